"""PolicyClient against the real server serving the session's tiny model."""

from __future__ import annotations

import hashlib
import json

import grpc
import numpy as np
import pytest

from skilldiffuser_client.envs import MT10_INSTRUCTIONS

INSTRUCTION = MT10_INSTRUCTIONS["reach-v3"]


def _obs(t: int) -> np.ndarray:
    return np.linspace(-0.5, 0.5, 39, dtype=np.float32) + 0.01 * t


def test_info_matches_checkpoint(served, client):
    cfg = json.loads((served.checkpoint / "config.json").read_text())
    info = client.info()
    assert info.observation_kind == "state"
    assert info.observation_shape == (39,) == tuple(cfg["data"]["observation"]["shape"])
    assert info.action_dim == 4 == cfg["model"]["action_dim"]
    np.testing.assert_allclose(info.action_low, cfg["model"]["action_low"])
    np.testing.assert_allclose(info.action_high, cfg["model"]["action_high"])
    assert info.horizon == 4 == cfg["model"]["horizon"]
    assert info.replan_every == 3 == cfg["model"]["replan_every"]
    assert info.num_skills == cfg["model"]["vq"]["num_codes"] == 8
    assert info.raw.weights == "f32"  # the server default (`serve --weights`)
    assert sorted(info.training_instructions) == sorted(cfg["instructions"])
    assert sorted(info.training_instructions) == sorted(MT10_INSTRUCTIONS[t] for t in served.tasks)
    weights = (served.checkpoint / "model.safetensors").read_bytes()
    assert info.checkpoint_sha256 == hashlib.sha256(weights).hexdigest()
    assert info.model_id


@pytest.mark.parametrize("stream", [False, True], ids=["unary", "stream"])
def test_episode(client, stream):
    info = client.info()
    with client.episode(INSTRUCTION, seed=7, stream=stream) as ep:
        for t in range(5):
            r = ep.plan(_obs(t))
            assert r.step == t
            assert r.seed == 7
            assert isinstance(r.action, np.ndarray)
            assert r.action.shape == (4,) and r.action.dtype == np.float32
            assert np.all(r.action >= info.action_low - 1e-6) and np.all(r.action <= info.action_high + 1e-6)
            assert isinstance(r.planned_latents, np.ndarray) and r.planned_latents.shape == (4, 39)
            assert r.replanned == (t % 3 == 0)
            assert 0 <= r.skill < info.num_skills
            assert r.timing_ns["total_ns"] > 0


def test_same_seed_same_actions(client):
    def actions(stream: bool) -> np.ndarray:
        with client.episode(INSTRUCTION, seed=11, stream=stream) as ep:
            return np.stack([ep.plan(_obs(t)).action for t in range(4)])

    a = actions(False)
    np.testing.assert_array_equal(a, actions(False))
    np.testing.assert_array_equal(a, actions(True))


def test_bad_observation_unary(client):
    with client.episode(INSTRUCTION, seed=1) as ep:
        assert ep.plan(_obs(0)).step == 0
        with pytest.raises(grpc.RpcError) as e:
            ep.plan(np.zeros(38, dtype=np.float32))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "39" in e.value.details()
        # the episode is unharmed: the bad step did not count
        assert ep.plan(_obs(1)).step == 1


def test_bad_observation_stream(client):
    # A stream ends with the server's error status; the error reaches the caller and closing is quiet.
    with client.episode(INSTRUCTION, seed=1, stream=True) as ep:
        assert ep.plan(_obs(0)).step == 0
        with pytest.raises(grpc.RpcError) as e:
            ep.plan(np.zeros(38, dtype=np.float32))
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    # the server is fine afterwards
    with client.episode(INSTRUCTION, seed=1, stream=True) as ep:
        assert ep.plan(_obs(0)).step == 0


@pytest.mark.parametrize("stream", [False, True], ids=["unary", "stream"])
def test_end_twice(client, stream):
    with client.episode(INSTRUCTION, seed=3, stream=stream) as ep:
        ep.plan(_obs(0))
        ep.close()
        ep.close()
    ep.close()
    if not stream:
        with pytest.raises(grpc.RpcError) as e:
            ep.plan(_obs(1))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
