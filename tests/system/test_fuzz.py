"""Fuzzing the real server's request decoding and validation: random and mutated PlanRequests
(bytes flipped, cut, inserted; fields set to hostile values), mutated PNGs and PNGs that claim huge
sizes. Every call must end with a status from the documented set (README "Errors"), a reply must
be finite, and the server must keep serving a normal episode afterwards."""

from __future__ import annotations

import pathlib
import struct
import zlib

import grpc
import numpy as np
import pytest

from skilldiffuser_client import PolicyClient
from skilldiffuser_client._pb import policy_pb2 as pb

# What a caller can get for a bad request; INTERNAL, UNKNOWN or UNAVAILABLE would be a bug.
DOCUMENTED = {grpc.StatusCode.OK, grpc.StatusCode.INVALID_ARGUMENT, grpc.StatusCode.OUT_OF_RANGE,
              grpc.StatusCode.NOT_FOUND, grpc.StatusCode.ALREADY_EXISTS, grpc.StatusCode.ABORTED,
              grpc.StatusCode.RESOURCE_EXHAUSTED, grpc.StatusCode.DEADLINE_EXCEEDED}
HOSTILE_FLOATS = [np.nan, np.inf, -np.inf, 1e38, -3.4e38, 1e-45, 0.0, -0.0, 1e6, 7.0]


def raw_call(channel: grpc.Channel, method: str, body: bytes) -> tuple[grpc.StatusCode, bytes | None]:
    """One unary call of ``method`` with ``body`` as the request's bytes, as is."""
    call = channel.unary_unary(f"/skilldiffuser.v1.Policy/{method}",
                               request_serializer=lambda b: b, response_deserializer=lambda b: b)
    try:
        return grpc.StatusCode.OK, call(body, timeout=30)
    except grpc.RpcError as e:
        return e.code(), None


def mutate(rng: np.random.Generator, data: bytes) -> bytes:
    """``data`` with a few bytes flipped, cut, inserted or repeated."""
    b = bytearray(data)
    for _ in range(rng.integers(1, 6)):
        op = rng.integers(5)
        i = int(rng.integers(len(b) + 1))
        if op == 0 and b:
            b[min(i, len(b) - 1)] ^= 1 << int(rng.integers(8))
        elif op == 1:
            del b[i:i + int(rng.integers(1, 16))]
        elif op == 2:
            b[i:i] = rng.bytes(int(rng.integers(1, 16)))
        elif op == 3 and b:
            b[i:i] = b[max(0, i - 8):i] * int(rng.integers(1, 50))
        else:
            b = b[:i]
    return bytes(b)


def hostile_request(rng: np.random.Generator, episode_id: str, dim: int) -> pb.PlanRequest:
    """A well-formed message with hostile field values."""
    values = rng.uniform(-1, 1, int(rng.choice([0, 1, dim - 1, dim, dim + 1, 4 * dim]))).astype(np.float32)
    if values.size and rng.random() < 0.5:
        values[rng.integers(values.size)] = rng.choice(HOSTILE_FLOATS)
    req = pb.PlanRequest(episode_id=rng.choice([episode_id, "", "x" * 5000, "é\u0000\U0001F600", "ep-0"]),
                         observation=pb.Observation(state=pb.StateVector(values=values.tolist())),
                         force_replan=bool(rng.random() < 0.3))
    if rng.random() < 0.3:
        req.instruction = rng.choice(["", "open the drawer", "a" * 100_000, "\u202e" * 300, "reach " * 2000])
    if rng.random() < 0.3:
        req.seed = int(rng.integers(0, 2**63))
    if rng.random() < 0.3:
        steps = int(rng.choice([0, 1, 7, 10**6, 2**32 - 1]))
        getattr(req.sampler, str(rng.choice(["ddpm", "ddim"]))).steps = steps
    return req


def check(code: grpc.StatusCode, reply: bytes | None, what: str) -> None:
    assert code in DOCUMENTED, f"{what}: {code}"
    if reply is not None:
        r = pb.PlanResponse.FromString(reply)
        assert np.isfinite(r.action).all() and np.isfinite(r.planned_latents.data).all(), what


def still_serving(address: str, obs: np.ndarray) -> None:
    with PolicyClient(address) as client, client.episode("reach the goal point", seed=1) as ep:
        assert [ep.plan(obs).step for _ in range(3)] == [0, 1, 2]


def test_fuzzed_state_requests(served):
    rng = np.random.default_rng(20261217)
    dim = 39
    obs = np.zeros(dim, np.float32)
    with PolicyClient(served.address) as client:
        channel = client._channel  # episodes belong to the connection that started them
        episode = client.episode("reach the goal point", seed=3)
        valid = pb.PlanRequest(episode_id=episode.episode_id,
                               observation=pb.Observation(state=pb.StateVector(values=obs.tolist())))
        seen: dict[grpc.StatusCode, int] = {}
        for i in range(400):
            kind = i % 4
            if kind == 0:
                body = mutate(rng, valid.SerializeToString())
            elif kind == 1:
                body = hostile_request(rng, episode.episode_id, dim).SerializeToString()
            elif kind == 2:
                body = mutate(rng, hostile_request(rng, episode.episode_id, dim).SerializeToString())
            else:
                body = rng.bytes(int(rng.integers(0, 300)))
            method = "Plan" if i % 10 else str(rng.choice(["StartEpisode", "EndEpisode"]))
            code, reply = raw_call(channel, method, body)
            check(code, reply if method == "Plan" else None, f"{method} #{i} {body[:60]!r}")
            seen[code] = seen.get(code, 0) + 1
        invalid, ok = seen.get(grpc.StatusCode.INVALID_ARGUMENT, 0), seen.get(grpc.StatusCode.OK, 0)
        assert invalid > 50 and ok > 0, seen  # both the refusals and the accepted path are exercised
    assert served.process.poll() is None
    still_serving(served.address, obs)


def test_fuzzed_streams(served):
    rng = np.random.default_rng(7)
    obs = np.zeros(39, np.float32)
    valid = pb.PlanRequest(instruction="reach the goal point",
                           observation=pb.Observation(state=pb.StateVector(values=obs.tolist())))
    with grpc.insecure_channel(served.address) as channel:
        stream = channel.stream_stream("/skilldiffuser.v1.Policy/PlanStream",
                                       request_serializer=lambda b: b, response_deserializer=lambda b: b)
        for i in range(40):
            first = valid.SerializeToString() if i % 2 else mutate(rng, valid.SerializeToString())
            bodies = [first] + [mutate(rng, valid.SerializeToString()) for _ in range(3)]
            try:
                for reply in stream(iter(bodies), timeout=30):
                    check(grpc.StatusCode.OK, reply, f"stream #{i}")
                code = grpc.StatusCode.OK
            except grpc.RpcError as e:
                code = e.code()
            check(code, None, f"stream #{i} {first[:60]!r}")
    still_serving(served.address, obs)


def png(width: int, height: int, pixels: bytes, *, claim: tuple[int, int] | None = None) -> bytes:
    """A PNG (RGB8, no filter) of ``pixels``; ``claim`` writes other dimensions into its header."""
    w, h = claim or (width, height)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    rows = b"".join(b"\x00" + pixels[y * width * 3:(y + 1) * width * 3] for y in range(height))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


@pytest.fixture(scope="module")
def image_server(binary, serve, tmp_path_factory):
    checkpoint = pathlib.Path(__file__).resolve().parents[2] / "models" / "mt10-image"
    with serve(binary, checkpoint, tmp_path_factory.mktemp("fuzz-image")) as (address, proc):
        yield address, proc


def test_fuzzed_pngs(image_server):
    address, proc = image_server
    rng = np.random.default_rng(11)
    with PolicyClient(address) as client:
        channel = client._channel  # episodes belong to the connection that started them
        h, w, _ = client.info().observation_shape
        episode = client.episode("reach the goal point", seed=3)
        good = png(w, h, rng.bytes(w * h * 3))
        cases = [good,
                 png(w, h, rng.bytes(w * h * 3), claim=(100_000, 100_000)),
                 png(w, h, rng.bytes(w * h * 3), claim=(2**31 - 1, 1)),
                 png(w + 1, h, rng.bytes((w + 1) * h * 3)),
                 good[:40], b"\x89PNG\r\n\x1a\n", rng.bytes(500)]
        cases += [mutate(rng, good) for _ in range(40)]
        codes = []
        for i, data in enumerate(cases):
            req = pb.PlanRequest(episode_id=episode.episode_id, observation=pb.Observation(
                image=pb.Image(data=data, width=w, height=h, encoding=pb.Image.ENCODING_PNG)))
            code, reply = raw_call(channel, "Plan", req.SerializeToString())
            check(code, reply, f"png #{i}")
            codes.append(code)
        assert codes[0] == grpc.StatusCode.OK
        assert all(c == grpc.StatusCode.INVALID_ARGUMENT for c in codes[1:7]), codes[:7]
    assert proc.poll() is None
