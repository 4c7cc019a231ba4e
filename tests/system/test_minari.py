"""Minari export/import: our collector's datasets → ``skilldiffuser-dataset export-minari`` → a
Minari dataset Minari itself reads → ``import-minari`` → the same dataset, which the real
``skilldiffuser train`` trains on; foreign Minari datasets without instructions.

What the round trip cannot carry, and so does not compare: the shard layout (import writes its
own shards), and extra tensors other than ``states``.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable

import minari  # the [minari] extra, which scripts/setup.sh installs
import numpy as np
import pytest
from gymnasium import spaces
from minari.data_collector import EpisodeBuffer

from skilldiffuser_client import cli, minari_io
from skilldiffuser_client.dataset import DatasetWriter, Recorded, read_episodes, read_manifest
from skilldiffuser_client.dataset_cli import dataset_main
from skilldiffuser_client.envs.lorel import STATE_DIM
from skilldiffuser_client.minari_io import minari_root


def _round_trip(data: pathlib.Path, tmp: pathlib.Path, dataset_id: str) -> pathlib.Path:
    """Exports ``data`` and imports it back through the CLI; returns the imported directory."""
    root = tmp / "minari"
    assert dataset_main(["export-minari", str(data), "--id", dataset_id, "--minari-root", str(root)]) == 0
    back = tmp / "back"
    assert dataset_main(["import-minari", dataset_id, "--out", str(back), "--minari-root", str(root)]) == 0
    return back


def _assert_same(original: pathlib.Path, back: pathlib.Path) -> None:
    a, b = read_manifest(original), read_manifest(back)
    for field in ("format", "version", "suite", "observation", "action"):
        assert a[field] == b[field], field
    assert len(a["episodes"]) == len(b["episodes"])
    for ea, eb in zip(read_episodes(original, a), read_episodes(back, b), strict=True):
        for field in ("instruction", "task", "length", "success"):
            assert ea.meta[field] == eb.meta[field], field
        assert sorted(eb.tensors) == sorted(ea.tensors)  # observations, actions and states, if any
        for name, t in ea.tensors.items():
            assert eb.tensors[name].dtype == t.dtype, name
            np.testing.assert_array_equal(eb.tensors[name], t, err_msg=name)


def _minari_view(root: pathlib.Path, dataset_id: str) -> tuple[minari.MinariDataset, list[dict]]:
    with minari_root(root):
        ds = minari.load_dataset(dataset_id)
    return ds, list(ds.storage.get_episode_metadata(ds.episode_indices))


@pytest.fixture(scope="module")
def lorel_state(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("lorel-state") / "data"
    assert cli.collect_main(["lorel", "--out", str(out), "--episodes", "20", "--workers", "1"]) == 0
    return out


def test_lorel_state_round_trip(lorel_state: pathlib.Path, tmp_path: pathlib.Path) -> None:
    back = _round_trip(lorel_state, tmp_path, "skilldiffuser/lorel-state-v0")
    _assert_same(lorel_state, back)

    # What a Minari user sees: T + 1 observations, the last the recorded state after the last action.
    ds, metas = _minari_view(tmp_path / "minari", "skilldiffuser/lorel-state-v0")
    m = read_manifest(lorel_state)
    assert len(ds) == len(m["episodes"]) and ds.total_steps == sum(e["length"] for e in m["episodes"])
    assert ds.storage.metadata["skilldiffuser"] == {"format": "skilldiffuser-dataset", "version": 1,
                                                    "suite": "lorel", "observation": m["observation"]}
    assert ds.storage.metadata["jpeg_encoding"] is False
    for stored, ep, meta in zip(read_episodes(lorel_state, m), ds.iterate_episodes(), metas, strict=True):
        np.testing.assert_array_equal(ep.observations, stored.tensors["states"])
        assert ep.observations.shape == (21, STATE_DIM) and ep.actions.shape == (20, 4)
        assert meta["instruction"] == stored.meta["instruction"] and meta["task"] == stored.meta["task"]
        assert not meta["final_observation_repeated"]
        assert ep.rewards.tolist() == [0.0] * 19 + [1.0]
        assert ep.terminations.tolist() == [False] * 19 + [True] and not ep.truncations.any()


def test_lorel_image_round_trip(tmp_path: pathlib.Path) -> None:
    data = tmp_path / "data"
    assert cli.collect_main(["lorel", "--out", str(data), "--episodes", "4", "--workers", "1",
                             "--observation", "image", "--bias", "1"]) == 0
    back = _round_trip(data, tmp_path, "lorel-image-v1")
    _assert_same(data, back)
    ds, metas = _minari_view(tmp_path / "minari", "lorel-image-v1")
    ep = ds[0]
    assert ep.observations["image"].shape == (21, 64, 64, 3) and ep.observations["image"].dtype == np.uint8
    assert ep.observations["state"].shape == (21, STATE_DIM)
    np.testing.assert_array_equal(ep.observations["image"][-1], ep.observations["image"][-2])
    assert metas[0]["final_observation_repeated"] and metas[0]["states_rows"] == 21


def _synthetic(out: pathlib.Path, kind: str) -> pathlib.Path:
    """MT10-shaped episodes the collector would take minutes for: one failed, images with T-row states."""
    rng = np.random.default_rng(0)
    shape = (39,) if kind == "state" else (32, 32, 3)
    w = DatasetWriter(out, "mt10", shape, kind, -np.ones(4, np.float32), np.ones(4, np.float32),
                      episodes_per_shard=2)
    episodes = [("reach-v3", "reach the goal", 7, True), ("push-v3", "push the puck", 5, False),
                ("reach-v3", "reach the goal", 1, True)]
    for task, text, t, success in episodes:
        obs = (rng.standard_normal((t, 39)).astype(np.float32) if kind == "state"
               else rng.integers(0, 256, (t, *shape), dtype=np.uint8))
        act = rng.uniform(-1, 1, (t, 4)).astype(np.float32)
        extra = {"states": rng.standard_normal((t, 39)).astype(np.float32)} if kind == "image" else None
        w.add(Recorded(task, text, obs, act, success), extra=extra)
    w.close()
    return out


@pytest.mark.parametrize("kind", ["state", "image"])
def test_synthetic_round_trip_with_failures(kind: str, tmp_path: pathlib.Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(minari_io, "CHUNK", 2)  # two writes: episode metadata must land on the right ids
    data = _synthetic(tmp_path / "data", kind)
    _assert_same(data, _round_trip(data, tmp_path, "mt10-synthetic-v0"))
    ds, metas = _minari_view(tmp_path / "minari", "mt10-synthetic-v0")
    failed = ds[1]
    assert failed.rewards.tolist() == [0.0] * 5
    assert failed.truncations.tolist() == [False] * 4 + [True] and not failed.terminations.any()
    assert [bool(m["success"]) for m in metas] == [True, False, True]
    assert [m["instruction"] for m in metas] == ["reach the goal", "push the puck", "reach the goal"]
    assert all(m["final_observation_repeated"] for m in metas)
    assert ("states_rows" in metas[0]) == (kind == "image")


def _foreign(root: pathlib.Path, dataset_id: str) -> None:
    """A Minari dataset not made by us: float64 states, no instructions, one episode truncated."""
    rng = np.random.default_rng(2)
    buffers = []
    for t, terminated in [(6, True), (4, False)]:
        last, never = np.arange(t) == t - 1, np.zeros(t, bool)
        buffers.append(EpisodeBuffer(
            observations=rng.standard_normal((t + 1, 3)), actions=rng.uniform(-2, 2, (t, 2)),
            rewards=np.ones(t), terminations=last if terminated else never,
            truncations=never if terminated else last, infos={}))
    with minari_root(root), pytest.warns(UserWarning):  # Minari's warnings about unset optional metadata
        minari.create_dataset_from_buffers(dataset_id, buffers, action_space=spaces.Box(-2.0, 2.0, (2,)),
                                           observation_space=spaces.Box(-np.inf, np.inf, (3,)))


def test_foreign_dataset_needs_an_instruction(tmp_path: pathlib.Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "minari"
    _foreign(root, "other/point-v2")
    base = ["import-minari", "other/point-v2", "--out", str(tmp_path / "d"), "--minari-root", str(root)]
    with pytest.raises(SystemExit, match="episode 0 has no instruction.*--instruction"):
        dataset_main(base)
    assert dataset_main([*base, "--instruction", "reach the point"]) == 0
    assert "2 episodes, 1 successful" in capsys.readouterr().out
    m = read_manifest(tmp_path / "d")
    assert m["suite"] == "other/point-v2" and m["action"]["low"] == [-2.0, -2.0]
    assert m["observation"] == {"kind": "state", "shape": [3], "dtype": "float32"}
    assert [(e["instruction"], e["task"], e["length"], e["success"]) for e in m["episodes"]] == [
        ("reach the point", "other/point-v2", 6, True), ("reach the point", "other/point-v2", 4, False)]
    ep = next(read_episodes(tmp_path / "d", m))
    assert ep.tensors["observations"].shape == (6, 3) and sorted(ep.tensors) == ["actions", "observations"]


def test_clear_errors(lorel_state: pathlib.Path, tmp_path: pathlib.Path) -> None:
    root = str(tmp_path / "minari")
    with pytest.raises(SystemExit, match="must look like"):
        dataset_main(["export-minari", str(lorel_state), "--id", "no-version", "--minari-root", root])
    assert dataset_main(["export-minari", str(lorel_state), "--id", "taken-v0", "--minari-root", root]) == 0
    with pytest.raises(SystemExit, match="already exists"):
        dataset_main(["export-minari", str(lorel_state), "--id", "taken-v0", "--minari-root", root])
    with pytest.raises(SystemExit, match="not found locally"):
        dataset_main(["import-minari", "absent-v0", "--out", str(tmp_path / "d"), "--minari-root", root])
    with pytest.raises(SystemExit, match="is not a dataset directory"):
        dataset_main(["export-minari", str(tmp_path), "--id", "x-v0", "--minari-root", root])


def test_trainer_trains_on_an_imported_dataset(lorel_state: pathlib.Path, tmp_path: pathlib.Path,
                                               binary: pathlib.Path, tiny_config: pathlib.Path,
                                               run_command: Callable[..., object]) -> None:
    back = _round_trip(lorel_state, tmp_path, "skilldiffuser/lorel-train-v0")
    run_command([binary, "train", "--data", back, "--out", tmp_path / "model", "--config", tiny_config,
                 "--steps", "2", "--quiet"])
    cfg = json.loads((tmp_path / "model" / "config.json").read_text())
    assert cfg["steps"] == 2 and cfg["data"]["suite"] == "lorel"
    assert (tmp_path / "model" / "model.safetensors").is_file()
    instructions = {e["instruction"] for e in read_manifest(lorel_state)["episodes"]}
    assert sorted(cfg["instructions"]) == sorted(instructions)
