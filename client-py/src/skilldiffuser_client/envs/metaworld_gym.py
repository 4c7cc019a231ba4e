"""``skilldiffuser/MetaWorldMT10-v0``: one Meta-World MT10 task as a :class:`gymnasium.Env`.

A thin adapter over :class:`.metaworld.Mt10Env`, the environment ``skilldiffuser-eval mt10`` and
``skilldiffuser-collect mt10`` step: the same physics, goals, observations and clipping.

- Observation: the 39-d state (float32, Meta-World's bounds for the task) or an
  ``(size, size, 3)`` uint8 image from ``camera``.
- Action: ``Box(-1, 1, (4,), float32)``: end-effector ``dx, dy, dz`` and the gripper.
- Reset: goal variation ``options["variation"]`` (0..49) of ``MT10(benchmark_seed)``, or one drawn
  from the environment's generator (``reset(seed=...)``). ``benchmark_seed`` 1000 + s with
  variation i is episode i of ``skilldiffuser-eval mt10 --seeds s``.
- Step: Meta-World's reward; ``terminated`` when Meta-World reports success (with
  ``terminate_on_success``, the default: the evaluation ends episodes there), ``truncated`` after
  500 steps. ``info``: Meta-World's metrics, ``success`` (bool) and ``state`` (the 39-d state,
  also in image environments).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from .metaworld import EVAL_BENCHMARK_SEED, MT10_INSTRUCTIONS, Mt10Env, cached_mt10
from .sim_env import SimEnv


class MetaWorldMT10Env(SimEnv):
    """One MT10 task (``task``, e.g. ``"reach-v3"``); ``instruction`` defaults to the paper's
    annotation of the task (:data:`.metaworld.MT10_INSTRUCTIONS`). See the module docstring."""

    # Meta-World's own: 1 / dt, one step being 5 physics steps of 2.5 ms (a test holds the two together).
    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, task: str, *, instruction: str | None = None, observation: str = "state",
                 camera: str = "corner", size: int = 64, benchmark_seed: int = EVAL_BENCHMARK_SEED,
                 terminate_on_success: bool = True, render_mode: str | None = None):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.sim = Mt10Env(task, cached_mt10(benchmark_seed), observation, camera, size,
                           rendering=render_mode is not None)
        self.task = task
        self.instruction = instruction or MT10_INSTRUCTIONS[task]
        self.terminate_on_success = terminate_on_success
        self.action_space = spaces.Box(self.sim.action_low, self.sim.action_high, dtype=np.float32)
        if observation == "state":
            low, high = _state_bounds(self.sim)
            self.observation_space = spaces.Box(low, high, dtype=np.float32)
        else:
            self.observation_space = spaces.Box(0, 255, self.sim.observation_shape, dtype=np.uint8)

    @property
    def dt(self) -> float:
        """Simulated seconds per step."""
        return float(self.sim.env.dt)

    @property
    def num_variations(self) -> int:
        """Goal variations of this task in the benchmark (50)."""
        return len(self.sim.tasks)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        options = options or {}
        if "variation" in options:
            variation = int(options["variation"])
        else:
            variation = int(self.np_random.integers(self.num_variations))
        obs, state = self.sim.reset(variation)
        return obs, dict(task=self.task, instruction=self.instruction, variation=variation, state=state)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        r = self.sim.step(action)
        info = {**r.info, "success": r.success, "state": r.state}
        return r.observation, r.reward, r.success and self.terminate_on_success, r.truncated, info



def _state_bounds(sim: Mt10Env) -> tuple[np.ndarray, np.ndarray]:
    """The task's state bounds, float32: Meta-World's ``sawyer_observation_space`` once a task is
    set (its ``observation_space`` is computed before ``set_task`` makes the goal observable and
    keeps zero bounds for the goal). Meta-World clips every state to these bounds."""
    sim.env.set_task(sim.tasks[0])
    box = sim.env.sawyer_observation_space
    return box.low.astype(np.float32), box.high.astype(np.float32)
