"""LOReL-style Sawyer tabletop (Nair et al. 2021) on today's MuJoCo: drawer, faucet, black and white mug.

The scene is :mod:`.lorel_scene`; the tasks, success predicates and labels are :mod:`.lorel_tasks`.

Observations: the 15-d state below (float32), or a 64×64 RGB uint8 image (HWC) from the fixed
``lorel`` camera with the fast headless rendering settings.

State layout (:data:`STATE_LAYOUT`)::

    0:3   hand xyz (body ``hand``, m)          6:9   black mug xyz (m)
    3     gripper opening, 0 closed … 1 open    9:12  white mug xyz (m)
    4     drawer joint (m): 0 closed, −0.16 fully open (more negative = more open)
    5     faucet joint (rad): + = counterclockwise seen from above (= "left" in the image)
    12:15 hand target xyz (m): the mocap position the hand is pulled toward

The mugs slide on x/y joints as in LOReL, so their z is constant (kept so that the state names
every object's position). The hand target is our addition to LOReL's state: an action moves the
target by up to 0.2 m, which the hand needs ~6 steps to follow, so without it the action that
made a transition cannot be read off the transition (docs/lorel.md, "The hand target").

Actions (4-d, in [−1, 1]): ``[dx, dy, dz, grip]``. As in LOReL the mocap target moves by
``0.2 m × clip(a[:3], −1, 1)`` per step and is clipped to the hand box
``(−0.3, 0.4, 0.0)…(0.3, 0.8, 0.15)``; ``grip`` drives both fingers' position actuators
(+1 closes); one step is 5 physics steps of 2.5 ms. LOReL's fifth (rotation) dimension is dropped:
LOReL zeroes it inside ``step()``, so it never had an effect.

Resets follow LOReL's ``reset_model``: the hand to (0, 0.5, 0.07) or, with probability ½, to
(−0.2, 0.65, 0.07) + U(±0.05)² (100 steps with the gripper open, then 100 more), then the mugs
at (−0.2, 0.65) + U(±0.1)² each, the faucet at U(±π/4), the drawer at U(−0.09, 0), and 100
physics steps. One deviation: the mugs are resampled until their centres are ≥ 7 cm apart
(LOReL let them overlap and the contact solver push them apart). :meth:`LorelEnv.reset_for_eval`
then applies a task's evaluation initialisation (see :mod:`.lorel_tasks`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from .lorel_scene import CAMERA, MUG_HOME, build_model, fast_rendering

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

STATE_LAYOUT = (
    ("hand_x", "hand_y", "hand_z", "gripper", "drawer", "faucet",
     "black_mug_x", "black_mug_y", "black_mug_z", "white_mug_x", "white_mug_y", "white_mug_z",
     "target_x", "target_y", "target_z")
)
STATE_DIM = len(STATE_LAYOUT)
HAND, GRIPPER, DRAWER, FAUCET, TARGET = slice(0, 3), 3, 4, 5, slice(12, 15)
MUG_SLICES = {"black_mug": slice(6, 9), "white_mug": slice(9, 12)}

ACTION_DIM = 4
ACTION_SCALE = 0.2  # LOReL: 1/5 m of mocap motion per unit of action
HAND_LOW = np.array([-0.3, 0.4, 0.0])
HAND_HIGH = np.array([0.3, 0.8, 0.15])
FRAME_SKIP = 5
MOCAP_QUAT = np.array([1.0, 0.0, 1.0, 0.0])  # fingers pointing down (metaworld's and LOReL's)
MAX_STEPS = 20  # LOReL's episode length (play data and the 77-instruction evaluation)

MIN_MUG_DISTANCE = 0.07


@dataclass
class StepResult:
    """One environment step."""

    observation: np.ndarray
    state: np.ndarray


class LorelEnv:
    """The LOReL-style tabletop; ``observation`` is ``"state"`` or ``"image"`` (``size``² RGB)."""

    def __init__(self, observation: str = "state", size: int = 64):
        import mujoco  # noqa: PLC0415 — heavy import, only when an environment is built

        if observation not in ("state", "image"):
            raise ValueError("observation must be 'state' or 'image'")
        self._mj = mujoco
        self.observation, self.size = observation, size
        self.model = build_model()
        self.data = mujoco.MjData(self.model)
        self._qadr = {n: int(self.model.joint(n).qposadr[0])
                      for n in ("goal_slidey", "knob_Joint_1", "black_mug_x", "black_mug_y",
                                "white_mug_x", "white_mug_y")}
        self._vadr = {n: int(self.model.joint(n).dofadr[0]) for n in self._qadr}
        self._hand = self.model.body("hand").id
        self._claws = (self.model.body("rightclaw").id, self.model.body("leftclaw").id)
        self._mocap = int(self.model.body_mocapid[self.model.body("mocap").id])
        self._renderers: dict[int, Any] = {}  # mujoco.Renderer
        fast_rendering(self.model, size)  # also for figures rendered from a state environment
        self.rng = np.random.default_rng()
        self.steps = 0

    # ----- spaces -----
    @property
    def action_low(self) -> np.ndarray:
        return -np.ones(ACTION_DIM, dtype=np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return np.ones(ACTION_DIM, dtype=np.float32)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return (STATE_DIM,) if self.observation == "state" else (self.size, self.size, 3)

    # ----- state and observations -----
    def state(self) -> np.ndarray:
        """The 15-d state (:data:`STATE_LAYOUT`), float32."""
        d = self.data
        right, left = (d.xpos[i] for i in self._claws)
        grip = np.clip(np.linalg.norm(right - left) / 0.1, 0.0, 1.0)  # metaworld's normalised finger gap
        q = d.qpos
        out = np.empty(STATE_DIM, dtype=np.float64)
        out[HAND] = d.xpos[self._hand]
        out[GRIPPER] = grip
        out[DRAWER] = q[self._qadr["goal_slidey"]]
        out[FAUCET] = q[self._qadr["knob_Joint_1"]]
        for name, sl in MUG_SLICES.items():
            out[sl] = d.xpos[self.model.body(name).id]
        out[TARGET] = d.mocap_pos[self._mocap]
        return out.astype(np.float32)

    def render(self, size: int | None = None) -> np.ndarray:
        """The ``lorel`` camera's view, ``(size, size, 3)`` uint8 (default: the observation size).

        Sizes other than the observation's render with a separate renderer (for figures).
        """
        size = int(size or self.size)
        r = self._renderers.get(size)
        if r is None:
            if size > self.model.vis.global_.offwidth or size > self.model.vis.global_.offheight:
                self.model.vis.global_.offwidth = max(size, self.model.vis.global_.offwidth)
                self.model.vis.global_.offheight = max(size, self.model.vis.global_.offheight)
            r = self._mj.Renderer(self.model, size, size)
            self._renderers[size] = r
        r.update_scene(self.data, camera=CAMERA)
        return np.ascontiguousarray(r.render(), dtype=np.uint8)

    def _obs(self) -> np.ndarray:
        return self.state() if self.observation == "state" else self.render()

    # ----- control -----
    def _simulate(self, grip: float, n: int = FRAME_SKIP) -> None:
        self.data.ctrl[:] = (grip, -grip)
        self._mj.mj_step(self.model, self.data, nstep=n)

    def _hold_hand(self, pos, steps: int) -> None:
        self.data.mocap_pos[self._mocap] = pos
        self.data.mocap_quat[self._mocap] = MOCAP_QUAT
        for _ in range(steps):
            self._simulate(-1.0)

    def _set_joints(self, values: dict[str, float]) -> None:
        for name, v in values.items():
            self.data.qpos[self._qadr[name]] = v
            self.data.qvel[self._vadr[name]] = 0.0
        self._mj.mj_forward(self.model, self.data)

    def _mug_positions(self, rng: np.random.Generator, fixed: dict[str, tuple[float, float]],
                       avoid: tuple[float, float] | None = None) -> dict[str, float]:
        """Joint values placing the mugs: those in ``fixed`` there, the others at
        MUG_HOME + U(±0.1)², resampled until all centres are MIN_MUG_DISTANCE apart and from
        ``avoid`` (the hand's x/y)."""
        while True:
            xy = {n: np.asarray(fixed[n]) if n in fixed else np.asarray(MUG_HOME) + rng.uniform(-0.1, 0.1, 2)
                  for n in MUG_SLICES}
            drawn = [n for n in MUG_SLICES if n not in fixed]
            a, b = xy.values()
            if not drawn or (np.linalg.norm(a - b) >= MIN_MUG_DISTANCE and
                             (avoid is None or all(np.linalg.norm(xy[n] - avoid) >= MIN_MUG_DISTANCE
                                                   for n in drawn))):
                break
        return {f"{n}_{ax}": float(v[i]) for n, v in xy.items() for i, ax in enumerate("xy")}

    def reset(self, seed: int | np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
        """LOReL's reset randomisation (module docstring); returns (observation, state).

        ``seed`` (an int or a Generator) reseeds the environment's generator; ``None`` continues it.
        """
        if seed is not None:
            self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        rng = self.rng
        self._mj.mj_resetData(self.model, self.data)
        if rng.uniform() < 0.5:
            hand = np.array([0.0, 0.5, 0.07])
        else:
            hand = np.array([-0.2, 0.65, 0.07]) + np.r_[rng.uniform(-0.05, 0.05, 2), 0.0]
        self._hold_hand(hand, 100)
        for _ in range(100):
            self._simulate(0.0)
        joints = self._mug_positions(rng, {})
        joints["knob_Joint_1"] = rng.uniform(-np.pi / 4, np.pi / 4)
        joints["goal_slidey"] = rng.uniform(-0.09, 0.0)
        self._set_joints(joints)
        self._mj.mj_step(self.model, self.data, nstep=100)
        self.steps = 0
        return self._obs(), self.state()

    def reset_for_eval(self, rng: np.random.Generator, joints: dict[str, float],
                       hand: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
        """An evaluation start (LOReL's ``LorlWrapper.reset``): :meth:`reset` with ``rng``, then the
        task's joint values (``joints``: joint name → qpos, from :func:`.lorel_tasks.eval_init`)
        and the hand moved to ``hand``; then 50 physics steps, velocities zeroed, one more step.

        Deviations: the hand moves *before* the objects are placed (so it cannot knock them on its
        way), and a mug the task does not place is drawn again from the reset distribution after
        the hand has moved, at least MIN_MUG_DISTANCE from the other mug and from the hand (in
        LOReL it stayed wherever the reset and the hand's move had left it, possibly under the hand).
        """
        self.reset(rng)
        self._hold_hand(np.asarray(hand, dtype=np.float64), 50)
        fixed = {n: (joints[f"{n}_x"], joints[f"{n}_y"]) for n in MUG_SLICES if f"{n}_x" in joints}
        values = self._mug_positions(rng, fixed, avoid=(float(hand[0]), float(hand[1])))
        values.update({k: v for k, v in joints.items() if "mug" not in k})
        self._set_joints(values)
        self._mj.mj_step(self.model, self.data, nstep=50)
        self.data.qvel[:] = 0.0
        self.data.qacc[:] = 0.0
        self._mj.mj_step(self.model, self.data)
        self.steps = 0
        return self._obs(), self.state()

    def step(self, action: np.ndarray) -> StepResult:
        """One LOReL step (module docstring)."""
        a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        m = self._mocap
        self.data.mocap_pos[m] = np.clip(self.data.mocap_pos[m] + a[:3] * ACTION_SCALE, HAND_LOW, HAND_HIGH)
        self.data.mocap_quat[m] = MOCAP_QUAT
        self._simulate(float(a[3]))
        self.steps += 1
        return StepResult(self._obs(), self.state())

    def close(self) -> None:
        """Frees the renderers (EGL contexts)."""
        for r in self._renderers.values():
            r.close()
        self._renderers = {}
