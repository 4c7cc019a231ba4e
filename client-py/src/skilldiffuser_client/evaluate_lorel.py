"""``skilldiffuser-eval lorel`` and ``lorel-compose``: success rates on the LOReL-style tabletop.

``lorel`` (the paper's Tables 1–2): each of the 77 evaluation instructions
(:mod:`.envs.lorel_instructions`) ``repeats`` times (5), 20 steps. Results per task (all of its
instructions), per rephrase category (seen, unseen verb, unseen noun, unseen verb+noun, human;
the average is the mean of the five) and per instruction.

``lorel-compose``: the 12 compositions × ``repeats``, 40 steps, with the corrected predicates.

Protocol. Repeat r of task k under evaluation seed s starts from LOReL's reset and the task's
evaluation initialisation (:mod:`.envs.lorel_tasks`) drawn from ``default_rng([1000, s, k, r])``
(k indexes the 6 tasks, or 100 + the composition's index), and the server-side noise seed is
``s·100000 + k·1000 + r``: every phrasing of a task sees the same starts and the same noise, and a
run is deterministic per (seed, instruction, repeat). An episode ends at the first step where all
of the task's motions hold (LOReL's ``done = success``) or after ``max_steps``. The observation is
what the served model expects: the 12-d state or a square RGB image of its size.

``policy`` (:data:`.eval_common.POLICIES`): ``server`` (the model at ``server``), or a reference
run through the same protocol, code path and outputs without a server: ``expert`` (the scripted
experts, :mod:`.envs.lorel_expert`: the environment's sanity check and an upper baseline; the
older ``expert=True`` is an alias) or ``random`` (uniform actions in [-1, 1]⁴ from
``default_rng([2000, s, episode_seed])``: the lower baseline). The references step the state
environment and record no skills.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .envs.lorel import ACTION_DIM, STATE_DIM, LorelEnv
from .envs.lorel_expert import Expert
from .envs.lorel_instructions import CATEGORIES, COMPOSITIONS, eval_instructions
from .envs.lorel_tasks import TASKS, Motion, eval_init, holds_all
from .eval_common import (
    POLICIES,
    Act,
    episode_policy,
    format_table,
    pct,
    policy_json,
    policy_setup,
    print_skills,
    run_jobs,
    skills_json,
    state_act,
    summarise,
    summary,
    write_outputs,
)

EVAL_STREAM = 1000  # first word of every evaluation start's seed (play data uses [seed, episode])
COMPOSE_OFFSET = 100
STEPS = {"lorel": 20, "lorel-compose": 40}


@dataclass(frozen=True)
class LorelEvalConfig:
    """What to evaluate (see the module docstring for the protocol)."""

    server: str | None = "127.0.0.1:50051"
    suite: str = "lorel"  # or "lorel-compose"
    repeats: int = 5
    seeds: tuple[int, ...] = (0,)
    tasks: tuple[str, ...] | None = None  # a subset of the 6 tasks (or of the 12 compositions)
    categories: tuple[str, ...] | None = None  # a subset of the rephrase categories (lorel)
    workers: int = 2
    max_steps: int | None = None  # default: 20 (lorel) or 40 (lorel-compose)
    stream: bool = False
    ddim_steps: int | None = None
    expert: bool = False  # alias of policy="expert"
    out: Path = Path("runs/eval-lorel")
    policy: str = "server"  # or "random", "expert"

    def __post_init__(self):
        if self.expert and self.policy not in ("server", "expert"):
            raise ValueError(f"expert=True contradicts policy={self.policy!r}")
        policy = "expert" if self.expert else self.policy
        if policy not in POLICIES:
            raise ValueError(f"unknown policy {policy!r}; choose from {list(POLICIES)}")
        object.__setattr__(self, "policy", policy)
        object.__setattr__(self, "expert", policy == "expert")


@dataclass(frozen=True)
class _Job:
    seed: int
    task: str
    task_index: int
    entry: int  # index in the instruction list (duplicates are separate entries)
    instruction: str
    category: str
    repeat: int
    observation: str
    size: int

    @property
    def episode_seed(self) -> int:
        return self.seed * 100000 + self.task_index * 1000 + self.repeat


def task_motions(suite: str) -> dict[str, tuple[Motion, ...]]:
    """Task name → the motions that must hold, for ``suite``."""
    if suite == "lorel":
        return {t: (m,) for t, m in TASKS.items()}
    if suite == "lorel-compose":
        return dict(COMPOSITIONS)
    raise ValueError(f"unknown LOReL suite {suite!r}; 'lorel' or 'lorel-compose'")


def episode_start(seed: int, task_index: int, repeat: int, motions: tuple[Motion, ...]):
    """(generator, joints, hand) of one evaluation start; the generator then resets the env."""
    rng = np.random.default_rng([EVAL_STREAM, seed, task_index, repeat])
    joints, hand = eval_init(motions, rng)
    return rng, joints, hand


def run_episode(env: LorelEnv, start: tuple, motions: tuple[Motion, ...], max_steps: int, act: Act,
                frames: list | None = None, frame_size: int | None = None) -> dict:
    """One episode from ``start`` (:func:`episode_start`): ``act(observation, state)`` → (action,
    skill chosen at this step or None) until all ``motions`` hold or ``max_steps``.

    Returns ``{success, steps, skills, replan_steps}``; with ``frames``, appends the first and the
    last frame (``frame_size``² renders) to it.
    """
    rng, joints, hand = start
    obs, s0 = env.reset_for_eval(rng, joints, hand)
    if frames is not None:
        frames.append(env.render(frame_size))
    state, steps, success = s0, 0, False
    skills: list[int] = []
    replan_steps: list[int] = []
    while steps < max_steps:
        action, skill = act(obs, state)
        if skill is not None:
            skills.append(int(skill))
            replan_steps.append(steps)
        r = env.step(action)
        obs, state = r.observation, r.state
        steps += 1
        if holds_all(motions, s0, state):
            success = True
            break
    if frames is not None:
        frames.append(env.render(frame_size))
    return dict(success=success, steps=steps, skills=skills, replan_steps=replan_steps)


# Per-process environments by (observation kind, size).
_ENVS: dict[tuple[str, int], LorelEnv] = {}


def _env(kind: str, size: int) -> LorelEnv:
    env = _ENVS.get((kind, size))
    if env is None:
        env = _ENVS[(kind, size)] = LorelEnv(kind, size)
    return env


def _close_envs() -> None:
    # An environment is cheap to rebuild (~0.2 s); closing frees its EGL context before exit
    # (a renderer left to the interpreter's shutdown prints an EGLError).
    while _ENVS:
        _ENVS.popitem()[1].close()


def _run_job(arg: tuple[LorelEvalConfig, _Job]) -> dict:
    cfg, job = arg
    motions = task_motions(cfg.suite)[job.task]
    start = episode_start(job.seed, job.task_index, job.repeat, motions)
    env = _env(job.observation, job.size)
    with episode_policy(cfg.policy, server=cfg.server, instruction=job.instruction, seed=job.seed,
                        episode_seed=job.episode_seed, low=env.action_low, high=env.action_high,
                        expert=lambda: Expert(motions).act, stream=cfg.stream,
                        ddim_steps=cfg.ddim_steps) as act:
        out = run_episode(env, start, motions, cfg.max_steps or STEPS[cfg.suite], act)
    return dict(task=job.task, instruction=job.instruction, category=job.category, entry=job.entry,
                seed=job.seed, repeat=job.repeat, episode=job.repeat, episode_seed=job.episode_seed, **out)


def _entries(cfg: LorelEvalConfig) -> list[tuple[str, int, str, str]]:
    """(task, task index, instruction, category) of every instruction entry to evaluate."""
    motions = task_motions(cfg.suite)
    tasks = list(cfg.tasks) if cfg.tasks else list(motions)
    unknown = [t for t in tasks if t not in motions]
    if unknown:
        raise ValueError(f"unknown {cfg.suite} tasks {unknown}; choose from {list(motions)}")
    if cfg.suite == "lorel-compose":
        names = list(motions)
        return [(t, COMPOSE_OFFSET + names.index(t), t, "composition") for t in tasks]
    cats = list(cfg.categories) if cfg.categories else list(CATEGORIES)
    if set(cats) - set(CATEGORIES):
        raise ValueError(f"unknown rephrase categories {sorted(set(cats) - set(CATEGORIES))}; "
                         f"choose from {list(CATEGORIES)}")
    names = list(TASKS)
    return [(e.task, names.index(e.task), e.instruction, e.category) for e in eval_instructions()
            if e.task in tasks and e.category in cats]


def _rephrase(records: list[dict]) -> dict:
    """Per rephrase category: the summary of its episodes; ``average``: the mean of the rates."""
    per = {c: summary([r for r in records if r["category"] == c]) for c in CATEGORIES}
    per = {c: s for c, s in per.items() if s["n"]}
    return dict(categories=per, average=float(np.mean([s["rate"] for s in per.values()])) if per else 0.0)


def format_rephrase(rephrase: dict) -> str:
    """The rephrase table (the paper's Table 2) as text."""
    lines = [f"{'rephrase':26s} {'succ/n':^9s} {'rate':>7s}   {'95% CI':^16s} {'mean steps':>10s}"]
    for c, s in rephrase["categories"].items():
        lo, hi = s["ci"]
        lines.append(f"{c:26s} {s['successes']:>4d}/{s['n']:<4d} {pct(s['rate']):>7s}   "
                     f"[{pct(lo)}, {pct(hi)}] {s['mean_steps']:10.1f}")
    lines.append(f"{'average':26s} {'':9s} {pct(rephrase['average']):>7s}   (mean of the category rates)")
    return "\n".join(lines)


def evaluate_lorel(cfg: LorelEvalConfig) -> dict:
    """Runs the evaluation under ``cfg.policy`` (against ``cfg.server``, or a reference); prints
    the tables, writes ``out/results.json``, ``out/success.png`` (per task), for ``lorel``
    ``out/rephrase.png``, and for a served model with skills ``out/skills.png``; returns the results.

    The results hold ``config``, ``protocol``, ``policy``, for the server ``server``, ``tasks``,
    ``overall``, ``instructions`` (per task and instruction; duplicates pooled), for ``lorel``
    ``rephrase`` (``categories``, ``average``), for the server ``skills_by_word`` and ``skills``
    (codes used, task/instruction–code NMI, …; null without skills), and ``episodes``.
    """
    if cfg.repeats < 1 or not cfg.seeds or (cfg.max_steps is not None and cfg.max_steps < 1):
        raise ValueError("need repeats >= 1, at least one seed and max_steps >= 1")
    entries = _entries(cfg)
    steps = cfg.max_steps or STEPS[cfg.suite]
    info, kind, size, name = policy_setup(cfg.policy, cfg.server, "LOReL", (STATE_DIM,), ACTION_DIM)
    if info is not None:
        trained = set(info.training_instructions)
        missing = sorted({ins for _, _, ins, cat in entries if cat == "seen" and ins not in trained})
        if missing:
            print(f"note: seen instructions the model was not trained on: {missing}", file=sys.stderr)

    jobs = [_Job(s, task, k, n, ins, cat, r, kind, size)
            for s in cfg.seeds for n, (task, k, ins, cat) in enumerate(entries) for r in range(cfg.repeats)]
    try:
        records = run_jobs(_run_job, [(cfg, j) for j in jobs], cfg.workers, f"eval {cfg.suite} ({name})")
    finally:
        _close_envs()
    tasks = list(dict.fromkeys(t for t, _, _, _ in entries))

    config = dataclasses.asdict(cfg)
    config["out"] = str(cfg.out)
    results = dict(
        config=config,
        protocol=dict(
            suite=cfg.suite, instructions=len(entries), repeats=cfg.repeats, max_steps=steps,
            start_seed="default_rng([1000, seed, task_index, repeat]) (task_index 100 + i: composition i)",
            episode_seed="seed*100000 + task_index*1000 + repeat",
            success="all of the task's motions hold at the same step (the episode then ends)",
            observation=dict(kind=kind, shape=[STATE_DIM] if kind == "state" else [size, size, 3],
                             camera="lorel" if kind == "image" else None),
        ),
        **policy_json(cfg.policy, info, cfg.server),
        **summarise(records, tasks, cfg.seeds, per_instruction=True),
    )
    if cfg.suite == "lorel":
        results["rephrase"] = _rephrase(records)
    results.update(skills_json(records, info))
    results["episodes"] = records

    print(format_table(results))
    what = "tasks" if cfg.suite == "lorel" else "compositions"
    charts = {"success.png": (results, f"LOReL {what} — {name}")}
    if "rephrase" in results:
        print(format_rephrase(results["rephrase"]))
        per = results["rephrase"]
        charts["rephrase.png"] = (dict(tasks=per["categories"], overall=dict(rate=per["average"])),
                                  f"LOReL rephrasings — {name}")
    print_skills(results)
    write_outputs(results, cfg.out, records, info.num_skills if info else None, charts)
    return results


def expert_montage(path: Path, size: int = 128, seed: int = 0, suite: str = "lorel") -> Path:
    """A PNG of the first and last frame of each task's first evaluation episode under its expert
    (``size``² renders of the ``lorel`` camera, the observation's fast settings), with the outcome."""
    from .plots import frame_montage  # noqa: PLC0415

    env = LorelEnv("state", size)
    starts, ends, titles = [], [], []
    try:
        for k, (task, motions) in enumerate(task_motions(suite).items()):
            index = k if suite == "lorel" else COMPOSE_OFFSET + k
            frames: list[np.ndarray] = []
            out = run_episode(env, episode_start(seed, index, 0, motions), motions, STEPS[suite],
                              state_act(Expert(motions).act), frames, size)
            starts.append(frames[0])
            ends.append(frames[1])
            verdict = f"done in {out['steps']} steps" if out["success"] else "failed"
            titles.append(f"{task}\n({verdict})")
    finally:
        env.close()
    return frame_montage([("start", starts), ("end", ends)], path, titles)
