"""Choose a training run's checkpoint by success on validation episodes, and plot the run.

A run trained with ``"keep_checkpoints": true`` keeps every checkpoint under
``RUN/training/checkpoints/step-N/``. This evaluates each of them (``scripts/evaluate.sh``) on
*validation* seeds — starts and goals disjoint from the reported evaluation seeds 0 1 2 and from
the training data — then writes ``OUT/training.json`` (success and losses against steps, the
chosen step) and ``OUT/training.png``; ``--install`` copies the best checkpoint into ``RUN`` (the
model directory that is served and shipped). Evaluations already in ``OUT/validation/step-N``
are reused, so an interrupted selection resumes, and a run still training can be selected again.

    python scripts/select_checkpoint.py --run models/mt10-state --suite mt10 \\
        --out docs/results/mt10-state --install -- --episodes 5 --seeds 100 101
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import subprocess

REPO = pathlib.Path(__file__).resolve().parents[1]
CHECKPOINT_FILES = ("config.json", "model.safetensors")


def checkpoints(run: pathlib.Path) -> list[tuple[int, pathlib.Path]]:
    root = run / "training" / "checkpoints"
    found = [(int(p.name.removeprefix("step-")), p) for p in root.glob("step-*")
             if all((p / f).exists() for f in CHECKPOINT_FILES)]
    return sorted(found)


def validate(step: int, ck: pathlib.Path, a: argparse.Namespace) -> dict:
    out = a.out / "validation" / f"step-{step}"
    results = out / "results.json"
    if not results.exists():
        print(f"[select] step {step}: evaluating {ck}", flush=True)
        subprocess.run(["bash", str(REPO / "scripts/evaluate.sh"), str(ck), a.suite, str(out),
                        *a.eval_args], check=True)
    res = json.loads(results.read_text())
    rates = [t["rate"] for t in res["tasks"].values()]
    return {"step": step, "rate": res["overall"]["rate"], "ci": res["overall"]["ci"],
            "n": res["overall"]["n"], "task_average": sum(rates) / len(rates),
            "tasks": {k: t["rate"] for k, t in res["tasks"].items()}}


def losses(run: pathlib.Path) -> list[dict]:
    log = run / "training" / "log.jsonl"
    return [json.loads(line) for line in log.read_text().splitlines() if line.strip()]


def plot(curve: list[dict], log: list[dict], best: int, title: str, path: pathlib.Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (ax_l, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    steps = [r["step"] for r in log]
    for key, label in [("loss_diffusion", "diffusion"), ("loss_inverse", "inverse dynamics"),
                       ("loss_commitment", "commitment")]:
        if any(r.get(key) for r in log):
            ax_l.plot(steps, [r[key] for r in log], label=label)
    ax_l.set_yscale("log")
    ax_l.set_xlabel("training step")
    ax_l.set_ylabel("loss")
    ax_l.legend()
    ax_l.set_title("training losses")
    xs = [c["step"] for c in curve]
    ys = [100 * c["task_average"] for c in curve]
    lo = [100 * c["ci"][0] for c in curve]
    hi = [100 * c["ci"][1] for c in curve]
    ax_s.fill_between(xs, lo, hi, alpha=0.2, label="95% CI (pooled)")
    ax_s.plot(xs, ys, marker="o", label="task average")
    ax_s.axvline(best, color="gray", linestyle="--", label=f"chosen: step {best}")
    ax_s.set_ylim(0, 100)
    ax_s.set_xlabel("training step")
    ax_s.set_ylabel("validation success (%)")
    ax_s.legend(loc="lower right")
    ax_s.set_title("validation success (seeds apart from the reported ones)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", type=pathlib.Path, required=True, help="training output directory")
    p.add_argument("--suite", choices=["mt10", "lorel", "lorel-compose"], required=True)
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--install", action="store_true", help="copy the best checkpoint into --run")
    p.add_argument("--chosen", type=int, help="the step chosen by another criterion (e.g. a "
                   "second validation set), marked and installed instead of the best here")
    p.add_argument("--every", type=int, default=1,
                   help="validate only the kept checkpoints whose step is a multiple of this "
                        "(ones validated before are always in the curve)")
    p.add_argument("eval_args", nargs="*", help="after --: skilldiffuser-eval arguments")
    a = p.parse_args()
    found = [(step, ck) for step, ck in checkpoints(a.run)
             if step % a.every == 0 or (a.out / "validation" / f"step-{step}" / "results.json").exists()]
    if not found:
        raise SystemExit(f"no kept checkpoints under {a.run}/training/checkpoints "
                         "(train with \"keep_checkpoints\": true)")
    curve = [validate(step, ck, a) for step, ck in found]
    # Ties go to the later checkpoint: more training at the same validation success.
    best = max(curve, key=lambda c: (c["task_average"], c["step"]))
    if a.chosen is not None:
        picked = next((c for c in curve if c["step"] == a.chosen), None)
        if picked is None:
            raise SystemExit(f"--chosen {a.chosen}: no validated checkpoint at that step")
        best = picked
    a.out.mkdir(parents=True, exist_ok=True)
    summary = {"run": str(a.run), "suite": a.suite, "validation_args": a.eval_args,
               "chosen_step": best["step"], "curve": curve, "losses": losses(a.run)}
    (a.out / "training.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot(curve, summary["losses"], best["step"], f"{a.run.name}: {a.suite}", a.out / "training.png")
    for c in curve:
        print(f"[select] step {c['step']:>6}: task average {100 * c['task_average']:5.1f}% "
              f"(pooled {100 * c['rate']:.1f}%, n={c['n']})", flush=True)
    print(f"[select] chosen: step {best['step']}", flush=True)
    if a.install:
        ck = dict(found)[best["step"]]
        for f in CHECKPOINT_FILES:
            shutil.copy2(ck / f, a.run / f)
        print(f"[select] installed step {best['step']} into {a.run}", flush=True)


if __name__ == "__main__":
    main()
