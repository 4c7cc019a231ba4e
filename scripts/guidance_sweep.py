#!/usr/bin/env python3
"""Guidance sweep summary: task and composition averages per guidance weight and planner, from
the results.json of `bash scripts/evaluate.sh COPY lorel|lorel-compose OUT --seeds …` runs on copies
of a checkpoint whose config.json differs only in `diffusion.guidance_weight`.

    python3 scripts/guidance_sweep.py --out DIR \\
        --run "SkillDiffuser" 2.0 TASKS.json COMPOSE.json --run "SkillDiffuser" 3.0 … --run "Lang Diffuser" 2.0 …

Writes DIR/guidance.json and DIR/guidance.png (two panels: tasks, compositions).
"""

from __future__ import annotations

import argparse
import json
import pathlib


def average(path: pathlib.Path) -> float:
    """The suite's average as the evaluation wrote it (the mean of the per-task rates), in percent."""
    return 100 * float(json.loads(path.read_text())["overall"]["rate"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--run", nargs=4, action="append", metavar=("PLANNER", "GUIDANCE", "TASKS", "COMPOSE"),
                   required=True)
    a = p.parse_args()
    rows = [{"planner": name, "guidance": float(g), "tasks": average(pathlib.Path(t)),
             "compositions": average(pathlib.Path(c)), "tasks_results": t, "compositions_results": c}
            for name, g, t, c in a.run]
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "guidance.json").write_text(json.dumps(rows, indent=1) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, key in zip(axes, ("tasks", "compositions")):
        for name in dict.fromkeys(r["planner"] for r in rows):
            pts = sorted((r["guidance"], r[key]) for r in rows if r["planner"] == name)
            ax.plot(*zip(*pts), marker="o", label=name)
        ax.set_xlabel("guidance weight")
        ax.set_ylabel(f"{key}, validation (%)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(a.out / "guidance.png", dpi=120)
    for r in rows:
        print(f"{r['planner']:14s} guidance {r['guidance']:.1f}: tasks {r['tasks']:.1f}%, compositions {r['compositions']:.1f}%")


if __name__ == "__main__":
    main()
