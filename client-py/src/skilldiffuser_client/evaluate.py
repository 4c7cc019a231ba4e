"""``skilldiffuser-eval mt10``: success rates of a served policy on Meta-World MT10.

Protocol. For each evaluation seed ``s`` the benchmark is ``MT10(seed=1000 + s)``: its goal
variations are sampled independently of the collection benchmarks (``MT10(0)``, ``MT10(1)``, …
used by ``skilldiffuser-collect``), so evaluation goals are disjoint from the training goals.
Episode ``i`` of a task uses goal variation ``i mod 50`` and the server-side noise seed
``s·100000 + task_index·1000 + i`` (``task_index`` in :data:`MT10_TASKS`), so a run is
reproducible and every instruction of a task sees the same goals and noise. The instruction is
the paper's annotation (:data:`MT10_INSTRUCTIONS`) or, with ``instructions``, each of the given
ones in turn. An episode runs ``plan → step`` until Meta-World reports success (it then ends) or
``max_steps`` steps.

Environments step in ``workers`` spawned processes, each with its own benchmark and its own
connection, one episode on the server per environment; ``workers=1`` runs in this process (and
keeps its benchmark cached for later calls).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import multiprocessing as mp
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from .client import PolicyClient, PolicyInfo
from .envs.metaworld import MT10_INSTRUCTIONS, MT10_TASKS, Mt10Env, make_mt10
from .stats import wilson_interval

BENCHMARK_SEED_OFFSET = 1000
NUM_VARIATIONS = 50
MT10_STATE_SHAPE = (39,)
MT10_ACTION_DIM = 4


@dataclass(frozen=True)
class EvalConfig:
    """What to evaluate (see the module docstring for the protocol)."""

    server: str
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


# Per-process state of the episode runner: connections by address, environments by
# (benchmark seed, task, observation kind, size, camera).
_CLIENTS: dict[str, PolicyClient] = {}
_ENVS: dict[tuple, Mt10Env] = {}


def _client(address: str) -> PolicyClient:
    c = _CLIENTS.get(address)
    if c is None:
        c = PolicyClient(address)
        c.wait_ready()
        _CLIENTS[address] = c
    return c


def _env(job: _Job, camera: str) -> Mt10Env:
    key = (job.benchmark_seed, job.task, job.observation, job.size, camera)
    env = _ENVS.get(key)
    if env is None:
        for k in [k for k in _ENVS if k[0] != job.benchmark_seed]:
            _ENVS.pop(k).close()
        env = Mt10Env(job.task, cached_benchmark(job.benchmark_seed), job.observation, camera, job.size)
        _ENVS[key] = env
    return env


def run_episode(client: PolicyClient, env: Mt10Env, instruction: str, variation: int, seed: int,
                max_steps: int = 500, stream: bool = False, ddim_steps: int | None = None) -> dict:
    """One episode: ``plan → step`` until success or ``max_steps``.

    Returns ``{success, steps, skills, replan_steps}``: ``skills[j]`` is the skill chosen at the
    j-th replanning step, taken at step ``replan_steps[j]``.
    """
    obs, _ = env.reset(variation)
    skills: list[int] = []
    replan_steps: list[int] = []
    success, steps = False, 0
    with client.episode(instruction, seed=seed, stream=stream) as ep:
        while steps < max_steps:
            r = ep.plan(obs, ddim_steps=ddim_steps)
            if r.replanned:
                skills.append(int(r.skill))
                replan_steps.append(steps)
            s = env.step(r.action)
            steps += 1
            obs = s.observation
            if s.success:
                success = True
                break
            if s.truncated:
                break
    return dict(success=success, steps=steps, skills=skills, replan_steps=replan_steps)


def _run_job(arg: tuple[EvalConfig, _Job]) -> dict:
    cfg, job = arg
    out = run_episode(_client(cfg.server), _env(job, cfg.camera), job.instruction, job.variation,
                      job.episode_seed, cfg.max_steps, cfg.stream, cfg.ddim_steps)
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


def _observation(info: PolicyInfo, address: str) -> tuple[str, int]:
    """(kind, image size) the MT10 environments must produce for this model, or a clear error."""
    shape = tuple(info.observation_shape)
    if info.action_dim != MT10_ACTION_DIM:
        raise RuntimeError(f"the model at {address} outputs {info.action_dim}-d actions; MT10 takes "
                           f"{MT10_ACTION_DIM}-d actions")
    if info.observation_kind == "state":
        if shape != MT10_STATE_SHAPE:
            raise RuntimeError(f"the model at {address} expects state observations of shape {list(shape)}; "
                               f"MT10 states have shape {list(MT10_STATE_SHAPE)}")
        return "state", 64
    if info.observation_kind == "image":
        if len(shape) != 3 or shape[2] != 3 or shape[0] != shape[1]:
            raise RuntimeError(f"the model at {address} expects images of shape {list(shape)}; the MT10 "
                               "environments render square RGB images [S, S, 3]")
        return "image", int(shape[0])
    raise RuntimeError(f"the model at {address} expects {info.observation_kind!r} observations; "
                       "MT10 provides 'state' or 'image'")


def _summary(records: list[dict]) -> dict:
    n = len(records)
    k = sum(1 for r in records if r["success"])
    lo, hi = wilson_interval(k, n)
    return dict(n=n, successes=k, rate=k / n if n else 0.0, ci=[lo, hi],
                mean_steps=float(np.mean([r["steps"] for r in records])) if n else 0.0)


def _with_seeds(records: list[dict], seeds: Iterable[int]) -> dict:
    s = _summary(records)
    s["per_seed"] = {str(seed): _summary([r for r in records if r["seed"] == seed])["rate"] for seed in seeds}
    return s


def summarise(records: list[dict], tasks: list[str], seeds: Iterable[int], per_instruction: bool) -> dict:
    """Per-task, overall and (optionally) per-instruction results from episode records.

    ``overall.rate`` is the mean of the per-task rates (each task weighs the same); its ``ci`` is
    the Wilson interval of all episodes pooled (``pooled_rate``).
    """
    seeds = list(seeds)
    by_task = {t: _with_seeds([r for r in records if r["task"] == t], seeds) for t in tasks}
    pooled = _summary(records)
    overall = dict(
        n=pooled["n"], successes=pooled["successes"],
        rate=float(np.mean([s["rate"] for s in by_task.values()])) if by_task else 0.0,
        pooled_rate=pooled["rate"], ci=pooled["ci"], mean_steps=pooled["mean_steps"],
        per_seed={str(seed): float(np.mean([s["per_seed"][str(seed)] for s in by_task.values()]))
                  for seed in seeds} if by_task else {},
    )
    out = dict(tasks=by_task, overall=overall)
    if per_instruction:
        out["instructions"] = {
            t: {ins: _with_seeds([r for r in records if r["task"] == t and r["instruction"] == ins], seeds)
                for ins in dict.fromkeys(r["instruction"] for r in records if r["task"] == t)}
            for t in tasks
        }
    return out


def _pct(x: float) -> str:
    return f"{100 * x:5.1f}%"


def format_table(results: Mapping) -> str:
    """The per-task table (and per-seed averages, per-instruction rows) as text."""
    lines = [f"{'task':26s} {'succ/n':^9s} {'rate':>7s}   {'95% CI':^16s} {'mean steps':>10s}"]
    for t, s in results["tasks"].items():
        lo, hi = s["ci"]
        lines.append(f"{t:26s} {s['successes']:>4d}/{s['n']:<4d} {_pct(s['rate']):>7s}   "
                     f"[{_pct(lo)}, {_pct(hi)}] {s['mean_steps']:10.1f}")
    o = results["overall"]
    lo, hi = o["ci"]
    lines.append(f"{'average':26s} {o['successes']:>4d}/{o['n']:<4d} {_pct(o['rate']):>7s}   "
                 f"[{_pct(lo)}, {_pct(hi)}] {o['mean_steps']:10.1f}")
    lines.append("(average: mean of the per-task rates; interval and mean steps from all episodes pooled)")
    if len(o["per_seed"]) > 1:
        per_seed = ", ".join(f"seed {k}: {_pct(v).strip()}" for k, v in o["per_seed"].items())
        lines.append(f"per-seed averages: {per_seed}")
    for t, per in results.get("instructions", {}).items():
        for ins, s in per.items():
            lo, hi = s["ci"]
            lines.append(f"  {t:24s} {s['successes']:>4d}/{s['n']:<4d} {_pct(s['rate']):>7s}   "
                         f"[{_pct(lo)}, {_pct(hi)}] {s['mean_steps']:10.1f}  {ins!r}")
    return "\n".join(lines)


def _config_json(cfg: EvalConfig) -> dict:
    d = dataclasses.asdict(cfg)
    d["out"] = str(cfg.out)
    return d


def evaluate_mt10(cfg: EvalConfig) -> dict:
    """Runs the evaluation against the server at ``cfg.server``; prints the table, writes
    ``out/results.json``, ``out/success.png`` and ``out/skills.png``; returns the results.

    The results hold ``config``, ``protocol``, ``server`` (model_id, checkpoint_sha256, …),
    ``tasks`` (per task: n, successes, rate, ci, mean_steps, per_seed rates), ``overall``,
    ``instructions`` (per task and instruction, when ``cfg.instructions`` is given),
    ``skills_by_word`` (the heatmap's matrix) and ``episodes`` (every episode's record: task,
    instruction, seed, variation, success, steps, the skills chosen at replanning steps).
    """
    if cfg.episodes < 1 or not cfg.seeds or cfg.max_steps < 1:
        raise ValueError("need episodes >= 1, at least one seed and max_steps >= 1")
    tasks = _tasks(cfg)
    instructions = _instructions(cfg, tasks)

    client = PolicyClient(cfg.server)
    try:
        try:
            client.wait_ready(timeout=60)
        except TimeoutError as e:
            raise RuntimeError(f"no SkillDiffuser policy server is SERVING at {cfg.server} ({e}); "
                               "start one with `skilldiffuser serve --checkpoint DIR`") from e
        info = client.info()
    finally:
        client.close()
    kind, size = _observation(info, cfg.server)
    trained = set(info.training_instructions)
    for t in tasks:
        if not cfg.instructions or t not in cfg.instructions:
            if MT10_INSTRUCTIONS[t] not in trained:
                print(f"note: {t}: {MT10_INSTRUCTIONS[t]!r} is not one of the model's training instructions",
                      file=sys.stderr)

    jobs = [_Job(s, t, i, ins, kind, size)
            for s in cfg.seeds for t in tasks for i in range(cfg.episodes) for ins in instructions[t]]
    records: list[dict] = []
    bar = tqdm(total=len(jobs), desc=f"eval mt10 ({info.model_id})", unit="ep")

    def done(rec: dict) -> None:
        records.append(rec)
        bar.update(1)
        bar.set_postfix(success=f"{sum(r['success'] for r in records)}/{len(records)}")

    try:
        if cfg.workers <= 1:
            try:
                for j in jobs:
                    done(_run_job((cfg, j)))
            finally:
                while _CLIENTS:  # keep the benchmark cached, not the connection
                    _CLIENTS.popitem()[1].close()
        else:
            ctx = mp.get_context("spawn")
            with ctx.Pool(min(cfg.workers, len(jobs))) as pool:
                for rec in pool.imap_unordered(_run_job, [(cfg, j) for j in jobs]):
                    done(rec)
    finally:
        bar.close()
    order = {(j.seed, j.task, j.episode, j.instruction): n for n, j in enumerate(jobs)}
    records.sort(key=lambda r: order[(r["seed"], r["task"], r["episode"], r["instruction"])])

    from .plots import skill_word_matrix  # noqa: PLC0415 — plots imports matplotlib lazily

    results = dict(
        config=_config_json(cfg),
        protocol=dict(
            benchmark="metaworld.MT10", benchmark_seeds=[BENCHMARK_SEED_OFFSET + s for s in cfg.seeds],
            variation="episode i uses goal variation i mod 50",
            episode_seed="seed*100000 + task_index*1000 + i",
            observation=dict(kind=kind, shape=list(info.observation_shape),
                             camera=cfg.camera if kind == "image" else None),
        ),
        server=dict(address=cfg.server, model_id=info.model_id, checkpoint_sha256=info.checkpoint_sha256,
                    server_version=info.raw.server_version, observation_kind=info.observation_kind,
                    observation_shape=list(info.observation_shape), horizon=info.horizon,
                    replan_every=info.replan_every, num_skills=info.num_skills,
                    training_instructions=info.training_instructions),
        **summarise(records, tasks, cfg.seeds, per_instruction=cfg.instructions is not None),
        skills_by_word=skill_word_matrix(records, info.num_skills),
        episodes=records,
    )

    print(format_table(results))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    try:
        from .plots import skill_heatmap, success_bar_chart  # noqa: PLC0415

        success_bar_chart(results, out / "success.png")
        skill_heatmap(records, out / "skills.png", num_skills=info.num_skills)
        print(f"wrote {out / 'results.json'}, {out / 'success.png'}, {out / 'skills.png'}")
    except ImportError as e:
        print(f"wrote {out / 'results.json'} (no plots: {e}; install skilldiffuser-client[plots])",
              file=sys.stderr)
    return results
