"""DatasetWriter: the files round-trip through safetensors + json, and the Rust trainer accepts them."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from skilldiffuser_client.dataset import DatasetWriter, Recorded

LOW, HIGH = -np.ones(4, np.float32), np.ones(4, np.float32)
TASKS = [("reach-v3", "reach the goal point"), ("push-v3", "push the puck to the goal point")]


def _episodes(rng, n: int) -> list[Recorded]:
    out = []
    for i in range(n):
        t = 12 + 3 * i
        task, instruction = TASKS[i % 2]
        out.append(Recorded(task=task, instruction=instruction,
                            observations=rng.standard_normal((t, 39)).astype(np.float32),
                            actions=rng.uniform(-1, 1, (t, 4)).astype(np.float32), success=i != 3))
    return out


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    eps = _episodes(rng, 5)
    w = DatasetWriter(tmp_path / "d", "mt10", (39,), "state", LOW, HIGH, episodes_per_shard=2)
    for i, e in enumerate(eps):
        w.add(e, extra={"states": e.observations * 2} if i == 0 else None)
    manifest_path = w.close()

    m = json.loads(manifest_path.read_text())
    assert m["format"] == "skilldiffuser-dataset" and m["version"] == 1 and m["suite"] == "mt10"
    assert m["observation"] == {"kind": "state", "shape": [39], "dtype": "float32"}
    assert m["action"] == {"shape": [4], "dtype": "float32", "low": [-1.0] * 4, "high": [1.0] * 4}
    assert m["shards"] == ["shard-00000.safetensors", "shard-00001.safetensors", "shard-00002.safetensors"]
    shards = [load_file(str(tmp_path / "d" / s)) for s in m["shards"]]
    assert len(m["episodes"]) == len(eps)
    for meta, e in zip(m["episodes"], eps, strict=True):
        t = shards[meta["shard"]]
        np.testing.assert_array_equal(t[f"{meta['key']}.observations"], e.observations)
        np.testing.assert_array_equal(t[f"{meta['key']}.actions"], e.actions)
        assert t[f"{meta['key']}.observations"].dtype == np.float32
        assert meta["length"] == len(e.actions)
        assert (meta["task"], meta["instruction"], meta["success"]) == (e.task, e.instruction, e.success)
    first = m["episodes"][0]
    np.testing.assert_array_equal(shards[0][f"{first['key']}.states"], eps[0].observations * 2)


def test_image_dataset_spec(tmp_path):
    w = DatasetWriter(tmp_path / "img", "mt10", (8, 8, 3), "image", LOW, HIGH)
    obs = np.zeros((5, 8, 8, 3), np.uint8)
    w.add(Recorded("reach-v3", "reach the goal point", obs, np.zeros((5, 4), np.float32), True))
    with pytest.raises(ValueError, match="do not match the spec"):
        w.add(Recorded("reach-v3", "reach", obs.astype(np.float32), np.zeros((5, 4), np.float32), True))
    with pytest.raises(ValueError, match="do not match the spec"):
        w.add(Recorded("reach-v3", "reach", obs, np.zeros((4, 4), np.float32), True))
    m = json.loads(w.close().read_text())
    assert m["observation"] == {"kind": "image", "shape": [8, 8, 3], "dtype": "uint8"}
    assert len(m["episodes"]) == 1
    t = load_file(str(tmp_path / "img" / m["shards"][0]))
    assert t["ep000000.observations"].dtype == np.uint8 and t["ep000000.observations"].shape == (5, 8, 8, 3)


def test_rust_trainer_accepts_it(tmp_path, binary, tiny_config, run_command):
    rng = np.random.default_rng(1)
    w = DatasetWriter(tmp_path / "d", "mt10", (39,), "state", LOW, HIGH, episodes_per_shard=2)
    for e in _episodes(rng, 4):
        w.add(e)
    w.close()
    run_command([binary, "train", "--data", tmp_path / "d", "--out", tmp_path / "m", "--config", tiny_config,
         "--steps", "1", "--quiet"])
    cfg = json.loads((tmp_path / "m" / "config.json").read_text())
    assert cfg["steps"] == 1
    assert cfg["data"]["observation"] == {"kind": "state", "shape": [39], "dtype": "float32"}
    # episode 3 is flagged failed, so only successful episodes' instructions are listed
    assert sorted(cfg["instructions"]) == ["push the puck to the goal point", "reach the goal point"]
    assert (tmp_path / "m" / "model.safetensors").is_file()


def test_rust_trainer_names_a_broken_shard(tmp_path, binary, tiny_config):
    import subprocess

    rng = np.random.default_rng(2)
    w = DatasetWriter(tmp_path / "d", "mt10", (39,), "state", LOW, HIGH, episodes_per_shard=2)
    for e in _episodes(rng, 4):
        w.add(e)
    w.close()

    def train_error() -> str:
        r = subprocess.run([binary, "train", "--data", tmp_path / "d", "--out", tmp_path / "m",
                            "--config", tiny_config, "--steps", "1", "--quiet"],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode != 0
        return r.stderr

    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    shard = tmp_path / "d" / manifest["shards"][1]
    whole = shard.read_bytes()
    shard.write_bytes(whole[: len(whole) - 10])
    err = train_error()
    assert "shard-00001.safetensors is truncated or corrupt" in err and "panicked" not in err, err
    shard.write_bytes(whole)
    manifest["episodes"][2]["key"] = "no-such-episode"
    (tmp_path / "d" / "manifest.json").write_text(json.dumps(manifest))
    err = train_error()
    assert "has no tensor no-such-episode.observations" in err and "panicked" not in err, err
