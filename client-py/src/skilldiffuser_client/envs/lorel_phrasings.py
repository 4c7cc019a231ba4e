"""Varied training phrasings for LOReL-style play data, kept apart from the evaluation's words.

LOReL's play data was labelled by crowd workers, so its training labels came in many phrasings;
ours are written by rules. Labelled with one phrasing per motion (the seen one, ``"open drawer"``),
a model can key on the exact tokens, and the evaluation's unseen phrasings ("shut drawer", "turn
tap left", human ones) fell 12–23 points below the seen phrasing (docs/method.md). ``varied``
labels draw each motion's words from a small grammar instead, so the policy must read the
instruction's meaning through the frozen encoder rather than its exact tokens.

The rule that keeps the evaluation honest: **no training phrasing uses a word of an evaluation
instruction that is not a word of some motion's seen phrasing** (:data:`EVALUATION_ONLY_WORDS`:
shut, pull, container, rotate, tap, push, dark, light, cup, the, to, …), and no training phrasing
equals an evaluation instruction other than a seen phrasing. The unseen categories stay unseen.
A test checks both over every phrasing the grammar can produce.
"""

from __future__ import annotations

import itertools
import re

import numpy as np

from .lorel_instructions import COMPOSITIONS, eval_instructions
from .lorel_tasks import MOTIONS, Motion

# object → noun phrases; {c} is the mug's colour
_NOUNS = {
    "drawer": ("drawer", "desk drawer", "top drawer"),
    "faucet": ("faucet", "spigot", "faucet lever"),
    "mug": ("{c} mug", "{c} coffee mug", "mug that is {c}"),
}
# (object, direction) → templates; {n} is a noun phrase of the object
_TEMPLATES = {
    ("drawer", "open"): ("open {n}", "open up {n}", "{n} open", "draw out {n}", "make {n} open",
                         "please open {n}", "get {n} open", "open {n} up"),
    ("drawer", "close"): ("close {n}", "close up {n}", "{n} close", "tuck in {n}", "make {n} close",
                          "please close {n}", "get {n} in", "close {n} fully"),
    ("faucet", "left"): ("turn {n} left", "twist {n} left", "swing {n} left", "{n} left",
                         "turn {n} left a bit", "please turn {n} left", "crank {n} left",
                         "turn left {n}"),
    ("faucet", "right"): ("turn {n} right", "twist {n} right", "swing {n} right", "{n} right",
                          "turn {n} right a bit", "please turn {n} right", "crank {n} right",
                          "turn right {n}"),
    "mug": ("move {n} {d}", "nudge {n} {d}", "drag {n} {d}", "{n} {d} a bit", "get {n} {d}",
            "please move {n} {d}", "move {n} {d} some", "carry {n} {d}"),
}


def _words(text: str) -> set[str]:
    return set(re.findall(r"[a-z]+", text.lower()))


SEEN_WORDS = frozenset(w for m in MOTIONS for w in _words(m.phrase))
_EVALUATION = [e.instruction for e in eval_instructions()] + list(COMPOSITIONS)
EVALUATION_ONLY_WORDS = frozenset(w for s in _EVALUATION for w in _words(s)) - SEEN_WORDS - {"and"}
_SEEN_PHRASES = frozenset(m.phrase for m in MOTIONS)
_EVALUATION_PHRASES = frozenset(s.strip(". ").lower() for s in _EVALUATION) - _SEEN_PHRASES


def _candidates(motion: Motion) -> list[str]:
    nouns: tuple[str, ...]
    templates: tuple[str, ...]
    fill: dict[str, str]
    if motion.obj in ("drawer", "faucet"):
        nouns, templates, fill = _NOUNS[motion.obj], _TEMPLATES[(motion.obj, motion.direction)], {}
    else:
        colour = motion.obj.split("_")[0]
        nouns = tuple(n.format(c=colour) for n in _NOUNS["mug"])
        templates, fill = _TEMPLATES["mug"], {"d": motion.direction}
    out = [t.format(n=n, **fill) for t, n in itertools.product(templates, nouns)]
    return [p for p in dict.fromkeys(out) if p not in _EVALUATION_PHRASES]


# motion → every training phrasing of it, the seen phrasing first
PHRASINGS: dict[Motion, tuple[str, ...]] = {
    m: (m.phrase, *(p for p in _candidates(m) if p != m.phrase)) for m in MOTIONS
}


def varied_phrase(motion: Motion, rng: np.random.Generator) -> str:
    """A training phrasing of ``motion``, uniform over :data:`PHRASINGS`."""
    options = PHRASINGS[motion]
    return options[int(rng.integers(len(options)))]
