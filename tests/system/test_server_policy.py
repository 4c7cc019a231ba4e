"""ServerPolicy against the real server: the README's Gymnasium loop exactly as written, the episode
lifecycle (start on the first call, end on reset / close / with), seeds, and errors."""

from __future__ import annotations

import contextlib
import io
import pathlib
import re

import grpc
import gymnasium
import numpy as np
import pytest

from skilldiffuser_client import PolicyClient, ServerPolicy
from skilldiffuser_client._pb import policy_pb2 as pb
from skilldiffuser_client.client import observation_message
from skilldiffuser_client.envs import MT10_ENV_ID

README = pathlib.Path(__file__).resolve().parents[2] / "client-py" / "README.md"
README_ADDRESS = "127.0.0.1:50051"


def readme_gym_example() -> str:
    """The README's Python block that runs ServerPolicy in a Gymnasium loop."""
    blocks = [b for b in re.findall(r"```python\n(.*?)```", README.read_text(), re.S) if "ServerPolicy(" in b]
    assert len(blocks) == 1, "expected one README example with ServerPolicy"
    return blocks[0]


def ended(client: PolicyClient, episode_id: str) -> bool:
    """Whether the server has no episode ``episode_id`` (a Plan on it answers NOT_FOUND).

    ``client`` must be the connection that started the episode: to any other, an episode is
    NOT_FOUND whether it ended or not (it belongs to the connection that started it)."""
    obs = observation_message(np.zeros(39, np.float32))
    try:
        client._stub.Plan(pb.PlanRequest(episode_id=episode_id, observation=obs), timeout=30)
    except grpc.RpcError as e:
        return e.code() == grpc.StatusCode.NOT_FOUND
    return False


def test_readme_gym_loop(served, client, monkeypatch):
    code = readme_gym_example()
    assert README_ADDRESS in code
    ns: dict = {}
    out = io.StringIO()
    # The example's policy makes its own connection and closes it at the end of its with block;
    # whether the block ended the episode can only be asked through that connection, so closing
    # is put off until the test has asked.
    unclosed: list[PolicyClient] = []
    monkeypatch.setattr(PolicyClient, "close", lambda self: unclosed.append(self))
    with contextlib.redirect_stdout(out):
        exec(compile(code.replace(README_ADDRESS, served.address), str(README), "exec"), ns)
    monkeypatch.undo()
    lines = out.getvalue().splitlines()
    assert [line.split(":")[0] for line in lines] == ["seed 0", "seed 1"], lines
    assert ns["terminated"] or ns["truncated"]
    assert isinstance(ns["info"]["success"], bool)
    plan, policy = ns["plan"], ns["policy"]
    assert set(plan) == {"skill", "replanned", "planned_latents", "step", "seed", "timing_ns", "episode_id"}
    assert 0 <= plan["skill"] < client.info().num_skills and plan["planned_latents"].ndim == 2
    assert plan["seed"] == 1  # the seed given to reset()
    assert unclosed == [policy.client]
    assert policy.episode_id is None and ended(policy.client, plan["episode_id"])  # the with block ended it
    policy.client.close()


def test_lifecycle(served, client):
    env = gymnasium.make(MT10_ENV_ID, task="reach-v3")
    obs, info = env.reset(seed=0)
    env.close()
    with ServerPolicy(client, instruction=info["instruction"], seed=7) as policy:
        assert policy.episode_id is None  # nothing on the server before the first call
        assert policy.spec.action_dim == 4 and policy.spec.observation_shape == (39,)
        first = [policy(obs) for _ in range(4)]
        a, a_info = first[0]
        assert a.shape == (4,) and a.dtype == np.float32
        assert [i["step"] for _, i in first] == [0, 1, 2, 3] and a_info["seed"] == 7
        assert a_info["replanned"] and not first[1][1]["replanned"]  # replans every 3 steps
        old = policy.episode_id
        assert old == a_info["episode_id"] and not ended(client, old)

        policy.reset(seed=7)  # ends the episode; the next call starts another with the same noise
        assert ended(client, old) and policy.episode_id is None
        again = [policy(obs) for _ in range(4)]
        assert again[0][1]["episode_id"] != old and again[0][1]["step"] == 0
        for (x, _), (y, _) in zip(first, again, strict=True):
            np.testing.assert_array_equal(x, y)

        policy.reset(instruction="open a drawer")  # no seed: the server draws one
        _, i = policy(obs)
        assert policy.instruction == "open a drawer" and i["step"] == 0
        last = policy.episode_id
    assert ended(client, last)
    client.info()  # a client the caller passed in stays open


@pytest.mark.parametrize("stream", [False, True], ids=["unary", "stream"])
def test_same_as_a_client_episode(client, stream):
    """The policy is one Episode of the client: the same seed and observations give the same plans."""
    rng = np.random.default_rng(0)
    observations = rng.normal(size=(5, 39)).astype(np.float32)
    with client.episode("reach the goal point", seed=11, stream=stream) as ep:
        direct = [ep.plan(o, ddim_steps=3) for o in observations]
    with ServerPolicy(client, "reach the goal point", seed=11, stream=stream, ddim_steps=3) as policy:
        wrapped = [policy(o) for o in observations]
    for r, (action, info) in zip(direct, wrapped, strict=True):
        np.testing.assert_array_equal(r.action, action)
        np.testing.assert_array_equal(r.planned_latents, info["planned_latents"])
        assert (r.skill, r.replanned, r.step, r.seed) == (info["skill"], info["replanned"], info["step"],
                                                         info["seed"])


@pytest.mark.parametrize("stream", [False, True], ids=["unary", "stream"])
def test_owned_connection_and_stream(served, stream):
    obs = np.zeros(39, np.float32)
    policy = ServerPolicy(served.address, instruction="reach the goal point", seed=1, stream=stream,
                          ddim_steps=2)
    actions = [policy(obs)[0] for _ in range(3)]
    assert all(a.shape == (4,) for a in actions)
    policy.close()
    policy.close()  # closing again does nothing
    with pytest.raises(ValueError, match="Cannot invoke RPC on closed channel"):
        policy.client.info()


def test_no_instruction(served, client):
    policy = ServerPolicy(client)
    with pytest.raises(ValueError, match="no instruction"):
        policy(np.zeros(39, np.float32))
    policy.close()


def test_no_server():
    with pytest.raises(TimeoutError):
        ServerPolicy("127.0.0.1:1", ready_timeout=0.5)
