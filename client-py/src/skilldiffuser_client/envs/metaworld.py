"""Meta-World MT10 (v3 tasks) with the benchmark's own goal sampling, seeded.

Observations are the 39-d state, or an ``(H, W, 3)`` uint8 image from a camera with the fast
headless rendering settings (no shadows, reflections or MSAA: ~15× faster on CPU); the corner
cameras render upside down and are turned upright. Episodes stop at 500 steps.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "1")

MT10_TASKS = [
    "reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
    "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3",
]

# The paper's MT10 annotations (SkillDiffuser lisa4metaworld branch, metaworld_utils.py).
MT10_INSTRUCTIONS = {
    "window-close-v3": "push and close a window",
    "window-open-v3": "push and open a window",
    "door-open-v3": "open a door with a revolving joint",
    "peg-insert-side-v3": "insert a peg sideways to the goal point",
    "drawer-open-v3": "open a drawer",
    "pick-place-v3": "pick a puck, and place the puck to the goal",
    "reach-v3": "reach the goal point",
    "button-press-topdown-v3": "press the button from the top",
    "push-v3": "push the puck to the goal point",
    "drawer-close-v3": "push and close a drawer",
}

MAX_STEPS = 500
# ``skilldiffuser-eval mt10`` seed s evaluates on MT10(1000 + s): goals disjoint from the
# collection benchmarks MT10(0), MT10(1), …
EVAL_BENCHMARK_SEED = 1000
UPSIDE_DOWN_CAMERAS = {"corner", "corner2", "corner3", "corner4"}


@dataclass
class StepResult:
    """One environment step; ``reward`` and ``info`` are Meta-World's own."""

    observation: np.ndarray
    success: bool
    truncated: bool
    state: np.ndarray
    reward: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)


class Mt10Env:
    """One MT10 task; :meth:`reset` takes the goal variation index (0..49) of the benchmark.

    ``rendering`` builds the camera for :meth:`render` in a state environment too (an image
    environment always has it); the physics is the same either way.
    """

    def __init__(self, task: str, benchmark, observation: str = "state", camera: str = "corner",
                 size: int = 64, rendering: bool = False):
        if task not in MT10_TASKS:
            raise ValueError(f"unknown MT10 task {task!r}; one of {MT10_TASKS}")
        if observation not in ("state", "image"):
            raise ValueError("observation must be 'state' or 'image'")
        self.task, self.observation, self.camera, self.size = task, observation, camera, size
        rendering = rendering or observation == "image"
        kwargs = {}
        if rendering:
            kwargs = dict(render_mode="rgb_array", camera_name=camera, width=size, height=size)
        self.env = benchmark.train_classes[task](**kwargs)
        self.tasks = [t for t in benchmark.train_tasks if t.env_name == task]
        if rendering:
            m = self.env.model
            m.light_castshadow[:] = 0
            m.mat_reflectance[:] = 0
            m.vis.quality.offsamples = 0
            m.vis.global_.offwidth = size
            m.vis.global_.offheight = size
        self.steps = 0

    @property
    def action_low(self) -> np.ndarray:
        return self.env.action_space.low.astype(np.float32)

    @property
    def action_high(self) -> np.ndarray:
        return self.env.action_space.high.astype(np.float32)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return (39,) if self.observation == "state" else (self.size, self.size, 3)

    def render(self) -> np.ndarray:
        """The camera's view, ``(size, size, 3)`` uint8, upright (needs an image environment or
        ``rendering``)."""
        img = self.env.render()
        if self.camera in UPSIDE_DOWN_CAMERAS:
            img = img[::-1, ::-1]
        return np.ascontiguousarray(img, dtype=np.uint8)

    def _obs(self, state: np.ndarray) -> np.ndarray:
        return state.astype(np.float32) if self.observation == "state" else self.render()

    def reset(self, variation: int, seed: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Resets to goal variation ``variation`` of this task; returns (observation, state)."""
        self.env.set_task(self.tasks[variation % len(self.tasks)])
        state, _ = self.env.reset(seed=seed)
        self.steps = 0
        return self._obs(state), state

    def step(self, action: np.ndarray) -> StepResult:
        """One step; ``success`` is Meta-World's ``info['success']``."""
        a = np.clip(np.asarray(action, dtype=np.float32), self.action_low, self.action_high)
        state, reward, _, truncated, info = self.env.step(a)
        self.steps += 1
        truncated = bool(truncated) or self.steps >= MAX_STEPS
        return StepResult(self._obs(state), bool(info["success"] > 0.5), truncated, state,
                          float(reward), info)

    def close(self) -> None:
        self.env.close()


def scripted_expert(task: str, low: np.ndarray, high: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """Meta-World's scripted policy for ``task`` as state → float32 action clipped to ``[low, high]``.

    The scripted experts return actions far outside the action space (up to ~10); the environment
    clips them, so the clipped action is the one taken (and what a demonstration records)."""
    from metaworld.policies import ENV_POLICY_MAP  # noqa: PLC0415 — heavy import

    policy_class: Any = ENV_POLICY_MAP[task]  # typed as the abstract base
    policy = policy_class()
    return lambda state: np.clip(policy.get_action(state), low, high).astype(np.float32)


def make_mt10(seed: int = 0):
    """The MT10 benchmark (10 task classes × 50 goal variations), deterministic for ``seed``."""
    import metaworld  # noqa: PLC0415 — heavy import, only when environments are built

    return metaworld.MT10(seed=seed)


@functools.lru_cache(maxsize=1)
def cached_mt10(seed: int):
    """``make_mt10(seed)``, kept for the process's next call (building one takes ~6 s)."""
    return make_mt10(seed)
