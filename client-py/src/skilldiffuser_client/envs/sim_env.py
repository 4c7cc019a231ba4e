"""What both Gymnasium adapters share: rendering and closing the simulator they wrap."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class SimEnv(gym.Env[np.ndarray, np.ndarray]):
    """A :class:`gymnasium.Env` over a simulator ``self.sim`` with ``render()`` and ``close()``."""

    sim: Any
    metadata = {"render_modes": ["rgb_array"], "render_fps": 80}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: make the environment with "
                            "render_mode='rgb_array'")
            return None
        return self.sim.render()

    def close(self) -> None:
        self.sim.close()
