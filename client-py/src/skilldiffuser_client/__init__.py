"""Python client for the SkillDiffuser policy server.

- :class:`PolicyClient` talks to ``skilldiffuser serve`` over gRPC.
- :mod:`skilldiffuser_client.envs` builds Meta-World MT10 environments (state or image observations)
  and the LOReL-style tabletop (:mod:`skilldiffuser_client.envs.lorel`).
- :mod:`skilldiffuser_client.collect` writes demonstration datasets that ``skilldiffuser train`` reads.
- :mod:`skilldiffuser_client.evaluate` (MT10) and :mod:`skilldiffuser_client.evaluate_lorel` run
  episodes against a server and report success rates.
"""

from .client import Episode, PlanResult, PolicyClient, PolicyInfo

__all__ = ["Episode", "PlanResult", "PolicyClient", "PolicyInfo"]
__version__ = "0.1.0"
