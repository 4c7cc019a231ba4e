"""``skilldiffuser-eval lorel`` and ``lorel-compose``: success rates on the LOReL-style tabletop.

``lorel`` (the paper's Tables 1–2): each of the 77 evaluation instructions
(:mod:`.envs.lorel_instructions`) ``repeats`` times (5), 20 steps. Results per task (all of its
instructions), per rephrase category (seen, unseen verb, unseen noun, unseen verb+noun, human;
the average is the mean of the categories) and per instruction.

``lorel-compose``: the 12 compositions × ``repeats``, 40 steps, with the corrected predicates.

``instructions`` (``--instructions FILE``, :func:`.suite.load_instructions`) replaces the
phrasings of the tasks it lists (a list: category ``custom``; an object: its own categories,
which join the rephrase table); the other tasks keep the suite's, filtered by ``categories``.

Protocol. Repeat r of task k under evaluation seed s starts from LOReL's reset and the task's
evaluation initialisation (:mod:`.envs.lorel_tasks`) drawn from ``default_rng([1000, s, k, r])``
(k indexes the 6 tasks, or 100 + the composition's index), and the server-side noise seed is
``s·100000 + k·1000 + r``: every phrasing of a task sees the same starts and the same noise, and a
run is deterministic per (seed, instruction, repeat). An episode ends at the first step where all
of the task's motions hold (LOReL's ``done = success``) or after ``max_steps``. The observation is
what the served model expects: the 15-d state or a square RGB image of its size.

``policy`` (:data:`.eval_common.POLICIES`): ``server`` (the model at ``server``), or a reference
run through the same protocol, code path and outputs without a server: ``expert`` (the scripted
experts, :mod:`.envs.lorel_expert`: the environment's sanity check and an upper baseline; the
older ``expert=True`` is an alias) or ``random`` (uniform actions in [-1, 1]⁴,
:func:`.eval_common.random_rng`: the lower baseline). The references step the state environment
and record no skills.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .envs.lorel import ACTION_DIM, STATE_DIM, LorelEnv
from .envs.lorel_expert import Expert
from .envs.lorel_instructions import CATEGORIES, COMPOSITIONS, eval_instructions
from .envs.lorel_tasks import TASKS, Motion, eval_init, holds_all
from .eval_common import Act, state_act
from .report import header, pct, row, summary
from .runner import evaluate
from .suite import EpisodeRecord, EvalOptions, Outcome, Rollout, Suite, instruction_entries, play

EVAL_STREAM = 1000  # first word of every evaluation start's seed (play data uses [seed, episode])
COMPOSE_OFFSET = 100
STEPS = {"lorel": 20, "lorel-compose": 40}


@dataclass(frozen=True)
class LorelEvalConfig(EvalOptions):
    """What to evaluate (see the module docstring for the protocol)."""

    suite: str = "lorel"  # or "lorel-compose"
    repeats: int = 5  # episodes per instruction per seed
    tasks: tuple[str, ...] | None = None  # a subset of the 6 tasks (or of the 12 compositions)
    categories: tuple[str, ...] | None = None  # a subset of the rephrase categories (lorel)
    max_steps: int | None = None  # default: 20 (lorel) or 40 (lorel-compose)
    expert: bool = False  # alias of policy="expert"

    def __post_init__(self) -> None:
        if self.expert and self.policy not in ("server", "expert"):
            raise ValueError(f"expert=True contradicts policy={self.policy!r}")
        policy = "expert" if self.expert else self.policy
        object.__setattr__(self, "policy", policy)
        object.__setattr__(self, "expert", policy == "expert")
        super().__post_init__()


@dataclass(frozen=True)
class LorelEpisode:
    """One LOReL episode (its fields, in order, are its results.json keys before the outcome)."""

    task: str
    instruction: str
    category: str
    entry: int  # index in the instruction list (duplicates are separate entries)
    seed: int
    repeat: int
    episode: int  # = repeat (MT10's name for the same index)
    episode_seed: int


def task_motions(suite: str) -> dict[str, tuple[Motion, ...]]:
    """Task name → the motions that must hold, for ``suite``."""
    if suite == "lorel":
        return {t: (m,) for t, m in TASKS.items()}
    if suite == "lorel-compose":
        return dict(COMPOSITIONS)
    raise ValueError(f"unknown LOReL suite {suite!r}; 'lorel' or 'lorel-compose'")


def task_index(suite: str, task: str) -> int:
    """k of the start seeds: the task's index, or 100 + the composition's."""
    offset = COMPOSE_OFFSET if suite == "lorel-compose" else 0
    return offset + list(task_motions(suite)).index(task)


def episode_start(seed: int, task_index: int, repeat: int, motions: tuple[Motion, ...]):
    """(generator, joints, hand) of one evaluation start; the generator then resets the env."""
    rng = np.random.default_rng([EVAL_STREAM, seed, task_index, repeat])
    joints, hand = eval_init(motions, rng)
    return rng, joints, hand


def _stepper(env: LorelEnv, motions: tuple[Motion, ...], s0: list[np.ndarray]):
    def step(action: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, bool]:
        r = env.step(action)
        return r.observation, r.state, holds_all(motions, s0[0], r.state), False
    return step


def _reset(env: LorelEnv, start: tuple, s0: list[np.ndarray]):
    obs, state = env.reset_for_eval(*start)
    s0[:] = [state]  # the predicates compare with the start
    return obs, state


def run_episode(env: LorelEnv, start: tuple, motions: tuple[Motion, ...], max_steps: int, act: Act,
                frames: list | None = None, frame_size: int | None = None) -> Outcome:
    """One episode from ``start`` (:func:`episode_start`): ``act(observation, state)`` → (action,
    skill chosen at this step or None) until all ``motions`` hold or ``max_steps``. With
    ``frames``, appends the first and the last frame (``frame_size``² renders) to it."""
    s0: list[np.ndarray] = []
    obs, state = _reset(env, start, s0)
    if frames is not None:
        frames.append(env.render(frame_size))
    out = play(obs, state, act, _stepper(env, motions, s0), max_steps)
    if frames is not None:
        frames.append(env.render(frame_size))
    return out


# Per-process environments by (observation kind, size).
_ENVS: dict[tuple[str, int], LorelEnv] = {}


def _env(kind: str, size: int) -> LorelEnv:
    env = _ENVS.get((kind, size))
    if env is None:
        env = _ENVS[(kind, size)] = LorelEnv(kind, size)
    return env


def close_envs() -> None:
    """Closes this process's environments (a renderer left to the interpreter's shutdown prints an
    EGLError; an environment is cheap to rebuild, ~0.2 s)."""
    while _ENVS:
        _ENVS.popitem()[1].close()


class LorelSuite(Suite):
    """The 77 instructions × repeats, 20 steps (:class:`LorelEvalConfig`)."""

    name = "lorel"
    label = "LOReL"
    state_shape = (STATE_DIM,)
    action_dim = ACTION_DIM
    config_type = LorelEvalConfig
    help = "the 77 LOReL instructions × repeats, 20 steps (Tables 1–2)"
    what = "tasks"
    cfg: LorelEvalConfig

    def _entries(self) -> list[tuple[str, str, str]]:
        """(task, instruction, category) of every instruction entry to evaluate."""
        cfg, motions = self.cfg, task_motions(self.name)
        tasks = list(cfg.tasks) if cfg.tasks else list(motions)
        unknown = [t for t in tasks if t not in motions]
        if unknown:
            raise ValueError(f"unknown {self.name} tasks {unknown}; choose from {list(motions)}")
        given = instruction_entries(cfg.instructions or {}, list(motions), self.name)
        own = [e for e in self._own_entries(tasks) if e[0] not in given]
        return own + [(t, ins, cat) for t in tasks if t in given for ins, cat in given[t]]

    def _own_entries(self, tasks: list[str]) -> list[tuple[str, str, str]]:
        """The suite's own entries of ``tasks``, in the public list's order (category-major)."""
        cats = list(self.cfg.categories) if self.cfg.categories else list(CATEGORIES)
        if set(cats) - set(CATEGORIES):
            raise ValueError(f"unknown rephrase categories {sorted(set(cats) - set(CATEGORIES))}; "
                             f"choose from {list(CATEGORIES)}")
        return [(e.task, e.instruction, e.category) for e in eval_instructions()
                if e.task in tasks and e.category in cats]

    def tasks(self) -> list[str]:
        return list(dict.fromkeys(t for t, _, _ in self._entries()))

    @property
    def max_steps(self) -> int:
        return self.cfg.max_steps or STEPS[self.name]

    def episodes(self) -> list[LorelEpisode]:
        cfg = self.cfg
        if cfg.repeats < 1 or (cfg.max_steps is not None and cfg.max_steps < 1):
            raise ValueError("need repeats >= 1, at least one seed and max_steps >= 1")
        k = {t: task_index(self.name, t) for t in task_motions(self.name)}
        return [LorelEpisode(task, ins, cat, n, s, r, r, s * 100000 + k[task] * 1000 + r)
                for s in cfg.seeds for n, (task, ins, cat) in enumerate(self._entries())
                for r in range(cfg.repeats)]

    def rollout(self, spec: LorelEpisode) -> Rollout:
        motions = task_motions(self.name)[spec.task]
        start = episode_start(spec.seed, task_index(self.name, spec.task), spec.repeat, motions)
        env = _env(self.kind, self.size)
        s0: list[np.ndarray] = []
        return Rollout(reset=lambda: _reset(env, start, s0), step=_stepper(env, motions, s0),
                       low=env.action_low, high=env.action_high, expert=lambda: Expert(motions).act,
                       max_steps=self.max_steps)

    def protocol(self) -> dict:
        kind, size = self.kind, self.size
        return dict(
            suite=self.name, instructions=len(self._entries()), repeats=self.cfg.repeats,
            max_steps=self.max_steps,
            start_seed="default_rng([1000, seed, task_index, repeat]) (task_index 100 + i: composition i)",
            episode_seed="seed*100000 + task_index*1000 + repeat",
            success="all of the task's motions hold at the same step (the episode then ends)",
            observation=dict(kind=kind, shape=[STATE_DIM] if kind == "state" else [size, size, 3],
                             camera="lorel" if kind == "image" else None),
        )

    def close(self) -> None:
        close_envs()

    def extra_results(self, records: Sequence[EpisodeRecord]) -> dict:
        return dict(rephrase=rephrase(records))

    def report(self, results: Mapping, name: str) -> dict[str, tuple[Mapping, str]]:
        charts: dict[str, tuple[Mapping, str]] = {"success.png": (results, f"LOReL {self.what} — {name}")}
        if "rephrase" in results:
            per = results["rephrase"]
            print(format_rephrase(per))
            charts["rephrase.png"] = (dict(tasks=per["categories"], overall=dict(rate=per["average"])),
                                      f"LOReL rephrasings — {name}")
        return charts

    def note_untrained(self, trained: set[str], episodes: Sequence[Any]) -> None:
        missing = sorted({e.instruction for e in episodes
                          if e.category == "seen" and e.instruction not in trained})
        if missing:
            print(f"note: seen instructions the model was not trained on: {missing}", file=sys.stderr)

    @classmethod
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        d = LorelEvalConfig(suite=cls.name)
        p.add_argument("--expert", action="store_true", default=None,
                       help="alias of --policy expert (the scripted experts)")
        p.add_argument("--repeats", type=int, help=f"episodes per instruction per seed (default {d.repeats})")
        p.add_argument("--tasks", nargs="*", help=f"subset of the {cls.what}")
        if cls.name == "lorel":
            p.add_argument("--categories", nargs="*",
                           help="subset of: seen, 'unseen verb', 'unseen noun', 'unseen verb+noun', human")
        p.add_argument("--max-steps", type=int, help=f"episode length (default {STEPS[cls.name]})")
        p.add_argument("--montage", type=Path, default=None,
                       help="also write a PNG of each task's first and last frame under its expert")

    @classmethod
    def config_from_args(cls, fields: dict[str, Any]) -> LorelEvalConfig:
        for key in ("tasks", "categories"):
            if fields.get(key) is not None:
                fields[key] = tuple(fields[key]) or None
        return LorelEvalConfig(suite=cls.name, **fields)

    @classmethod
    def after(cls, cfg: EvalOptions, args: argparse.Namespace) -> None:
        if args.montage:
            print(f"wrote {expert_montage(args.montage, suite=cls.name)}")


class LorelComposeSuite(LorelSuite):
    """The 12 compositions × repeats, 40 steps (:class:`LorelEvalConfig` with suite ``lorel-compose``)."""

    name = "lorel-compose"
    help = "the 12 LOReL compositions × repeats, 40 steps"
    what = "compositions"

    def _own_entries(self, tasks: list[str]) -> list[tuple[str, str, str]]:
        return [(t, t, "composition") for t in tasks]  # a composition's name is its instruction

    def extra_results(self, records: Sequence[EpisodeRecord]) -> dict:
        return {}


def rephrase(records: Sequence[EpisodeRecord]) -> dict:
    """Per rephrase category (the five, then an instructions file's own, in order): the summary of
    its episodes; ``average``: the mean of the rates."""
    cats = dict.fromkeys([*CATEGORIES, *(r.spec.category for r in records)])
    per = {c: summary([r for r in records if r.spec.category == c]) for c in cats}
    per = {c: s for c, s in per.items() if s["n"]}
    return dict(categories=per, average=float(np.mean([s["rate"] for s in per.values()])) if per else 0.0)


def format_rephrase(rephrase: Mapping) -> str:
    """The rephrase table (the paper's Table 2) as text."""
    lines = [header("rephrase", 26)]
    lines += [row(c, s, 26) for c, s in rephrase["categories"].items()]
    lines.append(f"{'average':26s} {'':9s} {pct(rephrase['average']):>7s}   (mean of the category rates)")
    return "\n".join(lines)


def evaluate_lorel(cfg: LorelEvalConfig) -> dict:
    """Runs ``cfg.suite`` under ``cfg.policy`` (against ``cfg.server``, or a reference); prints the
    tables, writes ``out/results.json``, ``out/success.png`` (per task), for ``lorel``
    ``out/rephrase.png``, and for a served model with skills ``out/skills.png``; returns the
    results (:func:`.runner.evaluate`; ``instructions`` per task and instruction, duplicates
    pooled; for ``lorel`` ``rephrase`` with ``categories`` and ``average``)."""
    task_motions(cfg.suite)  # a clear error for an unknown suite
    suite = LorelComposeSuite(cfg) if cfg.suite == "lorel-compose" else LorelSuite(cfg)
    return evaluate(suite)


def expert_montage(path: Path, size: int = 128, seed: int = 0, suite: str = "lorel") -> Path:
    """A PNG of the first and last frame of each task's first evaluation episode under its expert
    (``size``² renders of the ``lorel`` camera, the observation's fast settings), with the outcome."""
    from .plots import frame_montage  # noqa: PLC0415

    env = LorelEnv("state", size)
    starts, ends, titles = [], [], []
    try:
        for task, motions in task_motions(suite).items():
            frames: list[np.ndarray] = []
            out = run_episode(env, episode_start(seed, task_index(suite, task), 0, motions), motions,
                              STEPS[suite], state_act(Expert(motions).act), frames, size)
            starts.append(frames[0])
            ends.append(frames[1])
            verdict = f"done in {out.steps} steps" if out.success else "failed"
            titles.append(f"{task}\n({verdict})")
    finally:
        env.close()
    return frame_montage([("start", starts), ("end", ends)], path, titles)
