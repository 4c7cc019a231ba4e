"""The comparisons behind the README, docs/images.md and the model cards: our methods, their
baselines and the reference policies side by side with the paper's numbers, from the evaluation
results already on disk.

    python3 scripts/image_results.py [--set images|state] [--results docs/results] [--out DIR]

``--set images`` (default; out: docs/results/images) compares the visual-only runs, ``--set
state`` (out: docs/results/state) the state runs beside a random policy and the scripted experts
on the same starts. Reads ``<results>/<run>/results.json`` for the set's runs (missing runs are skipped) and writes
``<out>/summary.json``, ``<out>/summary.md`` and ``<out>/comparison.png`` (per-task success with
95% Wilson intervals, one bar per run, and the paper's averages as dashed lines).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

# (suite, run directory, label) per comparison set
RUNS = {"images": [
    ("mt10", "mt10-image", "SkillDiffuser (EfficientNet + PCA; planner sees the latent, language skip)"),
    ("mt10", "mt10-image-lang-diffuser", "Lang Diffuser"),
    ("mt10", "mt10-image-flat-bc", "flat BC"),
    # Before: 982 demonstrations, 2,500 steps, the planner blind to the observation.
    ("mt10", "mt10-image-2500", "SkillDiffuser, shipped before (2,500 steps)"),
    ("mt10", "mt10-image-dead-code", "SkillDiffuser + dead-code restarts (2,500 steps)"),
    ("mt10", "mt10-image-lang-diffuser-2500", "Lang Diffuser (2,500 steps)"),
    ("mt10", "mt10-image-flat-bc-2500", "flat BC (2,500 steps)"),
    ("mt10", "mt10-state", "SkillDiffuser, state (reference)"),
    ("mt10", "mt10-ref-random", "random policy"),
    ("mt10", "mt10-ref-expert", "scripted experts"),
    ("lorel", "lorel-image", "SkillDiffuser (EfficientNet + PCA; the state model's recipe: instruction in the low level, context 40, guidance 3.0; paired play, 13,058 episodes; action gain)"),
    ("lorel", "lorel-image-pairs-lang-diffuser", "Lang Diffuser, same paired image play, gain rule and validation (step 8,000)"),
    ("lorel", "lorel-image-standardised", "SkillDiffuser, standardised skip, action gain, 9,735 episodes (shipped before)"),
    ("lorel", "lorel-image-plain-skip", "SkillDiffuser, plain skip, no gain"),
    # Before: 3,275 play episodes, the planner blind to the observation, the paper's skill read-out.
    ("lorel", "lorel-image-3k", "SkillDiffuser, shipped before (3,275 episodes)"),
    ("lorel", "lorel-image-dead-code", "SkillDiffuser + dead-code restarts (3,275 episodes)"),
    ("lorel", "lorel-image-cnn", "SkillDiffuser (LOReL CNN, trained; 3,275 episodes)"),
    ("lorel", "lorel-image-lang-diffuser", "Lang Diffuser (3,275 episodes)"),
    ("lorel", "lorel-state", "SkillDiffuser, state (reference)"),
    ("lorel", "lorel-ref-random", "random policy"),
    ("lorel", "lorel-ref-expert", "scripted experts"),
], "state": [
    ("mt10", "mt10-state", "SkillDiffuser (language skip)"),
    ("mt10", "mt10-state-no-skip", "SkillDiffuser (paper's skill read-out)"),
    ("mt10", "mt10-state-lang-diffuser", "Lang Diffuser"),
    ("mt10", "mt10-state-flat-bc", "flat BC"),
    ("mt10", "mt10-ref-random", "random policy"),
    ("mt10", "mt10-ref-expert", "scripted experts"),
    ("lorel", "lorel-state", "SkillDiffuser, instruction in the low level at dropout 0.25, context 40, paired play, guidance 3.0 (shipped)"),
    ("lorel", "lorel-state-dropout-0", "SkillDiffuser, the same at dropout 0 (shipped before)"),
    ("lorel", "lorel-low-level-dropout-0.5", "SkillDiffuser, instruction in the low level at dropout 0.5, context 40, paired play"),
    ("lorel", "lorel-state-context-8", "SkillDiffuser, skill-only condition, context 8 (language skip, dead-code restarts, guidance 2.0, grounding, temperature 0; shipped before)"),
    ("lorel", "lorel-state-temperature-0.5", "SkillDiffuser (skill-only, shipped before) at the paper's noise temperature 0.5"),
    ("lorel", "lorel-state-no-grounding", "SkillDiffuser (skill-only, shipped before) without instruction grounding"),
    ("lorel", "lorel-state-lang-diffuser", "Lang Diffuser (guidance 2.0, grounding, temperature 0)"),
    ("lorel", "lorel-state-lang-diffuser-temperature-0.5", "Lang Diffuser (guidance 1.2, grounding, temperature 0.5)"),
    ("lorel", "lorel-state-flat-bc", "flat BC"),
    # Paired directed play (docs/compositions.md): the Lang Diffuser on data/lorel-pairs-20k.
    ("lorel", "lorel-pairs-lang-diffuser", "Lang Diffuser on paired play (data/lorel-pairs-20k)"),
    ("lorel", "lorel-pairs-flat-bc", "flat BC on paired play (data/lorel-pairs-20k)"),
    # The same play episodes without the hand target in the state (docs/lorel.md), shipped before it.
    ("lorel", "lorel-state-12d", "SkillDiffuser, 12-d state (no hand target)"),
    ("lorel", "lorel-state-cosine", "SkillDiffuser, 12-d state, cosine LR decay (not shipped)"),
    ("lorel", "lorel-state-12d-lang-diffuser", "Lang Diffuser, 12-d state"),
    ("lorel", "lorel-state-lang-diffuser-cosine", "Lang Diffuser, 12-d state, cosine LR decay"),
    ("lorel", "lorel-state-12d-flat-bc", "flat BC, 12-d state"),
    ("lorel", "lorel-ref-random", "random policy"),
    ("lorel", "lorel-ref-expert", "scripted experts"),
]}
TITLE = {"images": "visual-only", "state": "state observations"}
# Where each LOReL run's composition results are (default: ``<run>-compose``).
COMPOSE: dict[str, str] = {}
# The paper's visual-only results (Tables 1-3): MT10 average; LOReL task-wise, rephrasal-wise, compositions.
PAPER = {
    "mt10": {"SkillDiffuser": 23.3, "Lang Diffuser": 16.7, "LISA": 13.8, "Flat R3M": 13.3},
    "lorel": {"SkillDiffuser": {"tasks": 43.0, "rephrasals": 39.7, "compositions": 25.2}},
}


def _pct(x: float) -> float:
    return round(100.0 * x, 1)


def _codes_used(r: dict) -> int | None:
    """Skills chosen at least once (None for models without skills and reference policies)."""
    if not r.get("server", {}).get("num_skills"):
        return None
    m = r.get("skills_by_word", {})
    return m.get("codes_used", sum(1 for row in m.get("counts", []) if sum(row) > 0))


def summarise(results: Path, which: str = "images") -> dict:
    out: dict = {"set": which, "mt10": [], "lorel": [], "paper": PAPER}
    for suite, run, label in RUNS[which]:
        f = results / run / "results.json"
        if not f.exists():
            continue
        r = json.loads(f.read_text())
        o = r["overall"]
        server = r.get("server", {})
        row = {"run": run, "label": label, "policy": r.get("policy", "server"),
                   "planner": server.get("planner", "skill_diffuser") if server else None,
                   "encoder": server.get("observation_encoder", ""), "episodes": o["n"],
                   "seeds": sorted(o.get("per_seed", {})), "average": _pct(o["rate"]),
                   "ci": [_pct(c) for c in o["ci"]],
                   "tasks": {t: _pct(v["rate"]) for t, v in r["tasks"].items()},
                   "codes_used": _codes_used(r), "num_skills": server.get("num_skills", 0),
                   "skills": r.get("skills")}
        if suite == "lorel":
            row["rephrasals"] = {c: _pct(v["rate"]) for c, v in r["rephrase"]["categories"].items()}
            row["rephrasal_average"] = _pct(r["rephrase"]["average"])
            comp = results / COMPOSE.get(run, f"{run}-compose") / "results.json"
            if comp.exists():
                c = json.loads(comp.read_text())["overall"]
                row["compositions"] = {"rate": _pct(c["rate"]), "ci": [_pct(x) for x in c["ci"]], "episodes": c["n"]}
        out[suite].append(row)
    return out


def markdown(s: dict) -> str:
    kind = TITLE[s.get("set", "images")]
    lines = [f"## MT10, {kind} (average of per-task rates, 95% CI)", "",
             "| run | episodes (seeds) | average | 95% CI | codes used |", "|---|---|---|---|---|"]
    for r in s["mt10"]:
        lines.append(f"| {r['label']} | {r['episodes']} ({len(r['seeds'])}) | **{r['average']}%** | "
                     f"[{r['ci'][0]}, {r['ci'][1]}] | {r['codes_used'] if r['codes_used'] is not None else '–'} |")
    images = s.get("set", "images") == "images"  # the paper's numbers are for images
    if images:
        lines += ["", "Paper (R3M features): " + ", ".join(f"{k} {v}%" for k, v in PAPER["mt10"].items())]
    lines.append("")
    if s["mt10"]:
        tasks = list(s["mt10"][0]["tasks"])
        lines += ["| task | " + " | ".join(r["label"] for r in s["mt10"]) + " |",
                  "|---|" + "---|" * len(s["mt10"])]
        lines += [f"| {t} | " + " | ".join(f"{r['tasks'].get(t, '–')}%" for r in s["mt10"]) + " |" for t in tasks]
    lines += ["", f"## LOReL-style, {kind}", "",
              "| run | episodes (seeds) | task average | 95% CI (pooled) | rephrasal average | compositions | codes used |",
              "|---|---|---|---|---|---|---|"]
    for r in s["lorel"]:
        c = r.get("compositions")
        comp = f"{c['rate']}% [{c['ci'][0]}, {c['ci'][1]}] of {c['episodes']}" if c else "–"
        lines.append(f"| {r['label']} | {r['episodes']} ({len(r['seeds'])}) | **{r['average']}%** | "
                     f"[{r['ci'][0]}, {r['ci'][1]}] | {r['rephrasal_average']}% | {comp} | "
                     f"{r['codes_used'] if r['codes_used'] is not None else '–'} |")
    p = PAPER["lorel"]["SkillDiffuser"]
    lines += ["", (f"Paper (SkillDiffuser, images, 40k trajectories): tasks {p['tasks']}%, rephrasals "
              f"{p['rephrasals']}%, compositions {p['compositions']}%."), ""]
    if s["lorel"]:
        tasks = list(s["lorel"][0]["tasks"])
        cats = list(s["lorel"][0]["rephrasals"])
        lines += ["| task / rephrasing | " + " | ".join(r["label"] for r in s["lorel"]) + " |",
                  "|---|" + "---|" * len(s["lorel"])]
        lines += [f"| {t} | " + " | ".join(f"{r['tasks'].get(t, '–')}%" for r in s["lorel"]) + " |" for t in tasks]
        lines += [f"| *{c}* | " + " | ".join(f"{r['rephrasals'].get(c, '–')}%" for r in s["lorel"]) + " |"
                  for c in cats]
    return "\n".join(lines) + "\n"


def plot(s: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, 1, figsize=(12, 8))
    for ax, suite, paper in [(axes[0], "mt10", PAPER["mt10"]["SkillDiffuser"]),
                             (axes[1], "lorel", PAPER["lorel"]["SkillDiffuser"]["tasks"])]:
        runs = s[suite]
        if not runs:
            continue
        tasks = list(runs[0]["tasks"]) + ["average"]
        x = np.arange(len(tasks))
        w = 0.8 / len(runs)
        for i, r in enumerate(runs):
            v = [r["tasks"].get(t, 0.0) for t in tasks[:-1]] + [r["average"]]
            ax.bar(x + (i - (len(runs) - 1) / 2) * w, v, w, label=f"{r['label']} ({r['average']}%)")
        if s["set"] == "images":  # the paper's numbers are for image observations
            ax.axhline(paper, ls="--", c="k", lw=1, label=f"paper SkillDiffuser ({paper}%)")
        ax.set_xticks(x, tasks, rotation=20, ha="right", fontsize=8)
        ax.set_ylabel("success %")
        ax.set_ylim(0, 135)  # room for the legend above the bars
        ax.set_title(f"{'MT10' if suite == 'mt10' else 'LOReL-style'}, {TITLE[s['set']]}: per-task success")
        ax.legend(fontsize=7, ncol=3, loc="upper center")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", type=Path, default=Path("docs/results"))
    ap.add_argument("--set", choices=sorted(RUNS), default="images", dest="which")
    ap.add_argument("--out", type=Path, default=None, help="default: docs/results/<set>")
    a = ap.parse_args()
    a.out = a.out or Path("docs/results") / a.which
    s = summarise(a.results, a.which)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "summary.json").write_text(json.dumps(s, indent=1))
    (a.out / "summary.md").write_text(markdown(s))
    plot(s, a.out / "comparison.png")
    print(f"wrote {a.out}/summary.json, summary.md, comparison.png")


if __name__ == "__main__":
    main()
