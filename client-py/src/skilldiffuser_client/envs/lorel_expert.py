"""Waypoint scripted experts for LOReL's motions: the environment's sanity check and an upper baseline.

An expert plans each motion once, from the state where the motion starts, as hand waypoints in
metaworld's style (approach, descend, push/pull). Each waypoint is anchored to an object (its
position is recomputed from every state, so the drawer's gap moves with the drawer and the last
waypoint is a carrot that keeps pushing). Control is closed-loop: the expert keeps its own estimate
of the mocap target (the first hand position plus its own clipped actions — everything a policy
could know), puts the target ``LEAD`` times the remaining hand error ahead of the hand (the weld
lags ~5 steps behind a jump of the target) and moves on when the hand is within the waypoint's
tolerance. Pushes use the closed gripper (an open one straddles a mug or the drawer handle's posts).

A task of several motions (a composition) runs the motions' experts one after another.

Geometry, measured from the compiled scene (:mod:`.lorel_scene`): the drawer handle's bar lies at
x = 0.14 + q (q the drawer joint), y = 0.6, z = 0.06, the drawer's front at x = 0.2 + q, posts
join them at y = 0.55 and 0.65, so the hand reaches the gap only from above; the faucet handle
(z 0.125, radius 1.7 cm) points along (sin q, −cos q) from (−0.05, 0.8) and reaches 0.19 m; a mug
is a 2.8 cm cylinder with its handle towards +x. The gripper's base (the ``right_hand`` mesh, ~4 cm
in radius) reaches down to 5.5 cm above the hand body and cannot pass the faucet handle, so a mug
push whose straight approach would run into the handle pushes at an angle instead (still along
the wanted axis, e.g. "right" = −x together with some +y).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .lorel import ACTION_SCALE, DRAWER, FAUCET, HAND, HAND_HIGH, HAND_LOW, MUG_SLICES
from .lorel_scene import FAUCET_POS
from .lorel_tasks import Motion

LEAD = 2.0         # target = hand + LEAD·(waypoint − hand): pulls harder than a plain jump to the waypoint
OVER_BAR_Z = 0.13  # the pads' bottom 1.6 cm above the drawer handle's bar
DRAWER_Z = 0.06    # the bar's height (the drawer stands 3 cm into the table, see lorel_scene)
FAUCET_Z = 0.13    # the pads across the faucet handle's height
PUSH_Z = 0.05      # the fingertips 5 mm above the table, the pads across a mug's height
FAUCET_HANDLE = 0.19
HANDLE_CLEARANCE = 0.065  # gripper base radius + handle radius + margin
DRAWER_MARGIN = 0.03  # a pad's half width + 1.5 cm


@dataclass(frozen=True)
class Waypoint:
    """A hand position, recomputed from each state by ``at``, to reach within ``tol`` metres in x/y
    and ``ztol`` in z (default ``tol``); ``tol = 0`` marks the final carrot."""

    at: Callable[[np.ndarray], np.ndarray]
    tol: float = 0.02
    ztol: float | None = None

    def reached(self, hand: np.ndarray, state: np.ndarray) -> bool:
        """Whether ``hand`` is close enough to move on."""
        p = self.at(state)
        ztol = self.tol if self.ztol is None else self.ztol
        return bool(np.linalg.norm(hand[:2] - p[:2]) < self.tol and abs(hand[2] - p[2]) < ztol)


def _fixed(x: float, y: float, z: float) -> Callable[[np.ndarray], np.ndarray]:
    p = np.array([x, y, z], dtype=np.float64)
    return lambda state: p


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - p))


def _clearance(path: list[np.ndarray], obstacles: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """The smallest x/y distance between the polyline ``path`` (checked at 21 points per leg) and
    the ``obstacles`` (segments (a, b); a point is a segment with a = b)."""
    best = math.inf
    for p, q in zip(path, path[1:], strict=False):
        for t in np.linspace(0.0, 1.0, 21):
            x = p + t * (q - p)
            best = min(best, *(_distance_to_segment(x, a, b) for a, b in obstacles))
    return best


def _drawer(motion: Motion) -> list[Waypoint]:
    def gap(z: float, dx: float = 0.0):  # between the handle's bar and the drawer's front
        return lambda s: np.array([0.175 + s[DRAWER] + dx, 0.6, z])

    if motion.direction == "open":  # up in front of the bar, over it, down behind it, pull towards −x
        return [Waypoint(lambda s: np.array([0.06 + s[DRAWER], 0.6, OVER_BAR_Z]), 0.04, 0.01),
                Waypoint(gap(OVER_BAR_Z), 0.015), Waypoint(gap(DRAWER_Z), 0.015),
                Waypoint(gap(DRAWER_Z, -0.12), 0.0)]
    # push the bar towards +x from in front of it
    return [Waypoint(lambda s: np.array([0.09 + s[DRAWER], 0.6, 0.1]), 0.02),
            Waypoint(lambda s: np.array([0.24 + s[DRAWER], 0.6, 0.1]), 0.0)]


def _faucet(motion: Motion) -> list[Waypoint]:
    sign = 1.0 if motion.direction == "left" else -1.0
    c = np.asarray(FAUCET_POS[:2])

    def at(turn: float, r: float, behind: float):
        def where(s: np.ndarray) -> np.ndarray:
            q = float(s[FAUCET]) + sign * turn
            d = np.array([math.sin(q), -math.cos(q)])          # the handle's direction
            t = sign * np.array([math.cos(q), math.sin(q)])    # the push direction
            p = c + r * d - behind * t
            # stay 3 cm short of the drawer's front (its walls reach above the pads' bottom)
            p[0] = min(p[0], 0.2 + float(s[DRAWER]) - DRAWER_MARGIN)
            return np.r_[p, FAUCET_Z]
        return where

    # beyond the tip and behind the handle, slide in along it, then push along the arc
    return [Waypoint(at(0.0, 0.25, 0.07), 0.03), Waypoint(at(0.0, 0.13, 0.06), 0.02),
            Waypoint(at(0.5, 0.13, 0.0), 0.0)]


# direction → (unit push direction, approach distance from the mug centre)
_PUSH = {"right": ((-1.0, 0.0), 0.085), "left": ((1.0, 0.0), 0.06),
         "down": ((0.0, 1.0), 0.065), "up": ((0.0, -1.0), 0.07)}


def _mug(motion: Motion, state: np.ndarray) -> list[Waypoint]:
    sl = MUG_SLICES[motion.obj]
    hand = np.asarray(state[HAND][:2], dtype=np.float64)
    mug = np.asarray(state[sl][:2], dtype=np.float64)
    push0, reach = _PUSH[motion.direction]
    q = float(state[FAUCET])
    c = np.asarray(FAUCET_POS[:2])
    handle = (c, c + FAUCET_HANDLE * np.array([math.sin(q), -math.cos(q)]))
    others = [np.asarray(state[o][:2], dtype=np.float64) + (0.015, 0.0)  # the centre of mug + handle
              for n, o in MUG_SLICES.items() if n != motion.obj]
    # Candidate pushes: straight, or (sideways pushes) tilted towards +y so that the hand comes
    # from the −y side, away from the faucet; candidate routes: straight to the approach point,
    # or round the other mug on its +x or −y side. The first pair whose hand path keeps clear of
    # the faucet handle and the other mug, and whose pushed mug does not run into the other one,
    # wins; else the one with the most room.
    pushes = [np.asarray(push0)]
    if push0[1] == 0.0:
        pushes += [np.array([push0[0] * math.cos(math.radians(d)), math.sin(math.radians(d))])
                   for d in (25, 45, 60)]
    best: tuple[np.ndarray, Any] | None = None  # (push direction, via point or None)
    best_room = -math.inf
    for push in pushes:
        start = mug - reach * push
        # the pushed mug's own path, as far as it must go along the wanted axis (+1 cm)
        carry = 0.03 / abs(float(push @ np.asarray(push0))) * push
        mug_room = _clearance([mug, mug + carry], [(o, o) for o in others]) - 0.065
        for via in [None, *(o + side for o in others for side in ((0.09, 0.0), (0.0, -0.09), (0.07, -0.07)))]:
            path = [hand, *([] if via is None else [np.asarray(via)]), start, start + carry]
            room = min(_clearance(path, [handle]) - HANDLE_CLEARANCE,
                       _clearance(path, [(o, o) for o in others]) - 0.075, mug_room)
            if room > best_room:
                best, best_room = (push, via), room
            if room >= 0.0:
                break
        if best_room >= 0.0:
            break
    assert best is not None, "pushes is never empty; this is a bug"
    push, via = best
    travel = 0.07 / max(abs(float(push @ np.asarray(push0))), 0.5)

    def on_mug(offset: np.ndarray, z: float):
        return lambda s: np.r_[np.asarray(s[sl][:2], dtype=np.float64) + offset, z]

    # Down to pushing height first, then travel there: no height clears both the mugs (pads) and
    # the faucet handle (the gripper's base), so the route goes round them instead.
    route = [Waypoint(_fixed(hand[0], hand[1], PUSH_Z), 0.03, 0.02)]
    if via is not None:
        route.append(Waypoint(_fixed(via[0], via[1], PUSH_Z), 0.03))
    return [*route, Waypoint(on_mug(-reach * push, PUSH_Z), 0.015),
            Waypoint(on_mug(travel * push, PUSH_Z), 0.0)]


def leave(previous: Motion, state: np.ndarray) -> list[Waypoint]:
    """Waypoints that free the hand after ``previous`` before the next motion is planned: after
    opening the drawer the fingers are behind the handle's bar, so they rise over it and back off."""
    if previous.obj == "drawer" and previous.direction == "open":
        x, y = float(state[HAND][0]), float(state[HAND][1])
        return [Waypoint(_fixed(x, y, OVER_BAR_Z), 0.03, 0.01),
                Waypoint(lambda s: np.array([0.06 + s[DRAWER], 0.55, OVER_BAR_Z]), 0.04)]
    return []


def plan(motion: Motion, state: np.ndarray) -> list[Waypoint]:
    """The waypoints that perform ``motion`` from ``state`` (15-d, :mod:`.lorel`)."""
    if motion.obj == "drawer":
        return _drawer(motion)
    if motion.obj == "faucet":
        return _faucet(motion)
    return _mug(motion, state)


class Expert:
    """Performs ``motions`` in order; call :meth:`act` with each step's state."""

    def __init__(self, motions: tuple[Motion, ...]):
        self.motions = tuple(motions)
        self._part = 0
        self._stage = 0
        self._start: np.ndarray | None = None   # the state where the current motion began
        self._target: np.ndarray | None = None  # our estimate of the mocap target
        self._pending: np.ndarray | None = None  # the last action, until executed() says otherwise
        self._waypoints: list[Waypoint] = []
        self._leaving = False  # following leave() before planning the current part

    def executed(self, action: np.ndarray) -> None:
        """Tells the expert which action was really taken (e.g. its own plus noise), so that its
        estimate of the mocap target stays right."""
        step = np.clip(action[:3], -1.0, 1.0) * ACTION_SCALE
        self._target = np.clip(self._target + step, HAND_LOW, HAND_HIGH)
        self._pending = None

    def act(self, state: np.ndarray) -> np.ndarray:
        """The action ``[dx, dy, dz, grip]`` for ``state``."""
        state = np.asarray(state, dtype=np.float64)
        hand = state[HAND]
        if self._start is None:
            self._start, self._target = state.copy(), hand.copy()
            self._waypoints = plan(self.motions[0], state)
        elif self._pending is not None:
            self.executed(self._pending)
        if not self._leaving and self._part + 1 < len(self.motions) and \
                self.motions[self._part].holds(self._start, state):
            previous = self.motions[self._part]
            self._part, self._stage, self._start = self._part + 1, 0, state.copy()
            self._waypoints = leave(previous, state)
            self._leaving = bool(self._waypoints)
            if not self._leaving:
                self._waypoints = plan(self.motions[self._part], state)
        while self._stage < len(self._waypoints) - 1 and self._waypoints[self._stage].reached(hand, state):
            self._stage += 1
        if self._leaving and self._waypoints[-1].reached(hand, state):
            self._leaving, self._stage = False, 0
            self._waypoints = plan(self.motions[self._part], state)
        goal = self._waypoints[self._stage].at(state)
        want = np.clip(hand + LEAD * (goal - hand), HAND_LOW, HAND_HIGH)
        delta = np.clip((want - self._target) / ACTION_SCALE, -1.0, 1.0)
        self._pending = np.append(delta, 1.0).astype(np.float32)  # grip +1: closed
        return self._pending.copy()
