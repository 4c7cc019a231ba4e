"""Load and soak test of ``skilldiffuser serve`` on loopback.

Starts the server on a state checkpoint, runs ``--episodes`` concurrent episodes (a share of them
over PlanStream, the rest unary) for ``--duration`` seconds — each episode runs ``--episode-steps``
steps, ends, and a new one starts in its place — and reports calls/s, latency percentiles with and
without a replan, errors by status code, step-index mismatches, non-finite replies, and the
server's RSS at the start (after warm-up), the end and its maximum. Exits 1 if any check fails.

    python3 scripts/soak.py --checkpoint models/mt10-state --episodes 64 --duration 300
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib
import socket
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
from skilldiffuser_client import PolicyClient

REPO = pathlib.Path(__file__).resolve().parents[1]


def rss_mib(pid: int) -> float:
    """The resident set of process ``pid``, MiB."""
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for pid {pid}")


class Tally:
    """What the episode threads saw, under one lock."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency: dict[bool, list[float]] = {True: [], False: []}  # replanned → seconds
        self.errors: collections.Counter[str] = collections.Counter()
        self.mismatches = 0
        self.non_finite = 0
        self.episodes = 0

    def call(self, seconds: float, replanned: bool, step_ok: bool, finite: bool) -> None:
        with self.lock:
            self.latency[replanned].append(seconds)
            self.mismatches += not step_ok
            self.non_finite += not finite

    def error(self, code: str) -> None:
        with self.lock:
            self.errors[code] += 1


def run_episodes(client: PolicyClient, worker: int, stream: bool, steps: int, dim: int,
                 stop: threading.Event, tally: Tally) -> None:
    """Episodes back to back until ``stop``; observations drift like a moving arm."""
    rng = np.random.default_rng(worker)
    n = 0
    while not stop.is_set():
        obs = rng.uniform(-0.3, 0.3, dim).astype(np.float32)
        try:
            with client.episode("reach the goal point", seed=worker * 100_000 + n, stream=stream) as ep:
                for t in range(steps):
                    if stop.is_set():
                        break
                    obs = obs + rng.normal(0, 0.01, dim).astype(np.float32)
                    start = time.perf_counter()
                    r = ep.plan(obs)
                    finite = bool(np.isfinite(r.action).all() and np.isfinite(r.planned_latents).all())
                    tally.call(time.perf_counter() - start, r.replanned, r.step == t, finite)
        except grpc.RpcError as e:
            tally.error(e.code().name)
        n += 1
        with tally.lock:
            tally.episodes += 1


def percentiles(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1e3
    return {"n": len(xs), "p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99))}


def shown(path: pathlib.Path) -> str:
    """``path`` relative to the repository when inside it, so reports name no machine's paths."""
    path = path.resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def free_address() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"127.0.0.1:{s.getsockname()[1]}"


def soak(args: argparse.Namespace) -> dict:
    address = free_address()
    server = subprocess.Popen([str(args.binary), "serve", "--checkpoint", str(args.checkpoint),
                               "--addr", address, "--metrics-addr", "off", *args.server_arg],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        client = PolicyClient(address)
        client.wait_ready()
        info = client.info()
        if info.observation_kind != "state":
            raise SystemExit(f"soak: {args.checkpoint} takes {info.observation_kind} observations; "
                             "the soak drives state models")
        dim = info.observation_shape[0]
        stop, tally = threading.Event(), Tally()
        n_stream = round(args.episodes * args.stream_share)
        threads = [threading.Thread(target=run_episodes, daemon=True,
                                    args=(client, w, w < n_stream, args.episode_steps, dim, stop, tally))
                   for w in range(args.episodes)]
        for t in threads:
            t.start()
        start = time.monotonic()
        time.sleep(min(args.warmup, args.duration))
        rss_start = rss = rss_max = rss_mib(server.pid)
        calls_at_warmup = sum(len(v) for v in tally.latency.values())
        next_report = time.monotonic() + args.report_every
        while time.monotonic() - start < args.duration:
            time.sleep(1)
            rss = rss_mib(server.pid)
            rss_max = max(rss_max, rss)
            if time.monotonic() >= next_report:
                calls = sum(len(v) for v in tally.latency.values())
                print(f"soak: {time.monotonic() - start:.0f}/{args.duration:.0f} s, {calls} calls, "
                      f"{sum(tally.errors.values())} errors, server RSS {rss:.0f} MiB", flush=True)
                next_report += args.report_every
        stop.set()
        for t in threads:
            t.join(timeout=60)
        elapsed = time.monotonic() - start
        calls = sum(len(v) for v in tally.latency.values())
        steady = calls - calls_at_warmup
        client.close()
    finally:
        server.terminate()
        code = server.wait(timeout=60)
    return {
        "checkpoint": shown(args.checkpoint), "episodes_concurrent": args.episodes, "stream_episodes": n_stream,
        "episode_steps": args.episode_steps, "duration_s": elapsed, "calls": calls,
        "calls_per_s": steady / max(elapsed - args.warmup, 1e-9), "episodes_run": tally.episodes,
        "replan": percentiles(tally.latency[True]), "step": percentiles(tally.latency[False]),
        "errors": dict(tally.errors), "step_mismatches": tally.mismatches, "non_finite": tally.non_finite,
        "rss_mib": {"start": rss_start, "end": rss, "max": rss_max}, "server_exit": code,
    }


def failures(r: dict, max_rss_growth_mib: float) -> list[str]:
    """What the run got wrong (empty when it passed)."""
    out = []
    if r["errors"]:
        out.append(f"errors {r['errors']}")
    if r["step_mismatches"]:
        out.append(f"{r['step_mismatches']} replies with a wrong step index")
    if r["non_finite"]:
        out.append(f"{r['non_finite']} non-finite replies")
    if r["rss_mib"]["end"] - r["rss_mib"]["start"] > max_rss_growth_mib:
        out.append(f"server RSS grew {r['rss_mib']['end'] - r['rss_mib']['start']:.0f} MiB "
                   f"(bound {max_rss_growth_mib:.0f})")
    if r["server_exit"] != 0:
        out.append(f"server exited {r['server_exit']} on SIGTERM")
    if r["calls"] == 0:
        out.append("no calls completed")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--binary", type=pathlib.Path, default=REPO / "target" / "release" / "skilldiffuser")
    p.add_argument("--checkpoint", type=pathlib.Path, default=REPO / "models" / "mt10-state")
    p.add_argument("--episodes", type=int, default=64, help="concurrent episodes (default 64)")
    p.add_argument("--stream-share", type=float, default=0.5, help="share over PlanStream (default 0.5)")
    p.add_argument("--episode-steps", type=int, default=100, help="steps before an episode ends (default 100)")
    p.add_argument("--duration", type=float, default=300, help="seconds (default 300)")
    p.add_argument("--warmup", type=float, default=10, help="seconds before RSS start and calls/s (default 10)")
    p.add_argument("--max-rss-growth-mib", type=float, default=64, help="fail above this (default 64)")
    p.add_argument("--report-every", type=float, default=30, help="seconds between progress lines")
    p.add_argument("--server-arg", action="append", default=[], help="extra `serve` argument (repeatable)")
    p.add_argument("--json", type=pathlib.Path, help="write the report here")
    args = p.parse_args()
    r = soak(args)
    print(json.dumps(r, indent=1))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    bad = failures(r, args.max_rss_growth_mib)
    if bad:
        sys.exit("soak failed: " + "; ".join(bad))
    print("soak passed")


if __name__ == "__main__":
    main()
