"""``skilldiffuser-dataset relabel-lorel``: episodes cut where their label first holds, one more
episode per motion of a multi-motion label, and clear errors for datasets it cannot relabel."""

from __future__ import annotations

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from skilldiffuser_client.collect_lorel import LorelCollectConfig, collect_lorel
from skilldiffuser_client.dataset_cli import dataset_main
from skilldiffuser_client.envs.lorel_tasks import BY_PHRASE, holds_all


def _load(path):
    m = json.loads((path / "manifest.json").read_text())
    shards = {s: load_file(str(path / s)) for s in m["shards"]}
    return m, [(e, {k.split(".", 1)[1]: v for k, v in shards[m["shards"][e["shard"]]].items()
                    if k.startswith(e["key"] + ".")}) for e in m["episodes"]]


@pytest.fixture(scope="module")
def play(tmp_path_factory):
    out = tmp_path_factory.mktemp("play") / "d"
    collect_lorel(LorelCollectConfig(out=out, episodes=80, workers=1, seed=5, bias=0.5))
    return out


def _holds_first_at_the_end(e, t):
    """The label holds at the last observation kept (or only after it, for uncut episodes) and at
    no earlier one."""
    motions = tuple(BY_PHRASE[p] for p in e["task"].split(" and "))
    obs, states = t["observations"], t["states"]
    assert len(states) == len(obs) + 1 and len(t["actions"]) == len(obs) == e["length"]
    np.testing.assert_array_equal(obs, states[:-1])
    held = [holds_all(motions, states[0], s) for s in states]
    first = held.index(True)
    assert first == len(obs) - 1 or (first == len(obs) == 20)


def test_first_hold_cuts_every_episode_where_its_label_first_holds(play, tmp_path, capsys):
    out = tmp_path / "f"
    assert dataset_main(["relabel-lorel", str(play), "--out", str(out), "--mode", "first-hold"]) == 0
    assert "mode first-hold" in capsys.readouterr().out
    (m0, before), (m1, after) = _load(play), _load(out)
    assert [e["instruction"] for e, _ in before] == [e["instruction"] for e, _ in after]
    assert sum(e["length"] for e in m1["episodes"]) < sum(e["length"] for e in m0["episodes"])
    for (e, t), (_, t0) in zip(after, before, strict=True):
        _holds_first_at_the_end(e, t)
        np.testing.assert_array_equal(t["actions"], t0["actions"][: e["length"]])


def test_motions_adds_one_episode_per_motion_of_a_multi_motion_label(play, tmp_path):
    assert dataset_main(["relabel-lorel", str(play), "--out", str(tmp_path / "m")]) == 0
    _, before = _load(play)
    _, after = _load(tmp_path / "m")
    multi = [e for e, _ in before if " and " in e["task"]]
    assert multi, "the fixture needs multi-motion episodes"
    assert len(after) == len(before) + sum(len(e["task"].split(" and ")) for e in multi)
    singles = [e for e, _ in after if " and " not in e["task"]]
    assert all(e["instruction"] == e["task"] for e in singles if e["task"] in BY_PHRASE)
    for e, t in after:
        _holds_first_at_the_end(e, t)


def test_clear_errors(play, tmp_path):
    with pytest.raises(SystemExit, match="new directory"):
        dataset_main(["relabel-lorel", str(play), "--out", str(play)])
    with pytest.raises(SystemExit, match="not a dataset directory"):
        dataset_main(["relabel-lorel", str(tmp_path / "missing"), "--out", str(tmp_path / "x")])
