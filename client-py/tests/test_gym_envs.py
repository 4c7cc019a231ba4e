"""The Gymnasium environments: registration without heavy imports, Gymnasium's own env checker
(state and image, both environments), spaces and rendering, LOReL task resolution, and the same
episodes as the environments the evaluations step."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from skilldiffuser_client.envs import LOREL_ENV_ID, MT10_ENV_ID
from skilldiffuser_client.envs.lorel import MAX_STEPS as LOREL_STEPS
from skilldiffuser_client.envs.lorel import LorelEnv
from skilldiffuser_client.envs.lorel_expert import Expert
from skilldiffuser_client.envs.lorel_gym import resolve_task
from skilldiffuser_client.envs.lorel_instructions import COMPOSITIONS
from skilldiffuser_client.envs.lorel_tasks import BY_PHRASE, TASKS, eval_init
from skilldiffuser_client.envs.metaworld import (
    EVAL_BENCHMARK_SEED,
    MT10_INSTRUCTIONS,
    Mt10Env,
    cached_mt10,
    scripted_expert,
)

ENVS = [
    (MT10_ENV_ID, dict(task="reach-v3", observation="state")),
    (MT10_ENV_ID, dict(task="drawer-open-v3", observation="image", size=48)),
    (LOREL_ENV_ID, dict(task="open drawer", observation="state")),
    (LOREL_ENV_ID, dict(instruction="pull the handle", observation="image", size=48)),
]


def test_registered_on_import_without_simulators():
    code = ("import sys, gymnasium, skilldiffuser_client\n"
            f"assert {MT10_ENV_ID!r} in gymnasium.registry and {LOREL_ENV_ID!r} in gymnasium.registry\n"
            "heavy = {'mujoco', 'metaworld'} & set(sys.modules)\n"
            "assert not heavy, heavy\n")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert gymnasium.spec(MT10_ENV_ID).max_episode_steps == 500
    assert gymnasium.spec(LOREL_ENV_ID).max_episode_steps == LOREL_STEPS == 20


UNBOUNDED = ".*Box observation space (minimum|maximum) value is -?infinity"


@pytest.mark.parametrize("env_id,kwargs", ENVS, ids=[f"{i.split('/')[1]}-{k['observation']}"
                                                     for i, k in ENVS])
def test_check_env(env_id, kwargs):
    env = gymnasium.make(env_id, **kwargs)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # every warning of the checker fails the test, but:
            if kwargs["observation"] == "state":  # object poses and joints are unbounded
                warnings.filterwarnings("ignore", message=UNBOUNDED)
            check_env(env.unwrapped)
    finally:
        env.close()


@pytest.mark.parametrize("env_id,kwargs", [
    (MT10_ENV_ID, dict(task="push-v3")), (LOREL_ENV_ID, dict(task="turn faucet left")),
])
def test_spaces_metadata_and_rendering(env_id, kwargs):
    env = gymnasium.make(env_id, **kwargs, render_mode="rgb_array", size=32)
    try:
        u = env.unwrapped
        assert u.metadata["render_fps"] == round(1 / u.dt)
        assert env.action_space == gymnasium.spaces.Box(-1, 1, (4,), np.float32)
        space = env.observation_space
        assert space.dtype == np.float32 and space.shape == u.sim.observation_shape
        obs, info = env.reset(seed=0)
        assert obs in env.observation_space and isinstance(info["instruction"], str) and info["instruction"]
        assert info["instruction"] == u.instruction
        frame = env.render()
        assert frame.shape == (32, 32, 3) and frame.dtype == np.uint8 and frame.std() > 0
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(info["success"], bool) and isinstance(reward, float)
        assert info["state"].shape == u.sim.observation_shape
    finally:
        env.close()
    plain = gymnasium.make(env_id, **kwargs).unwrapped
    try:
        with pytest.warns(UserWarning, match="render_mode"):
            assert plain.render() is None
    finally:
        plain.close()


def test_mt10_same_episodes_as_the_evaluation():
    """Variation v of ``benchmark_seed`` 1000 + s is the evaluation's start; the expert succeeds,
    terminating the episode; a seeded reset draws the variation from the environment's generator."""
    task, variation = "drawer-open-v3", 7
    env = gymnasium.make(MT10_ENV_ID, task=task)
    ref = Mt10Env(task, cached_mt10(EVAL_BENCHMARK_SEED))
    try:
        assert env.unwrapped.instruction == MT10_INSTRUCTIONS[task]
        obs, info = env.reset(options={"variation": variation})
        ref_obs, state = ref.reset(variation)
        np.testing.assert_array_equal(obs, ref_obs)
        assert info["variation"] == variation
        expert = scripted_expert(task, ref.action_low, ref.action_high)
        for _ in range(200):
            action = expert(state)
            obs, reward, terminated, truncated, info = env.step(action)
            r = ref.step(action)
            np.testing.assert_array_equal(obs, r.observation)
            assert (info["success"], reward) == (r.success, r.reward)
            state = r.state
            if terminated or truncated:
                break
        assert terminated and info["success"] and not truncated
        a, b = env.reset(seed=3)[1]["variation"], env.reset(seed=3)[1]["variation"]
        assert a == b and 0 <= a < env.unwrapped.num_variations == 50
    finally:
        env.close()
        ref.close()


def test_lorel_same_starts_as_the_evaluation():
    """``reset(seed=s)`` is the evaluation's start drawn from ``default_rng(s)``; the expert
    succeeds and the episode terminates with reward 1."""
    task = "move black mug right"
    env = gymnasium.make(LOREL_ENV_ID, task=task)
    ref = LorelEnv("state")
    try:
        obs, info = env.reset(seed=5)
        rng = np.random.default_rng(5)
        joints, hand = eval_init((TASKS[task],), rng)
        ref_obs, _ = ref.reset_for_eval(rng, joints, hand)
        np.testing.assert_array_equal(obs, ref_obs)
        expert = Expert((TASKS[task],))
        for _ in range(LOREL_STEPS):
            obs, reward, terminated, truncated, info = env.step(expert.act(info["state"]))
            if terminated or truncated:
                break
        assert terminated and info["success"] and reward == 1.0
        env.reset(seed=5)
        for _ in range(LOREL_STEPS):  # doing nothing: no success, truncated by the time limit
            obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        assert truncated and not terminated and reward == 0.0
    finally:
        env.close()
        ref.close()


def test_lorel_task_resolution():
    assert resolve_task("open drawer", None) == ("open drawer", (TASKS["open drawer"],), "open drawer")
    assert resolve_task(None, "shut the dresser")[0] == "close drawer"  # a human phrasing of the 77
    composition = "close drawer and turn faucet left"
    assert resolve_task(None, composition)[1] == COMPOSITIONS[composition]
    label = "move white mug left and close drawer"  # a play label
    assert resolve_task(None, label)[1] == (BY_PHRASE["move white mug left"], BY_PHRASE["close drawer"])
    assert resolve_task("open drawer", "please open it") == ("open drawer", (TASKS["open drawer"],),
                                                            "please open it")
    with pytest.raises(ValueError, match="give task="):
        resolve_task(None, "please open it")
    with pytest.raises(ValueError, match="task= or an instruction="):
        resolve_task(None, None)


def test_lorel_play_start():
    env = gymnasium.make(LOREL_ENV_ID, task="open drawer", start="play")
    ref = LorelEnv("state")
    try:
        obs, _ = env.reset(seed=2)
        np.testing.assert_array_equal(obs, ref.reset(np.random.default_rng(2))[0])
    finally:
        env.close()
        ref.close()
    with pytest.raises(ValueError, match="start"):
        gymnasium.make(LOREL_ENV_ID, task="open drawer", start="home")
