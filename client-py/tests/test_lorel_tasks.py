"""LOReL's predicates, hindsight labels and instruction sets, on synthetic state changes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from skilldiffuser_client.envs.lorel_instructions import (
    CATEGORIES,
    COMPOSITIONS,
    PUBLIC_COMPOSITION_PREDICATES,
    eval_instructions,
)
from skilldiffuser_client.envs.lorel_tasks import (
    BY_PHRASE,
    MOTIONS,
    TASKS,
    Motion,
    eval_init,
    holds_all,
    label,
    motions_between,
)

BASE = np.array([0.0, 0.5, 0.1, 1.0, -0.05, 0.1, -0.2, 0.65, 0.0, -0.15, 0.6, 0.0], dtype=np.float32)
# state index and signed change that makes each motion happen (just past its threshold)
CHANGES = {
    "open drawer": (4, -0.021), "close drawer": (4, 0.021),
    "turn faucet left": (5, math.pi / 10 + 0.001), "turn faucet right": (5, -math.pi / 10 - 0.001),
    "move black mug left": (6, 0.021), "move black mug right": (6, -0.021),
    "move black mug down": (7, 0.021), "move black mug up": (7, -0.021),
    "move white mug left": (9, 0.021), "move white mug right": (9, -0.021),
    "move white mug down": (10, 0.021), "move white mug up": (10, -0.021),
}


def _moved(index: int, delta: float) -> np.ndarray:
    s = BASE.copy()
    s[index] += delta
    return s


def test_each_predicate_fires_for_exactly_its_change():
    assert set(CHANGES) == set(BY_PHRASE) and len(MOTIONS) == 12
    for phrase, (i, d) in CHANGES.items():
        assert motions_between(BASE, _moved(i, d)) == [BY_PHRASE[phrase]], phrase
        # just below the threshold nothing holds
        below = d * (0.019 / 0.021) if abs(d) < 0.1 else d - math.copysign(0.002, d)
        assert motions_between(BASE, _moved(i, below)) == [], phrase
    assert motions_between(BASE, BASE) == []


def test_thresholds_are_loreLs():
    drawer, faucet, mug = Motion("drawer", "open"), Motion("faucet", "left"), Motion("white_mug", "down")
    assert (drawer.threshold, mug.threshold) == (0.02, 0.02)
    assert faucet.threshold == pytest.approx(math.pi / 10)
    assert TASKS["move black mug right"].holds(BASE, _moved(6, -0.03))
    assert not TASKS["move black mug right"].holds(BASE, _moved(6, 0.03))  # that is "left"
    assert TASKS["move white mug down"].holds(BASE, _moved(10, 0.03))
    assert not TASKS["move white mug down"].holds(BASE, _moved(9, 0.03))  # x is not "down"


def test_labels():
    rng = np.random.default_rng(0)
    assert label([], rng) is None
    s = BASE.copy()
    s[4] -= 0.05   # drawer opened
    s[9] -= 0.03   # white mug right …
    s[10] += 0.04  # … and down at once
    moved = motions_between(BASE, s)
    assert [m.phrase for m in moved] == ["open drawer", "move white mug right", "move white mug down"]
    orders = {label(moved, np.random.default_rng(k)) for k in range(30)}
    assert len(orders) > 1  # random order, as LOReL's collector joins them
    for text in orders:
        parts = text.split(" and ")
        assert sorted(parts) == sorted(m.phrase for m in moved)


def test_training_vocabulary_has_no_unseen_words():
    unseen = {"shut", "pull", "container", "rotate", "tap", "push", "dark", "light", "cup"}
    words = {w for m in MOTIONS for w in m.phrase.split()}
    assert not words & unseen
    for task, motion in TASKS.items():
        assert motion.phrase == task  # the seen phrasing is the training label


def test_eval_instructions():
    entries = eval_instructions()
    assert len(entries) == 77
    counts = {c: sum(e.category == c for e in entries) for c in CATEGORIES}
    assert counts == {"seen": 6, "unseen verb": 6, "unseen noun": 6, "unseen verb+noun": 6, "human": 53}
    assert [e.instruction for e in entries if e.category == "seen"] == list(TASKS)
    # the public list's duplicates are kept
    assert sum(e.instruction == "shut the drawer" for e in entries) == 2
    assert sum(e.instruction == "push black cup right" for e in entries) == 2
    assert {e.task for e in entries} == set(TASKS)


def test_compositions_use_the_words_axes():
    assert len(COMPOSITIONS) == 12
    fixed = {ins: m for ins, m in COMPOSITIONS.items() if ins in PUBLIC_COMPOSITION_PREDICATES}
    assert len(fixed) == 3
    for ins, motions in COMPOSITIONS.items():
        for m in motions:
            if m.obj.endswith("mug"):
                assert m.direction in ins and m.obj.split("_")[0] in ins, (ins, m)
    for ins, public in PUBLIC_COMPOSITION_PREDICATES.items():
        assert public != COMPOSITIONS[ins]
    # "move black mug down" is +y (as the labels say), not +x as the public predicate checks
    assert holds_all(COMPOSITIONS["move black mug down"], BASE, _moved(7, 0.03))
    assert not holds_all(COMPOSITIONS["move black mug down"], BASE, _moved(6, 0.03))
    assert holds_all(PUBLIC_COMPOSITION_PREDICATES["move black mug down"], BASE, _moved(6, 0.03))
    both = _moved(4, 0.03)
    both[5] -= 0.4
    assert holds_all(COMPOSITIONS["close drawer and turn faucet right"], BASE, both)
    assert not holds_all(COMPOSITIONS["close drawer and turn faucet right"], BASE, _moved(4, 0.03))


def test_eval_init_is_deterministic_and_task_specific():
    a = eval_init(COMPOSITIONS["close the drawer, turn the faucet left and move black mug right"],
                  np.random.default_rng([1, 2]))
    b = eval_init(COMPOSITIONS["close the drawer, turn the faucet left and move black mug right"],
                  np.random.default_rng([1, 2]))
    assert a == b
    joints, hand = a
    assert set(joints) == {"goal_slidey", "knob_Joint_1", "black_mug_x", "black_mug_y"}
    assert hand == (-0.1, 0.55, 0.1)
    joints, hand = eval_init((TASKS["open drawer"],), np.random.default_rng(0))
    assert set(joints) == {"goal_slidey"} and -0.05 <= joints["goal_slidey"] <= 0 and hand == (0.0, 0.45, 0.1)
