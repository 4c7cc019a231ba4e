"""What does a served LOReL-style image model's latent know about the scene?

Plays episodes on the suite's evaluation starts (half uniform-random actions, half a scripted
expert, so that objects move), asks the server for a replan at every step and reads the current
latent off the plan (row 0 of ``planned_latents`` is the encoded current frame), next to the
simulator's state (``info["state"]``, the state models' 15 values). A ridge regression from latent
to each state value, fitted on 80% of the episodes, is scored by R² on the other 20%: how much of
the hand, the drawer, the faucet and the mugs a linear read-out of the latent recovers. The
planner and the inverse dynamics see nothing else, so a state value with R² near 0 is invisible to
the model.

    python3 scripts/probe_latents.py --server 127.0.0.1:50051 [--episodes 60] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
from skilldiffuser_client import PolicyClient
from skilldiffuser_client.envs.lorel import STATE_LAYOUT
from skilldiffuser_client.envs.lorel_expert import Expert
from skilldiffuser_client.envs.lorel_gym import LorelSawyerEnv
from skilldiffuser_client.envs.lorel_tasks import TASKS

STEPS = 20  # the suite's episode length
RIDGE = 1e-2  # on standardised latents


def collect(address: str, episodes: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per episode: (latents (T, D), states (T, 15))."""
    client = PolicyClient(address)
    client.wait_ready()
    rng = np.random.default_rng(seed)
    out = []
    for e in range(episodes):
        task = list(TASKS)[e % len(TASKS)]
        env = LorelSawyerEnv(task, observation="image")
        obs, info = env.reset(seed=seed + e)
        expert = Expert((TASKS[task],)).act if e % 2 else None
        latents, states = [], []
        with client.episode(env.instruction, seed=e) as ep:
            for _ in range(STEPS):
                r = ep.plan(obs, force_replan=True)
                latents.append(r.planned_latents[0])
                states.append(info["state"])
                action = expert(info["state"]) if expert else rng.uniform(-1, 1, 4)
                obs, _, _, _, info = env.step(np.asarray(action, dtype=np.float32))
        out.append((np.array(latents), np.array(states)))
    client.close()
    return out


def held_out_r2(episodes: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    split = int(0.8 * len(episodes))
    fit = [np.concatenate(x) for x in zip(*episodes[:split])]
    test = [np.concatenate(x) for x in zip(*episodes[split:])]
    mu, sd = fit[0].mean(0), fit[0].std(0) + 1e-6
    x_fit = np.hstack([(fit[0] - mu) / sd, np.ones((len(fit[0]), 1))])
    x_test = np.hstack([(test[0] - mu) / sd, np.ones((len(test[0]), 1))])
    w = np.linalg.solve(x_fit.T @ x_fit + RIDGE * len(x_fit) * np.eye(x_fit.shape[1]), x_fit.T @ fit[1])
    pred = x_test @ w
    r2 = {}
    for i, name in enumerate(STATE_LAYOUT):
        var = test[1][:, i].var()
        r2[name] = float(1 - ((pred[:, i] - test[1][:, i]) ** 2).mean() / var) if var > 1e-10 else float("nan")
    return r2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", required=True)
    ap.add_argument("--episodes", type=int, default=60)
    ap.add_argument("--seed", type=int, default=500)
    ap.add_argument("--json", type=pathlib.Path)
    a = ap.parse_args()
    r2 = held_out_r2(collect(a.server, a.episodes, a.seed))
    print(f"held-out R² of a ridge read-out from the latent ({a.episodes} episodes × {STEPS} steps):")
    for name, v in r2.items():
        print(f"  {name:12s} {v:6.2f}")
    if a.json:
        a.json.write_text(json.dumps({"episodes": a.episodes, "steps": STEPS, "r2": r2}, indent=2))


if __name__ == "__main__":
    main()
