"""TLS, mTLS and API keys end to end: the real server with certificates made here (a CA, a server
certificate for 127.0.0.1/localhost, client certificates of that CA and of another), the Python
client, ``skilldiffuser health`` (the container probe) and ``skilldiffuser-eval``'s connection flags."""

from __future__ import annotations

import json
import pathlib
import shutil
import subprocess
from dataclasses import dataclass

import grpc
import numpy as np
import pytest

from skilldiffuser_client import PolicyClient, cli
from skilldiffuser_client._pb import policy_pb2 as pb
from skilldiffuser_client.client import observation_message
from skilldiffuser_client.envs import MT10_INSTRUCTIONS

INSTRUCTION = MT10_INSTRUCTIONS["reach-v3"]
UNAUTHENTICATED = "this call needs a valid API key: authorization: Bearer <key>"
KEYS = ("key-one", "key-two")
SERVER_EXT = ("basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=serverAuth\n"
              "subjectAltName=IP:127.0.0.1,DNS:localhost\n")
CLIENT_EXT = "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature\nextendedKeyUsage=clientAuth\n"


@dataclass(frozen=True)
class Pki:
    """PEM files in ``dir``: ``ca``, ``server`` (of ca), ``client`` (of ca), ``rogue-ca`` and
    ``rogue-client`` (of rogue-ca); ``NAME.pem`` the certificate, ``NAME.key`` its key."""

    dir: pathlib.Path

    def path(self, name: str) -> pathlib.Path:
        return self.dir / name

    def read(self, name: str) -> bytes:
        return (self.dir / name).read_bytes()


def _openssl(d: pathlib.Path, *args: str) -> None:
    r = subprocess.run(["openssl", *args], cwd=d, capture_output=True, text=True)
    assert r.returncode == 0, f"openssl {' '.join(args)}:\n{r.stderr}"


def _key_and_request(d: pathlib.Path, name: str, *x509: str) -> None:
    _openssl(d, "req", *x509, "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem" if x509 else f"{name}.csr",
             "-days", "2", "-subj", f"/CN=skilldiffuser test {name}")


def _signed(d: pathlib.Path, name: str, ca: str, ext: str) -> None:
    _key_and_request(d, name)
    (d / f"{name}.ext").write_text(ext)
    _openssl(d, "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-days", "2", "-sha256", "-extfile", f"{name}.ext", "-out", f"{name}.pem")


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Pki:
    if shutil.which("openssl") is None:
        pytest.fail("the openssl command makes these tests' certificates; install it")
    d = tmp_path_factory.mktemp("pki")
    for ca in ("ca", "rogue-ca"):
        _key_and_request(d, ca, "-x509")
    _signed(d, "server", "ca", SERVER_EXT)
    _signed(d, "client", "ca", CLIENT_EXT)
    _signed(d, "rogue-client", "rogue-ca", CLIENT_EXT)
    return Pki(d)


def _tls_args(pki: Pki) -> tuple:
    return ("--tls-cert", pki.path("server.pem"), "--tls-key", pki.path("server.key"))


def _obs(t: int) -> np.ndarray:
    return np.linspace(-0.5, 0.5, 39, dtype=np.float32) + 0.01 * t


def _episodes(c: PolicyClient) -> None:
    """Info, a unary and a stream episode of 3 steps each."""
    assert c.info().observation_shape == (39,)
    for stream in (False, True):
        with c.episode(INSTRUCTION, seed=2, stream=stream) as ep:
            assert [ep.plan(_obs(t)).step for t in range(3)] == [0, 1, 2]


def _refused(c: PolicyClient) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as e:
        c.info()
    return e.value


def _health(binary: pathlib.Path, address: str, *flags) -> subprocess.CompletedProcess:
    """``skilldiffuser health`` against ``address``, outside the test's environment variables."""
    return subprocess.run([str(binary), "health", "--addr", address, *map(str, flags)],
                          capture_output=True, text=True, timeout=30, env={"PATH": "/usr/bin:/bin"})


def test_tls(served, serve, pki, tmp_path):
    tls = dict(root_certificates=pki.read("ca.pem"))
    args = _tls_args(pki)
    with serve(served.binary, served.checkpoint, tmp_path, args=args, client_args=tls) as (address, _):
        with PolicyClient(address, **tls) as c:
            _episodes(c)
        # Plaintext to the TLS port, or a client that trusts another CA: no connection.
        refused = {"plaintext": {}, "another CA": dict(root_certificates=pki.read("rogue-ca.pem"))}
        for name, kwargs in refused.items():
            with PolicyClient(address, timeout=5, **kwargs) as c:
                assert _refused(c).code() == grpc.StatusCode.UNAVAILABLE, name
        # localhost is in the certificate too.
        with PolicyClient(address.replace("127.0.0.1", "localhost"), **tls) as c:
            c.info()
        ok = _health(served.binary, address, "--tls-ca", pki.path("ca.pem"))
        assert ok.returncode == 0 and ok.stdout.strip() == "SERVING", ok.stderr
        assert _health(served.binary, address).returncode != 0


def test_mtls_refuses_clients_without_a_certificate_of_its_ca(served, serve, pki, tmp_path):
    args = (*_tls_args(pki), "--tls-client-ca", pki.path("ca.pem"))
    mtls = dict(root_certificates=pki.read("ca.pem"), certificate_chain=pki.read("client.pem"),
                private_key=pki.read("client.key"))
    with serve(served.binary, served.checkpoint, tmp_path, args=args, client_args=mtls) as (address, _):
        with PolicyClient(address, **mtls) as c:
            _episodes(c)
        refused = {
            "no client certificate": dict(root_certificates=pki.read("ca.pem")),
            "a certificate of another CA": dict(root_certificates=pki.read("ca.pem"),
                                                certificate_chain=pki.read("rogue-client.pem"),
                                                private_key=pki.read("rogue-client.key")),
        }
        for name, kwargs in refused.items():
            with PolicyClient(address, timeout=5, **kwargs) as c:
                assert _refused(c).code() == grpc.StatusCode.UNAVAILABLE, name
            with PolicyClient(address, **kwargs) as c, pytest.raises(TimeoutError):
                c.wait_ready(timeout=2)
        with PolicyClient(address, **mtls) as c:  # the server is fine afterwards
            c.info()
        ca = ("--tls-ca", pki.path("ca.pem"))
        client = ("--tls-client-cert", pki.path("client.pem"), "--tls-client-key", pki.path("client.key"))
        ok = _health(served.binary, address, *ca, *client)
        assert ok.returncode == 0, ok.stderr
        assert _health(served.binary, address, *ca).returncode != 0


def test_api_key_with_tls(served, serve, pki, tmp_path, eval_benchmark, monkeypatch):
    tls = dict(root_certificates=pki.read("ca.pem"))
    env = {"SKILLDIFFUSER_API_KEY": ",".join(KEYS)}  # the environment's comma-separated list
    with serve(served.binary, served.checkpoint, tmp_path, args=_tls_args(pki), env=env,
               client_args=tls) as (address, _):  # health is open: the readiness wait sent no key
        for key in (None, "key-three", "key-one-"):
            with PolicyClient(address, api_key=key, **tls) as c:
                err = _refused(c)
                assert (err.code(), err.details()) == (grpc.StatusCode.UNAUTHENTICATED, UNAUTHENTICATED), key
                with pytest.raises(grpc.RpcError) as e, c.episode(INSTRUCTION, stream=True) as ep:
                    ep.plan(_obs(0))
                assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with PolicyClient(address, api_key="key-two", **tls) as c:
            _episodes(c)
        # An episode is its key's: NOT_FOUND for the other key, found by the same key on another
        # connection.
        one, two, one_again = (PolicyClient(address, api_key=k, **tls)
                               for k in ("key-one", "key-two", "key-one"))
        with one, two, one_again, one.episode(INSTRUCTION, seed=4) as ep:
            assert ep.plan(_obs(0)).step == 0
            req = pb.PlanRequest(episode_id=ep.episode_id, observation=observation_message(_obs(1)))
            with pytest.raises(grpc.RpcError) as e:
                two._stub.Plan(req, timeout=30)
            assert e.value.code() == grpc.StatusCode.NOT_FOUND
            assert one_again._stub.Plan(req, timeout=30).step == 1
        # skilldiffuser-eval connects with --api-key and --tls-ca, its worker processes too.
        for name in ("SKILLDIFFUSER_API_KEY", "SKILLDIFFUSER_TLS_CA"):  # eval_main sets them: undone after
            monkeypatch.setenv(name, "")
            monkeypatch.delenv(name)
        out = tmp_path / "eval"
        rc = cli.eval_main(["mt10", "--server", address, "--api-key", "key-one", "--tls-ca",
                            str(pki.path("ca.pem")), "--episodes", "2", "--seeds", "0", "--tasks", "reach-v3",
                            "--workers", "2", "--max-steps", "3", "--ddim-steps", "2", "--out", str(out)])
        assert rc == 0
        assert json.loads((out / "results.json").read_text())["tasks"]["reach-v3"]["n"] == 2


def test_closed_health_needs_the_key(served, serve, pki, tmp_path):
    keyed = dict(root_certificates=pki.read("ca.pem"), api_key="key-one")
    args = (*_tls_args(pki), "--api-key", "key-one", "--auth-health")
    with serve(served.binary, served.checkpoint, tmp_path, args=args, client_args=keyed) as (address, _):
        with PolicyClient(address, root_certificates=pki.read("ca.pem")) as c, pytest.raises(TimeoutError):
            c.wait_ready(timeout=1)
        ca = ("--tls-ca", pki.path("ca.pem"))
        assert _health(served.binary, address, *ca).returncode != 0
        ok = _health(served.binary, address, *ca, "--api-key", "key-one")
        assert ok.returncode == 0, ok.stderr
