"""``skilldiffuser-dataset``: works on dataset directories already collected (docs/dataset.md).

Converts them to and from Minari, and relabels LOReL-style play data from its stored states
(:mod:`.lorel_relabel`). A separate command rather than flags of ``skilldiffuser-collect``: each
works on a dataset without simulating it again, and import has no collector to belong to.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from .dataset import read_manifest
from .lorel_relabel import MODES, relabel_lorel

MINARI_MISSING = "Minari is not installed: pip install 'skilldiffuser-client[minari]' (Python >= 3.11)"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="skilldiffuser-dataset", description="Converts datasets between the "
                                "skilldiffuser format (docs/dataset.md) and local Minari datasets.")
    sub = p.add_subparsers(dest="command", required=True)
    root_help = "Minari datasets directory (default: $MINARI_DATASETS_PATH, else ~/.minari/datasets)"
    e = sub.add_parser("export-minari", help="write a dataset directory as a local Minari dataset")
    e.add_argument("data", type=pathlib.Path, help="dataset directory (with manifest.json)")
    e.add_argument("--id", required=True, help="Minari dataset id, [NAMESPACE/]NAME-vVERSION")
    e.add_argument("--minari-root", type=pathlib.Path, default=None, help=root_help)
    i = sub.add_parser("import-minari", help="write a local Minari dataset as a dataset directory")
    i.add_argument("id", help="Minari dataset id, [NAMESPACE/]NAME-vVERSION")
    i.add_argument("--out", type=pathlib.Path, required=True, help="dataset directory to write")
    i.add_argument("--minari-root", type=pathlib.Path, default=None, help=root_help)
    i.add_argument("--instruction", default=None,
                   help="instruction for episodes that have none (without it they are an error)")
    i.add_argument("--suite", default=None, help="manifest suite (default: the exported one, else the id)")
    r = sub.add_parser("relabel-lorel", help="relabel LOReL-style play data from its stored states")
    r.add_argument("data", type=pathlib.Path, help="dataset written by skilldiffuser-collect lorel")
    r.add_argument("--out", type=pathlib.Path, required=True, help="dataset directory to write")
    r.add_argument("--mode", choices=MODES, default="motions",
                   help="first-hold: cut each episode where its label first holds; motions: also one "
                        "episode per motion of a multi-motion label (default)")
    return p


def _relabel(a: argparse.Namespace) -> None:
    s = relabel_lorel(a.data, a.out, a.mode)
    print(f"wrote {a.out}: {s.written} episodes, {s.steps_after} steps "
          f"(from {s.read} episodes, {s.steps_before} steps; mode {a.mode})")


def dataset_main(argv: list[str] | None = None) -> int:
    """``skilldiffuser-dataset export-minari DIR --id ID | import-minari ID --out DIR [...] |
    relabel-lorel DIR --out DIR [--mode M]``."""
    a = _parser().parse_args(argv)
    if a.command == "relabel-lorel":
        try:
            _relabel(a)
        except (ValueError, FileNotFoundError) as e:
            raise SystemExit(f"skilldiffuser-dataset: {e}") from e
        return 0
    try:
        from . import minari_io  # noqa: PLC0415 — Minari is an optional extra
    except ImportError as e:
        raise SystemExit(f"skilldiffuser-dataset: {MINARI_MISSING} ({e})") from e
    try:
        if a.command == "export-minari":
            ds = minari_io.export_minari(a.data, a.id, a.minari_root)
            print(f"wrote Minari dataset {a.id}: {ds.total_episodes} episodes, {ds.total_steps} steps, "
                  f"at {ds.storage.data_path}")
        else:
            path = minari_io.import_minari(a.id, a.out, a.minari_root, a.instruction, a.suite)
            episodes = read_manifest(path.parent)["episodes"]
            print(f"wrote {path}: {len(episodes)} episodes, {sum(e['success'] for e in episodes)} successful")
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(f"skilldiffuser-dataset: {e}") from e
    return 0


if __name__ == "__main__":
    sys.exit(dataset_main())
