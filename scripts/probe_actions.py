"""How large are a served LOReL-style model's actions, and does the hand follow its plans?

Runs a few episodes per task on the evaluation starts and prints, against a uniform-random
policy's 0.5: the mean |action| over the hand's xyz, by steps since the last replan; the
planned hand displacement between consecutive plan latents (index 0 is the current state) — a plan
whose first step is much smaller than its later ones makes frequent replanning slow (docs/method.md,
"Replanning"); and plan tracking: how far the observed hand is from the planned one k steps after a
replan, against how far the plan moves it. Tracking error far below the planned motion means the
actions execute the plans, so what fails is the plans. For an image model (whose latents are not
the hand) it prints the actions and how far the hand actually moves per step, from the
simulator's state; plan tracking needs a state model.

    python3 scripts/probe_actions.py --server 127.0.0.1:50051 [--episodes 4] [--json OUT] [--data DIR]

With ``--data`` it also prints the dataset's mean |xyz action| and their ratio: the xyz
``inverse_dynamics.gain`` that gives the model's actions the data's size (docs/method.md, "An
action gain for Ψ").
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
from skilldiffuser_client import PolicyClient
from skilldiffuser_client.dataset import read_episodes, read_manifest
from skilldiffuser_client.envs.lorel_gym import LorelSawyerEnv
from skilldiffuser_client.envs.lorel_tasks import TASKS

HAND = slice(0, 3)  # the state's hand xyz, and the action's
STEPS = 20  # the suite's episode length


def probe(address: str, episodes: int, seed: int) -> dict:
    client = PolicyClient(address)
    client.wait_ready()
    info = client.info()
    image = info.observation_kind == "image"
    by_k: dict[int, list[float]] = {}
    hand_steps: list[float] = []  # |Δ hand| per step, from the simulator's state
    planned: list[np.ndarray] = []
    tracking: dict[int, list[tuple[float, float]]] = {}  # k → (|observed − planned|, |planned − start|)
    successes = 0
    for ti, task in enumerate(TASKS):
        for e in range(episodes):
            env = (LorelSawyerEnv(task, observation="image", size=int(info.observation_shape[0]))
                   if image else LorelSawyerEnv(task))
            obs, reset_info = env.reset(seed=seed + 100 * ti + e)
            hand = reset_info["state"][HAND]
            with client.episode(env.instruction, seed=e) as ep:
                k, plan = 0, None
                for _ in range(STEPS):
                    r = ep.plan(obs)
                    if r.replanned:
                        k = 0
                        if not image:  # a state model's latents hold the hand; an image model's do not
                            plan = r.planned_latents[:, HAND]
                            planned.append(np.abs(np.diff(plan, axis=0)).mean(axis=1))
                    elif plan is not None and k < len(plan):
                        tracking.setdefault(k, []).append(
                            (float(np.linalg.norm(obs[HAND] - plan[k])), float(np.linalg.norm(plan[k] - plan[0]))))
                    by_k.setdefault(k, []).append(float(np.abs(r.action[HAND]).mean()))
                    obs, _, done, _, step_info = env.step(r.action)
                    hand_steps.append(float(np.linalg.norm(step_info["state"][HAND] - hand)))
                    hand = step_info["state"][HAND]
                    k += 1
                    if done:
                        successes += 1
                        break
            env.close()
    client.close()
    return {
        "episodes": episodes * len(TASKS), "successes": successes, "random_mean_abs_action": 0.5,
        "mean_abs_action": float(np.mean([x for v in by_k.values() for x in v])),
        "mean_abs_action_by_steps_since_replan": {k: float(np.mean(v)) for k, v in sorted(by_k.items())},
        "observation": info.observation_kind,
        "mean_hand_step_m": float(np.mean(hand_steps)),
        "planned_hand_step_by_index": [float(x) for x in np.mean(planned, axis=0)] if planned else [],
        "tracking_by_steps_since_replan": {k: {"hand_error_m": float(np.mean([e for e, _ in v])),
                                               "planned_motion_m": float(np.mean([m for _, m in v]))}
                                           for k, v in sorted(tracking.items())},
    }


def data_mean_abs_action(data: pathlib.Path, episodes: int = 3000) -> float:
    """Mean |xyz action| over a dataset's first ``episodes`` episodes."""
    means = []
    for i, ep in enumerate(read_episodes(data, read_manifest(data))):
        if i >= episodes:
            break
        means.append(float(np.abs(ep.tensors["actions"][:, HAND]).mean()))
    return float(np.mean(means))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--server", default="127.0.0.1:50051")
    p.add_argument("--episodes", type=int, default=4, help="episodes per task (default 4)")
    p.add_argument("--seed", type=int, default=1000, help="first start's seed (default 1000)")
    p.add_argument("--json", type=pathlib.Path)
    p.add_argument("--data", type=pathlib.Path, help="a dataset to compare the action size with")
    args = p.parse_args()
    r = probe(args.server, args.episodes, args.seed)
    if args.data:
        r["data_mean_abs_action"] = data_mean_abs_action(args.data)
        r["gain_to_data_size"] = r["data_mean_abs_action"] / r["mean_abs_action"]
    print(f"{r['successes']}/{r['episodes']} successes")
    print(f"mean |action xyz| {r['mean_abs_action']:.3f}; by steps since replan (random: 0.5):",
          " ".join(f"{k}: {v:.3f}" for k, v in r["mean_abs_action_by_steps_since_replan"].items()))
    print(f"mean |Δ hand| per step (simulator): {r['mean_hand_step_m']:.4f} m")
    print("planned |Δ hand| by plan index:", " ".join(f"{x:.4f}" for x in r["planned_hand_step_by_index"]))
    print("k steps after a replan, |observed − planned hand| / |planned hand − start| (m):",
          " ".join(f"{k}: {v['hand_error_m']:.3f}/{v['planned_motion_m']:.3f}"
                   for k, v in r["tracking_by_steps_since_replan"].items()))
    if args.data:
        print(f"data mean |action xyz| {r['data_mean_abs_action']:.3f}: "
              f"xyz gain to the data's size {r['gain_to_data_size']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")


if __name__ == "__main__":
    main()
