"""Environments the evaluation and collection commands run: Meta-World MT10 (state or image), and the
LOReL-style tabletop (:mod:`.lorel`, imported on its own: it is not re-exported here).

Importing this package registers both with Gymnasium (when it is installed) as
:data:`MT10_ENV_ID` and :data:`LOREL_ENV_ID` (:mod:`.metaworld_gym`, :mod:`.lorel_gym`); the entry
points are strings, so nothing heavy is imported until ``gymnasium.make``.
"""

from . import lorel as _lorel
from .metaworld import MAX_STEPS as _MT10_MAX_STEPS
from .metaworld import MT10_INSTRUCTIONS, MT10_TASKS, Mt10Env, make_mt10, scripted_expert

__all__ = ["LOREL_ENV_ID", "MT10_ENV_ID", "MT10_INSTRUCTIONS", "MT10_TASKS", "Mt10Env", "make_mt10",
           "register_envs", "scripted_expert"]

MT10_ENV_ID = "skilldiffuser/MetaWorldMT10-v0"
LOREL_ENV_ID = "skilldiffuser/LorelSawyer-v0"


def register_envs() -> None:
    """Registers :data:`MT10_ENV_ID` and :data:`LOREL_ENV_ID` with Gymnasium (once; nothing without
    Gymnasium, which comes with the ``sim`` extra)."""
    try:
        import gymnasium  # noqa: PLC0415 — optional
    except ImportError:
        return
    for env_id, entry_point, steps in (
        (MT10_ENV_ID, "skilldiffuser_client.envs.metaworld_gym:MetaWorldMT10Env", _MT10_MAX_STEPS),
        (LOREL_ENV_ID, "skilldiffuser_client.envs.lorel_gym:LorelSawyerEnv", _lorel.MAX_STEPS),
    ):
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=entry_point, max_episode_steps=steps)


register_envs()
