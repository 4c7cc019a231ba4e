"""Visual-only MT10 models end to end: ``skilldiffuser-collect mt10 --observation image`` → the real
``skilldiffuser train`` (the pretrained EfficientNet-Lite0 + PCA encoder) for the method and both
baselines (``model.planner``) → the real server → ``evaluate_mt10``, plus the server refusing
observations an image model cannot take."""

from __future__ import annotations

import json

import grpc
import numpy as np
import pytest

from skilldiffuser_client import PolicyClient, cli
from skilldiffuser_client.envs import MT10_INSTRUCTIONS
from skilldiffuser_client.evaluate import EvalConfig, evaluate_mt10

PNG = b"\x89PNG\r\n\x1a\n"
TASKS = ("reach-v3", "drawer-open-v3")
SIZE = 32  # image side: small keeps rendering, encoding and the PCA fit fast
PLANNERS = ("skill_diffuser", "lang_diffuser", "flat_bc")
ENCODER = "efficientnet_lite0[11 blocks]+pca"  # the default image encoder


@pytest.fixture(scope="module")
def image_data(tmp_path_factory):
    """2 scripted-expert episodes of each task, rendered as 32×32 RGB frames."""
    out = tmp_path_factory.mktemp("mt10-image") / "data"
    assert cli.collect_main(["mt10", "--out", str(out), "--episodes-per-task", "2", "--observation", "image",
                             "--size", str(SIZE), "--tasks", *TASKS, "--workers", "1"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["observation"] == {"kind": "image", "shape": [SIZE, SIZE, 3], "dtype": "uint8"}
    assert [e["task"] for e in manifest["episodes"]] == [t for t in TASKS for _ in range(2)]
    return out


@pytest.fixture(scope="module", params=PLANNERS)
def image_model(request, image_data, binary, tiny_config, tmp_path_factory, run_command, serve):
    """The tiny config with image observations and ``request.param`` as planner, trained for 60 steps
    and served; yields (address, the checkpoint's config). One server at a time (module-scoped
    parameters are grouped)."""
    planner = request.param
    tmp = tmp_path_factory.mktemp(f"image-{planner}")
    cfg = json.loads(tiny_config.read_text())
    cfg["model"]["observation"] = {"kind": "image", "height": SIZE, "width": SIZE, "latent_dim": 8}
    cfg["model"]["planner"] = planner
    cfg["training"]["steps"] = 60
    (tmp / "config.json").write_text(json.dumps(cfg))
    run_command([binary, "train", "--data", image_data, "--config", tmp / "config.json",
                 "--out", tmp / "model", "--quiet"])
    trained = json.loads((tmp / "model" / "config.json").read_text())
    assert trained["model"]["planner"] == planner
    assert trained["model"]["observation"] == {**cfg["model"]["observation"],  # the default encoder
                                               "encoder": {"kind": "efficientnet_lite0", "blocks": 11}}
    assert trained["data"]["observation"] == {"kind": "image", "shape": [SIZE, SIZE, 3], "dtype": "uint8"}
    with serve(binary, tmp / "model", tmp) as (address, _):
        yield address, trained


def _num_skills(cfg: dict) -> int:
    return cfg["model"]["vq"]["num_codes"] if cfg["model"]["planner"] == "skill_diffuser" else 0


def test_info(image_model):
    address, cfg = image_model
    with PolicyClient(address) as client:
        info = client.info()
    assert info.observation_kind == "image"
    assert info.observation_shape == (SIZE, SIZE, 3)
    assert info.planner == cfg["model"]["planner"]
    assert info.observation_encoder == ENCODER
    assert info.num_skills == _num_skills(cfg)
    assert info.action_dim == 4 and info.horizon == 4 and info.replan_every == 3
    assert sorted(info.training_instructions) == sorted(MT10_INSTRUCTIONS[t] for t in TASKS)


def test_evaluate(image_model, eval_benchmark, tmp_path):
    address, cfg = image_model
    planner = cfg["model"]["planner"]
    results = evaluate_mt10(EvalConfig(server=address, episodes=1, seeds=(0,), tasks=TASKS, workers=1,
                                       max_steps=15, out=tmp_path))
    r = json.loads((tmp_path / "results.json").read_text())
    assert r["tasks"] == results["tasks"] and list(r["tasks"]) == list(TASKS)
    assert all(r["tasks"][t]["n"] == 1 for t in TASKS) and r["overall"]["n"] == 2
    s = r["server"]
    assert s["planner"] == planner and s["observation_encoder"] == ENCODER
    assert s["observation_kind"] == "image" and s["observation_shape"] == [SIZE, SIZE, 3]
    assert s["num_skills"] == _num_skills(cfg)
    assert r["protocol"]["observation"] == {"kind": "image", "shape": [SIZE, SIZE, 3], "camera": "corner"}
    assert [e["task"] for e in r["episodes"]] == list(TASKS)
    assert all(1 <= e["steps"] <= 15 for e in r["episodes"])
    assert (tmp_path / "success.png").read_bytes()[:8] == PNG
    if planner == "skill_diffuser":
        assert (tmp_path / "skills.png").read_bytes()[:8] == PNG
        for e in r["episodes"]:
            assert e["replan_steps"] == list(range(0, e["steps"], 3))
            assert len(e["skills"]) == len(e["replan_steps"])
            assert all(0 <= k < s["num_skills"] for k in e["skills"])
        assert 1 <= r["skills_by_word"]["codes_used"] <= s["num_skills"]
    else:
        assert not (tmp_path / "skills.png").exists()
        assert r["skills_by_word"]["codes_used"] == 0, "a model without skills uses no codes"


def test_refuses_other_observations(image_model):
    """A state vector and a wrong-size image are INVALID_ARGUMENT; the episode goes on, and only the
    valid steps count."""
    address, cfg = image_model
    frame = np.random.default_rng(0).integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    bad = [  # (observation, what the error says)
        (np.zeros(39, np.float32), "this model takes image observations"),
        (np.zeros((2 * SIZE, SIZE, 3), np.uint8), f"is {SIZE}x{2 * SIZE}, the model needs {SIZE}x{SIZE}"),
    ]
    with PolicyClient(address) as client, client.episode(MT10_INSTRUCTIONS["reach-v3"], seed=3) as ep:
        for obs, message in bad:
            with pytest.raises(grpc.RpcError) as e:
                ep.plan(obs)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value
            assert message in e.value.details()
        first = ep.plan(frame)
        assert first.step == 0 and first.replanned and first.action.shape == (4,)
        assert np.isfinite(first.action).all()
        for obs, _ in bad:
            with pytest.raises(grpc.RpcError) as e:
                ep.plan(obs)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        second = ep.plan(frame)
        assert second.step == 1 and np.isfinite(second.action).all()
