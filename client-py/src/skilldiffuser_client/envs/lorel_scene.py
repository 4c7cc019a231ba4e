"""The LOReL-style Sawyer scene, assembled at run time from the assets inside the installed metaworld.

LOReL's own model (``updated_new.xml``, MuJoCo 2.0) is not available; this is our own scene
description in its layout (paper-code-facts §G): metaworld's Sawyer with mocap control, a drawer
at (0.3, 0.6) turned so it opens towards −x (sunk 3 cm, see DRAWER_POS), a faucet at (−0.05, 0.8),
and a black and a white mug on x/y slide joints near (−0.2, 0.65), seen by a fixed camera from
(−0.45, 0.95, 0.45).

Nothing is copied: the MJCF below only *includes* metaworld's files by absolute path, resolved from
the installed package (``importlib``), and points ``meshdir``/``texturedir`` at its ``sawyer_xyz/``
folder, so the ``../objects/...`` and ``../textures/...`` paths inside those files resolve exactly
as they do for metaworld's own task files. The model compiles from a string: no files are written.

Two mugs cannot come from metaworld's ``mug.xml`` (it hard-codes body, geom and site names), so the
mug bodies are written here from the coffee machine's ``mug``/``handle`` meshes and materials.
"""

from __future__ import annotations

import functools
import importlib.util
import pathlib

import numpy as np

# Positions from LOReL's model (paper-code-facts §G), in world coordinates (metres).
# The drawer stands 3 cm into the table (LOReL's stood on it): metaworld 3's drawer handle is at
# 9 cm, and with LOReL's hand box (top 0.15 m) the 9 cm fingers could not clear it by more than
# 2 mm, so nothing could reach behind the handle to open the drawer. Sunk, the bar is at 6 cm.
DRAWER_POS = (0.3, 0.6, -0.03)
DRAWER_QUAT = (0.7071068, 0.0, 0.0, -0.7071068)  # −90° about z: the drawer slides out towards −x
FAUCET_POS = (-0.05, 0.8, 0.0)
MUG_HOME = (-0.2, 0.65)  # centre of both mugs' reset region
CAMERA_POS = (-0.45, 0.95, 0.45)
CAMERA_TARGET = (-0.1, 0.6, 0.0)  # LOReL's camera tracks a body placed here
CAMERA_FOVY = 45.0
CAMERA = "lorel"

# LOReL's joint damping: the mugs' slide joints 200 (they stop as soon as they are let go), the
# drawer 20 (metaworld's drawer.xml says 2).
MUG_DAMPING = 200.0
DRAWER_DAMPING = 20.0
# Stiffer joint limits for the drawer and the faucet than MuJoCo's default (0.02 s): the weld can
# pull harder than a default limit holds, and random play then dragged the drawer 8 cm past its
# 16 cm range; with 0.005 s it overshoots by ≤ 1.2 cm (measured over 6,000 random steps).
LIMIT_SOLREF = (0.005, 1.0)

# The mugs in the MJCF below: (body name, material from coffeemachine_dependencies.xml).
MUGS = (("black_mug", "cmblack"), ("white_mug", "cmwhite"))


def metaworld_assets() -> pathlib.Path:
    """``<site-packages>/metaworld/assets`` of the installed metaworld (found without importing it)."""
    spec = importlib.util.find_spec("metaworld")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("metaworld is not installed: pip install -e 'client-py[sim]'")
    root = pathlib.Path(next(iter(spec.submodule_search_locations))) / "assets"
    if not (root / "sawyer_xyz").is_dir():
        raise FileNotFoundError(f"{root} has no sawyer_xyz/ folder: not metaworld 3's asset layout")
    return root


def camera_xyaxes(pos=CAMERA_POS, target=CAMERA_TARGET) -> np.ndarray:
    """The camera's image-right and image-up axes (6 values, MJCF ``xyaxes``) for a camera at
    ``pos`` looking at ``target`` with a horizontal image-right axis (what MuJoCo's ``targetbody``
    mode computes; written out so the right/down mapping of docs/lorel.md is fixed in the model)."""
    fwd = np.subtract(target, pos, dtype=np.float64)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return np.concatenate([right, up])


def _vec(v) -> str:
    return " ".join(f"{x:.7g}" for x in v)


def _mug_body(name: str, material: str) -> str:
    # The slide joints' ``ref`` is the body position, so qpos of `<name>_x`/`_y` is the mug's world
    # x/y. Geometry offsets follow metaworld's mug.xml (visual meshes, two collision cylinders).
    x, y = MUG_HOME
    return f"""
    <body name="{name}" pos="{x} {y} 0" childclass="cm_base">
      <joint name="{name}_x" type="slide" axis="1 0 0" ref="{x}" limited="false" damping="{MUG_DAMPING}"/>
      <joint name="{name}_y" type="slide" axis="0 1 0" ref="{y}" limited="false" damping="{MUG_DAMPING}"/>
      <geom name="{name}_visual" mesh="mug" pos="0 0 0.034" material="{material}"/>
      <geom name="{name}_handle_visual" mesh="handle" euler="1.571 0 0" pos="0.039 0 0.047"
            material="{material}"/>
      <geom name="{name}_body" class="cm_col" type="cylinder" pos="0 0 0.035" size="0.028 0.033" mass="0.1"/>
      <geom name="{name}_handle" class="cm_col" type="cylinder" euler="1.57 0 0" pos="0.034 0 0.042"
            size="0.02 0.005" mass="0.01"/>
      <site name="{name}_site" pos="0 0 0.035" size="0.01" rgba="0 0 0 0"/>
    </body>"""


def scene_xml(assets: pathlib.Path | None = None) -> str:
    """The scene's MJCF, with metaworld's files included from ``assets`` (default: the installed
    package's)."""
    a = pathlib.Path(assets or metaworld_assets()).resolve()
    sx = a / "sawyer_xyz"
    deps = "\n".join(f'  <include file="{a}/objects/assets/{d}_dependencies.xml"/>'
                     for d in ("xyz_base", "drawer", "faucet", "coffeemachine"))
    mugs = "".join(_mug_body(n, m) for n, m in MUGS)
    return f"""<mujoco model="lorel_sawyer">
  <compiler meshdir="{sx}" texturedir="{sx}"/>
  <include file="{a}/scene/basic_scene.xml"/>
{deps}
  <worldbody>
    <include file="{a}/objects/assets/xyz_base.xml"/>
    <camera name="{CAMERA}" mode="fixed" pos="{_vec(CAMERA_POS)}" xyaxes="{_vec(camera_xyaxes())}"
            fovy="{CAMERA_FOVY}"/>
    <body name="drawer" pos="{_vec(DRAWER_POS)}" quat="{_vec(DRAWER_QUAT)}">
      <include file="{a}/objects/assets/drawer.xml"/>
    </body>
    <body name="faucetBase" pos="{_vec(FAUCET_POS)}">
      <include file="{a}/objects/assets/faucet.xml"/>
    </body>{mugs}
  </worldbody>
  <actuator>
    <position ctrllimited="true" ctrlrange="-1 1" joint="r_close" kp="400"/>
    <position ctrllimited="true" ctrlrange="-1 1" joint="l_close" kp="400"/>
  </actuator>
  <equality>
    <weld name="mocap_weld" body1="mocap" body2="hand" solref="0.02 1"/>
  </equality>
</mujoco>
"""


@functools.lru_cache(maxsize=1)
def _compiled_xml() -> str:
    return scene_xml()


def build_model(assets: pathlib.Path | None = None):
    """Compiles the scene (``mujoco.MjModel``; ~0.2 s) with LOReL's drawer damping, stiffer limits
    (:data:`LIMIT_SOLREF`) and metaworld's mocap weld: the weld's relative pose is the identity,
    so the hand follows the mocap body's position and orientation (metaworld's
    ``reset_mocap_welds``)."""
    import mujoco  # noqa: PLC0415 — heavy import, only when a scene is built

    model = mujoco.MjModel.from_xml_string(_compiled_xml() if assets is None else scene_xml(assets))
    drawer = model.joint("goal_slidey")
    model.dof_damping[drawer.dofadr[0]] = DRAWER_DAMPING
    for joint in ("goal_slidey", "knob_Joint_1"):
        model.jnt_solref[model.joint(joint).id] = LIMIT_SOLREF
    weld = model.equality("mocap_weld").id
    model.eq_data[weld, :] = 0.0
    model.eq_data[weld, 6] = -1.0  # relpose quaternion (−1, 0, 0, 0): the identity rotation
    model.eq_data[weld, 10] = 5.0  # torquescale, as metaworld sets it
    return model


def fast_rendering(model, size: int) -> None:
    """The fast headless settings of envs/metaworld.py (no shadow map, no reflections, no MSAA,
    an offscreen buffer of the image's size): ~15× faster on CPU llvmpipe."""
    model.light_castshadow[:] = 0
    model.mat_reflectance[:] = 0
    model.vis.quality.offsamples = 0
    model.vis.global_.offwidth = size
    model.vis.global_.offheight = size
