"""The one evaluation runner: any :class:`.suite.Suite` under any policy, its episodes in this
process, in worker processes or as Ray tasks, with progress, then the same results.json, tables
and figures for every suite.

Every episode is a pure function of (suite config, episode spec): the environment is reset from
the spec's seeds and the random policy reseeded per episode, so where an episode runs — this
process, a spawned worker, a Ray worker on another machine — does not change its record, and
records are put back in the suite's order whatever order they finish in.
"""

from __future__ import annotations

import atexit
import multiprocessing as mp
from collections.abc import Iterator, Sequence
from typing import Any

from . import eval_common
from .eval_common import episode_policy, policy_json, print_skills, skills_json
from .progress import Progress
from .report import format_table, summarise, write_outputs
from .suite import EpisodeRecord, Suite, play

LOCAL_RAY = "local"  # --ray without an address: ray.init(address="local") starts a new local cluster


def evaluate(suite: Suite) -> dict:
    """Runs ``suite`` under its config's policy; prints the tables, writes ``out/results.json``
    and the figures; returns the results.

    results.json holds ``config``, ``protocol``, ``policy``, for the server ``server`` (for the
    random policy ``random``), ``tasks`` (per task: n, successes, rate, ci, mean_steps, per_seed
    rates), ``overall``, ``instructions`` (per task and instruction, when the suite reports
    them), the suite's own sections (LOReL: ``rephrase``), for a served model ``skills_by_word``
    and ``skills`` (:mod:`.skill_stats`; null for a model without skills), and ``episodes``
    (every episode's record: the suite's spec fields, success, steps, skills, replan_steps).
    """
    cfg = suite.cfg
    specs = suite.episodes()  # checks the config before any server is contacted
    info, kind, size, name = eval_common.policy_setup(cfg.policy, cfg.server, suite.label,
                                                      suite.state_shape, suite.action_dim)
    suite = suite.observed(kind, size)
    if info is not None:
        suite.note_untrained(set(info.training_instructions), specs)

    records = run_episodes(suite, specs, f"eval {suite.name} ({name})")
    episodes = [r.to_json() for r in records]
    results = dict(
        config=cfg.to_json(),
        protocol=suite.protocol(),
        **policy_json(cfg.policy, info, cfg.server),
        **summarise(records, suite.tasks(), cfg.seeds, per_instruction=suite.per_instruction),
        **suite.extra_results(records),
        **skills_json(episodes, info),
        episodes=episodes,
    )
    print(format_table(results))
    charts = suite.report(results, name)
    print_skills(results)
    write_outputs(results, cfg.out_dir, episodes, info.num_skills if info else None, dict(charts))
    return results


def play_episode(suite: Suite, spec: Any) -> EpisodeRecord:
    """One episode of ``suite`` under its config's policy, in this process."""
    cfg = suite.cfg
    r = suite.rollout(spec)
    with episode_policy(cfg.policy, server=cfg.server, instruction=spec.instruction, seed=spec.seed,
                        episode_seed=spec.episode_seed, low=r.low, high=r.high, expert=r.expert,
                        stream=cfg.stream, ddim_steps=cfg.ddim_steps) as act:
        obs, state = r.reset()
        outcome = play(obs, state, act, r.step, r.max_steps)
    return EpisodeRecord(spec, outcome)


def run_episodes(suite: Suite, specs: Sequence[Any], desc: str) -> list[EpisodeRecord]:
    """Every episode of ``specs`` (in this process for ``workers <= 1``, in ``workers`` spawned
    processes, or as Ray tasks with ``cfg.ray``), with progress; records in ``specs`` order."""
    records: list[EpisodeRecord | None] = [None] * len(specs)
    progress = Progress(len(specs), desc)
    try:
        for i, rec in _finished(suite, specs):
            records[i] = rec
            progress.update(rec.success)
    finally:
        progress.close()
    assert all(r is not None for r in records), "an episode came back twice or never; this is a bug"
    return records  # type: ignore[return-value]


def _finished(suite: Suite, specs: Sequence[Any]) -> Iterator[tuple[int, EpisodeRecord]]:
    """(index, record) of every episode as it finishes."""
    cfg = suite.cfg
    if cfg.ray is not None:
        yield from _ray(suite, specs, cfg.ray)
    elif cfg.workers <= 1 or len(specs) <= 1:
        try:
            for i, spec in enumerate(specs):
                yield i, play_episode(suite, spec)
        finally:  # an environment is cheap to rebuild; its EGL context must go before exit
            suite.close()
            eval_common.close_clients()
    else:
        yield from _pool(suite, specs, cfg.workers)


def _pool(suite: Suite, specs: Sequence[Any], workers: int) -> Iterator[tuple[int, EpisodeRecord]]:
    # Closed and joined (not terminated) after the last episode, so each worker exits normally and
    # its at-exit hook (_indexed) closes its environments and connections: a renderer left to the
    # interpreter's teardown prints an EGL traceback.
    pool = mp.get_context("spawn").Pool(min(workers, len(specs)))
    try:
        yield from pool.imap_unordered(_indexed, [(suite, i, s) for i, s in enumerate(specs)])
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


_CLOSING: set[type] = set()  # suite types whose environments this process closes at exit


def _indexed(arg: tuple[Suite, int, Any]) -> tuple[int, EpisodeRecord]:
    """One episode in a worker process (or Ray worker), which closes what it opened at exit."""
    suite, i, spec = arg
    record = play_episode(suite, spec)
    # Registered after the first episode, i.e. after mujoco.egl registered its eglTerminate:
    # at-exit hooks run last-in first-out, so the contexts go before the display does
    # (the other way round, each prints an EGL_NOT_INITIALIZED traceback).
    if type(suite) not in _CLOSING:
        _CLOSING.add(type(suite))
        atexit.register(suite.close)
        atexit.register(eval_common.close_clients)
    return i, record


def _ray(suite: Suite, specs: Sequence[Any], address: str) -> Iterator[tuple[int, EpisodeRecord]]:
    """Episodes as Ray tasks (one CPU each) on the cluster at ``address`` or, for
    :data:`LOCAL_RAY`, a new local cluster of ``workers`` CPUs; an already initialised Ray is used
    as it is."""
    try:
        import ray  # noqa: PLC0415 — optional: skilldiffuser-client[ray]
    except ImportError as e:
        raise RuntimeError("--ray needs Ray: pip install 'skilldiffuser-client[ray]'") from e
    started = not ray.is_initialized()
    if started:
        if address == LOCAL_RAY:
            ray.init(address=address, num_cpus=max(1, suite.cfg.workers), include_dashboard=False)
        else:
            ray.init(address=address)
    try:
        task = ray.remote(num_cpus=1)(_ray_task)
        shared = ray.put(suite)  # sent once, not once per episode; Ray resolves it in the worker
        pending = [task.remote(shared, i, s) for i, s in enumerate(specs)]
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            yield ray.get(ready[0])
    finally:
        if started:
            ray.shutdown()


def _ray_task(suite: Suite, i: int, spec: Any) -> tuple[int, EpisodeRecord]:
    """:func:`_indexed` with its arguments top level, where Ray resolves object references."""
    return _indexed((suite, i, spec))
