"""Statistics for success rates."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion ``successes / n``.

    With the default ``z = 1.96`` it is the 95% interval. Unlike the normal ("Wald") interval it
    stays inside [0, 1] and does not collapse to a point at 0 or n successes, which matters for
    the small per-task episode counts of an evaluation:

    ``(p + z²/2n ± z·sqrt(p(1 − p)/n + z²/4n²)) / (1 + z²/n)`` with ``p = successes / n``.

    ``n = 0`` carries no information and gives ``(0.0, 1.0)``.

    >>> [round(x, 4) for x in wilson_interval(0, 10)]
    [0.0, 0.2775]
    >>> [round(x, 4) for x in wilson_interval(5, 10)]
    [0.2366, 0.7634]
    """
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, center - half)
    high = 1.0 if successes == n else min(1.0, center + half)
    return (low, high)


def clustered_mean_interval(groups: Mapping[str, Sequence[Sequence[bool]]], resamples: int = 2000,
                            seed: int = 0, level: float = 0.95) -> tuple[float, float]:
    """A percentile bootstrap interval for the mean over groups (tasks) of each group's success
    rate, with the cluster (an evaluation start) as the unit: each resample draws a group's
    clusters with replacement, every episode of a drawn cluster with it.

    Why: the phrasings of a LOReL-style task share its starts, and at noise temperature 0 a start's
    outcome is nearly the same for all of them, so the episodes are not independent and the
    Wilson interval of the pooled episodes is too narrow. Deterministic for a given ``seed``.

    >>> clustered_mean_interval({"a": [[True, True], [False, False]]}, resamples=200)
    (0.0, 1.0)
    >>> clustered_mean_interval({"a": [[True], [True]], "b": [[False], [False]]})
    (0.5, 0.5)
    """
    if not groups or any(len(c) == 0 or any(len(x) == 0 for x in c) for c in groups.values()):
        raise ValueError("need at least one group, each with clusters of at least one episode")
    rng = np.random.default_rng(seed)
    means = np.zeros(resamples)
    for clusters in groups.values():
        k = np.array([sum(bool(x) for x in c) for c in clusters])
        n = np.array([len(c) for c in clusters])
        idx = rng.integers(len(clusters), size=(resamples, len(clusters)))
        means += k[idx].sum(axis=1) / n[idx].sum(axis=1)
    means /= len(groups)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return (float(lo), float(hi))
