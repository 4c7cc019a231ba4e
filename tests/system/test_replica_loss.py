"""An episode whose server goes away, as when the replica holding it behind a proxy is replaced
(docs/deploy.md): the next unary Plan answers NOT_FOUND, and a client made with
``restart_lost_episodes=True`` starts the episode again under the same id and seed."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from skilldiffuser_client import PolicyClient
from skilldiffuser_client.envs import MT10_INSTRUCTIONS

INSTRUCTION = MT10_INSTRUCTIONS["reach-v3"]


def _obs(t: int) -> np.ndarray:
    return np.linspace(-0.5, 0.5, 39, dtype=np.float32) + 0.01 * t


@pytest.mark.parametrize("restart", [True, False], ids=["restart", "raise"])
def test_episode_outlives_its_server(served, serve, free_address, tmp_path, restart):
    address = free_address()
    with PolicyClient(address, restart_lost_episodes=restart) as client:
        with serve(served.binary, served.checkpoint, tmp_path, address=address):
            ep = client.episode(INSTRUCTION, seed=5)
            assert [ep.plan(_obs(t)).step for t in range(3)] == [0, 1, 2]
        # The replacement knows nothing of the episode.
        with serve(served.binary, served.checkpoint, tmp_path, address=address):
            client.wait_ready()
            if not restart:
                with pytest.raises(grpc.RpcError) as e:
                    ep.plan(_obs(3))
                assert e.value.code() == grpc.StatusCode.NOT_FOUND and ep.restarts == 0
                return
            r = ep.plan(_obs(3))
            assert (r.step, r.seed, ep.restarts) == (0, 5, 1)
            assert [ep.plan(_obs(t)).step for t in (4, 5)] == [1, 2]
            ep.close()
            # Started again, it is a new episode with the old seed: the same first action.
            with client.episode(INSTRUCTION, seed=5) as fresh:
                np.testing.assert_array_equal(fresh.plan(_obs(3)).action, r.action)
