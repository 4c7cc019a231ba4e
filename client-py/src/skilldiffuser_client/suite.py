"""What every evaluation suite is made of (``skilldiffuser-eval mt10 | lorel | lorel-compose``, and
any future one): its options (:class:`EvalOptions`), its episodes (:class:`EpisodeSpec`), one
episode's environment side (:class:`Rollout`), the outcome and the typed record of an episode
(:class:`Outcome`, :class:`EpisodeRecord`), the shared ``act → step`` loop (:func:`play`), the
instructions file (:func:`load_instructions`), and the :class:`Suite` interface the runner
(:mod:`.runner`) and the command line (:mod:`.cli`) drive.

A suite says *what* to run (its episodes, its protocol, its extra tables and charts); the runner
owns *how* (the policy, workers or Ray, progress, results.json and figures), once for all suites.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Generic, Protocol, TypeVar

import numpy as np

from .eval_common import POLICIES, Act

# Category of the phrasings an instructions file lists without naming a category.
CUSTOM_CATEGORY = "custom"

# An instructions file's content: task → phrasings, or task → category → phrasings.
Instructions = Mapping[str, "Sequence[str] | Mapping[str, Sequence[str]]"]


@dataclass(frozen=True)
class EvalOptions:
    """What every suite's evaluation takes; each suite's config adds its own fields (and its own
    ``seeds`` default). ``out`` defaults to ``runs/eval-<suite>``."""

    suite: str
    server: str | None = "127.0.0.1:50051"  # used by policy "server" only
    seeds: tuple[int, ...] = (0,)
    workers: int = 2  # environments stepping in parallel (and a local Ray cluster's CPUs)
    stream: bool = False  # episodes over PlanStream
    ddim_steps: int | None = None  # override the server's sampler with DDIM-k
    out: Path | None = None
    policy: str = "server"  # or "random", "expert" (eval_common.POLICIES)
    instructions: Instructions | None = None  # phrasings instead of the suite's (load_instructions)
    ray: str | None = None  # Ray: None (worker processes), "local" (a new local cluster) or an address

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"unknown policy {self.policy!r}; choose from {list(POLICIES)}")
        if self.policy != "server":  # the references contact no server (and results.json says so)
            object.__setattr__(self, "server", None)
        if self.out is None:
            object.__setattr__(self, "out", Path(f"runs/eval-{self.suite}"))
        if not self.seeds:
            raise ValueError("need at least one seed")

    @property
    def out_dir(self) -> Path:
        """``out`` (never None after construction)."""
        assert self.out is not None, "EvalOptions.__post_init__ sets out; this is a bug"
        return self.out

    def to_json(self) -> dict:
        """results.json's ``config`` block."""
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        return d


class EpisodeSpec(Protocol):
    """What the runner needs of a suite's episode description (a frozen dataclass whose fields,
    in order, are the episode's keys in results.json)."""

    @property
    def task(self) -> str: ...
    @property
    def instruction(self) -> str: ...
    @property
    def seed(self) -> int: ...
    @property
    def episode(self) -> int: ...  # the start's index within (task, seed); instructions share it
    @property
    def episode_seed(self) -> int: ...  # the server-side noise seed (and the random policy's)


S = TypeVar("S", bound=EpisodeSpec)


@dataclass(frozen=True)
class Outcome:
    """How an episode went: ``skills[j]`` is the skill chosen at the j-th replanning step, taken at
    step ``replan_steps[j]`` (both empty for policies that choose no skills)."""

    success: bool
    steps: int
    skills: list[int]
    replan_steps: list[int]


@dataclass(frozen=True)
class EpisodeRecord(Generic[S]):
    """One evaluated episode: its spec and its outcome; :meth:`to_json` is its results.json entry
    (the spec's fields, then the outcome's)."""

    spec: S
    outcome: Outcome

    @property
    def task(self) -> str:
        return self.spec.task

    @property
    def instruction(self) -> str:
        return self.spec.instruction

    @property
    def seed(self) -> int:
        return self.spec.seed

    @property
    def success(self) -> bool:
        return self.outcome.success

    @property
    def steps(self) -> int:
        return self.outcome.steps

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self.spec), **dataclasses.asdict(self.outcome)}  # type: ignore[call-overload]


@dataclass(frozen=True)
class Rollout:
    """One episode's environment side, built by :meth:`Suite.rollout` in the process that runs it.

    ``reset()`` → (observation, state); ``step(action)`` → (observation, state, success, stop):
    the episode ends at success or stop. ``expert()`` builds the scripted expert (state → action)."""

    reset: Callable[[], tuple[np.ndarray, np.ndarray]]
    step: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, bool, bool]]
    low: np.ndarray
    high: np.ndarray
    expert: Callable[[], Callable[[np.ndarray], np.ndarray]]
    max_steps: int


def play(obs: np.ndarray, state: np.ndarray, act: Act,
         step: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, bool, bool]], max_steps: int) -> Outcome:
    """The episode loop of every suite, from a reset's (observation, state): ``act(observation,
    state)`` → (action, skill chosen at this step or None), then ``step``, until success, stop or
    ``max_steps`` steps."""
    skills: list[int] = []
    replan_steps: list[int] = []
    success, steps = False, 0
    while steps < max_steps:
        action, skill = act(obs, state)
        if skill is not None:
            skills.append(int(skill))
            replan_steps.append(steps)
        obs, state, success, stop = step(action)
        steps += 1
        if success or stop:
            break
    return Outcome(success=bool(success), steps=steps, skills=skills, replan_steps=replan_steps)


def load_instructions(path: Path) -> dict:
    """The JSON of an instructions file (``--instructions FILE``): an object mapping a task to the
    phrasings to evaluate it with, either a list (category ``custom``) or an object mapping a
    rephrase category to a list. Checked against the suite by :func:`instruction_entries`."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"cannot read the instructions file {path}: {e}") from e
    if not isinstance(data, dict):
        raise ValueError(f"{path}: an instructions file is a JSON object mapping a task to its phrasings "
                         '(e.g. {"open drawer": ["pull the drawer open"]}), not a '
                         f"{type(data).__name__}")
    return data


def instruction_entries(given: Instructions, tasks: Sequence[str],
                        suite: str) -> dict[str, list[tuple[str, str]]]:
    """task → [(instruction, category), ...] of the tasks an instructions file lists (each
    phrasing once per task, in the file's order), or a clear error naming what is wrong."""
    unknown = [t for t in given if t not in tasks]
    if unknown:
        raise ValueError(f"instructions for unknown {suite} tasks {unknown}; choose from {list(tasks)}")
    out: dict[str, list[tuple[str, str]]] = {}
    for task, value in given.items():
        groups = value if isinstance(value, Mapping) else {CUSTOM_CATEGORY: value}
        entries: list[tuple[str, str]] = []
        for category, phrasings in groups.items():
            if isinstance(phrasings, str) or not isinstance(phrasings, Sequence) or not phrasings \
                    or not all(isinstance(s, str) and s.strip() for s in phrasings):
                where = f"instructions[{task!r}]" + (f"[{category!r}]" if isinstance(value, Mapping) else "")
                raise ValueError(f"{where} must be a non-empty list of non-empty strings")
            entries += [(s, category) for s in phrasings]
        out[task] = list(dict.fromkeys(entries))
    return out


class Suite(ABC):
    """One evaluation suite over its config ``cfg`` (an :class:`EvalOptions`). Instances travel to
    worker processes and Ray tasks with every episode, so they hold only the config and the
    observation the run settled on; environments are cached per process by the suite's module."""

    name: ClassVar[str]  # the command-line subcommand
    label: ClassVar[str]  # for messages: "MT10", "LOReL"
    state_shape: ClassVar[tuple[int, ...]]
    action_dim: ClassVar[int]

    def __init__(self, cfg: EvalOptions, kind: str = "state", size: int = 64):
        self.cfg, self.kind, self.size = cfg, kind, size

    def observed(self, kind: str, size: int) -> Suite:
        """This suite with the observation the policy takes (``kind``, image ``size``)."""
        return type(self)(self.cfg, kind, size)

    @abstractmethod
    def episodes(self) -> list[Any]:
        """Every episode to run (:class:`EpisodeSpec` dataclasses), in results order; checks the config."""

    @abstractmethod
    def tasks(self) -> list[str]:
        """The tasks of the table, in order."""

    @abstractmethod
    def rollout(self, spec: Any) -> Rollout:
        """The environment side of one episode, in the process that runs it."""

    @abstractmethod
    def protocol(self) -> dict:
        """results.json's ``protocol`` block."""

    @abstractmethod
    def close(self) -> None:
        """Closes this process's environments (their EGL contexts)."""

    per_instruction = True  # results.json has per-instruction rows

    def extra_results(self, records: Sequence[EpisodeRecord]) -> dict:
        """Suite-specific results.json sections after ``tasks``, ``overall`` and ``instructions``."""
        return {}

    def report(self, results: Mapping, name: str) -> dict[str, tuple[Mapping, str]]:
        """Prints the suite's tables after the task table; returns its charts: file name →
        (results-like mapping with ``tasks`` and ``overall``, title); ``name`` names the policy."""
        return {"success.png": (results, f"{self.label} success rates — {name}")}

    def note_untrained(self, trained: set[str], episodes: Sequence[Any]) -> None:  # noqa: B027 — optional
        """Notes (on stderr) the suite's own instructions the served model was not trained on."""

    # The command line: a suite's own flags, and its config from parsed arguments.
    config_type: ClassVar[type[EvalOptions]]
    help: ClassVar[str]

    @classmethod  # noqa: B027 — optional
    def add_arguments(cls, p: argparse.ArgumentParser) -> None:
        """Adds the suite's own flags (dest = the config field; default None = the config's)."""

    @classmethod
    def config_from_args(cls, fields: dict[str, Any]) -> EvalOptions:
        """The config from parsed flags (unset ones dropped, so the config's defaults apply)."""
        return cls.config_type(suite=cls.name, **fields)

    @classmethod  # noqa: B027 — optional
    def after(cls, cfg: EvalOptions, args: argparse.Namespace) -> None:
        """What the command line does after the evaluation (LOReL: ``--montage``)."""
