"""The numbers and outputs of an evaluation, the same for every suite: summaries with 95% Wilson
intervals (per task, overall, per seed, per instruction), the text table, and the output files
(results.json, one success chart per table, the skill heatmap of a served model with skills).
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .stats import clustered_mean_interval, wilson_interval
from .suite import EpisodeRecord


def summary(records: Sequence[EpisodeRecord]) -> dict:
    """n, successes, rate, 95% Wilson interval and mean steps of some episodes."""
    n = len(records)
    k = sum(1 for r in records if r.success)
    lo, hi = wilson_interval(k, n)
    return dict(n=n, successes=k, rate=k / n if n else 0.0, ci=[lo, hi],
                mean_steps=float(np.mean([r.steps for r in records])) if n else 0.0)


def with_seeds(records: Sequence[EpisodeRecord], seeds: Iterable[int]) -> dict:
    """:func:`summary` plus the rate per evaluation seed."""
    s = summary(records)
    s["per_seed"] = {str(seed): summary([r for r in records if r.seed == seed])["rate"] for seed in seeds}
    return s


def summarise(records: Sequence[EpisodeRecord], tasks: list[str], seeds: Iterable[int],
              per_instruction: bool) -> dict:
    """Per-task, overall and (optionally) per-instruction results from episode records.

    ``overall.rate`` is the mean of the per-task rates (each task weighs the same); its ``ci`` is
    the Wilson interval of all episodes pooled (``pooled_rate``), ``ci_starts`` a bootstrap
    interval of ``rate`` with the start (task, seed, episode index) as the unit
    (:func:`.stats.clustered_mean_interval`), present where instructions share starts: there it is
    the honest one.
    """
    seeds = list(seeds)
    by_task = {t: with_seeds([r for r in records if r.task == t], seeds) for t in tasks}
    pooled = summary(records)
    overall = dict(
        n=pooled["n"], successes=pooled["successes"],
        rate=float(np.mean([s["rate"] for s in by_task.values()])) if by_task else 0.0,
        pooled_rate=pooled["rate"], ci=pooled["ci"], mean_steps=pooled["mean_steps"],
        per_seed={str(seed): float(np.mean([s["per_seed"][str(seed)] for s in by_task.values()]))
                  for seed in seeds} if by_task else {},
    )
    starts = by_start((r.task, r.seed, r.spec.episode, r.success) for r in records)
    # Only where starts are shared: with one episode per start the pooled interval says it all.
    if any(len(c) > 1 for clusters in starts.values() for c in clusters):
        overall["ci_starts"] = list(clustered_mean_interval(starts))
    out: dict[str, Any] = dict(tasks=by_task, overall=overall)
    if per_instruction:
        out["instructions"] = {
            t: {ins: with_seeds([r for r in records if r.task == t and r.instruction == ins], seeds)
                for ins in dict.fromkeys(r.instruction for r in records if r.task == t)}
            for t in tasks
        }
    return out


def by_start(episodes: Iterable[tuple[str, int, int, bool]]) -> dict[str, list[list[bool]]]:
    """Per task, the successes of its episodes grouped by start, from (task, seed, episode index,
    success) — every suite's specs carry the index as ``episode`` (LOReL-style: the repeat)."""
    out: dict[str, dict[tuple[int, int], list[bool]]] = {}
    for task, seed, episode, success in episodes:
        out.setdefault(task, {}).setdefault((seed, episode), []).append(success)
    return {t: list(starts.values()) for t, starts in out.items()}


def pct(x: float) -> str:
    """A rate as ``' 42.0%'``."""
    return f"{100 * x:5.1f}%"


def row(name: str, s: Mapping, width: int) -> str:
    """One table row: name, successes/n, rate, interval, mean steps."""
    lo, hi = s["ci"]
    return (f"{name:{width}s} {s['successes']:>4d}/{s['n']:<4d} {pct(s['rate']):>7s}   "
            f"[{pct(lo)}, {pct(hi)}] {s['mean_steps']:10.1f}")


def header(label: str, width: int) -> str:
    """The table header over rows of :func:`row`."""
    return f"{label:{width}s} {'succ/n':^9s} {'rate':>7s}   {'95% CI':^16s} {'mean steps':>10s}"


def format_table(results: Mapping, label: str = "task") -> str:
    """The per-task table (and per-seed averages, per-instruction rows) as text."""
    width = max([26, *(len(t) + 1 for t in results["tasks"])])
    lines = [header(label, width)]
    lines += [row(t, s, width) for t, s in results["tasks"].items()]
    o = results["overall"]
    lines.append(row("average", o, width))
    lines.append("(average: mean of the per-task rates; interval and mean steps from all episodes pooled)")
    if "ci_starts" in o:
        lo, hi = o["ci_starts"]
        lines.append(f"average, 95% CI with the start as the unit (bootstrap): [{pct(lo)}, {pct(hi)}]")
    if len(o["per_seed"]) > 1:
        per_seed = ", ".join(f"seed {k}: {pct(v).strip()}" for k, v in o["per_seed"].items())
        lines.append(f"per-seed averages: {per_seed}")
    for t, per in results.get("instructions", {}).items():
        for ins, s in per.items():
            lines.append("  " + row(t, s, width - 2) + f"  {ins!r}")
    return "\n".join(lines)


def write_outputs(results: dict, out: Path, episodes: list[dict], num_skills: int | None,
                  charts: Mapping[str, tuple[Mapping, str | None]]) -> None:
    """Writes ``out/results.json``, one success bar chart per entry of ``charts``
    (file name → (results-like mapping with ``tasks`` and ``overall``, title or None for the
    default)) and, when a served model has skills (``num_skills``; None for the reference
    policies), ``out/skills.png`` from the ``episodes`` (results.json's entries); prints what it
    wrote."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    written = [out / "results.json"]
    try:
        from .plots import skill_heatmap, success_bar_chart  # noqa: PLC0415 — matplotlib is optional

        for name, (res, title) in charts.items():
            written.append(success_bar_chart(res, out / name, title=title))
        if num_skills:
            written.append(skill_heatmap(episodes, out / "skills.png", num_skills=num_skills))
        else:  # no skills chosen: no heatmap, and none left over from an earlier run in ``out``
            (out / "skills.png").unlink(missing_ok=True)
        print("wrote " + ", ".join(str(p) for p in written))
    except ImportError as e:
        print(f"wrote {out / 'results.json'} (no plots: {e}; install skilldiffuser-client[plots])",
              file=sys.stderr)
