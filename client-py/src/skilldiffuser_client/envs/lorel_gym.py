"""``skilldiffuser/LorelSawyer-v0``: the LOReL-style tabletop with one task, as a :class:`gymnasium.Env`.

A thin adapter over :class:`.lorel.LorelEnv`, the environment ``skilldiffuser-eval lorel`` and
``skilldiffuser-collect lorel`` step: the same physics, starts, observations and predicates.

- Task: what must happen for success, by name: one of the six evaluation tasks
  (:data:`.lorel_tasks.TASKS`, "open drawer"), one of the twelve compositions
  (:data:`.lorel_instructions.COMPOSITIONS`), or motion phrases joined by " and " as in the play
  labels ("move white mug left and close drawer"). Given only an ``instruction``, the task is the
  one it belongs to among the 77 evaluation instructions, the compositions or the play labels.
- Observation: the 15-d state (float32; :data:`.lorel.STATE_LAYOUT`) or a ``(size, size, 3)``
  uint8 image from the ``lorel`` camera.
- Action: ``Box(-1, 1, (4,), float32)``: ``dx, dy, dz`` of the hand's mocap target and the grip.
- Reset (from the environment's generator, ``reset(seed=...)``): ``start="eval"`` draws the
  task's evaluation start as ``skilldiffuser-eval lorel`` does (LOReL's reset, then the objects
  the task moves placed and the hand moved, :meth:`.lorel.LorelEnv.reset_for_eval`);
  ``start="play"`` is LOReL's reset alone (the play data's starts).
- Step: ``terminated`` and reward 1.0 at the first step where all the task's motions hold
  against the start (LOReL's ``done = success``), else reward 0.0; truncation at 20 steps
  (LOReL's episode; pass ``max_episode_steps=40`` for the compositions, as
  ``skilldiffuser-eval lorel-compose`` does). ``info``: ``success`` and ``state`` (the 15-d state,
  also in image environments).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from .lorel import ACTION_DIM, FRAME_SKIP, GRIPPER, LorelEnv
from .lorel_instructions import COMPOSITIONS, eval_instructions
from .lorel_tasks import BY_PHRASE, TASKS, Motion, eval_init, holds_all
from .sim_env import SimEnv

STARTS = ("eval", "play")


def task_motions(task: str) -> tuple[Motion, ...] | None:
    """The motions of a task name (an evaluation task, a composition or " and "-joined motion
    phrases), or None for a name that is none of these."""
    if task in TASKS:
        return (TASKS[task],)
    if task in COMPOSITIONS:
        return COMPOSITIONS[task]
    phrases = task.split(" and ")
    if all(p in BY_PHRASE for p in phrases):
        return tuple(BY_PHRASE[p] for p in phrases)
    return None


def resolve_task(task: str | None, instruction: str | None) -> tuple[str, tuple[Motion, ...], str]:
    """(task, motions, instruction) of an environment given a task, an instruction or both;
    the instruction defaults to the task's name (its seen phrasing)."""
    if task is None:
        if instruction is None:
            raise ValueError("LorelSawyer needs a task= or an instruction=")
        task = {e.instruction: e.task for e in eval_instructions()}.get(instruction, instruction)
    motions = task_motions(task)
    if motions is None:
        raise ValueError(f"unknown LOReL task {task!r}: an evaluation task {list(TASKS)}, a composition, or "
                         "motion phrases joined by ' and '; give task= for a free instruction")
    return task, motions, instruction or task


class LorelSawyerEnv(SimEnv):
    """The LOReL-style tabletop with a task and an instruction (see the module docstring)."""

    # 1 / dt: one step is FRAME_SKIP physics steps of 2.5 ms (a test holds the two together).
    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, task: str | None = None, *, instruction: str | None = None,
                 observation: str = "state", size: int = 64, start: str = "eval",
                 render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        if start not in STARTS:
            raise ValueError(f"start must be one of {STARTS}")
        self.task, self.motions, self.instruction = resolve_task(task, instruction)
        self.start, self.render_mode = start, render_mode
        self.sim = LorelEnv(observation, size)
        self.action_space = spaces.Box(self.sim.action_low, self.sim.action_high, (ACTION_DIM,), np.float32)
        if observation == "state":
            # Positions and joints are unbounded (joint limits are soft in MuJoCo); the gripper
            # opening is clipped to [0, 1] by the state itself.
            low = np.full(self.sim.observation_shape, -np.inf, dtype=np.float32)
            high = np.full(self.sim.observation_shape, np.inf, dtype=np.float32)
            low[GRIPPER], high[GRIPPER] = 0.0, 1.0
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        else:
            self.observation_space = spaces.Box(0, 255, self.sim.observation_shape, dtype=np.uint8)
        self._initial: np.ndarray | None = None

    @property
    def dt(self) -> float:
        """Simulated seconds per step."""
        return FRAME_SKIP * float(self.sim.model.opt.timestep)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        if self.start == "eval":
            joints, hand = eval_init(self.motions, rng)
            obs, state = self.sim.reset_for_eval(rng, joints, hand)
        else:
            obs, state = self.sim.reset(rng)
        self._initial = state
        return obs, dict(task=self.task, instruction=self.instruction, state=state.copy())

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._initial is None:
            raise RuntimeError("call reset() before step()")
        r = self.sim.step(action)
        success = holds_all(self.motions, self._initial, r.state)
        return r.observation, float(success), success, False, dict(success=success, state=r.state)
