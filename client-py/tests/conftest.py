"""Fixtures of the package's own tests (no server binary; the system tests that drive the real
server are in the repository's tests/system/)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def eval_benchmark():
    """The evaluation benchmark of seed 0 (``MT10(1000)``), shared with in-process evaluations."""
    from skilldiffuser_client.evaluate import cached_benchmark

    return cached_benchmark(1000)
