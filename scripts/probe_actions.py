"""How large are a served LOReL-style model's actions, and does the hand follow its plans?

Runs a few episodes per task on the evaluation starts and prints, against a uniform-random
policy's 0.5: the mean |action| over the hand's xyz, by steps since the last replan; the
planned hand displacement between consecutive plan latents (index 0 is the current state) — a plan
whose first step is much smaller than its later ones makes frequent replanning slow (docs/method.md,
"Replanning"); and plan tracking: how far the observed hand is from the planned one k steps after a
replan, against how far the plan moves it. Tracking error far below the planned motion means the
actions execute the plans, so what fails is the plans.

    python3 scripts/probe_actions.py --server 127.0.0.1:50051 [--episodes 4] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
from skilldiffuser_client import PolicyClient
from skilldiffuser_client.envs.lorel_gym import LorelSawyerEnv
from skilldiffuser_client.envs.lorel_tasks import TASKS

HAND = slice(0, 3)  # the state's hand xyz, and the action's
STEPS = 20  # the suite's episode length


def probe(address: str, episodes: int, seed: int) -> dict:
    client = PolicyClient(address)
    client.wait_ready()
    by_k: dict[int, list[float]] = {}
    planned: list[np.ndarray] = []
    tracking: dict[int, list[tuple[float, float]]] = {}  # k → (|observed − planned|, |planned − start|)
    successes = 0
    for ti, task in enumerate(TASKS):
        for e in range(episodes):
            env = LorelSawyerEnv(task)
            obs, _ = env.reset(seed=seed + 100 * ti + e)
            with client.episode(env.instruction, seed=e) as ep:
                k, plan = 0, None
                for _ in range(STEPS):
                    r = ep.plan(obs)
                    if r.replanned:
                        k, plan = 0, r.planned_latents[:, HAND]
                        planned.append(np.abs(np.diff(plan, axis=0)).mean(axis=1))
                    elif plan is not None and k < len(plan):
                        tracking.setdefault(k, []).append(
                            (float(np.linalg.norm(obs[HAND] - plan[k])), float(np.linalg.norm(plan[k] - plan[0]))))
                    by_k.setdefault(k, []).append(float(np.abs(r.action[HAND]).mean()))
                    obs, _, done, _, _ = env.step(r.action)
                    k += 1
                    if done:
                        successes += 1
                        break
    client.close()
    return {
        "episodes": episodes * len(TASKS), "successes": successes, "random_mean_abs_action": 0.5,
        "mean_abs_action_by_steps_since_replan": {k: float(np.mean(v)) for k, v in sorted(by_k.items())},
        "planned_hand_step_by_index": [float(x) for x in np.mean(planned, axis=0)],
        "tracking_by_steps_since_replan": {k: {"hand_error_m": float(np.mean([e for e, _ in v])),
                                               "planned_motion_m": float(np.mean([m for _, m in v]))}
                                           for k, v in sorted(tracking.items())},
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--server", default="127.0.0.1:50051")
    p.add_argument("--episodes", type=int, default=4, help="episodes per task (default 4)")
    p.add_argument("--seed", type=int, default=1000, help="first start's seed (default 1000)")
    p.add_argument("--json", type=pathlib.Path)
    args = p.parse_args()
    r = probe(args.server, args.episodes, args.seed)
    print(f"{r['successes']}/{r['episodes']} successes")
    print("mean |action xyz| by steps since replan (random: 0.5):",
          " ".join(f"{k}: {v:.3f}" for k, v in r["mean_abs_action_by_steps_since_replan"].items()))
    print("planned |Δ hand| by plan index:", " ".join(f"{x:.4f}" for x in r["planned_hand_step_by_index"]))
    print("k steps after a replan, |observed − planned hand| / |planned hand − start| (m):",
          " ".join(f"{k}: {v['hand_error_m']:.3f}/{v['planned_motion_m']:.3f}"
                   for k, v in r["tracking_by_steps_since_replan"].items()))
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")


if __name__ == "__main__":
    main()
