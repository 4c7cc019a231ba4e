"""Which evaluation starts of one LOReL-style task does a served model fail, and how?

Runs the task's seen phrasing from each evaluation start (``evaluate_lorel.episode_start``, the
suite's own starts) once, sorted by the moved object's starting position, and prints per start:
the object's start, success, the object's final change, and the hand at a few steps. A model that
fails every start on one side of the object's range fails a skill, not the noise of a few starts.
``--policy expert`` runs the scripted expert on the same starts for comparison.

    python3 scripts/probe_starts.py --server 127.0.0.1:50051 --task "turn faucet left" \\
        --seeds 0 1 2 --repeats 5 [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
from skilldiffuser_client.envs.lorel import DRAWER, FAUCET, HAND, MUG_SLICES, LorelEnv
from skilldiffuser_client.envs.lorel_expert import Expert
from skilldiffuser_client.envs.lorel_tasks import TASKS, holds_all
from skilldiffuser_client.eval_common import state_act
from skilldiffuser_client.evaluate_lorel import episode_start, task_index
from skilldiffuser_client.policy import ServerPolicy

STEPS = 20  # the suite's episode length
HAND_AT = (0, 5, 10, 19)


def object_of(state: np.ndarray, obj: str) -> np.ndarray:
    """The moved object's position in the 15-d state (a joint, or a mug's xyz)."""
    index = {"drawer": DRAWER, "faucet": FAUCET}.get(obj)
    return np.atleast_1d(state[index] if index is not None else state[MUG_SLICES[obj]])


def run(env: LorelEnv, start: tuple, task: str, act) -> dict:
    motion = TASKS[task]
    obs, state = env.reset_for_eval(*start)
    s0, states, success = state, [state], False
    for _ in range(STEPS):
        action, _ = act(obs, state)
        r = env.step(action)
        obs, state = r.observation, r.state
        states.append(state)
        if holds_all((motion,), s0, state):
            success = True
            break
    start_pos = object_of(s0, motion.obj)
    return {"start": start_pos.round(3).tolist(), "success": success, "steps": len(states) - 1,
            "change": (object_of(state, motion.obj) - start_pos).round(3).tolist(),
            "hand": {k: states[min(k, len(states) - 1)][HAND].round(3).tolist() for k in HAND_AT}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--server")
    p.add_argument("--policy", choices=("server", "expert"), default="server")
    p.add_argument("--task", required=True, choices=sorted(TASKS))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", type=pathlib.Path)
    a = p.parse_args()
    motion, env, rows = TASKS[a.task], LorelEnv(), []
    ti = task_index("lorel", a.task)
    for seed in a.seeds:
        for repeat in range(a.repeats):
            start = episode_start(seed, ti, repeat, (motion,))
            if a.policy == "expert":
                row = run(env, start, a.task, state_act(Expert((motion,)).act))
            else:
                with ServerPolicy(a.server, a.task, seed=seed * 1000 + repeat) as served:
                    row = run(env, start, a.task,
                              lambda obs, state: (served(obs)[0], None))
            rows.append({"seed": seed, "repeat": repeat, **row})
    rows.sort(key=lambda r: r["start"])
    for r in rows:
        print(f"seed {r['seed']} repeat {r['repeat']}: start {r['start']} "
              f"{'success' if r['success'] else 'fail   '} in {r['steps']:2d} steps, "
              f"change {r['change']}, hand {r['hand']}")
    print(f"{a.task}: {sum(r['success'] for r in rows)} of {len(rows)} starts")
    if a.json:
        a.json.write_text(json.dumps({"task": a.task, "policy": a.policy, "starts": rows}, indent=1))


if __name__ == "__main__":
    main()
