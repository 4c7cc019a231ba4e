"""LOReL's motions: success predicates, hindsight labels and evaluation initialisations.

A :class:`Motion` is one change of one object between an initial and a current state (the 15-d
state of :mod:`.lorel`), with LOReL's thresholds: 0.02 m for the drawer and the mugs, π/10 for the
faucet. Directions are what they mean in the ``lorel`` camera's image (docs/lorel.md): the camera
looks from (−0.45, 0.95, 0.45) at (−0.1, 0.6, 0), so image-right is world (−1, −1)/√2 on the table
and image-down is (−x, +y). LOReL reads a mug's motion along one world axis at a time:

    right  Δx < −0.02     left  Δx > +0.02     down  Δy > +0.02     up  Δy < −0.02
    open drawer   Δq < −0.02 (the joint grows more negative as the drawer opens)
    close drawer  Δq > +0.02
    turn faucet left   Δq > π/10 (counterclockwise from above)     right   Δq < −π/10

These are LOReL's ``gt_reward`` and its data labelling rules (paper-code-facts §G). A task is one
or more motions that must all hold at the same step.

Evaluation starts (LOReL ``LorlWrapper.reset``) place the objects a task moves: drawer U(−0.05, 0)
to open it, −0.1 + U(±0.05) to close it; faucet U(±π/5); a moved mug at (−0.2, 0.65) + U(±0.05)²;
the hand at (−0.1, 0.55, 0.1) if a mug moves, else (0, 0.45, 0.1). LOReL chooses the hand from
the *word* "mug" in the instruction; we choose it from the task, so every phrasing of a task starts
from the same states (in LOReL "move dark cup right" started from the drawer position).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .lorel import DRAWER, FAUCET, MUG_SLICES

MUG_THRESHOLD = 0.02
DRAWER_THRESHOLD = 0.02
FAUCET_THRESHOLD = math.pi / 10
HAND_MUG_TASK = (-0.1, 0.55, 0.1)
HAND_OTHER_TASK = (0.0, 0.45, 0.1)

_MUG_AXIS = {"left": (0, +1), "right": (0, -1), "down": (1, +1), "up": (1, -1)}  # (x=0/y=1, sign)


@dataclass(frozen=True)
class Motion:
    """One object's change: ``obj`` in {drawer, faucet, black_mug, white_mug} and ``direction``."""

    obj: str
    direction: str

    @property
    def phrase(self) -> str:
        """The training-label phrasing: "open drawer", "turn faucet left", "move black mug up"."""
        if self.obj == "drawer":
            return f"{self.direction} drawer"
        if self.obj == "faucet":
            return f"turn faucet {self.direction}"
        return f"move {self.obj.replace('_', ' ')} {self.direction}"

    def change(self, initial: np.ndarray, current: np.ndarray) -> float:
        """The signed change in this motion's direction (positive = towards success)."""
        if self.obj == "drawer":
            d = float(current[DRAWER] - initial[DRAWER])
            return -d if self.direction == "open" else d
        if self.obj == "faucet":
            d = float(current[FAUCET] - initial[FAUCET])
            return d if self.direction == "left" else -d
        axis, sign = _MUG_AXIS[self.direction]
        sl = MUG_SLICES[self.obj]
        return sign * float(current[sl][axis] - initial[sl][axis])

    @property
    def threshold(self) -> float:
        return {"drawer": DRAWER_THRESHOLD, "faucet": FAUCET_THRESHOLD}.get(self.obj, MUG_THRESHOLD)

    def holds(self, initial: np.ndarray, current: np.ndarray) -> bool:
        """LOReL's predicate: the change exceeds the threshold."""
        return self.change(initial, current) > self.threshold


MOTIONS: tuple[Motion, ...] = (
    Motion("drawer", "open"), Motion("drawer", "close"),
    Motion("faucet", "left"), Motion("faucet", "right"),
    *(Motion(m, d) for m in ("black_mug", "white_mug") for d in ("left", "right", "up", "down")),
)
BY_PHRASE = {m.phrase: m for m in MOTIONS}

# The six evaluation tasks, named by their seen phrasing, in the paper's table order.
TASKS: dict[str, Motion] = {
    "close drawer": Motion("drawer", "close"),
    "open drawer": Motion("drawer", "open"),
    "turn faucet left": Motion("faucet", "left"),
    "turn faucet right": Motion("faucet", "right"),
    "move black mug right": Motion("black_mug", "right"),
    "move white mug down": Motion("white_mug", "down"),
}


def holds_all(motions: tuple[Motion, ...], initial: np.ndarray, current: np.ndarray) -> bool:
    """All of ``motions`` hold at ``current`` (a task's success)."""
    return all(m.holds(initial, current) for m in motions)


def motions_between(initial: np.ndarray, final: np.ndarray) -> list[Motion]:
    """Every motion that holds from ``initial`` to ``final``: the hindsight labels of an episode.

    At most one direction per object axis can hold; a mug can move along both axes at once
    ("move white mug down" and "move white mug left").
    """
    return [m for m in MOTIONS if m.holds(initial, final)]


def label(motions: list[Motion], rng: np.random.Generator, phrase=None) -> str | None:
    """The instruction for these motions: their phrases joined with " and " in random order (as
    LOReL's collector does), or ``None`` when nothing moved. ``phrase(motion, rng)`` words each
    motion (default: its seen phrasing, :attr:`Motion.phrase`)."""
    if not motions:
        return None
    order = rng.permutation(len(motions))
    if phrase is None:
        return " and ".join(motions[i].phrase for i in order)
    return " and ".join(phrase(motions[i], rng) for i in order)


def eval_init(motions: tuple[Motion, ...], rng: np.random.Generator) -> tuple[dict[str, float], tuple]:
    """A task's evaluation start: (joint name → qpos for :meth:`LorelEnv.reset_for_eval`, hand xyz)."""
    joints: dict[str, float] = {}
    for m in motions:
        if m.obj == "drawer":
            joints["goal_slidey"] = (rng.uniform(-0.05, 0.0) if m.direction == "open"
                                     else -0.1 + rng.uniform(-0.05, 0.05))
        elif m.obj == "faucet":
            joints["knob_Joint_1"] = rng.uniform(-math.pi / 5, math.pi / 5)
        else:
            joints[f"{m.obj}_x"] = -0.2 + rng.uniform(-0.05, 0.05)
            joints[f"{m.obj}_y"] = 0.65 + rng.uniform(-0.05, 0.05)
    hand = HAND_MUG_TASK if any("mug" in m.obj for m in motions) else HAND_OTHER_TASK
    return joints, hand
