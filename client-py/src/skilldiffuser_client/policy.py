"""A served model as a policy for a plain Gymnasium loop: ``action, info = policy(observation)``.

>>> env = gymnasium.make("skilldiffuser/MetaWorldMT10-v0", task="reach-v3")
>>> with ServerPolicy("127.0.0.1:50051") as policy:
...     obs, info = env.reset(seed=0)
...     policy.reset(instruction=info["instruction"], seed=0)
...     action, plan = policy(obs)          # plan["skill"], plan["replanned"], plan["planned_latents"]

It drives :class:`.client.PolicyClient` as the evaluations do (:mod:`.eval_common`): one
:class:`.client.Episode` on the server per environment episode, one ``plan`` per step.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from .client import Episode, PlanResult, PolicyClient, PolicyInfo

# What a step reports besides the action: every field of PlanResult but the action.
_INFO_FIELDS = tuple(f.name for f in dataclasses.fields(PlanResult) if f.name != "action")


class ServerPolicy:
    """The model at ``server`` (an address, or a :class:`.client.PolicyClient` the caller keeps
    and closes) acting for ``instruction``.

    An episode starts on the server at the first call after construction or :meth:`reset` (with
    the instruction and noise ``seed`` in force then; ``None``: the server draws one, reported in
    ``info["seed"]``) and ends at the next :meth:`reset`, :meth:`close` or the end of a ``with``
    block. ``stream`` runs each episode over one ``PlanStream``; ``ddim_steps`` overrides the
    server's sampler. An address is connected to and waited on (health SERVING) for up to
    ``ready_timeout`` seconds.
    """

    def __init__(self, server: str | PolicyClient, instruction: str | None = None, *,
                 seed: int | None = None, stream: bool = False, ddim_steps: int | None = None,
                 ready_timeout: float = 120.0):
        self._owns_client = not isinstance(server, PolicyClient)
        self.client = server if isinstance(server, PolicyClient) else PolicyClient(server)
        if self._owns_client:
            try:
                self.client.wait_ready(timeout=ready_timeout)
            except TimeoutError:
                self.client.close()
                raise
        self.instruction, self.seed = instruction, seed
        self.stream, self.ddim_steps = stream, ddim_steps
        self._episode: Episode | None = None
        self._spec: PolicyInfo | None = None

    @property
    def spec(self) -> PolicyInfo:
        """The served model's spec (observation, action bounds, horizon, skills), read once."""
        if self._spec is None:
            self._spec = self.client.info()
        return self._spec

    @property
    def episode_id(self) -> str | None:
        """The server's id of the running episode (None between episodes)."""
        return self._episode.episode_id if self._episode else None

    def __call__(self, observation: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        """The action for ``observation`` (a state ``(D,)`` or an image ``(H, W, 3)`` uint8) and
        ``info``: ``skill``, ``replanned`` (whether this step chose the skill and a new plan),
        ``planned_latents`` ``(horizon, latent_dim)``, ``step``, ``seed``, ``timing_ns``,
        ``episode_id``."""
        if self._episode is None:
            if not self.instruction:
                raise ValueError("no instruction: pass instruction= to ServerPolicy or to reset()")
            self._episode = self.client.episode(self.instruction, seed=self.seed, stream=self.stream)
        r = self._episode.plan(observation, ddim_steps=self.ddim_steps)
        info = {name: getattr(r, name) for name in _INFO_FIELDS}
        info["episode_id"] = self._episode.episode_id
        return r.action, info

    def reset(self, *, instruction: str | None = None, seed: int | None = None) -> None:
        """Ends the running episode; the next call starts one for ``instruction`` (default: the
        current one) with noise ``seed`` (default: drawn by the server)."""
        self._end_episode()
        if instruction is not None:
            self.instruction = instruction
        self.seed = seed

    def close(self) -> None:
        """Ends the running episode and closes the connection this policy made."""
        self._end_episode()
        if self._owns_client:
            self.client.close()

    def _end_episode(self) -> None:
        if self._episode is not None:
            episode, self._episode = self._episode, None
            episode.close()

    def __enter__(self) -> ServerPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
