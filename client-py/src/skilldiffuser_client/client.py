"""The gRPC client: connect, wait for health, read the policy's spec, run episodes."""

from __future__ import annotations

import collections
import queue
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import grpc
import numpy as np

from ._pb import policy_pb2 as pb
from ._pb import policy_pb2_grpc as rpc

_HEALTH_SERVING = 1
#: Metadata header carrying the episode id on every call of an episode, so that a gRPC-aware
#: proxy can route all of an episode's unary calls to the replica that holds it
#: (deploy/k8s/envoy-config.yaml hashes it).
EPISODE_HEADER = "skilldiffuser-episode"
_TIMINGS = ("queue_ns", "encode_ns", "skill_ns", "denoise_ns", "inverse_ns", "total_ns")


@dataclass(frozen=True)
class PolicyInfo:
    """What the served model expects and returns (``GetPolicyInfo``)."""

    model_id: str
    checkpoint_sha256: str
    observation_kind: str
    observation_shape: tuple[int, ...]
    action_dim: int
    action_low: np.ndarray
    action_high: np.ndarray
    horizon: int
    replan_every: int
    num_skills: int
    training_instructions: list[str]
    raw: pb.PolicyInfo = field(repr=False)
    #: ``skill_diffuser``, or a baseline: ``lang_diffuser`` / ``flat_bc`` (``num_skills`` 0).
    planner: str = "skill_diffuser"
    #: The frozen image encoder (``""`` for state models).
    observation_encoder: str = ""


@dataclass(frozen=True)
class PlanResult:
    """One step's reply. ``planned_latents`` has shape ``(horizon, latent_dim)``."""

    action: np.ndarray
    skill: int
    replanned: bool
    planned_latents: np.ndarray
    step: int
    seed: int
    timing_ns: dict[str, int]


class _CallDetails(collections.namedtuple("_CallDetails", ("method", "timeout", "metadata", "credentials",
                                                          "wait_for_ready", "compression")),
                   grpc.ClientCallDetails):
    pass


class _ApiKey(grpc.UnaryUnaryClientInterceptor, grpc.UnaryStreamClientInterceptor,
              grpc.StreamUnaryClientInterceptor, grpc.StreamStreamClientInterceptor):
    """Adds ``authorization: Bearer <key>`` to every call (unary, streams, health) beside the
    call's own metadata. Metadata rather than call credentials: grpc refuses call credentials on
    a channel without TLS, and a server on loopback may take keys without TLS."""

    def __init__(self, key: str):
        self._header = ("authorization", f"Bearer {key}")

    def _details(self, d: Any) -> _CallDetails:
        return _CallDetails(d.method, d.timeout, (*(d.metadata or ()), self._header), d.credentials,
                            d.wait_for_ready, d.compression)

    def intercept_unary_unary(self, continuation: Any, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation: Any, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation: Any, details: Any, requests: Any) -> Any:
        return continuation(self._details(details), requests)

    def intercept_stream_stream(self, continuation: Any, details: Any, requests: Any) -> Any:
        return continuation(self._details(details), requests)


def observation_message(obs: np.ndarray) -> pb.Observation:
    """A state vector ``(D,)`` float or an image ``(H, W, 3)`` uint8, as the API's Observation."""
    obs = np.asarray(obs)
    if obs.dtype == np.uint8 and obs.ndim == 3:
        h, w, _ = obs.shape
        return pb.Observation(image=pb.Image(data=obs.tobytes(), width=w, height=h))
    return pb.Observation(state=pb.StateVector(values=obs.astype(np.float32).ravel().tolist()))


def _result(r: pb.PlanResponse) -> PlanResult:
    lat = r.planned_latents
    t = r.timing
    return PlanResult(
        action=np.asarray(r.action, dtype=np.float32),
        skill=r.skill.index,
        replanned=r.skill.replanned,
        planned_latents=np.asarray(lat.data, dtype=np.float32).reshape(tuple(lat.shape)),
        step=r.step,
        seed=r.seed,
        timing_ns={k: getattr(t, k) for k in _TIMINGS},
    )


class Episode:
    """One episode on the server; use as a context manager (it ends the episode on exit).

    ``stream=True`` runs the episode over one bidirectional ``PlanStream`` (lower per-step latency);
    otherwise each :meth:`plan` is a unary ``Plan`` call.
    """

    def __init__(self, client: PolicyClient, instruction: str, seed: int | None, stream: bool,
                 episode_id: str = ""):
        self._client = client
        self.instruction = instruction
        self.stream = stream
        self._first = True
        self._closed = False
        #: Times the episode was started again because its server no longer held it.
        self.restarts = 0
        # Chosen here, not by the server, so that even StartEpisode carries the routing header.
        self.episode_id = episode_id or f"py-{uuid.uuid4().hex}"
        self._metadata = ((EPISODE_HEADER, self.episode_id),)
        self.seed = seed
        if stream:
            self._requests: queue.Queue = queue.Queue()
            self._replies = client._stub.PlanStream(iter(self._requests.get, None),
                                                    metadata=self._metadata)
        else:
            self._start()

    def _start(self) -> None:
        req = pb.StartEpisodeRequest(episode_id=self.episode_id, instruction=self.instruction)
        if self.seed is not None:
            req.seed = self.seed
        r = self._client._stub.StartEpisode(req, timeout=self._client.timeout, metadata=self._metadata)
        self.seed = r.seed

    def plan(self, observation: np.ndarray, *, force_replan: bool = False,
             ddim_steps: int | None = None, instruction: str | None = None) -> PlanResult:
        """The action for ``observation`` (and the skill and plan behind it).

        ``instruction`` replaces the episode's instruction from this step on (``PlanRequest.
        instruction``): a different one makes the server replan at this step, choosing the skill
        for it; ``None`` (or the current one) keeps the episode's instruction.
        """
        req = pb.PlanRequest(episode_id=self.episode_id, observation=observation_message(observation),
                             force_replan=force_replan)
        if ddim_steps is not None:
            req.sampler.ddim.steps = ddim_steps
        if instruction is not None and instruction != self.instruction:
            req.instruction = self.instruction = instruction
        if not self.stream:
            return self._unary_plan(req)
        if self._first:
            req.instruction = self.instruction
            if self.seed is not None:
                req.seed = self.seed
            self._first = False
        self._requests.put(req)
        return _result(next(self._replies))

    def _unary_plan(self, req: pb.PlanRequest) -> PlanResult:
        try:
            return _result(self._client._stub.Plan(req, timeout=self._client.timeout,
                                                   metadata=self._metadata))
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.NOT_FOUND or not self._client.restart_lost_episodes:
                raise
        # The server no longer holds the episode (its replica went away, or it idled out): start
        # it again under the same id, instruction and seed; its history starts afresh at step 0.
        self._start()
        self.restarts += 1
        return _result(self._client._stub.Plan(req, timeout=self._client.timeout,
                                               metadata=self._metadata))

    def close(self) -> None:
        """Ends the episode on the server; closing again does nothing.

        A stream the server already ended with an error (e.g. ``INVALID_ARGUMENT`` for a bad
        observation, which was raised by :meth:`plan`) closes quietly.
        """
        if self._closed:
            return
        self._closed = True
        if self.stream:
            self._requests.put(None)
            try:
                for _ in self._replies:
                    pass
            except grpc.RpcError:
                pass  # the stream ended with an error that plan() has already raised
        else:
            try:
                self._client._stub.EndEpisode(pb.EndEpisodeRequest(episode_id=self.episode_id),
                                              timeout=self._client.timeout, metadata=self._metadata)
            except grpc.RpcError as e:
                if e.code() != grpc.StatusCode.NOT_FOUND:
                    raise

    def __enter__(self) -> Episode:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class PolicyClient:
    """A connection to ``skilldiffuser serve``.

    >>> client = PolicyClient("127.0.0.1:50051"); client.wait_ready()
    >>> with client.episode("open a drawer", seed=0) as ep:
    ...     result = ep.plan(obs)

    ``api_key`` is sent on every call (``authorization: Bearer <key>``) to a server started with
    ``--api-key``. Any of ``root_certificates`` (the CA that signed the server's certificate),
    ``certificate_chain`` and ``private_key`` (this client's certificate and key, for a server
    that requires one: ``--tls-client-ca``), PEM bytes, makes the connection TLS; without
    ``root_certificates``, the system's roots are trusted. Episodes belong to the connection (or
    the key) that started them: another ``PolicyClient`` cannot see this one's episodes unless
    both use the same key.
    """

    def __init__(self, address: str = "127.0.0.1:50051", timeout: float | None = 120.0, *,
                 restart_lost_episodes: bool = False, api_key: str | None = None,
                 root_certificates: bytes | None = None, certificate_chain: bytes | None = None,
                 private_key: bytes | None = None):
        self.address = address
        self.timeout = timeout
        #: On NOT_FOUND for a unary Plan, start the episode again and retry once (behind a proxy,
        #: when the replica holding it went away) instead of raising.
        self.restart_lost_episodes = restart_lost_episodes
        options = [("grpc.max_receive_message_length", 64 << 20)]
        if root_certificates is None and certificate_chain is None and private_key is None:
            channel = grpc.insecure_channel(address, options=options)
        else:
            creds = grpc.ssl_channel_credentials(root_certificates, private_key, certificate_chain)
            channel = grpc.secure_channel(address, creds, options=options)
        self._channel = grpc.intercept_channel(channel, _ApiKey(api_key)) if api_key else channel
        self._stub = rpc.PolicyStub(self._channel)
        self._lock = threading.Lock()

    def wait_ready(self, timeout: float = 120.0) -> None:
        """Blocks until the server's health check says SERVING (the model is loaded and warm)."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc  # noqa: PLC0415

        stub = health_pb2_grpc.HealthStub(self._channel)
        deadline = time.monotonic() + timeout
        while True:
            try:
                r = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=5)
                if r.status == _HEALTH_SERVING:
                    return
            except grpc.RpcError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"{self.address} was not SERVING after {timeout:.0f} s")
            time.sleep(0.1)

    def info(self) -> PolicyInfo:
        """The served model's spec."""
        r = self._stub.GetPolicyInfo(pb.GetPolicyInfoRequest(), timeout=self.timeout)
        return PolicyInfo(
            model_id=r.model_id,
            checkpoint_sha256=r.checkpoint_sha256,
            observation_kind=r.observation.kind,
            observation_shape=tuple(r.observation.shape),
            action_dim=r.action.dim,
            action_low=np.asarray(r.action.low, dtype=np.float32),
            action_high=np.asarray(r.action.high, dtype=np.float32),
            horizon=r.horizon,
            replan_every=r.replan_every,
            num_skills=r.num_skills,
            training_instructions=list(r.training_instructions),
            raw=r,
            planner=r.planner or "skill_diffuser",
            observation_encoder=r.observation.encoder,
        )

    def episode(self, instruction: str, seed: int | None = None, *, stream: bool = False,
                episode_id: str = "") -> Episode:
        """Starts an episode (use it in a ``with`` block)."""
        return Episode(self, instruction, seed, stream, episode_id)

    def close(self) -> None:
        """Closes the channel."""
        self._channel.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
