"""``skilldiffuser-eval mt10``: success rates of a served policy (or a reference) on Meta-World MT10.

Protocol. For each evaluation seed ``s`` the benchmark is ``MT10(seed=1000 + s)``: its goal
variations are sampled independently of the collection benchmarks (``MT10(0)``, ``MT10(1)``, …
used by ``skilldiffuser-collect``), so evaluation goals are disjoint from the training goals.
Episode ``i`` of a task uses goal variation ``i mod 50`` and the server-side noise seed
``s·100000 + task_index·1000 + i`` (``task_index`` in :data:`MT10_TASKS`), so a run is
reproducible and every instruction of a task sees the same goals and noise. The instruction is
the paper's annotation (:data:`MT10_INSTRUCTIONS`) or, with ``instructions``, each of the given
ones in turn (:func:`.suite.load_instructions`; MT10 has no rephrase table, so categories are
ignored). An episode runs ``plan → step`` until Meta-World reports success (it then ends) or
``max_steps`` steps.

``policy`` (:data:`.eval_common.POLICIES`): ``server`` (the model at ``server``), or a reference
run through the same protocol, code path and outputs without a server: ``random`` (uniform
actions in the action space, :func:`.eval_common.random_rng`) or ``expert`` (Meta-World's
scripted policy of the task, :func:`.envs.metaworld.scripted_expert`). The references step state
environments and record no skills.

The runner (:mod:`.runner`) steps environments in ``workers`` spawned processes or Ray tasks,
each with its own benchmark and connection; ``workers=1`` runs in this process (and keeps its
benchmark cached for later calls).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .envs.metaworld import (
    EVAL_BENCHMARK_SEED,
    MT10_INSTRUCTIONS,
    MT10_TASKS,
    Mt10Env,
    cached_mt10,
    scripted_expert,
)
from .eval_common import Act
from .report import format_table, summarise
from .runner import evaluate
from .suite import EvalOptions, Outcome, Rollout, Suite, instruction_entries, play

__all__ = ["EvalConfig", "Mt10Suite", "cached_benchmark", "evaluate_mt10", "format_table", "run_episode",
           "summarise"]

BENCHMARK_SEED_OFFSET = EVAL_BENCHMARK_SEED
NUM_VARIATIONS = 50
MT10_STATE_SHAPE = (39,)
MT10_ACTION_DIM = 4


@dataclass(frozen=True)
class EvalConfig(EvalOptions):
    """What to evaluate on MT10 (see the module docstring for the protocol)."""

    suite: str = "mt10"
    seeds: tuple[int, ...] = (0, 1, 2)
    episodes: int = 10  # per task, instruction and seed
    tasks: tuple[str, ...] | None = None  # a subset of MT10_TASKS
    max_steps: int = 500
    camera: str = "corner"  # of image observations


@dataclass(frozen=True)
class Mt10Episode:
    """One MT10 episode (its fields, in order, are its results.json keys before the outcome)."""

    task: str
    instruction: str
    seed: int
    episode: int
    benchmark_seed: int
    variation: int
    episode_seed: int


cached_benchmark = cached_mt10  # the name older callers import


# Per-process environments of the episode runner by (benchmark seed, task, observation kind,
# size, camera).
_ENVS: dict[tuple, Mt10Env] = {}


def _env(spec: Mt10Episode, kind: str, size: int, camera: str) -> Mt10Env:
    key = (spec.benchmark_seed, spec.task, kind, size, camera)
    env = _ENVS.get(key)
    if env is None:
        for k in [k for k in _ENVS if k[0] != spec.benchmark_seed]:
            _ENVS.pop(k).close()
        env = Mt10Env(spec.task, cached_benchmark(spec.benchmark_seed), kind, camera, size)
        _ENVS[key] = env
    return env


def close_envs() -> None:
    """Closes this process's environments (an image environment's renderer holds an EGL context)."""
    while _ENVS:
        _ENVS.popitem()[1].close()


def _stepper(env: Mt10Env):
    def step(action: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        s = env.step(action)
        return s.observation, s.state, s.success, s.truncated
    return step


def run_episode(env: Mt10Env, variation: int, act: Act, max_steps: int = 500) -> Outcome:
    """One episode on goal variation ``variation``: ``act(observation, state)`` → (action, skill
    chosen at this step or None), then ``step``, until success or ``max_steps``."""
    obs, state = env.reset(variation)
    return play(obs, state, act, _stepper(env), max_steps)


class Mt10Suite(Suite):
    """Meta-World MT10 (:class:`EvalConfig`)."""

    name = "mt10"
    label = "MT10"
    state_shape = MT10_STATE_SHAPE
    action_dim = MT10_ACTION_DIM
    config_type = EvalConfig
    help = "success rates on Meta-World MT10 (a running server, or a reference)"
    cfg: EvalConfig

    def tasks(self) -> list[str]:
        tasks = list(self.cfg.tasks) if self.cfg.tasks else list(MT10_TASKS)
        unknown = [t for t in tasks if t not in MT10_TASKS]
        if unknown:
            raise ValueError(f"unknown MT10 tasks {unknown}; choose from {MT10_TASKS}")
        if len(set(tasks)) != len(tasks):
            raise ValueError(f"tasks listed twice: {tasks}")
        return tasks

    def _instructions(self) -> dict[str, list[str]]:
        given = instruction_entries(self.cfg.instructions or {}, MT10_TASKS, self.label)
        return {t: list(dict.fromkeys(ins for ins, _ in given[t])) if t in given else [MT10_INSTRUCTIONS[t]]
                for t in self.tasks()}

    @property
    def per_instruction(self) -> bool:  # type: ignore[override]
        return self.cfg.instructions is not None

    def episodes(self) -> list[Mt10Episode]:
        cfg = self.cfg
        if cfg.episodes < 1 or cfg.max_steps < 1:
            raise ValueError("need episodes >= 1, at least one seed and max_steps >= 1")
        instructions = self._instructions()
        return [Mt10Episode(t, ins, s, i, BENCHMARK_SEED_OFFSET + s, i % NUM_VARIATIONS,
                            s * 100000 + MT10_TASKS.index(t) * 1000 + i)
                for s in cfg.seeds for t in instructions for i in range(cfg.episodes)
                for ins in instructions[t]]

    def rollout(self, spec: Mt10Episode) -> Rollout:
        env = _env(spec, self.kind, self.size, self.cfg.camera)
        low, high = env.action_low, env.action_high
        return Rollout(reset=lambda: env.reset(spec.variation), step=_stepper(env), low=low, high=high,
                       expert=lambda: scripted_expert(spec.task, low, high), max_steps=self.cfg.max_steps)

    def protocol(self) -> dict:
        kind, size = self.kind, self.size
        return dict(
            benchmark="metaworld.MT10", benchmark_seeds=[BENCHMARK_SEED_OFFSET + s for s in self.cfg.seeds],
            variation="episode i uses goal variation i mod 50",
            episode_seed="seed*100000 + task_index*1000 + i",
            observation=dict(kind=kind, shape=list(MT10_STATE_SHAPE) if kind == "state" else [size, size, 3],
                             camera=self.cfg.camera if kind == "image" else None),
        )

    def close(self) -> None:
        close_envs()

    def note_untrained(self, trained: set[str], episodes: Sequence[Any]) -> None:
        given = self.cfg.instructions or {}
        for t in self.tasks():
            if t not in given and MT10_INSTRUCTIONS[t] not in trained:
                print(f"note: {t}: {MT10_INSTRUCTIONS[t]!r} is not one of the model's training instructions",
                      file=sys.stderr)

    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        d = EvalConfig(suite=cls.name)
        p.add_argument("--episodes", type=int, help=f"episodes per task per seed (default {d.episodes})")
        p.add_argument("--tasks", nargs="*", help="subset of MT10 tasks (default: all ten)")
        p.add_argument("--max-steps", type=int, help=f"episode length (default {d.max_steps})")
        p.add_argument("--camera", help=f"camera of image observations (image models; default {d.camera})")

    @classmethod
    def config_from_args(cls, fields: dict[str, Any]) -> EvalConfig:
        if fields.get("tasks") is not None:
            fields["tasks"] = tuple(fields["tasks"]) or None
        return EvalConfig(suite=cls.name, **fields)


def evaluate_mt10(cfg: EvalConfig) -> dict:
    """Runs the evaluation under ``cfg.policy`` (the server at ``cfg.server``, or a reference);
    prints the table, writes ``out/results.json``, ``out/success.png`` and, for a served model
    with skills, ``out/skills.png``; returns the results (:func:`.runner.evaluate`; per-instruction
    rows when ``cfg.instructions`` is given; each episode's record adds ``episode``,
    ``benchmark_seed``, ``variation`` and ``episode_seed``)."""
    return evaluate(Mt10Suite(cfg))

