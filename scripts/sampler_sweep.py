"""MT10 success rate against the sampler's step count, one checkpoint, one protocol.

For each sampler (``ddpm``, ``ddpm:K`` respaced ancestral, ``ddim:K``; ``@bf16`` appended runs that
one with bf16 weights, e.g. ``ddim:10@bf16``) and each ``--weights`` precision, starts
``skilldiffuser serve --sampler S --weights W`` on the checkpoint, runs ``skilldiffuser-eval mt10``
with the same seeds and episodes, and collects the average success (Wilson 95% interval). Writes ``success_vs_steps.json`` and ``success_vs_steps.png``
into ``--out``. Runs already in ``--out/runs/<name>/results.json`` are reused (``--fresh`` redoes
them), so an interrupted sweep resumes.

    python scripts/sampler_sweep.py --out docs/results/speed \
        --samplers ddpm ddpm:20 ddim:2 ddim:5 ddim:10 ddim:20 ddim:50
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import socket
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_one(name: str, sampler: str, weights: str, a: argparse.Namespace) -> dict:
    out = a.out / "runs" / name
    results = out / "results.json"
    if results.exists() and not a.fresh:
        print(f"[sweep] {name}: reusing {results}", flush=True)
        return json.loads(results.read_text())
    addr = f"127.0.0.1:{free_port()}"
    env = dict(os.environ, RAYON_NUM_THREADS="1")
    out.mkdir(parents=True, exist_ok=True)
    log = open(out / "server.log", "w")  # noqa: SIM115 — closed with the server below
    server = subprocess.Popen(
        [str(a.binary), "serve", "--checkpoint", str(a.checkpoint), "--addr", addr,
         "--metrics-addr", "off", "--sampler", sampler, "--weights", weights],
        env=env, stdout=subprocess.DEVNULL, stderr=log)
    try:
        cmd = ["skilldiffuser-eval", "mt10", "--server", addr, "--episodes", str(a.episodes),
               "--seeds", *map(str, a.seeds), "--workers", str(a.workers), "--out", str(out)]
        print(f"[sweep] {name}: {' '.join(cmd)}", flush=True)
        t0 = time.time()
        subprocess.run(cmd, check=True)
        res = json.loads(results.read_text())
        res["sweep"] = {"sampler": sampler, "weights": weights, "wall_s": time.time() - t0}
        results.write_text(json.dumps(res, indent=2) + "\n")
        return res
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=60)
        log.close()


def steps_of(sampler: str, timesteps: int) -> int:
    return timesteps if sampler == "ddpm" else int(sampler.split(":")[1])


def reference(path: pathlib.Path, a: argparse.Namespace) -> dict:
    """A reference policy's results on the sweep's protocol (checked), as a row of the JSON."""
    res = json.loads((path / "results.json").read_text())
    seeds = sorted(int(s) for s in res["overall"]["per_seed"])
    n = res["overall"]["n"]
    if seeds != sorted(a.seeds) or n != a.episodes * len(seeds) * len(res["tasks"]):
        raise SystemExit(f"{path}: seeds {seeds} and {n} episodes are not this sweep's protocol")
    avg = res["overall"]
    return {"policy": res["policy"], "success": avg["rate"], "ci": avg["ci"], "episodes": n,
            "source": str(path.relative_to(REPO) if path.is_relative_to(REPO) else path)}


def plot(rows: list[dict], refs: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=150)
    for family, marker in (("DDPM", "o"), ("DDIM", "s")):
        for weights, style in (("f32", "-"), ("bf16", ":")):
            pts = sorted((r for r in rows if r["family"] == family and r["weights"] == weights),
                         key=lambda r: r["steps"])
            if not pts:
                continue
            x = [p["steps"] for p in pts]
            y = [100 * p["success"] for p in pts]
            err = [[100 * (p["success"] - p["ci"][0]) for p in pts],
                   [100 * (p["ci"][1] - p["success"]) for p in pts]]
            ax.errorbar(x, y, yerr=err, marker=marker, linestyle=style, capsize=3,
                        label=f"{family} ({weights})")
    for ref, color in zip(refs, ("tab:gray", "black")):
        ax.axhline(100 * ref["success"], color=color, linestyle="--", linewidth=1,
                   label=f"{ref['policy']} policy ({100 * ref['success']:.1f}%)")
    ax.set_xscale("log")
    ax.set_xlabel("denoising steps per replan")
    ax.set_ylabel("MT10 average success (%)")
    n = rows[0]["episodes"] if rows else 0
    ax.set_title(f"One checkpoint, same {n} episodes per point", fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", type=pathlib.Path, default=REPO / "models/mt10-state")
    p.add_argument("--binary", type=pathlib.Path, default=REPO / "target/release/skilldiffuser")
    p.add_argument("--samplers", nargs="+", default=["ddpm", "ddim:10"])
    p.add_argument("--weights", nargs="+", default=["f32"], choices=["f32", "bf16"])
    p.add_argument("--episodes", type=int, default=10, help="per task per seed")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=pathlib.Path, default=REPO / "runs/sampler-sweep")
    p.add_argument("--references", type=pathlib.Path, nargs="*",
                   default=[REPO / "docs/results/mt10-ref-random", REPO / "docs/results/mt10-ref-expert"],
                   help="results of reference policies on the same seeds and episodes "
                        "(skilldiffuser-eval mt10 --policy random|expert), drawn beside the sweep")
    p.add_argument("--fresh", action="store_true", help="re-run evaluations already on disk")
    a = p.parse_args(argv)
    diffusion = json.loads((a.checkpoint / "config.json").read_text())["model"]["diffusion"]
    timesteps = diffusion["schedule"]["timesteps"]
    refs = [reference(r, a) for r in a.references]
    rows = []
    plan = [(s.split("@")[0], s.split("@")[1]) if "@" in s else (s, w)
            for w in a.weights for s in a.samplers if "@" not in s or w == a.weights[0]]
    for sampler, weights in plan:
        name = f"{sampler.replace(':', '-')}-{weights}"
        res = run_one(name, sampler, weights, a)
        avg = res["overall"]
        rows.append({
            "sampler": sampler, "family": sampler.split(":")[0].upper(),
            "steps": steps_of(sampler, timesteps), "weights": weights,
            "success": avg["rate"], "ci": avg["ci"], "episodes": avg["n"],
            "successes": avg["successes"], "per_seed": avg["per_seed"],
            "per_task": {t: v["rate"] for t, v in res["tasks"].items()},
            "wall_s": res.get("sweep", {}).get("wall_s"),
        })
        print(f"[sweep] {name}: {100 * avg['rate']:.1f}% "
              f"[{100 * avg['ci'][0]:.1f}, {100 * avg['ci'][1]:.1f}]", flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    doc = {"checkpoint": str(a.checkpoint.relative_to(REPO) if a.checkpoint.is_relative_to(REPO)
                             else a.checkpoint),
           "seeds": a.seeds, "episodes_per_task_per_seed": a.episodes, "rows": rows,
           "references": refs}
    (a.out / "success_vs_steps.json").write_text(json.dumps(doc, indent=2) + "\n")
    plot(rows, refs, a.out / "success_vs_steps.png")
    print(f"[sweep] wrote {a.out / 'success_vs_steps.json'} and success_vs_steps.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
