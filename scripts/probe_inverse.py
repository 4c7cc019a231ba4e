#!/usr/bin/env python3
"""How much of an action a transition explains: the inverse-dynamics probe.

Fits a_t from (s_t, s_{t+1} − s_t) and the last k observed displacements (s_{t−j+1} − s_{t−j},
j = 1..k, at rest before the episode's start — what `model.inverse_dynamics.history` = k gives
Ψ) with ridge regression on random ReLU features, on 80% of the transitions of a dataset's stored
states, and prints the held-out R² per action dimension and the mean |predicted xyz action|
against the data's. An R² near 0 means the transition does not determine the action: a regressor
trained with MSE (Ψ) then predicts the mean action, shrunk towards 0.

    python3 scripts/probe_inverse.py data/lorel-state-20k --episodes 3000 --histories 0 1 2 3 4
    python3 scripts/probe_inverse.py data/lorel-target-20k --episodes 2000 --histories 0 --state-dims 12 \
        --future 3 --past-actions 6   # what an image model's Ψ could read: no target, a plan, its own actions

Needs a dataset with `<key>.states` (`skilldiffuser-collect lorel`).
"""

from __future__ import annotations

import argparse
import pathlib
from dataclasses import dataclass

import numpy as np
from skilldiffuser_client.dataset import read_episodes, read_manifest

FEATURES = 1500  # random ReLU features
RIDGE = 0.1


def transitions(data: pathlib.Path, episodes: int, k_max: int, extra: Extra) -> tuple[list[np.ndarray], np.ndarray]:
    """Per k ≤ k_max the inputs (s_t, Δs_{t+1}, k past displacements, then ``extra``'s), and the
    actions."""
    inputs: list[list[np.ndarray]] = [[] for _ in range(k_max + 1)]
    actions = []
    for i, ep in enumerate(read_episodes(data, read_manifest(data))):
        if i >= episodes:
            break
        if "states" not in ep.tensors:
            raise SystemExit(f"{data}: episode {ep.meta['key']} has no states")
        s, a = ep.tensors["states"][:, : extra.state_dims], ep.tensors["actions"]
        for t in range(len(a)):
            past = [s[max(t - j + 1, 0)] - s[max(t - j, 0)] for j in range(1, k_max + 1)]
            more = [s[min(t + j, len(a))] - s[t] for j in range(2, extra.future + 1)]
            more += [a[t - j] if t >= j else np.zeros_like(a[0]) for j in range(1, extra.past_actions + 1)]
            for k in range(k_max + 1):
                inputs[k].append(np.concatenate([s[t], s[t + 1] - s[t], *past[:k], *more]))
            actions.append(a[t])
    return [np.array(x, np.float64) for x in inputs], np.array(actions, np.float64)


@dataclass(frozen=True)
class Extra:
    """What else the regressor reads: the first ``state_dims`` state dimensions only (12 drops the
    LOReL-style hand target, as an image's latent would), the displacements to the next ``future``
    states (1: only s_{t+1}, Ψ's input; more: a plan's later latents), the last ``past_actions``
    actions (what a policy knows it did; zeros before the start)."""

    state_dims: int | None = None
    future: int = 1
    past_actions: int = 0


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
    p.add_argument("--state-dims", type=int, help="read only the first N state dimensions (12: no hand target)")
    p.add_argument("--future", type=int, default=1, help="displacements to the next N states (1: s_{t+1} only)")
    p.add_argument("--past-actions", type=int, default=0, help="the last N actions as inputs too")
    a = p.parse_args()
    extra = Extra(a.state_dims, a.future, a.past_actions)
    inputs, actions = transitions(a.data, a.episodes, max(a.histories), extra)
    print(f"{len(actions)} transitions; mean |xyz action| in the data {np.abs(actions[:, :3]).mean():.3f}")
    for k in a.histories:
        r2, pred = held_out_fit(inputs[k], actions, np.random.default_rng(a.seed))
        print(f"history {k}: held-out R² per action dimension {np.round(r2, 3).tolist()}, "
              f"mean |predicted xyz action| {np.abs(pred[:, :3]).mean():.3f}")


if __name__ == "__main__":
    main()
