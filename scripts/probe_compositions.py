"""Where does a served LOReL-style model fail a composition? Part by part, step by step.

Runs the twelve composition instructions from ``skilldiffuser-eval lorel-compose``'s starts
(a state model) for 40 steps and prints, per composition: how often each part ever
held against the start, at which step it first held, how often a part held and was undone later,
how often all parts held at once (success), and the skill codes before and after the first part
held — a skill predictor that switches with the task changes its code there.

    python3 scripts/probe_compositions.py --server 127.0.0.1:50051 [--repeats 5] [--seeds 0] [--json OUT]

Use validation seeds (100, 101, …) when the probe guides a change.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
from skilldiffuser_client import PolicyClient
from skilldiffuser_client.envs.lorel import LorelEnv
from skilldiffuser_client.envs.lorel_instructions import COMPOSITIONS
from skilldiffuser_client.evaluate_lorel import COMPOSE_OFFSET, episode_start

STEPS = 40  # the composition suite's episode length


def episode(client: PolicyClient, env: LorelEnv, task: str, seed: int, index: int, repeat: int) -> dict:
    """One composition episode from the suite's start: per step, which of its parts hold; per
    replan, the skill code."""
    motions = COMPOSITIONS[task]
    obs, initial = env.reset_for_eval(*episode_start(seed, index, repeat, motions))
    held, codes = [], []
    with client.episode(task, seed=seed * 100000 + index * 1000 + repeat) as ep:
        for step in range(STEPS):
            r = ep.plan(obs)
            if r.replanned:
                codes.append((step, int(r.skill)))
            res = env.step(r.action)
            obs = res.observation
            held.append([m.holds(initial, res.state) for m in motions])
            if all(held[-1]):
                break
    return {"held": held, "codes": codes, "success": all(held[-1])}


def summarise(task: str, eps: list[dict]) -> dict:
    parts = [m.phrase for m in COMPOSITIONS[task]]
    first = [[next((t for t, h in enumerate(e["held"]) if h[p]), None) for p in range(len(parts))] for e in eps]
    undone = [sum(1 for e in eps if any(h[p] for h in e["held"]) and not e["held"][-1][p])
              for p in range(len(parts))]
    before, after = [], []
    for e, f in zip(eps, first):
        t0 = min((t for t in f if t is not None), default=None)
        for step, code in e["codes"]:
            (before if t0 is None or step <= t0 else after).append(code)
    return {
        "parts": parts,
        "ever": [sum(f[p] is not None for f in first) for p in range(len(parts))],
        "first_step": [float(np.mean([f[p] for f in first if f[p] is not None])) if any(f[p] is not None for f in first)
                    else None for p in range(len(parts))],
        "undone": undone, "success": sum(e["success"] for e in eps), "episodes": len(eps),
        "codes_before": sorted(set(before)), "codes_after": sorted(set(after)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", required=True)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--json", type=pathlib.Path)
    args = ap.parse_args()
    client = PolicyClient(args.server)
    client.wait_ready()
    env, out = LorelEnv("state"), {}
    for i, task in enumerate(COMPOSITIONS):
        eps = [episode(client, env, task, s, COMPOSE_OFFSET + i, r)
               for s in args.seeds for r in range(args.repeats)]
        s = out[task] = summarise(task, eps)
        print(f"{task}: {s['success']}/{s['episodes']}")
        for p, name in enumerate(s["parts"]):
            fs = "-" if s["first_step"][p] is None else f"{s['first_step'][p]:.1f}"
            print(f"    {name:24s} held in {s['ever'][p]}/{s['episodes']} (first at step {fs}), undone in {s['undone'][p]}")
        print(f"    codes before the first part held {s['codes_before']}, after {s['codes_after']}")
    multi = [s for s in out.values() if len(s["parts"]) > 1]
    switched = sum(1 for s in multi if set(s["codes_after"]) - set(s["codes_before"]))
    held = sum(sum(s["ever"]) for s in multi)
    parts = sum(len(s["parts"]) * s["episodes"] for s in multi)
    print(f"all: {sum(s['success'] for s in out.values())}/{sum(s['episodes'] for s in out.values())} successes; "
          f"a new code after the first part held in {switched} of {len(multi)} multi-part compositions; "
          f"{held} of {parts} of their parts held at some step")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
