"""The scripted experts in real physics: each task's predicate fires under its own expert and no
other task's does; the experts run through the evaluation protocol without a server."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skilldiffuser_client import cli
from skilldiffuser_client.envs.lorel import LorelEnv
from skilldiffuser_client.envs.lorel_expert import Expert
from skilldiffuser_client.envs.lorel_instructions import COMPOSITIONS
from skilldiffuser_client.envs.lorel_tasks import TASKS
from skilldiffuser_client.evaluate_lorel import (
    LorelEvalConfig,
    episode_start,
    evaluate_lorel,
    run_episode,
)

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def env():
    e = LorelEnv("state")
    yield e
    e.close()


@pytest.mark.parametrize("task", list(TASKS))
def test_predicate_fires_for_exactly_its_motion(env, task):
    """Over 6 evaluation starts the task's predicate fires under its expert (and is what the
    episode's success says) and no other task's predicate fires, except where the real contacts
    push a second object along (over 100 starts: 13% for the black mug, 11% for the white mug, 4%
    for closing the drawer, none otherwise; docs/lorel.md)."""
    motion = TASKS[task]
    k = list(TASKS).index(task)
    successes, clean = 0, 0
    for repeat in range(6):
        start = episode_start(0, k, repeat, (motion,))
        expert = Expert((motion,))
        states = []

        def act(obs, state, expert=expert, states=states):
            states.append(state)
            return expert.act(state), None

        out = run_episode(env, start, (motion,), 20, act)
        final = env.state()
        successes += out.success
        assert out.success == motion.holds(states[0], final)
        clean += not any(m.holds(states[0], final) for other, m in TASKS.items() if other != task)
    assert successes >= 5, (task, successes)
    assert clean >= 5, (task, clean)


def test_expert_chains_a_composition(env):
    ins = "close drawer and turn faucet left"
    motions = COMPOSITIONS[ins]
    start = episode_start(0, 105, 0, motions)
    expert = Expert(motions)
    out = run_episode(env, start, motions, 40, lambda obs, state: (expert.act(state), None))
    assert out.success, out


def test_expert_evaluation(tmp_path):
    cfg = LorelEvalConfig(server=None, expert=True, repeats=2, workers=1,
                          categories=("seen", "unseen noun"), out=tmp_path)
    r = evaluate_lorel(cfg)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk["tasks"] == r["tasks"] and on_disk["policy"] == "expert" and "server" not in on_disk
    assert list(r["tasks"]) == list(TASKS)
    assert all(s["n"] == 4 for s in r["tasks"].values())
    assert set(r["rephrase"]["categories"]) == {"seen", "unseen noun"}
    # the expert ignores the words: both phrasings of a task see the same starts and outcomes
    by = {}
    for e in r["episodes"]:
        by.setdefault((e["task"], e["repeat"]), set()).add((e["success"], e["steps"]))
    assert all(len(v) == 1 for v in by.values())
    assert r["overall"]["rate"] >= 0.75
    for name in ("success.png", "rephrase.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG
    assert not (tmp_path / "skills.png").exists() and "skills_by_word" not in on_disk


def test_expert_compose_cli_and_montage(tmp_path, capsys):
    tasks = ["move white mug right", "turn faucet right and close drawer"]
    rc = cli.eval_main(["lorel-compose", "--expert", "--repeats", "1", "--workers", "1", "--tasks", *tasks,
                        "--out", str(tmp_path), "--montage", str(tmp_path / "montage.png")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "turn faucet right and close drawer" in text and "average" in text
    r = json.loads((tmp_path / "results.json").read_text())
    assert list(r["tasks"]) == tasks and r["protocol"]["max_steps"] == 40 and "rephrase" not in r
    assert all(e["steps"] <= 40 for e in r["episodes"])
    assert (tmp_path / "montage.png").read_bytes()[:8] == PNG


def test_bad_config(tmp_path):
    with pytest.raises(ValueError, match="unknown lorel tasks"):
        evaluate_lorel(LorelEvalConfig(expert=True, tasks=("fly away",), out=tmp_path))
    with pytest.raises(ValueError, match="unknown rephrase categories"):
        evaluate_lorel(LorelEvalConfig(expert=True, categories=("typos",), out=tmp_path))
    with pytest.raises(ValueError, match="unknown LOReL suite"):
        evaluate_lorel(LorelEvalConfig(expert=True, suite="lorel-2", out=tmp_path))


def test_start_is_deterministic(env):
    a = env.reset_for_eval(*episode_start(3, 4, 2, (TASKS["move black mug right"],)))[1]
    b = env.reset_for_eval(*episode_start(3, 4, 2, (TASKS["move black mug right"],)))[1]
    c = env.reset_for_eval(*episode_start(3, 4, 3, (TASKS["move black mug right"],)))[1]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
