"""LOReL's evaluation instructions: the 77 of the paper's Tables 1–2 and the 12 compositions.

The 77 (SkillDiffuser/LISA ``utils.py LORL_EVAL_INSTRS``; paper-code-facts §G) are, per task of
:data:`.lorel_tasks.TASKS`, the seen phrasing (the training label), one unseen verb, one unseen
noun, one unseen verb + noun, and 8–9 human-written phrasings. The human lists keep the public
code's duplicates ("shut the drawer", "pull the drawer open" and "push black cup right" twice), so,
as in the paper, a duplicate counts again.

The 12 compositions (``LORL_COMPOSITION_INSTRS``) are tasks of several motions that must hold at
the same step. **Three public predicates test the wrong mug axis** (paper-code-facts §J.8): for
"pull the handle and move black mug down" and "move black mug down" the public code checks the
black mug's x (that is "left"), for "move white mug right" the white mug's y (that is "up"). We use
the motions the words say — "down" is +y, "right" is −x, as in LOReL's own labels and its six
evaluation tasks — so these three are scored differently from the public code.
"""

from __future__ import annotations

from dataclasses import dataclass

from .lorel_tasks import TASKS, Motion

SEEN, UNSEEN_VERB, UNSEEN_NOUN, UNSEEN_BOTH, HUMAN = (
    "seen", "unseen verb", "unseen noun", "unseen verb+noun", "human")
CATEGORIES = (SEEN, UNSEEN_VERB, UNSEEN_NOUN, UNSEEN_BOTH, HUMAN)

# task → (seen, unseen verb, unseen noun, unseen verb+noun)
_REPHRASINGS = {
    "close drawer": ("close drawer", "shut drawer", "close container", "shut container"),
    "open drawer": ("open drawer", "pull drawer", "open container", "pull container"),
    "turn faucet left": ("turn faucet left", "rotate faucet left", "turn tap left", "rotate tap left"),
    "turn faucet right": ("turn faucet right", "rotate faucet right", "turn tap right", "rotate tap right"),
    "move black mug right": ("move black mug right", "push black mug right", "move dark cup right",
                             "push dark cup right"),
    "move white mug down": ("move white mug down", "push white mug down", "move light cup down",
                            "push light cup down"),
}

_HUMAN = {
    "close drawer": (
        "push the drawer shut", "push the drawer", "shut the drawer", "shut drawer",
        "slide the drawer closed", "shut the drawer", "shut the dresser", "shut the drawer.",
        "shut the cupboard",
    ),
    "open drawer": (
        "pull the drawer open", "pull the handle", "pull the drawer handle", "pull the drawer open",
        "pull open the drawer", "open the dresser", "pull the drawer", "unclose the cabinet",
    ),
    "turn faucet left": (
        "rotate the tap counterclockwise", "turn faucet away from camera", "rotate nozzle left",
        "faucet counterclockwise", "rotate the faucet left", "turn the faucet to the left",
        "rotate handle to the left", "turn faucet counterclockwise", "spin nozzle left",
    ),
    "turn faucet right": (
        "rotate tap clockwise", "turn faucet towards camera", "rotate nozzle right", "faucet clockwise",
        "rotate the faucet right", "turn the faucet to the right", "rotate handle rightward",
        "turn faucet clockwise", "twirl valve right",
    ),
    "move black mug right": (
        "translate the black cup to the right", "move black mug away from drawer", "push black cup right",
        "black mug right", "slide the black mug right", "move the dark mug to the right",
        "push black cup right", "move black mug right.", "shift dark cup right",
    ),
    "move white mug down": (
        "translate the white cup down", "move white mug closer to the faucet", "bring white cup down",
        "white mug down", "push the white mug down and left", "move the lighter mug down",
        "shift white mug down", "pull white mug to the front.", "reposition white glass down",
    ),
}


@dataclass(frozen=True)
class EvalInstruction:
    """One evaluation entry: the instruction, its task (a key of TASKS) and rephrase category."""

    instruction: str
    task: str
    category: str


def eval_instructions() -> list[EvalInstruction]:
    """The 77 entries, task by task: seen, unseen verb, unseen noun, unseen verb+noun, then human."""
    out = []
    for task in TASKS:
        for cat, ins in zip(CATEGORIES[:4], _REPHRASINGS[task], strict=True):
            out.append(EvalInstruction(ins, task, cat))
        out.extend(EvalInstruction(ins, task, HUMAN) for ins in _HUMAN[task])
    return out


def _m(obj: str, direction: str) -> Motion:
    return Motion(obj, direction)


# instruction → motions that must hold together (the fixed predicates for #2, #3 and #4)
COMPOSITIONS: dict[str, tuple[Motion, ...]] = {
    "open drawer and move black mug right": (_m("drawer", "open"), _m("black_mug", "right")),
    "pull the handle and move black mug down": (_m("drawer", "open"), _m("black_mug", "down")),
    "move white mug right": (_m("white_mug", "right"),),
    "move black mug down": (_m("black_mug", "down"),),
    "close drawer and turn faucet right": (_m("drawer", "close"), _m("faucet", "right")),
    "close drawer and turn faucet left": (_m("drawer", "close"), _m("faucet", "left")),
    "turn faucet left and move white mug down": (_m("faucet", "left"), _m("white_mug", "down")),
    "turn faucet right and close drawer": (_m("faucet", "right"), _m("drawer", "close")),
    "move white mug down and turn faucet left": (_m("white_mug", "down"), _m("faucet", "left")),
    "close the drawer, turn the faucet left and move black mug right": (
        _m("drawer", "close"), _m("faucet", "left"), _m("black_mug", "right")),
    "open drawer and turn faucet counterclockwise": (_m("drawer", "open"), _m("faucet", "left")),
    "slide the drawer closed and then shift white mug down": (_m("drawer", "close"), _m("white_mug", "down")),
}

# What the public code checks for the three it gets wrong (for the record and the docs' table).
PUBLIC_COMPOSITION_PREDICATES = {
    "pull the handle and move black mug down": (_m("drawer", "open"), _m("black_mug", "left")),
    "move white mug right": (_m("white_mug", "up"),),
    "move black mug down": (_m("black_mug", "left"),),
}
