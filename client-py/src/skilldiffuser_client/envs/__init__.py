"""Environments the evaluation and collection commands run: Meta-World MT10 (state or image), and the
LOReL-style tabletop (:mod:`.lorel`, imported on its own: it is not re-exported here)."""

from .metaworld import MT10_INSTRUCTIONS, MT10_TASKS, Mt10Env, make_mt10, scripted_expert

__all__ = ["MT10_INSTRUCTIONS", "MT10_TASKS", "Mt10Env", "make_mt10", "scripted_expert"]
