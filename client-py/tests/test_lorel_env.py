"""The LOReL-style tabletop: built from metaworld's installed assets only, state layout, reset and
evaluation-start ranges, determinism, action semantics, and the image directions of "right"/"down"."""

from __future__ import annotations

import math
import re
import shutil

import numpy as np
import pytest

from skilldiffuser_client.envs.lorel import (
    ACTION_SCALE,
    HAND_HIGH,
    HAND_LOW,
    MUG_SLICES,
    STATE_DIM,
    STATE_LAYOUT,
    TARGET,
    LorelEnv,
)
from skilldiffuser_client.envs.lorel_scene import (
    CAMERA,
    build_model,
    metaworld_assets,
    scene_xml,
)
from skilldiffuser_client.envs.lorel_tasks import (
    HAND_MUG_TASK,
    HAND_OTHER_TASK,
    TASKS,
    eval_init,
)


@pytest.fixture(scope="module")
def env():
    e = LorelEnv("state")
    yield e
    e.close()


def test_scene_uses_only_the_installed_metaworld_assets(tmp_path):
    import metaworld

    root = metaworld_assets()
    assert root == (__import__("pathlib").Path(metaworld.__file__).parent / "assets")
    xml = scene_xml()
    files = re.findall(r'(?:file|meshdir|texturedir)="([^"]+)"', xml)
    assert files and all(f.startswith(str(root.resolve())) for f in files), files
    # The whole scene compiles from a copy of nothing but that folder: no other file is needed.
    copy = tmp_path / "assets"
    shutil.copytree(root, copy)
    import mujoco

    m = mujoco.MjModel.from_xml_string(scene_xml(copy))
    names = {m.joint(i).name for i in range(m.njnt)}
    assert {"goal_slidey", "knob_Joint_1", "black_mug_x", "black_mug_y", "white_mug_x", "white_mug_y",
            "r_close", "l_close"} <= names
    assert m.nq == 15 and m.nmocap == 1 and m.nu == 2  # as LOReL's model: 7 arm + 2 fingers + 6 object
    assert m.camera(CAMERA).id >= 0


def test_model_tweaks():
    m = build_model()
    assert m.dof_damping[m.joint("goal_slidey").dofadr[0]] == 20.0
    assert m.dof_damping[m.joint("black_mug_x").dofadr[0]] == 200.0
    weld = m.equality("mocap_weld").id
    np.testing.assert_array_equal(m.eq_data[weld, 3:7], [0, 0, 0, -1])


def test_state_layout(env):
    obs, state = env.reset(0)
    assert obs.shape == (STATE_DIM,) == env.observation_shape and obs.dtype == np.float32
    assert len(STATE_LAYOUT) == STATE_DIM == 15
    d = env.data
    q = {n: d.qpos[env.model.joint(n).qposadr[0]] for n in ("goal_slidey", "knob_Joint_1", "black_mug_x",
                                                             "black_mug_y", "white_mug_x", "white_mug_y")}
    assert state[4] == pytest.approx(q["goal_slidey"]) and state[5] == pytest.approx(q["knob_Joint_1"])
    for name, sl in MUG_SLICES.items():  # slide joints whose qpos is the world position
        assert state[sl][:2] == pytest.approx([q[f"{name}_x"], q[f"{name}_y"]], abs=1e-6)
    np.testing.assert_allclose(state[:3], d.body("hand").xpos, atol=1e-6)
    assert 0.9 <= state[3] <= 1.0  # reset leaves the gripper open
    np.testing.assert_allclose(state[TARGET], d.mocap_pos[0], atol=1e-6)


def test_target_is_the_commanded_position(env):
    """The target moves by ACTION_SCALE × action at once (clipped to the hand box); the hand lags."""
    _, s0 = env.reset(3)
    s1 = env.step(np.array([0.5, 0.0, 0.0, 0.0])).state
    assert s1[TARGET] == pytest.approx(s0[TARGET] + [0.5 * ACTION_SCALE, 0, 0], abs=1e-6)
    assert 0 < s1[0] - s0[0] < 0.5 * 0.5 * ACTION_SCALE  # the hand has not caught up
    for _ in range(4):
        s = env.step(np.array([1.0, 0.0, 0.0, 0.0])).state
    assert s[TARGET][0] == pytest.approx(HAND_HIGH[0])


def test_reset_ranges(env):
    states = np.array([env.reset(s)[1] for s in range(40)])
    tol = 0.01  # the hand may nudge an object during the 100 settling steps, as in LOReL
    assert states[:, 4].min() >= -0.09 - tol and states[:, 4].max() <= tol
    assert np.abs(states[:, 5]).max() <= math.pi / 4 + tol
    assert states[:, 5].std() > 0.2
    for sl in MUG_SLICES.values():
        assert np.all(np.abs(states[:, sl][:, 0] + 0.2) <= 0.1 + tol)
        assert np.all(np.abs(states[:, sl][:, 1] - 0.65) <= 0.1 + tol)
    assert np.all(np.linalg.norm(states[:, 6:8] - states[:, 9:11], axis=1) > 0.065)
    # the hand: (0, 0.5) or (−0.2, 0.65) ± 0.05, both at 7 cm
    home = np.linalg.norm(states[:, :2] - [0.0, 0.5], axis=1) < 0.01
    near = np.all(np.abs(states[:, :2] - [-0.2, 0.65]) <= 0.05 + tol, axis=1)
    assert np.all(home | near) and 5 < home.sum() < 35


def test_eval_start_ranges(env):
    for name, motion in TASKS.items():
        for r in range(4):
            rng = np.random.default_rng([9, r])
            joints, hand = eval_init((motion,), rng)
            _, s = env.reset_for_eval(rng, joints, hand)
            if name == "open drawer":
                assert -0.05 - 0.005 <= s[4] <= 0.005
            elif name == "close drawer":
                assert -0.15 - 0.005 <= s[4] <= -0.05 + 0.005
            elif "faucet" in name:
                assert abs(s[5]) <= math.pi / 5 + 0.01
            else:
                xy = s[MUG_SLICES[motion.obj]][:2]
                assert np.all(np.abs(xy - [-0.2, 0.65]) <= 0.05 + 0.005), (name, xy)
            want = HAND_MUG_TASK if "mug" in name else HAND_OTHER_TASK
            np.testing.assert_allclose(s[:3], want, atol=0.01)


def test_determinism():
    a, b = LorelEnv("image"), LorelEnv("image")
    try:
        oa, sa = a.reset(7)
        ob, sb = b.reset(7)
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_array_equal(oa, ob)
        actions = np.random.default_rng(0).uniform(-1, 1, (10, 4))
        for act in actions:
            ra, rb = a.step(act), b.step(act)
            np.testing.assert_array_equal(ra.state, rb.state)
            np.testing.assert_array_equal(ra.observation, rb.observation)
        assert not np.array_equal(a.reset(8)[1], sa)
    finally:
        a.close()
        b.close()


def test_action_semantics(env):
    env.reset(3)
    mocap = env.data.mocap_pos[0].copy()
    env.step(np.array([0.5, -0.25, 0.0, 1.0]))
    np.testing.assert_allclose(env.data.mocap_pos[0], np.clip(mocap + [0.1, -0.05, 0.0], HAND_LOW, HAND_HIGH))
    assert ACTION_SCALE == 0.2
    for _ in range(15):  # the mocap stays in the hand box whatever the action
        env.step(np.array([5.0, 5.0, 5.0, -1.0]))
    np.testing.assert_allclose(env.data.mocap_pos[0], HAND_HIGH)
    state = env.state()
    assert np.all(state[:3] <= HAND_HIGH + 0.03)
    assert state[3] > 0.9  # grip −1 opens
    for _ in range(10):
        env.step(np.array([0.0, 0.0, 0.0, 1.0]))
    assert env.state()[3] < state[3] - 0.25  # grip +1 closes (the fingers are slow: armature 100)


def _centroid(env, body: str) -> np.ndarray:
    """The (row, column) centroid of ``body``'s pixels in a 64² segmentation render."""
    import mujoco

    r = mujoco.Renderer(env.model, 64, 64)
    try:
        r.enable_segmentation_rendering()
        r.update_scene(env.data, camera=CAMERA)
        seg = r.render()
    finally:
        r.close()
    bid = env.model.body(body).id
    geoms = [g for g in range(env.model.ngeom) if env.model.geom_bodyid[g] == bid]
    mask = np.isin(seg[..., 0], geoms) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    assert mask.sum() > 10, f"{body} is not visible"
    return np.argwhere(mask).mean(axis=0)


def test_right_and_down_are_image_directions(env):
    import mujoco

    env.reset(0)
    q = env.data.qpos
    bx = env.model.joint("black_mug_x").qposadr[0]
    wy = env.model.joint("white_mug_y").qposadr[0]
    # put the mugs apart and away from the hand, then move each along its task's axis
    q[bx], q[bx + 1] = -0.25, 0.62
    q[wy - 1], q[wy] = -0.12, 0.62
    mujoco.mj_forward(env.model, env.data)
    black0, white0 = _centroid(env, "black_mug"), _centroid(env, "white_mug")
    q[bx] -= 0.05  # "move black mug right": x decreases
    q[wy] += 0.05  # "move white mug down": y increases
    mujoco.mj_forward(env.model, env.data)
    black1, white1 = _centroid(env, "black_mug"), _centroid(env, "white_mug")
    assert black1[1] - black0[1] > 2.0  # columns grow: right in the image
    assert white1[0] - white0[0] > 2.0  # rows grow: down in the image


def test_image_observations():
    e = LorelEnv("image", size=64)
    try:
        obs, state = e.reset(1)
        assert obs.shape == (64, 64, 3) == e.observation_shape and obs.dtype == np.uint8
        assert len(np.unique(obs.reshape(-1, 3), axis=0)) > 50
        assert e.render(96).shape == (96, 96, 3)
        assert state.shape == (STATE_DIM,)
    finally:
        e.close()
    with pytest.raises(ValueError, match="observation"):
        LorelEnv("depth")
