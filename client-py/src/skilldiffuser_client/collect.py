"""``skilldiffuser-collect mt10``: scripted-expert demonstrations on MT10, as a training dataset.

Each task's episodes come from Meta-World's scripted expert, run until the first success or 500
steps, on the benchmark's goal variations: episode i uses variation i mod 50 of ``MT10(seed + i // 50)``.
Observation t is recorded before action t. Failed demonstrations are kept and flagged
(``success: false``; ``skilldiffuser train`` skips them unless told otherwise) or, with
``skip_failed``, dropped. Image datasets also store the simulator state as ``<key>.states``.
"""

from __future__ import annotations

import multiprocessing as mp
import pathlib
from dataclasses import dataclass

import numpy as np

from .dataset import DatasetWriter, Recorded
from .envs.metaworld import MT10_INSTRUCTIONS, MT10_TASKS, Mt10Env, make_mt10, scripted_expert
from .progress import Progress


@dataclass(frozen=True)
class CollectConfig:
    """What to collect."""

    out: pathlib.Path
    episodes_per_task: int = 100
    seed: int = 0
    observation: str = "state"
    camera: str = "corner"
    size: int = 64
    workers: int = 2
    skip_failed: bool = False
    tasks: tuple[str, ...] = tuple(MT10_TASKS)


def _collect_task(args: tuple[CollectConfig, str]) -> list[tuple[Recorded, np.ndarray]]:
    cfg, task = args
    out = []
    benches: dict[int, object] = {}
    env, expert = None, None
    for i in range(cfg.episodes_per_task):
        bseed = cfg.seed + i // 50
        if bseed not in benches:
            benches = {bseed: make_mt10(bseed)}
            if env is not None:
                env.close()
            env = Mt10Env(task, benches[bseed], cfg.observation, cfg.camera, cfg.size)
            expert = scripted_expert(task, env.action_low, env.action_high)
        assert env is not None and expert is not None
        obs, state = env.reset(i % 50)
        observations, actions, states, success = [], [], [], False
        while True:
            action = expert(state)  # clipped to the action space: the action the env takes
            observations.append(obs)
            states.append(state.astype(np.float32))
            actions.append(action)
            r = env.step(action)
            obs, state = r.observation, r.state
            if r.success:
                success = True
                break
            if r.truncated:
                break
        rec = Recorded(task, MT10_INSTRUCTIONS[task], np.stack(observations), np.stack(actions), success)
        out.append((rec, np.stack(states)))
    if env is not None:
        env.close()
    return out


def collect_mt10(cfg: CollectConfig) -> dict[str, dict[str, int]]:
    """Collects the dataset into ``cfg.out``; returns per-task counts of kept and failed episodes."""
    probe = Mt10Env(cfg.tasks[0], make_mt10(cfg.seed), "state")
    low, high = probe.action_low, probe.action_high
    probe.close()
    shape = (39,) if cfg.observation == "state" else (cfg.size, cfg.size, 3)
    writer = DatasetWriter(cfg.out, "mt10", shape, cfg.observation, low, high,
                           episodes_per_shard=200 if cfg.observation == "state" else 50)
    counts: dict[str, dict[str, int]] = {t: {"success": 0, "failed": 0, "steps": 0} for t in cfg.tasks}
    jobs = [(cfg, t) for t in cfg.tasks]
    bar = Progress(len(jobs) * cfg.episodes_per_task, "collect mt10")
    ctx = mp.get_context("spawn")
    with ctx.Pool(max(1, cfg.workers)) as pool:
        for episodes in pool.imap(_collect_task, jobs):  # in task order: a reproducible manifest
            for rec, states in episodes:
                c = counts[rec.task]
                c["success" if rec.success else "failed"] += 1
                c["steps"] += len(rec.actions)
                bar.update(rec.success)
                if rec.success or not cfg.skip_failed:
                    writer.add(rec, extra={"states": states} if cfg.observation == "image" else None)
    bar.close()
    writer.close()
    return counts
