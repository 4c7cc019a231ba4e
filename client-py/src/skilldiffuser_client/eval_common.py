"""The policy side of every evaluation (``skilldiffuser-eval mt10 | lorel | lorel-compose``): the
choice (:data:`POLICIES`: the served model, uniform random actions or the suite's scripted
experts), the server check, per-process connections, one episode's :data:`Act`, and the policy's
results.json blocks (``policy``, ``server``, the skill numbers). The runner is :mod:`.runner`, the
tables and output files :mod:`.report`.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import zlib
from collections.abc import Callable, Iterator, Mapping

import numpy as np

from .client import PolicyClient, PolicyInfo
from .policy import ServerPolicy
from .skill_stats import format_skills, skill_stats

POLICIES = ("server", "random", "expert")
POLICY_NAMES = {"random": "uniform random actions", "expert": "scripted experts"}
RANDOM_STREAM = 2000  # first word of the random policy's seeds (evaluation starts use 1000)

# An episode's policy: (observation, simulator state) → (action, skill chosen at this step or None).
Act = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, int | None]]

# Per-process connections by address (worker processes keep theirs for their life).
_CLIENTS: dict[str, PolicyClient] = {}
#: The connection settings, read from the environment (``skilldiffuser-eval --api-key / --tls-ca``
#: set them there) so that worker processes, which inherit it, connect as the parent does.
API_KEY_ENV, TLS_CA_ENV = "SKILLDIFFUSER_API_KEY", "SKILLDIFFUSER_TLS_CA"


def connect(address: str) -> PolicyClient:
    """A new connection to ``address`` with the API key (``$SKILLDIFFUSER_API_KEY``) and, for TLS,
    the CA of the server's certificate (a PEM file at ``$SKILLDIFFUSER_TLS_CA``), if set."""
    ca = os.environ.get(TLS_CA_ENV)
    return PolicyClient(address, api_key=os.environ.get(API_KEY_ENV) or None,
                        root_certificates=pathlib.Path(ca).read_bytes() if ca else None)


def client_for(address: str) -> PolicyClient:
    """This process's connection to ``address`` (made and health-checked on first use)."""
    c = _CLIENTS.get(address)
    if c is None:
        c = connect(address)
        c.wait_ready()
        _CLIENTS[address] = c
    return c


def close_clients() -> None:
    """Closes this process's connections."""
    while _CLIENTS:
        _CLIENTS.popitem()[1].close()


def server_info(address: str) -> PolicyInfo:
    """The served model's spec, or a clear error when nothing is SERVING at ``address``."""
    client = connect(address)
    try:
        try:
            client.wait_ready()
        except TimeoutError as e:
            raise RuntimeError(f"no SkillDiffuser policy server is SERVING at {address} ({e}); "
                               "start one with `skilldiffuser serve --checkpoint DIR`") from e
        return client.info()
    finally:
        client.close()


def server_json(info: PolicyInfo, address: str | None) -> dict:
    """The server block of results.json."""
    return dict(address=address, model_id=info.model_id, checkpoint_sha256=info.checkpoint_sha256,
                server_version=info.raw.server_version, observation_kind=info.observation_kind,
                observation_shape=list(info.observation_shape), horizon=info.horizon,
                replan_every=info.replan_every, num_skills=info.num_skills, planner=info.planner,
                observation_encoder=info.observation_encoder,
                default_sampler=str(info.raw.default_sampler).replace("\n", " ").strip(),
                weights=info.raw.weights, training_instructions=info.training_instructions)


def check_observation(info: PolicyInfo, address: str, suite: str, state_shape: tuple[int, ...],
                      action_dim: int) -> tuple[str, int]:
    """(kind, image size) the ``suite``'s environments must produce for this model, or a clear error."""
    shape = tuple(info.observation_shape)
    if info.action_dim != action_dim:
        raise RuntimeError(f"the model at {address} outputs {info.action_dim}-d actions; {suite} takes "
                           f"{action_dim}-d actions")
    if info.observation_kind == "state":
        if shape != tuple(state_shape):
            raise RuntimeError(f"the model at {address} expects state observations of shape {list(shape)}; "
                               f"{suite} states have shape {list(state_shape)}")
        return "state", 64
    if info.observation_kind == "image":
        if len(shape) != 3 or shape[2] != 3 or shape[0] != shape[1]:
            raise RuntimeError(f"the model at {address} expects images of shape {list(shape)}; the {suite} "
                               "environments render square RGB images [S, S, 3]")
        return "image", int(shape[0])
    raise RuntimeError(f"the model at {address} expects {info.observation_kind!r} observations; "
                       f"{suite} provides 'state' or 'image'")


def policy_setup(policy: str, address: str | None, suite: str, state_shape: tuple[int, ...],
                 action_dim: int) -> tuple[PolicyInfo | None, str, int, str]:
    """(served model's spec or None, observation kind, image size, display name) of ``policy``.

    ``server`` checks the model at ``address`` (:func:`server_info`, :func:`check_observation`);
    ``random`` and ``expert`` contact no server and step state environments (neither looks at
    the observation)."""
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose from {list(POLICIES)}")
    if policy != "server":
        return None, "state", 64, POLICY_NAMES[policy]
    if not address:
        raise ValueError("policy 'server' needs a server address")
    info = server_info(address)
    kind, size = check_observation(info, address, suite, state_shape, action_dim)
    return info, kind, size, info.model_id


def random_rng(seed: int, episode_seed: int, instruction: str) -> np.random.Generator:
    """The random policy's generator of one episode:
    ``default_rng([2000, seed, episode_seed, crc32(instruction)])``. The instruction is part of
    it: phrasings of a task share their starts, and a random policy that also shared its actions
    would replay one episode per start (LOReL: 15 distinct episodes per task, not 195), counted
    as if independent."""
    return np.random.default_rng([RANDOM_STREAM, seed, episode_seed, zlib.crc32(instruction.encode())])


def state_act(fn: Callable[[np.ndarray], np.ndarray]) -> Act:
    """A state → action function (a scripted expert) as an :data:`Act` that chooses no skills."""
    return lambda obs, state: (fn(state), None)


@contextlib.contextmanager
def episode_policy(policy: str, *, server: str | None, instruction: str, seed: int, episode_seed: int,
                   low: np.ndarray, high: np.ndarray,
                   expert: Callable[[], Callable[[np.ndarray], np.ndarray]],
                   stream: bool = False, ddim_steps: int | None = None) -> Iterator[Act]:
    """The :data:`Act` of one episode under ``policy``, for the suites' episode runners.

    - ``server``: an episode on ``server`` for ``instruction`` with noise seed ``episode_seed``;
      the skill is reported at replanning steps.
    - ``random``: actions uniform in ``[low, high]``, fresh each step, from :func:`random_rng`
      (seed, episode_seed, instruction) — reproducible, and independent across episodes.
    - ``expert``: ``expert()`` (state → action), built for this episode.
    """
    if policy == "server":
        if not server:
            raise ValueError("policy 'server' needs a server address")
        with ServerPolicy(client_for(server), instruction, seed=episode_seed, stream=stream,
                          ddim_steps=ddim_steps) as served:
            def act(obs: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, int | None]:
                action, info = served(obs)
                return action, (int(info["skill"]) if info["replanned"] else None)
            yield act
    elif policy == "random":
        rng = random_rng(seed, episode_seed, instruction)
        lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
        yield lambda obs, state: (rng.uniform(lo, hi).astype(np.float32), None)
    elif policy == "expert":
        yield state_act(expert())
    else:
        raise ValueError(f"unknown policy {policy!r}; choose from {list(POLICIES)}")


def policy_json(policy: str, info: PolicyInfo | None, address: str | None) -> dict:
    """results.json's ``policy`` and, for the server, its ``server`` block (for ``random``, how its
    actions are drawn)."""
    if info is not None:
        return dict(policy=policy, server=server_json(info, address))
    if policy == "random":
        return dict(policy=policy,
                    random=dict(actions="uniform in the action space [low, high], fresh each step",
                                generator=f"default_rng([{RANDOM_STREAM}, seed, episode_seed, "
                                          "crc32(instruction)])"))
    return dict(policy=policy)


def skills_json(records: list[dict], info: PolicyInfo | None) -> dict:
    """results.json's ``skills_by_word`` (the heatmap's matrix) and ``skills`` (codes used, share
    per code, task/instruction–code NMI: :func:`.skill_stats.skill_stats`; null for a model
    without skills) for a served model; nothing for the reference policies, which choose no skills."""
    if info is None:
        return {}
    from .plots import skill_word_matrix  # noqa: PLC0415 — plots imports matplotlib lazily

    return dict(skills_by_word=skill_word_matrix(records, info.num_skills),
                skills=skill_stats(records, info.num_skills))


def print_skills(results: Mapping) -> None:
    """Prints the summary line of results.json's ``skills`` (:func:`.skill_stats.format_skills`),
    if the served model has skills."""
    if results.get("skills"):
        print(format_skills(results["skills"]))
