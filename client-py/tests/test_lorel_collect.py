"""``skilldiffuser-collect lorel``: hindsight labels match the stored states, the dataset format,
reproducibility across worker splits, image datasets."""

from __future__ import annotations

import json
import re

import numpy as np
from safetensors.numpy import load_file

from skilldiffuser_client import cli
from skilldiffuser_client.collect_lorel import (
    LorelCollectConfig,
    collect_lorel,
    directed_motions,
    label_statistics,
)
from skilldiffuser_client.envs.lorel import STATE_DIM
from skilldiffuser_client.envs.lorel_phrasings import EVALUATION_ONLY_WORDS, PHRASINGS
from skilldiffuser_client.envs.lorel_tasks import BY_PHRASE, motions_between


def _load(path):
    m = json.loads((path / "manifest.json").read_text())
    shards = {s: load_file(str(path / s)) for s in m["shards"]}
    return m, [(e, shards[m["shards"][e["shard"]]]) for e in m["episodes"]]


def test_labels_match_the_states(tmp_path, capsys):
    rc = cli.collect_main(["lorel", "--out", str(tmp_path / "d"), "--episodes", "40", "--workers", "1",
                           "--bias", "0.5"])
    assert rc == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "open drawer" in printed and "dropped" in printed
    assert re.search(r"^collect lorel: 40/40 episodes, \d+ kept", captured.err, re.M)  # lines, not a bar
    assert "\r" not in captured.err
    m, eps = _load(tmp_path / "d")
    assert m["suite"] == "lorel"
    assert m["observation"] == {"kind": "state", "shape": [STATE_DIM], "dtype": "float32"}
    assert m["action"]["low"] == [-1.0] * 4 and m["action"]["high"] == [1.0] * 4
    assert 0 < len(eps) <= 40
    assert f"kept {len(eps)} of 40 episodes" in printed
    for e, t in eps:
        obs, act, states = t[f"{e['key']}.observations"], t[f"{e['key']}.actions"], t[f"{e['key']}.states"]
        assert e["success"] is True and e["length"] == 20
        assert obs.shape == (20, STATE_DIM) and act.shape == (20, 4) and states.shape == (21, STATE_DIM)
        np.testing.assert_array_equal(obs, states[:20])  # observation t is the state before action t
        assert np.all(np.abs(act) <= 1.0)
        moved = [m.phrase for m in motions_between(states[0], states[-1])]
        assert moved and e["task"] == " and ".join(moved)
        parts = e["instruction"].split(" and ")
        assert sorted(parts) == sorted(moved) and all(p in BY_PHRASE for p in parts)


def test_reproducible_across_workers(tmp_path):
    a = collect_lorel(LorelCollectConfig(out=tmp_path / "a", episodes=60, workers=1, seed=3))
    b = collect_lorel(LorelCollectConfig(out=tmp_path / "b", episodes=60, workers=2, seed=3))
    assert a.labels == b.labels and a.attempted == b.attempted == 60
    (ma, ea), (mb, eb) = _load(tmp_path / "a"), _load(tmp_path / "b")
    assert ma["episodes"] == mb["episodes"]
    for (e, ta), (_, tb) in zip(ea, eb, strict=True):
        np.testing.assert_array_equal(ta[f"{e['key']}.actions"], tb[f"{e['key']}.actions"])
        np.testing.assert_array_equal(ta[f"{e['key']}.states"], tb[f"{e['key']}.states"])
    c = collect_lorel(LorelCollectConfig(out=tmp_path / "c", episodes=60, workers=1, seed=4))
    assert c.labels != a.labels
    text = label_statistics(a)
    assert "motions per episode" in text and f"of {a.attempted} episodes" in text


def test_image_dataset(tmp_path):
    c = collect_lorel(LorelCollectConfig(out=tmp_path / "img", episodes=6, workers=1, observation="image"))
    m, eps = _load(tmp_path / "img")
    assert m["observation"] == {"kind": "image", "shape": [64, 64, 3], "dtype": "uint8"}
    assert len(eps) == len(c.labels) > 0
    for e, t in eps:
        obs = t[f"{e['key']}.observations"]
        assert obs.dtype == np.uint8 and obs.shape == (20, 64, 64, 3)
        assert not np.array_equal(obs[0], obs[-1])  # the arm moved
        assert t[f"{e['key']}.states"].shape == (21, STATE_DIM)


def test_varied_phrasings_keep_the_episodes_and_the_evaluation_words_unseen(tmp_path):
    seen = collect_lorel(LorelCollectConfig(out=tmp_path / "s", episodes=40, workers=1, bias=0.5))
    varied = collect_lorel(LorelCollectConfig(out=tmp_path / "v", episodes=40, workers=1, bias=0.5,
                                              phrasings="varied"))
    assert [t for t, _ in seen.labels] == [t for t, _ in varied.labels]  # the same episodes
    (_, es), (_, ev) = _load(tmp_path / "s"), _load(tmp_path / "v")
    for (e, ts), (_, tv) in zip(es, ev, strict=True):
        np.testing.assert_array_equal(ts[f"{e['key']}.actions"], tv[f"{e['key']}.actions"])
    assert len({i for _, i in varied.labels}) > len({i for _, i in seen.labels})
    for task, instruction in varied.labels:  # each part is a phrasing of its motion, in some order
        parts = instruction.split(" and ")
        motions = [BY_PHRASE[p] for p in task.split(" and ")]
        assert len(parts) == len(motions)
        assert all(any(p in PHRASINGS[m] for m in motions) for p in parts)


def test_the_phrasing_grammar_never_uses_an_evaluation_only_word():
    from skilldiffuser_client.envs.lorel_instructions import eval_instructions

    unseen = {"shut", "pull", "container", "rotate", "tap", "push", "dark", "light", "cup"}
    assert unseen <= EVALUATION_ONLY_WORDS
    evaluation = {e.instruction for e in eval_instructions()}
    for m, phrasings in PHRASINGS.items():
        assert phrasings[0] == m.phrase and len(set(phrasings)) == len(phrasings) >= 10
        for p in phrasings:
            assert not set(re.findall(r"[a-z]+", p)) & EVALUATION_ONLY_WORDS, p
            assert p == m.phrase or p not in evaluation, p


def test_pairs_direct_two_objects_over_forty_steps(tmp_path):
    rng = np.random.default_rng(0)
    for _ in range(50):
        first, second = directed_motions(rng, pair=True)
        assert first.obj != second.obj
    assert len(directed_motions(rng, pair=False)) == 1
    cfg = LorelCollectConfig(out=tmp_path / "p", episodes=40, workers=1, bias=1.0, pairs=1.0)
    paired = collect_lorel(cfg)
    _, eps = _load(tmp_path / "p")
    assert {e["length"] for e, _ in eps} == {40}
    assert sum(len(task.split(" and ")) >= 2 for task, _ in paired.labels) > len(paired.labels) / 3
