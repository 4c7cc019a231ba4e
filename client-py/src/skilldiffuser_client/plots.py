"""Figures of an evaluation, written as PNG with matplotlib's Agg canvas (no display, no pyplot state).

- :func:`success_bar_chart`: per-task success rates with 95% Wilson intervals and the average.
- :func:`skill_heatmap`: the paper's interpretability figure, which skills the planner chose for
  which instruction words.
- :func:`frame_montage`: a grid of rendered frames (the LOReL montages in docs/lorel/).
"""

from __future__ import annotations

import pathlib
import re
import textwrap
from collections.abc import Iterable, Mapping

import numpy as np

from .skill_stats import skill_stats

# Function words dropped from the heatmap's columns: they carry no task meaning.
STOPWORDS = frozenset({
    "a", "an", "the", "to", "of", "and", "or", "with", "from", "into", "onto", "in", "on", "at",
    "for", "by", "your", "its", "it", "then", "is",
})


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def instruction_words(instruction: str) -> list[str]:
    """The content words of an instruction: lowercased, punctuation stripped, :data:`STOPWORDS`
    dropped, each once, in order.

    >>> instruction_words("Pick a puck, and place the puck to the goal")
    ['pick', 'puck', 'place', 'goal']
    """
    out: list[str] = []
    for w in re.findall(r"[a-z0-9]+", instruction.lower()):
        if w not in STOPWORDS and w not in out:
            out.append(w)
    return out


def skill_word_matrix(records: Iterable[Mapping], num_skills: int | None = None) -> dict:
    """How often each skill was chosen, per instruction word.

    ``records`` are episode records with ``instruction`` and ``skills`` (the skill index of every
    replanning step). Column w counts the skills chosen in the episodes whose instruction contains
    word w, normalised to sum to 1 (all zeros if those episodes never replanned). Rows are skills
    ``0 .. K-1`` with K the larger of ``num_skills`` and the highest index seen + 1.

    Returns ``{"words", "skills", "counts", "frequency", "codes_used"}`` (JSON-ready;
    ``codes_used`` is the number of skills chosen at least once — the paper's "11 of 20"; 0 for
    models without skills, whose replies all carry skill 0).
    """
    records = list(records)
    words: list[str] = []
    for r in records:
        for w in instruction_words(r["instruction"]):
            if w not in words:
                words.append(w)
    seen = [int(k) for r in records for k in r["skills"]]
    k_rows = max(num_skills or 0, (max(seen) + 1) if seen else 0, 1)
    col = {w: j for j, w in enumerate(words)}
    counts = np.zeros((k_rows, len(words)), dtype=np.int64)
    for r in records:
        cols = [col[w] for w in instruction_words(r["instruction"])]
        for k in r["skills"]:
            counts[int(k), cols] += 1
    totals = counts.sum(axis=0, keepdims=True)
    freq = np.divide(counts, totals, out=np.zeros(counts.shape, dtype=np.float64), where=totals > 0)
    return dict(words=words, skills=list(range(k_rows)), counts=counts.tolist(), frequency=freq.tolist(),
                codes_used=int((counts.sum(axis=1) > 0).sum()) if num_skills != 0 else 0)


def success_bar_chart(results: Mapping, path: str | pathlib.Path, title: str | None = None) -> pathlib.Path:
    """Per-task success rate bars with 95% Wilson-interval error bars and the average (mean of the
    per-task rates) as a dashed line; writes a PNG to ``path`` and returns it.

    ``results`` is what :func:`skilldiffuser_client.evaluate.evaluate_mt10` returns (``tasks``:
    task → ``{rate, ci, n}``; ``overall``: ``{rate}``), or any mapping of that shape (the LOReL
    evaluation also charts its rephrase categories this way). ``title`` replaces "MT10 success
    rates — <model>".
    """
    path = pathlib.Path(path)
    tasks = list(results["tasks"])
    rates = np.array([results["tasks"][t]["rate"] for t in tasks], dtype=np.float64) * 100
    lo = np.array([results["tasks"][t]["ci"][0] for t in tasks], dtype=np.float64) * 100
    hi = np.array([results["tasks"][t]["ci"][1] for t in tasks], dtype=np.float64) * 100
    yerr = np.stack([np.clip(rates - lo, 0, None), np.clip(hi - rates, 0, None)]) if tasks else None
    avg = float(results["overall"]["rate"]) * 100

    fig = _figure(max(6.0, 0.75 * len(tasks) + 2.5), 4.8)
    ax = fig.add_subplot()
    x = np.arange(len(tasks))
    ax.bar(x, rates, yerr=yerr, capsize=4, color="#4C72B0", ecolor="#333333", label="success rate (95% CI)")
    for xi, t, top in zip(x, tasks, hi, strict=True):
        r = results["tasks"][t]
        ax.text(xi, top + 1.5, f"{r['successes']}/{r['n']}", ha="center", va="bottom", fontsize=7,
                color="#222222")
    ax.axhline(avg, linestyle="--", color="#C44E52", label=f"average {avg:.1f}%")
    ax.set_xticks(x, tasks, rotation=35, ha="right")
    ax.set_xlim(-0.6, max(len(tasks) - 0.4, 0.6))
    ax.set_ylim(0, 122)  # headroom for the labels and the legend
    ax.set_yticks(np.arange(0, 101, 20))
    ax.set_ylabel("success rate (%)")
    ns = sorted({int(results["tasks"][t]["n"]) for t in tasks})
    per = f"{ns[0]} episodes per task" if len(ns) == 1 else "episodes per task vary"
    if title is None:
        model = results.get("server", {}).get("model_id", "")
        title = f"MT10 success rates{f' — {model}' if model else ''}"
    ax.set_title(f"{title} ({per})")
    ax.legend(loc="upper center", ncols=2, fontsize="small", frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=120)
    return path


def skill_heatmap(records: Iterable[Mapping], path: str | pathlib.Path,
                  num_skills: int | None = None) -> pathlib.Path:
    """The interpretability figure: rows are skill indices, columns the words of the instructions
    (see :func:`skill_word_matrix`), a cell the share of replanning steps that chose skill k in the
    episodes whose instruction contains the word; the title gives the replans, the codes used and
    (for records with tasks) the task– and instruction–code NMI (:mod:`.skill_stats`). Writes a
    PNG to ``path`` and returns it.
    """
    path = pathlib.Path(path)
    records = list(records)
    m = skill_word_matrix(records, num_skills)
    words, skills = m["words"], m["skills"]
    freq = np.asarray(m["frequency"], dtype=np.float64).reshape(len(skills), len(words))

    fig = _figure(max(5.0, 0.45 * len(words) + 2.5), max(3.5, 0.3 * len(skills) + 2.0))
    ax = fig.add_subplot()
    if words:
        im = ax.imshow(freq, aspect="auto", cmap="viridis", vmin=0.0, vmax=max(float(freq.max()), 1e-9),
                       interpolation="nearest")
        fig.colorbar(im, ax=ax, label="share of replans (per word)")
        ax.set_xticks(np.arange(len(words)), words, rotation=60, ha="right")
        if len(skills) <= 64:
            ax.set_yticks(np.arange(len(skills)), [str(k) for k in skills])
        if freq.size <= 300:
            for (i, j), v in np.ndenumerate(freq):
                if v > 0:
                    ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=6,
                            color="white" if v < 0.6 * freq.max() else "black")
    else:
        ax.text(0.5, 0.5, "no episodes", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        ax.set_yticks([])
    ax.set_xlabel("instruction word")
    ax.set_ylabel("skill index")
    n_rep = sum(len(r["skills"]) for r in records)
    title = (f"Skills chosen per instruction word ({n_rep} replans; "
             f"{m['codes_used']} of {len(skills)} codes used)")
    st = skill_stats(records, num_skills) if records and all("task" in r for r in records) else None
    if st is not None:
        title += (f"\ntask–code NMI {st['task_code_nmi']:.2f}, "
                  f"instruction–code NMI {st['instruction_code_nmi']:.2f}")
    ax.set_title(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=120)
    return path


def frame_montage(rows: Iterable[tuple[str, list[np.ndarray]]], path: str | pathlib.Path,
                  columns: Iterable[str] = ()) -> pathlib.Path:
    """A grid of RGB frames (uint8 ``(H, W, 3)``): one row per ``(label, frames)``, column titles
    ``columns``; writes a PNG to ``path`` and returns it."""
    path = pathlib.Path(path)
    rows = list(rows)
    columns = list(columns)
    ncol = max(len(f) for _, f in rows)
    fig = _figure(1.9 * ncol + 0.4, 2.0 * len(rows) + 0.9)
    for i, (label, frames) in enumerate(rows):
        for j, frame in enumerate(frames):
            ax = fig.add_subplot(len(rows), ncol, i * ncol + j + 1)
            ax.imshow(frame, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0 and j < len(columns):
                title = "\n".join(textwrap.fill(line, 24) for line in columns[j].split("\n"))
                ax.set_title(title, fontsize=8)
            if j == 0:
                ax.set_ylabel(label, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100)
    return path
