"""Relabels LOReL-style play data from its stored states: ``skilldiffuser-dataset relabel-lorel``.

LOReL labels a play episode with every motion that holds from its first state to its last, and
keeps all 20 steps. Two things in that are noise for a policy that is evaluated until its task first
holds (an evaluation episode ends there):

- **the steps after the label first holds** — on average 37% of a 20-step episode (the motions
  first hold at step 12.5 of 20 in ``--episodes 20000 --bias 0.5`` play): random motion the
  instruction does not describe;
- **motions that hold only together** — an episode labelled "close drawer and move black mug
  right" teaches "move black mug right" nothing, although the mug moved right in it; half the
  episodes have two or more motions, so single-motion instructions see a fraction of their data.

Modes:

``first-hold``
    every episode cut at the first step at which all the motions of its label hold (that state is
    the last observation kept); the label is unchanged.
``motions``
    ``first-hold``, plus, for every episode with more than one motion, one more episode per motion,
    labelled with that motion's seen phrasing alone and cut at the first step at which it holds.

The input must hold ``<key>.states`` (``skilldiffuser-collect lorel`` writes them); the output is a
new dataset directory in the same format, its episodes in input order.
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .dataset import DatasetWriter, Recorded, Stored, read_episodes, read_manifest
from .envs.lorel_tasks import BY_PHRASE, Motion, holds_all

MODES = ("first-hold", "motions")


@dataclass
class Relabelled:
    """What a relabelling wrote."""

    read: int
    written: int
    steps_before: int
    steps_after: int


def first_hold(motions: tuple[Motion, ...], states: np.ndarray) -> int:
    """The first index i of ``states`` at which all ``motions`` hold from ``states[0]``."""
    for i in range(1, len(states)):
        if holds_all(motions, states[0], states[i]):
            return i
    raise ValueError("the label's motions never hold in the episode's states")


def _cut(ep: Stored, motions: tuple[Motion, ...], instruction: str) -> tuple[Recorded, np.ndarray]:
    """The episode up to (and including, where it was observed) the state where ``motions`` first hold."""
    obs, act, states = ep.tensors["observations"], ep.tensors["actions"], ep.tensors["states"]
    # states[i] is observation i for i < T; states[T] (after the last action) was never observed.
    keep = min(first_hold(motions, states) + 1, len(obs))
    task = " and ".join(m.phrase for m in motions)
    return Recorded(task, instruction, obs[:keep], act[:keep], True), states[: keep + 1]


def relabelled(ep: Stored, mode: str) -> Iterator[tuple[Recorded, np.ndarray]]:
    """The episodes one stored play episode becomes under ``mode``."""
    if "states" not in ep.tensors:
        raise ValueError(f"episode {ep.meta['key']} has no states: relabelling needs a dataset "
                         "written by skilldiffuser-collect lorel")
    motions = tuple(BY_PHRASE[p] for p in ep.meta["task"].split(" and "))
    yield _cut(ep, motions, ep.meta["instruction"])
    if mode == "motions" and len(motions) > 1:
        for m in motions:
            yield _cut(ep, (m,), m.phrase)


def relabel_lorel(data: pathlib.Path, out: pathlib.Path, mode: str) -> Relabelled:
    """Writes ``data`` relabelled under ``mode`` to ``out``."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if pathlib.Path(out).resolve() == pathlib.Path(data).resolve():
        raise ValueError("--out must be a new directory, not the input dataset")
    manifest = read_manifest(data)
    if manifest["suite"] != "lorel":
        raise ValueError(f"{data} is a {manifest['suite']!r} dataset, not a LOReL-style one")
    spec = manifest["observation"]
    writer = DatasetWriter(out, "lorel", tuple(spec["shape"]), spec["kind"],
                           np.asarray(manifest["action"]["low"]), np.asarray(manifest["action"]["high"]),
                           episodes_per_shard=1000 if spec["kind"] == "state" else 200)
    stats = Relabelled(0, 0, 0, 0)
    for ep in read_episodes(data, manifest):
        stats.read += 1
        stats.steps_before += len(ep.tensors["actions"])
        for rec, states in relabelled(ep, mode):
            writer.add(rec, extra={"states": states})
            stats.written += 1
            stats.steps_after += len(rec.actions)
    writer.close()
    return stats
