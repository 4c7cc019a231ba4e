"""``skilldiffuser-collect lorel``: LOReL-style play data, labelled in hindsight, as a training dataset.

Each episode (LOReL ``collect_data.py``) resets the tabletop with LOReL's randomisation and takes
20 random actions, uniform in [−1, 1]⁴. Observation t is recorded before action t (20 of each;
the state after the last action is not an observation, as in LOReL). The label is every motion of
:mod:`.envs.lorel_tasks` that holds from the first state to the state after the last action —
"open drawer", "move black mug up", … — joined with " and " in random order; episodes in which
nothing moved are dropped and counted. Every kept episode is ``success: true``; its ``task`` is the
same motions in canonical order, and ``<key>.states`` holds the 21 states (20 + the final one; 41
for a pair, below), so episodes can be relabelled later.

The phrasings are the seen phrasing of each evaluation task and, for motions no task evaluates,
the same words ("move white mug left"); with ``phrasings="varied"`` each motion's words are drawn
from :mod:`.envs.lorel_phrasings` ("nudge white coffee mug left"). Either way no unseen verb or
noun of the evaluation (shut, pull, container, rotate, tap, push, dark, light, cup) ever appears in
the training labels. The trajectories do not depend on the phrasings (the label is drawn after the
episode), so the two datasets of one seed hold the same episodes.

``bias`` > 0 makes that share of the episodes object-directed play: the actions are those of the
waypoint expert (:mod:`.envs.lorel_expert`) of a random motion (favouring those random play
rarely makes, :data:`BIAS_WEIGHTS`), plus uniform noise of ±0.2. Pure random
actions rarely open the drawer (it must be hooked from above) or turn the faucet right; directed
play represents every label. The label is still whatever moved, found in hindsight.

Episode i draws everything from ``default_rng([seed, i])``, so a dataset does not depend on how
the episodes were split across worker processes.
"""

from __future__ import annotations

import multiprocessing as mp
import pathlib
from collections import Counter
from dataclasses import dataclass

import numpy as np

from .dataset import DatasetWriter, Recorded
from .envs.lorel import MAX_STEPS, STATE_DIM, LorelEnv
from .envs.lorel_expert import Expert
from .envs.lorel_phrasings import varied_phrase
from .envs.lorel_tasks import MOTIONS, Motion, label, motions_between
from .progress import Progress

BIAS_NOISE = 0.2
# Directed play favours the motions random play rarely makes: measured over 300 random episodes,
# "open drawer" and "turn faucet right" were in 10% and 7% of the labels, "close drawer" and "turn
# faucet left" in 32% and 29%, each mug direction in 10–15%.
BIAS_WEIGHTS = {"open drawer": 4.0, "close drawer": 1.0, "turn faucet left": 0.5, "turn faucet right": 3.0}
_BIAS_P = np.array([BIAS_WEIGHTS.get(m.phrase, 1.0) for m in MOTIONS])
_BIAS_P = _BIAS_P / _BIAS_P.sum()
CHUNK = 50  # episodes per job
PHRASINGS = {"seen": None, "varied": varied_phrase}  # --phrasings → how each motion is worded


@dataclass(frozen=True)
class LorelCollectConfig:
    """What to collect."""

    out: pathlib.Path
    episodes: int = 2000  # attempted; the unlabelled ones are dropped
    seed: int = 0
    observation: str = "state"
    size: int = 64
    workers: int = 2
    bias: float = 0.0
    pairs: float = 0.0  # share of the directed episodes that direct two motions in turn
    phrasings: str = "seen"  # or "varied"


def directed_motions(rng: np.random.Generator, pair: bool) -> tuple[Motion, ...]:
    """The motion(s) a directed episode plays, drawn with :data:`BIAS_WEIGHTS`; a pair's second
    motion moves another object."""
    first = MOTIONS[int(rng.choice(len(MOTIONS), p=_BIAS_P))]
    if not pair:
        return (first,)
    p = np.where([m.obj != first.obj for m in MOTIONS], _BIAS_P, 0.0)
    return first, MOTIONS[int(rng.choice(len(MOTIONS), p=p / p.sum()))]


def play_episode(env: LorelEnv, rng: np.random.Generator, biased: bool, pair: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One play episode of MAX_STEPS steps per directed motion (at least one):
    (observations (T, …), actions (T, 4), states (T + 1, 15)).

    Biased: the waypoint expert of a random motion (or, with ``pair``, two in turn:
    :func:`directed_motions`), with uniform noise of ±BIAS_NOISE on every action; else uniform
    random actions.
    """
    obs, state = env.reset(rng)
    directed = directed_motions(rng, pair) if biased else ()
    expert = Expert(directed) if directed else None
    observations, actions, states = [], [], [state]
    for _ in range(MAX_STEPS * max(len(directed), 1)):
        if expert is None:
            a = np.clip(rng.uniform(-1.0, 1.0, 4), -1.0, 1.0).astype(np.float32)
        else:
            a = (expert.act(state) + rng.uniform(-BIAS_NOISE, BIAS_NOISE, 4)).astype(np.float32)
            a = np.clip(a, -1.0, 1.0).astype(np.float32)
            expert.executed(a)
        observations.append(obs)
        actions.append(a)
        r = env.step(a)
        obs, state = r.observation, r.state
        states.append(state)
    return np.stack(observations), np.stack(actions), np.stack(states).astype(np.float32)


def _collect_chunk(args: tuple[LorelCollectConfig, int, int]) -> list[tuple[Recorded | None, np.ndarray]]:
    cfg, first, n = args
    env = LorelEnv(cfg.observation, cfg.size)
    out = []
    try:
        for i in range(first, first + n):
            rng = np.random.default_rng([cfg.seed, i])
            biased = bool(rng.uniform() < cfg.bias)
            # No draw when pairs is 0: datasets without pairs stay as they were.
            pair = biased and cfg.pairs > 0 and bool(rng.uniform() < cfg.pairs)
            obs, act, states = play_episode(env, rng, biased, pair)
            motions = motions_between(states[0], states[-1])
            instruction = label(motions, rng, PHRASINGS[cfg.phrasings])
            rec = None
            if instruction is not None:
                rec = Recorded(" and ".join(m.phrase for m in motions), instruction, obs, act, True)
            out.append((rec, states))
    finally:
        env.close()
    return out


@dataclass
class Collected:
    """What a collection kept: (task, instruction) per kept episode, and how many were attempted."""

    labels: list[tuple[str, str]]
    attempted: int


def label_statistics(c: Collected) -> str:
    """The label table: episodes per motion (an episode counts for each motion it contains),
    motions per episode and the dropped unlabelled episodes."""
    per_motion = Counter(p for task, _ in c.labels for p in task.split(" and "))
    sizes = Counter(len(task.split(" and ")) for task, _ in c.labels)
    kept, attempted = len(c.labels), c.attempted
    lines = [f"{'motion':24s} {'episodes':>8s} {'share':>7s}"]
    for m in MOTIONS:
        k = per_motion.get(m.phrase, 0)
        lines.append(f"{m.phrase:24s} {k:8d} {100 * k / max(kept, 1):6.1f}%")
    lines.append("motions per episode: " + ", ".join(f"{s}: {sizes[s]}" for s in sorted(sizes)))
    lines.append(f"kept {kept} of {attempted} episodes, dropped {attempted - kept} in which nothing moved")
    lines.append(f"distinct instructions: {len({ins for _, ins in c.labels})}")
    return "\n".join(lines)


def collect_lorel(cfg: LorelCollectConfig) -> Collected:
    """Collects the dataset into ``cfg.out``; returns the kept episodes' labels."""
    if cfg.episodes < 1 or not 0.0 <= cfg.bias <= 1.0 or not 0.0 <= cfg.pairs <= 1.0:
        raise ValueError("need episodes >= 1, 0 <= bias <= 1 and 0 <= pairs <= 1")
    if cfg.phrasings not in PHRASINGS:
        raise ValueError(f"phrasings must be one of {sorted(PHRASINGS)}, got {cfg.phrasings!r}")
    shape = (STATE_DIM,) if cfg.observation == "state" else (cfg.size, cfg.size, 3)
    low, high = -np.ones(4, np.float32), np.ones(4, np.float32)
    writer = DatasetWriter(cfg.out, "lorel", shape, cfg.observation, low, high,
                           episodes_per_shard=1000 if cfg.observation == "state" else 200)
    jobs = [(cfg, s, min(CHUNK, cfg.episodes - s)) for s in range(0, cfg.episodes, CHUNK)]
    kept: list[tuple[str, str]] = []
    bar = Progress(cfg.episodes, "collect lorel", counted="kept")

    def take(chunk: list) -> None:
        for rec, states in chunk:
            bar.update(rec is not None)
            if rec is not None:
                writer.add(rec, extra={"states": states})
                kept.append((rec.task, rec.instruction))

    try:
        if cfg.workers <= 1:
            for j in jobs:
                take(_collect_chunk(j))
        else:
            with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
                for chunk in pool.imap(_collect_chunk, jobs):  # in episode order: a reproducible manifest
                    take(chunk)
    finally:
        bar.close()
    writer.close()
    return Collected(kept, cfg.episodes)
