#!/usr/bin/env python3
"""The task average of an evaluation's results.json with a 95% interval that counts starts, not
episodes (the interval evaluations now print; this recomputes it for results written before).

    python3 scripts/start_interval.py docs/results/lorel-state/results.json [...]
"""

from __future__ import annotations

import argparse
import json
import pathlib

from skilldiffuser_client.report import by_start
from skilldiffuser_client.stats import clustered_mean_interval, wilson_interval


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", type=pathlib.Path, nargs="+")
    for path in p.parse_args().results:
        episodes = json.loads(path.read_text())["episodes"]
        groups = by_start((e["task"], e["seed"], e["episode"], bool(e["success"])) for e in episodes)
        rate = sum(sum(map(sum, c)) / sum(map(len, c)) for c in groups.values()) / len(groups)
        lo, hi = clustered_mean_interval(groups)
        wlo, whi = wilson_interval(sum(bool(e["success"]) for e in episodes), len(episodes))
        n_starts = sum(len(c) for c in groups.values())
        print(f"{path}: task average {100 * rate:.1f}%, starts as the unit [{100 * lo:.1f}, {100 * hi:.1f}] "
              f"({n_starts} starts); episodes pooled (Wilson) [{100 * wlo:.1f}, {100 * whi:.1f}] ({len(episodes)})")


if __name__ == "__main__":
    main()
