#!/usr/bin/env python3
"""Which skill each phrasing of a task gets, and how it does with it, from an evaluation's results.

For every (task, instruction) of a ``skilldiffuser-eval lorel`` (or ``mt10``) results.json this prints
the successes and the most frequent skill codes over the episodes' replans, and per task how
success splits by the instruction's main code. When phrasings of one task that share a code also
share their success rate, and those that get another task's code fail, the plans follow the code
and what limits success is which code the instruction maps to (docs/method.md).

    python3 scripts/skills_by_instruction.py docs/results/lorel-state/results.json [--task "turn faucet right"]
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib


def codes_of(episode: dict) -> list[int]:
    skills = episode["skills"]
    return json.loads(skills) if isinstance(skills, str) else list(skills)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", type=pathlib.Path)
    p.add_argument("--task", action="append", help="only these tasks (repeatable)")
    a = p.parse_args()
    episodes = json.loads(a.results.read_text())["episodes"]
    codes: dict[tuple[str, str], collections.Counter] = collections.defaultdict(collections.Counter)
    wins: dict[tuple[str, str], list[bool]] = collections.defaultdict(list)
    for e in episodes:
        if a.task and e["task"] not in a.task:
            continue
        codes[(e["task"], e["instruction"])].update(codes_of(e))
        wins[(e["task"], e["instruction"])].append(bool(e["success"]))
    by_code: dict[str, dict[int, list[bool]]] = collections.defaultdict(lambda: collections.defaultdict(list))
    for (task, instruction), c in sorted(codes.items()):
        w = wins[(task, instruction)]
        top = ", ".join(f"{k} ({v / sum(c.values()):.0%})" for k, v in c.most_common(3))
        print(f"{task:22s} {instruction:34s} {sum(w):3d}/{len(w):<3d} codes {top}")
        by_code[task][c.most_common(1)[0][0]].extend(w)
    print()
    for task, split in by_code.items():
        parts = "; ".join(f"code {k}: {sum(w)}/{len(w)} ({sum(w) / len(w):.0%})" for k, w in sorted(split.items()))
        print(f"{task:22s} by main code: {parts}")


if __name__ == "__main__":
    main()
