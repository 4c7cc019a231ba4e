#!/usr/bin/env python3
"""In which order do a composition's motions happen in LOReL-style play data? Per episode whose
label is exactly the given motions (in any order), the motion that first holds (from the stored
states), split by episode length (20-step single-motion play or 40-step paired play).

    python3 scripts/motion_order.py data/lorel-pairs-20k "close drawer and turn faucet right" [...]
"""

from __future__ import annotations

import argparse
import collections
import json
import pathlib

from safetensors.numpy import load_file
from skilldiffuser_client.envs.lorel_tasks import BY_PHRASE


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=pathlib.Path)
    p.add_argument("compositions", nargs="+", help="motions in their seen phrasing, joined with ' and '")
    a = p.parse_args()
    manifest = json.loads((a.data / "manifest.json").read_text())
    canonical = {" and ".join(sorted(c.split(" and "))): c for c in a.compositions}
    shards: dict[int, dict] = {}
    counts: dict[tuple[str, int], collections.Counter] = collections.defaultdict(collections.Counter)
    for e in manifest["episodes"]:
        key = " and ".join(sorted(e["task"].split(" and ")))
        if key not in canonical:
            continue
        if e["shard"] not in shards:
            shards[e["shard"]] = load_file(a.data / f"shard-{e['shard']:05d}.safetensors")
        states = shards[e["shard"]][e["key"] + ".states"]
        motions = [BY_PHRASE[m] for m in canonical[key].split(" and ")]
        first = [next(t for t in range(len(states)) if m.holds(states[0], states[t])) for m in motions]
        order = "at the same step" if len(set(first)) < len(first) else f"{motions[first.index(min(first))].phrase} first"
        counts[(canonical[key], len(states) - 1)][order] += 1
    for (comp, steps), c in sorted(counts.items()):
        print(f"{comp} ({steps}-step episodes): " + ", ".join(f"{k} {v}" for k, v in c.most_common()))


if __name__ == "__main__":
    main()
