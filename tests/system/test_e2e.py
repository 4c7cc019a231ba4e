"""collect → train (the session fixture) → serve → evaluate: results.json and the figures."""

from __future__ import annotations

import json

import pytest

from skilldiffuser_client import cli
from skilldiffuser_client.envs import MT10_INSTRUCTIONS, MT10_TASKS
from skilldiffuser_client.evaluate import EvalConfig, evaluate_mt10

PNG = b"\x89PNG\r\n\x1a\n"
TASKS = ("reach-v3", "drawer-open-v3")  # the tasks the session's model was trained on


def _check_outputs(out, results):
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["tasks"] == results["tasks"] and on_disk["overall"] == results["overall"]
    for name in ("success.png", "skills.png"):
        assert (out / name).read_bytes()[:8] == PNG, name
    return on_disk


def test_evaluate_mt10(served, eval_benchmark, tmp_path):
    cfg = EvalConfig(server=served.address, episodes=1, seeds=(0,), tasks=TASKS, workers=1, max_steps=30,
                     out=tmp_path)
    results = evaluate_mt10(cfg)
    r = _check_outputs(tmp_path, results)
    assert list(r["tasks"]) == list(TASKS)
    for t in TASKS:
        s = r["tasks"][t]
        assert s["n"] == 1 and 0 <= s["successes"] <= 1 and 0.0 <= s["rate"] <= 1.0
        assert 0.0 <= s["ci"][0] <= s["rate"] <= s["ci"][1] <= 1.0
        assert 1 <= s["mean_steps"] <= 30
        assert set(s["per_seed"]) == {"0"}
    assert r["overall"]["n"] == 2
    assert r["policy"] == "server" and r["config"]["policy"] == "server"
    assert r["server"]["model_id"] and len(r["server"]["checkpoint_sha256"]) == 64
    assert r["config"]["episodes"] == 1 and r["protocol"]["benchmark_seeds"] == [1000]
    assert "instructions" not in r
    assert len(r["episodes"]) == 2
    for e, t in zip(r["episodes"], TASKS, strict=True):
        assert e["task"] == t and e["instruction"] == MT10_INSTRUCTIONS[t]
        assert e["variation"] == 0 and e["benchmark_seed"] == 1000
        assert e["episode_seed"] == e["seed"] * 100000 + 1000 * MT10_TASKS.index(t) + e["episode"]
        # replanning every 3 steps: steps 0, 3, 6, ...
        assert e["replan_steps"] == list(range(0, e["steps"], 3))
        assert len(e["skills"]) == len(e["replan_steps"]) >= 1
        assert all(0 <= k < r["server"]["num_skills"] for k in e["skills"])
    m = r["skills_by_word"]
    assert "reach" in m["words"] and "drawer" in m["words"] and "the" not in m["words"]
    assert len(m["frequency"]) == r["server"]["num_skills"]


def test_evaluate_instructions(served, tmp_path):
    # workers=2: the spawned-process path
    instructions = {"reach-v3": ["reach the goal point", "move your hand to the goal"]}
    cfg = EvalConfig(server=served.address, episodes=1, seeds=(0,), tasks=TASKS, workers=2, max_steps=10,
                     instructions=instructions, stream=True, out=tmp_path)
    r = _check_outputs(tmp_path, evaluate_mt10(cfg))
    per = r["instructions"]
    assert list(per["reach-v3"]) == instructions["reach-v3"]
    assert list(per["drawer-open-v3"]) == [MT10_INSTRUCTIONS["drawer-open-v3"]]
    for s in per["reach-v3"].values():
        assert s["n"] == 1 and 0.0 <= s["rate"] <= 1.0
    assert r["tasks"]["reach-v3"]["n"] == 2 and r["tasks"]["drawer-open-v3"]["n"] == 1
    assert [e["instruction"] for e in r["episodes"]] == [*instructions["reach-v3"],
                                                         MT10_INSTRUCTIONS["drawer-open-v3"]]
    # every instruction of a task sees the same goal and noise seed
    assert len({(e["variation"], e["episode_seed"]) for e in r["episodes"] if e["task"] == "reach-v3"}) == 1
    assert "move" in r["skills_by_word"]["words"] and "your" not in r["skills_by_word"]["words"]


def test_cli(served, eval_benchmark, tmp_path, capsys):
    rc = cli.eval_main(["mt10", "--server", served.address, "--episodes", "2", "--seeds", "0",
                        "--tasks", "reach-v3", "--workers", "1", "--max-steps", "4", "--ddim-steps", "2",
                        "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "reach-v3" in out and "average" in out
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["config"]["ddim_steps"] == 2 and r["tasks"]["reach-v3"]["n"] == 2
    assert [e["variation"] for e in r["episodes"]] == [0, 1]


def test_bad_config(served, tmp_path):
    with pytest.raises(ValueError, match="unknown MT10 tasks"):
        evaluate_mt10(EvalConfig(server=served.address, tasks=("nope-v3",), out=tmp_path))
    with pytest.raises(ValueError, match="unknown MT10 tasks"):
        evaluate_mt10(EvalConfig(server=served.address, tasks=TASKS, instructions={"nope": ["x"]},
                                 out=tmp_path))


def test_no_server(tmp_path, monkeypatch):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    def not_serving(self, timeout=0.0):
        raise TimeoutError("not serving")

    monkeypatch.setattr("skilldiffuser_client.client.PolicyClient.wait_ready", not_serving)
    with pytest.raises(RuntimeError, match="no SkillDiffuser policy server"):
        evaluate_mt10(EvalConfig(server=f"127.0.0.1:{port}", tasks=TASKS, out=tmp_path))
