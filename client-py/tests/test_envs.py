"""The MT10 environment factory: observation kinds, shapes, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from skilldiffuser_client.envs import MT10_INSTRUCTIONS, MT10_TASKS, Mt10Env


def test_task_lists():
    assert len(MT10_TASKS) == 10 and set(MT10_INSTRUCTIONS) == set(MT10_TASKS)


def test_state_observations(eval_benchmark):
    env = Mt10Env("reach-v3", eval_benchmark, "state")
    try:
        obs, state = env.reset(0)
        assert obs.shape == (39,) == env.observation_shape and obs.dtype == np.float32
        assert env.action_low.shape == env.action_high.shape == (4,)
        r = env.step(np.zeros(4, dtype=np.float32))
        assert r.observation.shape == (39,) and r.observation.dtype == np.float32
        assert isinstance(r.success, bool) and isinstance(r.truncated, bool) and not r.truncated
        assert r.state.shape == (39,)
    finally:
        env.close()


def test_image_observations(eval_benchmark):
    env = Mt10Env("drawer-open-v3", eval_benchmark, "image", camera="corner", size=64)
    try:
        obs, state = env.reset(0)
        assert obs.shape == (64, 64, 3) == env.observation_shape and obs.dtype == np.uint8
        assert state.shape == (39,)
        assert len(np.unique(obs.reshape(-1, 3), axis=0)) > 10, "the image is (nearly) one colour"
        r = env.step(np.array([0.0, 0.0, 1.0, 0.0], dtype=np.float32))
        assert r.observation.shape == (64, 64, 3) and r.observation.dtype == np.uint8
    finally:
        env.close()


def test_same_variation_same_start(eval_benchmark):
    a = Mt10Env("push-v3", eval_benchmark, "state")
    b = Mt10Env("push-v3", eval_benchmark, "state")
    try:
        o1, _ = a.reset(3)
        a.step(np.ones(4, dtype=np.float32))
        o2, _ = a.reset(3)
        o3, _ = b.reset(3)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(o1, o3)
        o4, _ = a.reset(4)
        assert not np.array_equal(o1, o4), "different variations should have different goals"
    finally:
        a.close()
        b.close()


def test_bad_arguments(eval_benchmark):
    with pytest.raises(ValueError, match="unknown MT10 task"):
        Mt10Env("nope-v3", eval_benchmark)
    with pytest.raises(ValueError, match="observation"):
        Mt10Env("reach-v3", eval_benchmark, "depth")
