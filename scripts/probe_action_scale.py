#!/usr/bin/env python3
"""Does action magnitude limit a LOReL-style model? Evaluate with its xyz actions scaled by K.

Runs ``skilldiffuser-eval lorel …`` unchanged except that the environment multiplies the xyz part
of every action it receives by K before clipping it to [−1, 1] (the gripper is untouched). K = 1
is the plain evaluation. A probe, not a policy: if success rises with K, the model moves too
little per step (its inverse dynamics regresses towards the mean action, scripts/probe_inverse.py)
rather than in the wrong direction.

    python3 scripts/probe_action_scale.py 2 lorel --server ADDR --out OUT --repeats 2 --seeds 100 101

Runs the episodes in this process (``--workers 1`` is forced: the scaling is a patch of this
process's environment class).
"""

from __future__ import annotations

import sys

import numpy as np
from skilldiffuser_client import cli
from skilldiffuser_client.envs import lorel


def main() -> int:
    if len(sys.argv) < 3:
        raise SystemExit(__doc__)
    k = float(sys.argv[1])
    step = lorel.LorelEnv.step

    def scaled(self: lorel.LorelEnv, action: np.ndarray) -> lorel.StepResult:
        a = np.asarray(action, dtype=np.float64).copy()
        a[:3] *= k
        return step(self, a)

    lorel.LorelEnv.step = scaled  # type: ignore[method-assign]
    return cli.eval_main([*sys.argv[2:], "--workers", "1"])


if __name__ == "__main__":
    sys.exit(main())
