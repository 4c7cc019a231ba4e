"""Python client for the SkillDiffuser policy server.

- :class:`PolicyClient` talks to ``skilldiffuser serve`` over gRPC; :class:`ServerPolicy` is a
  served model as a policy for a Gymnasium loop (``action, info = policy(observation)``).
- :mod:`skilldiffuser_client.envs` builds Meta-World MT10 environments (state or image observations)
  and the LOReL-style tabletop (:mod:`skilldiffuser_client.envs.lorel`); importing this package
  registers them with Gymnasium as ``skilldiffuser/MetaWorldMT10-v0`` and ``skilldiffuser/LorelSawyer-v0``.
- :mod:`skilldiffuser_client.collect` writes demonstration datasets that ``skilldiffuser train`` reads.
- :mod:`skilldiffuser_client.evaluate` (MT10) and :mod:`skilldiffuser_client.evaluate_lorel` run
  episodes against a server and report success rates.
"""

from . import envs  # noqa: F401 — registers the Gymnasium environments
from .client import Episode, PlanResult, PolicyClient, PolicyInfo
from .policy import ServerPolicy

__all__ = ["Episode", "PlanResult", "PolicyClient", "PolicyInfo", "ServerPolicy"]
__version__ = "0.1.0"
