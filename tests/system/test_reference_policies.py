"""``--policy random|expert``: the reference policies run every suite's protocol in real physics
without a server, reproducibly, with the served model's outputs (minus the skill figures); the
server path goes through the same runner (here with a stand-in client)."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from skilldiffuser_client import cli, eval_common
from skilldiffuser_client.client import PlanResult, PolicyClient, PolicyInfo
from skilldiffuser_client.envs import MT10_TASKS
from skilldiffuser_client.eval_common import episode_policy
from skilldiffuser_client.evaluate import EvalConfig, evaluate_mt10
from skilldiffuser_client.evaluate_lorel import LorelEvalConfig

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def no_server(monkeypatch):
    """Fails the test if anything tries to connect to a policy server."""
    def refuse(*args, **kwargs):
        raise AssertionError("a reference policy contacted a server")

    monkeypatch.setattr("skilldiffuser_client.eval_common.PolicyClient", refuse)


def _results(out) -> dict:
    return json.loads((out / "results.json").read_text())


def _random_acts(seed: int, episode_seed: int, n: int = 5, instruction: str = "x") -> np.ndarray:
    low, high = -np.ones(4, dtype=np.float32), np.full(4, 2.0, dtype=np.float32)
    with episode_policy("random", server=None, instruction=instruction, seed=seed, episode_seed=episode_seed,
                        low=low, high=high, expert=lambda: None) as act:
        acts = [act(None, None) for _ in range(n)]
    assert all(skill is None for _, skill in acts)
    return np.stack([a for a, _ in acts])


def test_random_actions_are_seeded_and_in_bounds():
    a = _random_acts(0, 7)
    assert a.dtype == np.float32 and a.shape == (5, 4)
    assert np.all(a >= -1) and np.all(a <= 2) and len({tuple(r) for r in a}) == 5  # fresh each step
    np.testing.assert_array_equal(a, _random_acts(0, 7))
    assert not np.array_equal(a, _random_acts(0, 8)) and not np.array_equal(a, _random_acts(1, 7))
    # Phrasings share starts, not random actions: every episode is an independent draw.
    assert not np.array_equal(a, _random_acts(0, 7, instruction="y"))


def test_mt10_random_cli(no_server, eval_benchmark, tmp_path):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        (out).mkdir()
        (out / "skills.png").write_bytes(PNG)  # left over from an earlier server run
        assert cli.eval_main(["mt10", "--policy", "random", "--episodes", "1", "--tasks", "reach-v3",
                              "--seeds", "0", "--workers", "1", "--out", str(out)]) == 0
        r = _results(out)
        assert r["policy"] == "random" and r["config"]["policy"] == "random" and r["config"]["server"] is None
        assert "server" not in r and "skills_by_word" not in r and "skills" not in r
        assert r["protocol"]["observation"] == {"kind": "state", "shape": [39], "camera": None}
        assert (out / "success.png").read_bytes()[:8] == PNG and not (out / "skills.png").exists()
        (e,) = r["episodes"]
        assert e["task"] == "reach-v3" and e["variation"] == 0 and e["benchmark_seed"] == 1000
        assert e["skills"] == [] and e["replan_steps"] == [] and 1 <= e["steps"] <= 500
        runs.append(r)
    assert runs[0]["episodes"] == runs[1]["episodes"]
    assert runs[0]["tasks"] == runs[1]["tasks"] and runs[0]["overall"] == runs[1]["overall"]


def test_mt10_expert(no_server, eval_benchmark, tmp_path):
    tasks = ("reach-v3", "drawer-open-v3")
    r = evaluate_mt10(EvalConfig(server=None, policy="expert", episodes=2, seeds=(0,), tasks=tasks,
                                 workers=1, out=tmp_path))
    assert _results(tmp_path)["policy"] == "expert"
    assert "server" not in r and "skills_by_word" not in r and "skills" not in r
    assert r["overall"]["successes"] >= 3, r["tasks"]  # the scripted experts solve these
    assert [(e["task"], e["variation"]) for e in r["episodes"]] == [(t, i) for t in tasks for i in (0, 1)]
    assert all(e["steps"] < 500 for e in r["episodes"] if e["success"])
    assert not (tmp_path / "skills.png").exists()


def test_lorel_random(no_server, tmp_path):
    argv = ["lorel", "--policy", "random", "--repeats", "1", "--workers", "1", "--tasks", "open drawer",
            "--categories", "seen", "unseen noun"]
    assert cli.eval_main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert cli.eval_main([*argv, "--out", str(tmp_path / "b")]) == 0
    r = _results(tmp_path / "a")
    assert r["policy"] == "random" and "server" not in r and "skills_by_word" not in r and "skills" not in r
    assert r["config"]["expert"] is False and r["tasks"]["open drawer"]["n"] == 2
    assert set(r["rephrase"]["categories"]) == {"seen", "unseen noun"}
    assert all(e["steps"] <= 20 and e["skills"] == [] for e in r["episodes"])
    assert r["episodes"] == _results(tmp_path / "b")["episodes"]
    for name in ("success.png", "rephrase.png"):
        assert (tmp_path / "a" / name).read_bytes()[:8] == PNG
    assert not (tmp_path / "a" / "skills.png").exists()


def test_lorel_compose_random_and_expert_alias(no_server, tmp_path):
    base = ["lorel-compose", "--repeats", "1", "--workers", "1", "--max-steps", "5",
            "--tasks", "move black mug down"]
    assert cli.eval_main([*base, "--policy", "random", "--out", str(tmp_path / "r")]) == 0
    r = _results(tmp_path / "r")
    assert r["policy"] == "random" and [e["steps"] for e in r["episodes"]] == [5]
    assert cli.eval_main([*base, "--expert", "--out", str(tmp_path / "e")]) == 0
    assert _results(tmp_path / "e")["policy"] == "expert"
    with pytest.raises(SystemExit, match="contradicts"):
        cli.eval_main([*base, "--expert", "--policy", "random", "--out", str(tmp_path / "x")])
    assert LorelEvalConfig(expert=True).policy == "expert"
    assert LorelEvalConfig(policy="expert").expert is True
    with pytest.raises(ValueError, match="unknown policy"):
        LorelEvalConfig(policy="oracle")
    with pytest.raises(ValueError, match="unknown policy"):
        evaluate_mt10(EvalConfig(policy="oracle", tasks=("reach-v3",), out=tmp_path))


class _FakeEpisode:
    """A stand-in for a served model's episode: replans every 2 steps, skill = step // 2 mod 3."""

    def __init__(self):
        self.t = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    episode_id = "fake-episode"

    def close(self):
        pass

    def plan(self, obs, ddim_steps=None):
        t, self.t = self.t, self.t + 1
        return PlanResult(action=np.zeros(4, dtype=np.float32), skill=(t // 2) % 3, replanned=t % 2 == 0,
                          planned_latents=np.zeros((4, 39), dtype=np.float32), step=t, seed=0, timing_ns={})


def test_mt10_server_path(monkeypatch, eval_benchmark, tmp_path, capsys):
    """The server policy goes through the same runner and keeps its results and figures."""
    info = PolicyInfo(model_id="fake", checkpoint_sha256="0" * 64, observation_kind="state",
                      observation_shape=(39,), action_dim=4, action_low=None, action_high=None, horizon=4,
                      replan_every=2, num_skills=3, training_instructions=[],
                      raw=SimpleNamespace(server_version="t", default_sampler="ddim", weights="f32"))
    seeds = []

    class FakeClient(PolicyClient):  # a PolicyClient to ServerPolicy, with no connection
        def __init__(self):
            pass

        def episode(self, instruction, seed=None, *, stream=False, **kwargs):
            seeds.append(seed)
            return _FakeEpisode()

    def client_for(address):
        assert address == "fake:1"
        return FakeClient()

    monkeypatch.setattr(eval_common, "server_info", lambda address: info)
    monkeypatch.setattr(eval_common, "client_for", client_for)
    r = evaluate_mt10(EvalConfig(server="fake:1", episodes=1, seeds=(0,), tasks=("push-v3",), workers=1,
                                 max_steps=6, out=tmp_path))
    assert r["policy"] == "server" and r["server"]["model_id"] == "fake"
    (e,) = r["episodes"]
    assert e["replan_steps"] == [0, 2, 4] and e["skills"] == [0, 1, 2]
    assert seeds == [MT10_TASKS.index("push-v3") * 1000]
    assert r["skills_by_word"]["codes_used"] == 3
    sk = r["skills"]  # one task, codes 0, 1, 2 once each: all used, nothing said about the task
    assert sk["codes_used"] == 3 and sk["num_codes"] == 3 and sk["replans"] == 3
    assert sk["share_per_code"] == {str(k): pytest.approx(1 / 3) for k in range(3)}
    assert sk["task_code_nmi"] == 0.0 and sk["per_task"]["push-v3"]["replans"] == 3
    assert "skills: 3 of 3 codes used, task–code NMI 0.00" in capsys.readouterr().out
    assert json.loads((tmp_path / "results.json").read_text())["skills"] == sk
    assert (tmp_path / "skills.png").read_bytes()[:8] == PNG
    monkeypatch.setattr(eval_common, "server_info", lambda address: replace(info, num_skills=0))
    r = evaluate_mt10(EvalConfig(server="fake:1", episodes=1, seeds=(0,), tasks=("push-v3",), workers=1,
                                 max_steps=2, out=tmp_path))
    assert r["skills"] is None and "skills:" not in capsys.readouterr().out  # a model without skills
