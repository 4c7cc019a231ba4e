"""System-test fixtures: a tiny model trained on real MT10 demonstrations by the real binary,
served by the real server, and one MT10 benchmark for the evaluations.

The binary is ``$SKILLDIFFUSER_BIN`` or ``<repo>/target/release/skilldiffuser`` (``cargo build
--release``); the language encoder must be installed (``scripts/setup-encoder.sh``).
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import signal
import socket
import subprocess
import time
from dataclasses import dataclass

import pytest

from skilldiffuser_client import PolicyClient

REPO = pathlib.Path(__file__).resolve().parents[2]
TASKS = ("reach-v3", "drawer-open-v3")

# A network small enough to train in seconds on a CPU.
TINY_CONFIG = {
    "model": {
        "horizon": 4,
        "replan_every": 3,
        "skill_predictor": {"dim": 32, "heads": 4, "mlp_dim": 64, "context": 4, "skill_dim": 32,
                            "dropout": 0.0, "max_timestep": 512},
        "vq": {"num_codes": 8, "code_dim": 8},
        "unet": {"dim": 32, "dim_mults": [1, 2]},
        "diffusion": {"schedule": {"timesteps": 20}, "sampler": {"kind": "ddim", "steps": 5}},
        "inverse_dynamics": {"hidden_dim": 64},
    },
    "training": {"steps": 100, "batch_size": 16, "checkpoint_every": 0},
}


@dataclass(frozen=True)
class Served:
    """The session's trained model and the server serving it."""

    address: str
    tasks: tuple[str, ...]
    checkpoint: pathlib.Path
    data: pathlib.Path
    binary: pathlib.Path
    process: subprocess.Popen


def run(cmd: list, timeout: float = 600) -> subprocess.CompletedProcess:
    """Runs a command; on failure the test fails with its output."""
    r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout)
    if r.returncode != 0:
        pytest.fail(f"{' '.join(map(str, cmd))} exited {r.returncode}\n"
                    f"--- stdout\n{r.stdout}\n--- stderr\n{r.stderr}")
    return r


def free_port() -> int:
    """A TCP port nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def free_address():
    """A loopback ``host:port`` nothing listens on right now (:func:`free_port`), for a test that
    starts servers at an address of its choosing."""
    return lambda: f"127.0.0.1:{free_port()}"


@pytest.fixture(scope="session")
def binary() -> pathlib.Path:
    """The ``skilldiffuser`` release binary."""
    path = pathlib.Path(os.environ.get("SKILLDIFFUSER_BIN", REPO / "target" / "release" / "skilldiffuser"))
    if not path.is_file():
        pytest.fail(f"no skilldiffuser binary at {path}: run `cargo build --release` "
                    "or set SKILLDIFFUSER_BIN")
    return path


@pytest.fixture(scope="session")
def run_command():
    """:func:`run`, for the tests."""
    return run


@pytest.fixture(scope="session")
def tiny_config(tmp_path_factory) -> pathlib.Path:
    """The tiny training config as a file."""
    path = tmp_path_factory.mktemp("config") / "tiny.json"
    path.write_text(json.dumps(TINY_CONFIG))
    return path


@contextlib.contextmanager
def serving(binary: pathlib.Path, checkpoint: pathlib.Path, workdir: pathlib.Path,
            address: str | None = None, args: tuple = (), client_args: dict | None = None,
            env: dict | None = None):
    """``skilldiffuser serve`` on ``address`` (default: a free loopback port) until SERVING; yields
    (address, process) and stops it with SIGTERM, failing the test unless it exits 0. The log is
    ``workdir/serve.log``. ``args`` are more flags for ``serve`` and ``env`` more environment
    variables; ``client_args`` are the PolicyClient arguments that reach its health check (TLS)."""
    address = address or f"127.0.0.1:{free_port()}"
    log_path = workdir / "serve.log"
    log = log_path.open("w")
    proc = subprocess.Popen([str(binary), "serve", "--checkpoint", str(checkpoint), "--addr", address,
                             "--metrics-addr", "off", *map(str, args)], stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, **(env or {})})
    try:
        client = PolicyClient(address, **(client_args or {}))
        deadline = time.monotonic() + 120
        while True:
            if proc.poll() is not None:
                pytest.fail(f"skilldiffuser serve exited {proc.returncode}:\n{log_path.read_text()}")
            try:
                client.wait_ready(timeout=1)
                break
            except TimeoutError:
                if time.monotonic() > deadline:
                    pytest.fail(f"server not SERVING after 120 s:\n{log_path.read_text()}")
        client.close()
        yield address, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                rc = None
        else:
            rc = proc.returncode
        log.close()
    assert rc == 0, f"skilldiffuser serve exited {rc} on SIGTERM:\n{log_path.read_text()}"


@pytest.fixture(scope="session")
def serve():
    """:func:`serving`, for the tests."""
    return serving


@pytest.fixture(scope="session")
def served(binary, tiny_config, tmp_path_factory):
    """Collects 3 expert episodes of 2 MT10 tasks, trains the tiny model, serves it."""
    from skilldiffuser_client.collect import CollectConfig, collect_mt10

    tmp = tmp_path_factory.mktemp("served")
    counts = collect_mt10(CollectConfig(out=tmp / "data", episodes_per_task=3, tasks=TASKS, workers=2))
    assert all(c["success"] > 0 for c in counts.values()), counts
    run([binary, "train", "--data", tmp / "data", "--out", tmp / "model", "--config", tiny_config, "--quiet"])
    with serving(binary, tmp / "model", tmp) as (address, proc):
        yield Served(address, TASKS, tmp / "model", tmp / "data", binary, proc)


@pytest.fixture
def client(served):
    """A connection to the session's server."""
    with PolicyClient(served.address) as c:
        yield c


@pytest.fixture(scope="session")
def eval_benchmark():
    """The evaluation benchmark of seed 0 (``MT10(1000)``), shared with in-process evaluations."""
    from skilldiffuser_client.evaluate import cached_benchmark

    return cached_benchmark(1000)
