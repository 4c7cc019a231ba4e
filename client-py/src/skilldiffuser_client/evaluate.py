"""``skilldiffuser-eval mt10``: success rates of a served policy (or a reference) on Meta-World MT10.

Protocol. For each evaluation seed ``s`` the benchmark is ``MT10(seed=1000 + s)``: its goal
variations are sampled independently of the collection benchmarks (``MT10(0)``, ``MT10(1)``, …
used by ``skilldiffuser-collect``), so evaluation goals are disjoint from the training goals.
Episode ``i`` of a task uses goal variation ``i mod 50`` and the server-side noise seed
``s·100000 + task_index·1000 + i`` (``task_index`` in :data:`MT10_TASKS`), so a run is
reproducible and every instruction of a task sees the same goals and noise. The instruction is
the paper's annotation (:data:`MT10_INSTRUCTIONS`) or, with ``instructions``, each of the given
ones in turn. An episode runs ``plan → step`` until Meta-World reports success (it then ends) or
``max_steps`` steps.

``policy`` (:data:`.eval_common.POLICIES`): ``server`` (the model at ``server``), or a reference
run through the same protocol, code path and outputs without a server: ``random`` (uniform
actions in the action space from ``default_rng([2000, s, episode_seed])``) or ``expert``
(Meta-World's scripted policy of the task, :func:`.envs.metaworld.scripted_expert`). The
references step state environments and record no skills.

Environments step in ``workers`` spawned processes, each with its own benchmark and its own
connection, one episode on the server per environment; ``workers=1`` runs in this process (and
keeps its benchmark cached for later calls).
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from dataclasses import dataclass
from pathlib import Path

from .envs.metaworld import MT10_INSTRUCTIONS, MT10_TASKS, Mt10Env, make_mt10, scripted_expert
from .eval_common import (
    Act,
    episode_policy,
    format_table,
    policy_json,
    policy_setup,
    print_skills,
    run_jobs,
    skills_json,
    summarise,
    write_outputs,
)

__all__ = ["EvalConfig", "cached_benchmark", "evaluate_mt10", "format_table", "run_episode", "summarise"]

BENCHMARK_SEED_OFFSET = 1000
NUM_VARIATIONS = 50
MT10_STATE_SHAPE = (39,)
MT10_ACTION_DIM = 4


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate (see the module docstring for the protocol)."""

    server: str | None = "127.0.0.1:50051"  # used by policy "server" only
    episodes: int = 10
    seeds: tuple[int, ...] = (0, 1, 2)
    tasks: tuple[str, ...] | None = None
    workers: int = 2
    max_steps: int = 500
    instructions: dict[str, list[str]] | None = None
    stream: bool = False
    ddim_steps: int | None = None
    out: Path = Path("runs/eval-mt10")
    camera: str = "corner"
    policy: str = "server"  # or "random", "expert"


@dataclass(frozen=True)
class _Job:
    seed: int
    task: str
    episode: int
    instruction: str
    observation: str
    size: int

    @property
    def benchmark_seed(self) -> int:
        return BENCHMARK_SEED_OFFSET + self.seed

    @property
    def variation(self) -> int:
        return self.episode % NUM_VARIATIONS

    @property
    def episode_seed(self) -> int:
        return self.seed * 100000 + MT10_TASKS.index(self.task) * 1000 + self.episode


@functools.lru_cache(maxsize=1)
def cached_benchmark(seed: int):
    """``make_mt10(seed)``, kept for the process's next call (building one takes ~9 s)."""
    return make_mt10(seed)


# Per-process environments of the episode runner by (benchmark seed, task, observation kind,
# size, camera).
_ENVS: dict[tuple, Mt10Env] = {}


def _env(job: _Job, camera: str) -> Mt10Env:
    key = (job.benchmark_seed, job.task, job.observation, job.size, camera)
    env = _ENVS.get(key)
    if env is None:
        for k in [k for k in _ENVS if k[0] != job.benchmark_seed]:
            _ENVS.pop(k).close()
        env = Mt10Env(job.task, cached_benchmark(job.benchmark_seed), job.observation, camera, job.size)
        _ENVS[key] = env
    return env


def run_episode(env: Mt10Env, variation: int, act: Act, max_steps: int = 500) -> dict:
    """One episode on goal variation ``variation``: ``act(observation, state)`` → (action, skill
    chosen at this step or None), then ``step``, until success or ``max_steps``.

    Returns ``{success, steps, skills, replan_steps}``: ``skills[j]`` is the skill chosen at the
    j-th replanning step, taken at step ``replan_steps[j]``.
    """
    obs, state = env.reset(variation)
    skills: list[int] = []
    replan_steps: list[int] = []
    success, steps = False, 0
    while steps < max_steps:
        action, skill = act(obs, state)
        if skill is not None:
            skills.append(int(skill))
            replan_steps.append(steps)
        s = env.step(action)
        steps += 1
        obs, state = s.observation, s.state
        if s.success:
            success = True
            break
        if s.truncated:
            break
    return dict(success=success, steps=steps, skills=skills, replan_steps=replan_steps)


def _run_job(arg: tuple[EvalConfig, _Job]) -> dict:
    cfg, job = arg
    env = _env(job, cfg.camera)
    low, high = env.action_low, env.action_high
    with episode_policy(cfg.policy, server=cfg.server, instruction=job.instruction, seed=job.seed,
                        episode_seed=job.episode_seed, low=low, high=high,
                        expert=lambda: scripted_expert(job.task, low, high),
                        stream=cfg.stream, ddim_steps=cfg.ddim_steps) as act:
        out = run_episode(env, job.variation, act, cfg.max_steps)
    return dict(task=job.task, instruction=job.instruction, seed=job.seed, episode=job.episode,
                benchmark_seed=job.benchmark_seed, variation=job.variation,
                episode_seed=job.episode_seed, **out)


def _tasks(cfg: EvalConfig) -> list[str]:
    tasks = list(cfg.tasks) if cfg.tasks else list(MT10_TASKS)
    unknown = [t for t in tasks if t not in MT10_TASKS]
    if unknown:
        raise ValueError(f"unknown MT10 tasks {unknown}; choose from {MT10_TASKS}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"tasks listed twice: {tasks}")
    return tasks


def _instructions(cfg: EvalConfig, tasks: list[str]) -> dict[str, list[str]]:
    given = cfg.instructions or {}
    unknown = [t for t in given if t not in MT10_TASKS]
    if unknown:
        raise ValueError(f"instructions for unknown MT10 tasks {unknown}")
    out = {}
    for t in tasks:
        lst = list(given.get(t) or [MT10_INSTRUCTIONS[t]])
        if isinstance(given.get(t), str) or not all(isinstance(s, str) and s.strip() for s in lst):
            raise ValueError(f"instructions[{t!r}] must be a list of non-empty strings")
        out[t] = list(dict.fromkeys(lst))
    return out


def _config_json(cfg: EvalConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["out"] = str(cfg.out)
    return d


def evaluate_mt10(cfg: EvalConfig) -> dict:
    """Runs the evaluation under ``cfg.policy`` (the server at ``cfg.server``, or a reference);
    prints the table, writes ``out/results.json``, ``out/success.png`` and, for a served model
    with skills, ``out/skills.png``; returns the results.

    The results hold ``config``, ``protocol``, ``policy``, for the server ``server`` (model_id,
    checkpoint_sha256, …), ``tasks`` (per task: n, successes, rate, ci, mean_steps, per_seed
    rates), ``overall``, ``instructions`` (per task and instruction, when ``cfg.instructions`` is
    given), for the server ``skills_by_word`` (the heatmap's matrix) and ``skills`` (codes used,
    share per code, task/instruction–code NMI, per task; null for a model without skills; the
    summary line is printed after the table), and ``episodes`` (every
    episode's record: task, instruction, seed, variation, success, steps, the skills chosen at
    replanning steps — none for the references).
    """
    if cfg.episodes < 1 or not cfg.seeds or cfg.max_steps < 1:
        raise ValueError("need episodes >= 1, at least one seed and max_steps >= 1")
    tasks = _tasks(cfg)
    instructions = _instructions(cfg, tasks)

    info, kind, size, name = policy_setup(cfg.policy, cfg.server, "MT10", MT10_STATE_SHAPE, MT10_ACTION_DIM)
    if info is not None:
        _note_untrained(cfg, tasks, set(info.training_instructions))

    jobs = [_Job(s, t, i, ins, kind, size)
            for s in cfg.seeds for t in tasks for i in range(cfg.episodes) for ins in instructions[t]]
    records = run_jobs(_run_job, [(cfg, j) for j in jobs], cfg.workers, f"eval mt10 ({name})")

    results = dict(
        config=_config_json(cfg),
        protocol=dict(
            benchmark="metaworld.MT10", benchmark_seeds=[BENCHMARK_SEED_OFFSET + s for s in cfg.seeds],
            variation="episode i uses goal variation i mod 50",
            episode_seed="seed*100000 + task_index*1000 + i",
            observation=dict(kind=kind, shape=list(MT10_STATE_SHAPE) if kind == "state" else [size, size, 3],
                             camera=cfg.camera if kind == "image" else None),
        ),
        **policy_json(cfg.policy, info, cfg.server),
        **summarise(records, tasks, cfg.seeds, per_instruction=cfg.instructions is not None),
        **skills_json(records, info),
        episodes=records,
    )

    print(format_table(results))
    print_skills(results)
    write_outputs(results, cfg.out, records, info.num_skills if info else None,
                  {"success.png": (results, f"MT10 success rates — {name}")})
    return results


def _note_untrained(cfg: EvalConfig, tasks: list[str], trained: set[str]) -> None:
    """Notes the default instructions the served model was not trained on."""
    for t in tasks:
        if (not cfg.instructions or t not in cfg.instructions) and MT10_INSTRUCTIONS[t] not in trained:
            print(f"note: {t}: {MT10_INSTRUCTIONS[t]!r} is not one of the model's training instructions",
                  file=sys.stderr)
