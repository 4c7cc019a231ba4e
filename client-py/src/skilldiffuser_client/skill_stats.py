"""Skill quality as numbers: which of the codebook's skill codes a served model chose, and how
much the choice says about the task and the instruction (results.json's ``skills``).

A *replan* is one replanning step of one episode (``skills[j]`` of an episode record); every
number below counts replans, so long episodes weigh more than short ones.

- ``codes_used``: distinct codes chosen over all replans; ``num_codes``: the codebook size.
- ``share_per_code``: code → its share of all replans (codes never chosen are left out).
- ``code_entropy_bits``: H(code) in bits (0: one code for everything; log2 K: all K codes alike).
- ``task_code_nmi``: normalised mutual information between the episode's task and the code,
  ``I(task; code) / sqrt(H(task) · H(code))`` (the geometric normalisation), from the plug-in
  (empirical) distribution over replans; 1 when the code determines the task and the task the
  code, 0 when they are independent, and 0 by definition when either entropy is 0 (one task, or
  one code). ``instruction_code_nmi``: the same with the instruction strings in place of the
  tasks. The plug-in estimate is biased upwards when there are few replans per label.
- ``per_task``: task → its most frequent code (the lowest on ties), that code's share of the
  task's replans, and the task's number of replans.

``python -m skilldiffuser_client.skill_stats RESULTS.json [...]`` prints the summary line and the
JSON of existing results (``--write`` stores it back as their ``skills``).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from collections.abc import Hashable, Iterable, Mapping, Sequence

import numpy as np


def entropy_bits(counts: Iterable[float]) -> float:
    """The entropy in bits of the distribution proportional to ``counts`` (0 for no mass)."""
    c = np.asarray(list(counts), dtype=np.float64)
    n = c.sum()
    if n <= 0:
        return 0.0
    p = c[c > 0] / n
    return max(0.0, float(-(p * np.log2(p)).sum()))


def mutual_information_bits(joint: np.ndarray) -> float:
    """I(A; B) in bits of the distribution proportional to the contingency table ``joint`` (A × B)."""
    joint = np.asarray(joint, dtype=np.float64)
    n = joint.sum()
    if n <= 0:
        return 0.0
    p = joint / n
    indep = p.sum(axis=1, keepdims=True) * p.sum(axis=0, keepdims=True)
    nz = p > 0
    return max(0.0, float((p[nz] * np.log2(p[nz] / indep[nz])).sum()))


def normalised_mi(joint: np.ndarray) -> float:
    """``I(A; B) / sqrt(H(A) · H(B))`` of the contingency table ``joint``, in [0, 1]; 0 when either
    entropy is 0."""
    joint = np.asarray(joint, dtype=np.float64)
    ha, hb = entropy_bits(joint.sum(axis=1)), entropy_bits(joint.sum(axis=0))
    if ha <= 0 or hb <= 0:
        return 0.0
    return float(np.clip(mutual_information_bits(joint) / np.sqrt(ha * hb), 0.0, 1.0))


def contingency(labels: Sequence[Hashable], codes: Sequence[int], num_codes: int) -> np.ndarray:
    """Counts of (label, code) pairs: rows are the distinct labels in order of first appearance,
    columns the codes ``0 .. num_codes-1``."""
    rows = {lab: i for i, lab in enumerate(dict.fromkeys(labels))}
    table = np.zeros((len(rows), num_codes), dtype=np.int64)
    np.add.at(table, (np.asarray([rows[lab] for lab in labels], dtype=np.int64),
                      np.asarray(codes, dtype=np.int64)), 1)
    return table


def skill_stats(records: Iterable[Mapping], num_codes: int | None = None) -> dict | None:
    """The skill numbers (module docstring) of episode records with ``task``, ``instruction`` and
    ``skills``; ``num_codes`` is the codebook size (None: the highest code seen + 1). None for a
    model without skills (``num_codes == 0``)."""
    if num_codes == 0:
        return None
    records = list(records)
    tasks = [r["task"] for r in records for _ in r["skills"]]
    instructions = [r["instruction"] for r in records for _ in r["skills"]]
    codes = [int(k) for r in records for k in r["skills"]]
    k = max(num_codes or 0, max(codes) + 1 if codes else 0)
    per_code = np.bincount(np.asarray(codes, dtype=np.int64), minlength=k)
    n = len(codes)
    by_task = contingency(tasks, codes, k)
    rows = dict(zip(dict.fromkeys(tasks), by_task, strict=True))
    per_task = {}
    for task in dict.fromkeys(r["task"] for r in records):  # tasks that never replanned too
        row = rows.get(task, np.zeros(k, dtype=np.int64))
        total = int(row.sum())
        best = int(np.argmax(row)) if total else None
        per_task[task] = dict(code=best, share=float(row[best] / total) if total else 0.0, replans=total)
    return dict(
        num_codes=k, replans=n, codes_used=int((per_code > 0).sum()),
        share_per_code={str(c): float(per_code[c] / n) for c in range(k) if per_code[c] > 0},
        code_entropy_bits=entropy_bits(per_code),
        task_code_nmi=normalised_mi(by_task),
        instruction_code_nmi=normalised_mi(contingency(instructions, codes, k)),
        per_task=per_task,
    )


def format_skills(stats: Mapping) -> str:
    """The summary line: ``skills: 7 of 20 codes used, task–code NMI 0.62, instruction–code NMI 0.55,
    code entropy 2.31 bits (1234 replans)``."""
    return (f"skills: {stats['codes_used']} of {stats['num_codes']} codes used, "
            f"task–code NMI {stats['task_code_nmi']:.2f}, "
            f"instruction–code NMI {stats['instruction_code_nmi']:.2f}, "
            f"code entropy {stats['code_entropy_bits']:.2f} bits ({stats['replans']} replans)")


def results_skill_stats(results: Mapping) -> tuple[dict | None, str]:
    """(the skill numbers of a results.json, its summary line): None and a line saying why for
    the reference policies (no ``server`` block) and for models without skills."""
    server = results.get("server")
    if not server:
        policy = results.get("policy") or ("expert" if "expert" in results else "reference")
        return None, f"skills: none (policy {policy!r} chooses no skills)"
    stats = skill_stats(results["episodes"], int(server["num_skills"]))
    if stats is None:
        return None, f"skills: none ({server.get('planner') or 'the model'} has no skill codes)"
    return stats, format_skills(stats)


def main(argv: list[str] | None = None) -> int:
    """``python -m skilldiffuser_client.skill_stats RESULTS.json [...] [--write]``."""
    p = argparse.ArgumentParser(prog="python -m skilldiffuser_client.skill_stats",
                                description="Skill numbers (codes used, share per code, task/instruction–"
                                            "code NMI) of existing evaluation results.")
    p.add_argument("results", nargs="+", type=pathlib.Path, help="results.json files")
    p.add_argument("--write", action="store_true", help="store the numbers as the files' `skills`")
    a = p.parse_args(argv)
    for path in a.results:
        results = json.loads(path.read_text())
        if "episodes" not in results:
            print(f"{path}: no episode records", file=sys.stderr)
            return 1
        stats, line = results_skill_stats(results)
        if len(a.results) > 1:
            print(f"# {path}")
        print(line)
        print(json.dumps(stats, indent=1))
        if a.write and "server" in results:  # ``skills`` goes before the episode records
            rest = {k: v for k, v in results.items() if k not in ("skills", "episodes")}
            path.write_text(json.dumps({**rest, "skills": stats, "episodes": results["episodes"]}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
