#!/usr/bin/env python3
"""How much of an action a transition explains: the inverse-dynamics probe.

Fits a_t from (s_t, s_{t+1} − s_t) and the last k observed displacements (s_{t−j+1} − s_{t−j},
j = 1..k, at rest before the episode's start — what `model.inverse_dynamics.history` = k gives
Ψ) with ridge regression on random ReLU features, on 80% of the transitions of a dataset's stored
states, and prints the held-out R² per action dimension and the mean |predicted xyz action|
against the data's. An R² near 0 means the transition does not determine the action: a regressor
trained with MSE (Ψ) then predicts the mean action, shrunk towards 0.

    python3 scripts/probe_inverse.py data/lorel-state-20k --episodes 3000 --histories 0 1 2 3 4

Needs a dataset with `<key>.states` (`skilldiffuser-collect lorel`).
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np
from skilldiffuser_client.dataset import read_episodes, read_manifest

FEATURES = 1500  # random ReLU features
RIDGE = 0.1


def transitions(data: pathlib.Path, episodes: int, k_max: int) -> tuple[list[np.ndarray], np.ndarray]:
    """Per k ≤ k_max the inputs (s_t, Δs_{t+1}, k past displacements), and the actions."""
    inputs: list[list[np.ndarray]] = [[] for _ in range(k_max + 1)]
    actions = []
    for i, ep in enumerate(read_episodes(data, read_manifest(data))):
        if i >= episodes:
            break
        if "states" not in ep.tensors:
            raise SystemExit(f"{data}: episode {ep.meta['key']} has no states")
        s, a = ep.tensors["states"], ep.tensors["actions"]
        for t in range(len(a)):
            past = [s[max(t - j + 1, 0)] - s[max(t - j, 0)] for j in range(1, k_max + 1)]
            for k in range(k_max + 1):
                inputs[k].append(np.concatenate([s[t], s[t + 1] - s[t], *past[:k]]))
            actions.append(a[t])
    return [np.array(x, np.float64) for x in inputs], np.array(actions, np.float64)


def held_out_fit(x: np.ndarray, y: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(R² per output dimension, predictions) on a held-out 20%."""
    n = len(y)
    order = rng.permutation(n)
    train, test = order[: int(0.8 * n)], order[int(0.8 * n):]
    x = (x - x.mean(0)) / (x.std(0) + 1e-8)
    w = rng.normal(size=(x.shape[1], FEATURES)) / np.sqrt(x.shape[1])
    f = np.hstack([np.maximum(x @ w + rng.uniform(-1, 1, FEATURES), 0), x, np.ones((n, 1))])
    coef = np.linalg.solve(f[train].T @ f[train] + RIDGE * np.eye(f.shape[1]), f[train].T @ y[train])
    pred = f[test] @ coef
    r2 = 1 - ((pred - y[test]) ** 2).mean(0) / y[test].var(0)
    return r2, pred


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data", type=pathlib.Path)
    p.add_argument("--episodes", type=int, default=3000)
    p.add_argument("--histories", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    inputs, actions = transitions(a.data, a.episodes, max(a.histories))
    print(f"{len(actions)} transitions; mean |xyz action| in the data {np.abs(actions[:, :3]).mean():.3f}")
    for k in a.histories:
        r2, pred = held_out_fit(inputs[k], actions, np.random.default_rng(a.seed))
        print(f"history {k}: held-out R² per action dimension {np.round(r2, 3).tolist()}, "
              f"mean |predicted xyz action| {np.abs(pred[:, :3]).mean():.3f}")


if __name__ == "__main__":
    main()
