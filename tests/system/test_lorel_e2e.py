"""LOReL end to end: ``skilldiffuser-collect lorel`` → the real ``skilldiffuser train`` → the real
server → ``skilldiffuser-eval lorel`` / ``lorel-compose``, with a state and an image model."""

from __future__ import annotations

import json

import pytest

from skilldiffuser_client import cli
from skilldiffuser_client.client import PolicyInfo
from skilldiffuser_client.envs.lorel import STATE_DIM
from skilldiffuser_client.envs.lorel_tasks import BY_PHRASE
from skilldiffuser_client.eval_common import check_observation

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def lorel_state(binary, tiny_config, tmp_path_factory, run_command, serve):
    """A tiny state model trained on 40 play episodes, served."""
    tmp = tmp_path_factory.mktemp("lorel-state")
    assert cli.collect_main(["lorel", "--out", str(tmp / "data"), "--episodes", "40", "--workers", "1",
                             "--bias", "0.5"]) == 0
    run_command([binary, "train", "--data", tmp / "data", "--out", tmp / "model", "--config", tiny_config,
                 "--quiet"])
    cfg = json.loads((tmp / "model" / "config.json").read_text())
    assert cfg["data"]["suite"] == "lorel"
    assert cfg["data"]["observation"] == {"kind": "state", "shape": [STATE_DIM], "dtype": "float32"}
    with serve(binary, tmp / "model", tmp) as (address, _):
        yield address, cfg


def test_eval_lorel_state(lorel_state, tmp_path, capsys):
    address, cfg = lorel_state
    rc = cli.eval_main(["lorel", "--server", address, "--repeats", "1", "--workers", "2",
                        "--tasks", "open drawer", "move white mug down", "--out", str(tmp_path)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "rephrase" in text and "unseen verb+noun" in text
    r = json.loads((tmp_path / "results.json").read_text())
    assert list(r["tasks"]) == ["open drawer", "move white mug down"]
    assert r["tasks"]["open drawer"]["n"] == 12 and r["tasks"]["move white mug down"]["n"] == 13
    assert set(r["rephrase"]["categories"]) == {"seen", "unseen verb", "unseen noun", "unseen verb+noun",
                                                "human"}
    assert r["policy"] == "server" and r["server"]["model_id"] and len(r["server"]["checkpoint_sha256"]) == 64
    assert r["protocol"]["observation"]["kind"] == "state"
    for e in r["episodes"]:
        assert 1 <= e["steps"] <= 20
        assert e["replan_steps"] == list(range(0, e["steps"], 3))  # the tiny model replans every 3 steps
        assert all(0 <= k < r["server"]["num_skills"] for k in e["skills"])
    # every phrasing of a task is served the same noise seed
    seeds = {(e["task"], e["episode_seed"]) for e in r["episodes"]}
    assert seeds == {("open drawer", 1000), ("move white mug down", 5000)}
    for name in ("success.png", "rephrase.png", "skills.png"):
        assert (tmp_path / name).read_bytes()[:8] == PNG, name
    # trained on hindsight labels: phrases of the training vocabulary joined with "and"
    parts = [p for ins in cfg["instructions"] for p in ins.split(" and ")]
    assert parts and all(p in BY_PHRASE for p in parts)


def test_eval_lorel_compose_state(lorel_state, tmp_path):
    address, _ = lorel_state
    rc = cli.eval_main(["lorel-compose", "--server", address, "--repeats", "1", "--workers", "1", "--stream",
                        "--ddim-steps", "2", "--max-steps", "6", "--tasks", "move black mug down",
                        "--out", str(tmp_path)])
    assert rc == 0
    r = json.loads((tmp_path / "results.json").read_text())
    assert list(r["tasks"]) == ["move black mug down"] and r["config"]["ddim_steps"] == 2
    (e,) = r["episodes"]
    assert e["steps"] <= 6 and e["episode_seed"] == 3 * 1000 + 100 * 1000


def test_eval_lorel_image(binary, tiny_config, tmp_path_factory, run_command, serve):
    """An image model: the evaluation renders what the model expects (64×64 RGB)."""
    tmp = tmp_path_factory.mktemp("lorel-image")
    assert cli.collect_main(["lorel", "--out", str(tmp / "data"), "--episodes", "8", "--workers", "1",
                             "--observation", "image", "--bias", "1"]) == 0
    run_command([binary, "train", "--data", tmp / "data", "--out", tmp / "model", "--config", tiny_config,
                 "--steps", "20", "--quiet"])
    with serve(binary, tmp / "model", tmp) as (address, _):
        rc = cli.eval_main(["lorel", "--server", address, "--repeats", "1", "--workers", "1",
                            "--tasks", "close drawer", "--categories", "seen", "unseen noun",
                            "--out", str(tmp / "eval")])
    assert rc == 0
    r = json.loads((tmp / "eval" / "results.json").read_text())
    assert r["server"]["observation_kind"] == "image" and r["server"]["observation_shape"] == [64, 64, 3]
    assert r["protocol"]["observation"] == {"kind": "image", "shape": [64, 64, 3], "camera": "lorel"}
    assert r["tasks"]["close drawer"]["n"] == 2


def test_other_models_are_refused():
    """A model for MT10 (39-d states), for the 12-d LOReL-style state before the hand target, or with
    other actions cannot be evaluated on LOReL."""
    def info(kind, shape, action_dim=4):
        return PolicyInfo(model_id="m", checkpoint_sha256="0" * 64, observation_kind=kind,
                          observation_shape=shape, action_dim=action_dim, action_low=None, action_high=None,
                          horizon=4, replan_every=3, num_skills=8, training_instructions=[], raw=None)

    lorel = (STATE_DIM,)
    assert check_observation(info("state", lorel), "a", "LOReL", lorel, 4) == ("state", 64)
    assert check_observation(info("image", (64, 64, 3)), "a", "LOReL", lorel, 4) == ("image", 64)
    with pytest.raises(RuntimeError, match=r"LOReL states have shape \[15\]"):
        check_observation(info("state", (39,)), "a", "LOReL", lorel, 4)
    with pytest.raises(RuntimeError, match=r"LOReL states have shape \[15\]"):  # before the hand target
        check_observation(info("state", (12,)), "a", "LOReL", lorel, 4)
    with pytest.raises(RuntimeError, match="5-d actions; LOReL takes 4-d"):
        check_observation(info("state", lorel, action_dim=5), "a", "LOReL", lorel, 4)
