"""The Wilson interval, the summaries, the figures and the server spec check, without a server."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from skilldiffuser_client.client import PolicyInfo
from skilldiffuser_client.eval_common import check_observation
from skilldiffuser_client.evaluate import Mt10Episode, format_table, summarise
from skilldiffuser_client.plots import instruction_words, skill_heatmap, skill_word_matrix, success_bar_chart
from skilldiffuser_client.stats import clustered_mean_interval, wilson_interval
from skilldiffuser_client.suite import EpisodeRecord, Outcome

PNG = b"\x89PNG\r\n\x1a\n"


def test_wilson_interval():
    assert wilson_interval(0, 0) == (0.0, 1.0)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)
    assert wilson_interval(10, 10)[1] == 1.0 and wilson_interval(10, 10)[0] == pytest.approx(0.7225, abs=1e-4)
    lo99, hi99 = wilson_interval(5, 10, z=2.576)
    assert lo99 < lo and hi99 > hi
    for k in range(21):
        lo, hi = wilson_interval(k, 20)
        assert 0.0 <= lo <= k / 20 <= hi <= 1.0
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_clustered_interval_counts_starts_not_episodes():
    # 10 starts of one task, half succeed, each start's outcome shared by its 13 phrasings: the
    # episodes are worth 10 draws, not 130, so the interval is as wide as Wilson's for 10.
    starts = [[i % 2 == 0] * 13 for i in range(10)]
    lo, hi = clustered_mean_interval({"t": starts})
    wlo, whi = wilson_interval(65, 130)
    assert lo < wlo and hi > whi and hi - lo > 0.45
    # The same episodes, each its own start: close to the pooled Wilson interval.
    lo1, hi1 = clustered_mean_interval({"t": [[x] for s in starts for x in s]})
    assert abs((hi1 - lo1) - (whi - wlo)) < 0.04
    # The mean over tasks; every task's starts are resampled within it; deterministic per seed.
    assert clustered_mean_interval({"a": [[True]], "b": [[False]]}) == (0.5, 0.5)
    assert clustered_mean_interval({"t": starts}, seed=3) == clustered_mean_interval({"t": starts}, seed=3)
    with pytest.raises(ValueError):
        clustered_mean_interval({"t": []})


def _typed_records() -> list[EpisodeRecord]:
    rows = []
    for seed in (0, 1):
        for task, ins, ok, skills in [("reach-v3", "Reach the goal point.", True, [0, 2]),
                                      ("push-v3", "push the puck", False, [1, 1])]:
            spec = Mt10Episode(task, ins, seed, 0, 1000 + seed, 0, seed * 100000)
            rows.append(EpisodeRecord(spec, Outcome(ok and seed == 0, 10 + seed, skills, [0, 3])))
    return rows


def _records() -> list[dict]:
    """The results.json entries of :func:`_typed_records`, what the figures read."""
    return [r.to_json() for r in _typed_records()]


def test_record_json():
    (r, *_) = _typed_records()
    assert r.to_json() == dict(task="reach-v3", instruction="Reach the goal point.", seed=0, episode=0,
                               benchmark_seed=1000, variation=0, episode_seed=0, success=True, steps=10,
                               skills=[0, 2], replan_steps=[0, 3])


def test_summarise():
    r = summarise(_typed_records(), ["reach-v3", "push-v3"], (0, 1), per_instruction=True)
    assert r["tasks"]["reach-v3"]["rate"] == 0.5 and r["tasks"]["push-v3"]["rate"] == 0.0
    assert r["tasks"]["reach-v3"]["per_seed"] == {"0": 1.0, "1": 0.0}
    assert r["overall"]["rate"] == 0.25 and r["overall"]["n"] == 4 and r["overall"]["successes"] == 1
    assert r["overall"]["ci"] == list(wilson_interval(1, 4))
    assert r["overall"]["per_seed"] == {"0": 0.5, "1": 0.0}
    assert r["overall"]["mean_steps"] == 10.5
    assert "ci_starts" not in r["overall"]  # one episode per start: the pooled interval says it all
    # A second instruction on every start: now starts are shared and the by-start interval is there.
    shared = _typed_records() + [EpisodeRecord(dataclasses.replace(x.spec, instruction="reach"), x.outcome)
                                 for x in _typed_records()]
    lo, hi = summarise(shared, ["reach-v3", "push-v3"], (0, 1), per_instruction=False)["overall"]["ci_starts"]
    assert 0.0 <= lo <= 0.25 <= hi <= 0.5  # reach's two starts: one success, one failure
    assert r["instructions"]["push-v3"]["push the puck"]["n"] == 2
    text = format_table(r)
    assert "average" in text and "per-seed averages" in text and "reach-v3" in text
    assert "start as the unit" not in text
    assert "start as the unit" in format_table(summarise(shared, ["reach-v3", "push-v3"], (0, 1), False))


def test_skill_word_matrix():
    words = instruction_words("Pick a puck, and place the puck to the goal")
    assert words == ["pick", "puck", "place", "goal"]
    m = skill_word_matrix(_records(), num_skills=4)
    assert m["words"] == ["reach", "goal", "point", "push", "puck"]
    assert m["skills"] == [0, 1, 2, 3]
    f = np.array(m["frequency"])
    assert f.shape == (4, 5)
    np.testing.assert_allclose(f.sum(axis=0), 1.0)
    np.testing.assert_allclose(f[:, 0], [0.5, 0.0, 0.5, 0.0])
    np.testing.assert_allclose(f[:, 3], [0.0, 1.0, 0.0, 0.0])
    # without num_skills: up to the highest skill seen
    assert skill_word_matrix(_records())["skills"] == [0, 1, 2]


def test_figures(tmp_path):
    recs = _records()
    r = summarise(_typed_records(), ["reach-v3", "push-v3"], (0, 1), per_instruction=False)
    assert success_bar_chart(r, tmp_path / "s.png").read_bytes()[:8] == PNG
    assert skill_heatmap(recs, tmp_path / "k.png", num_skills=8).read_bytes()[:8] == PNG
    assert skill_heatmap([], tmp_path / "empty.png").read_bytes()[:8] == PNG


def _info(kind: str, shape: tuple[int, ...], action_dim: int = 4) -> PolicyInfo:
    return PolicyInfo(model_id="m", checkpoint_sha256="0" * 64, observation_kind=kind,
                      observation_shape=shape, action_dim=action_dim,
                      action_low=-np.ones(action_dim, np.float32),
                      action_high=np.ones(action_dim, np.float32), horizon=4, replan_every=3, num_skills=8,
                      training_instructions=[], raw=None)


def _observation(info: PolicyInfo, address: str) -> tuple[str, int]:
    return check_observation(info, address, "MT10", (39,), 4)


def test_observation_kind_check():
    assert _observation(_info("state", (39,)), "addr") == ("state", 64)
    assert _observation(_info("image", (96, 96, 3)), "addr") == ("image", 96)
    with pytest.raises(RuntimeError, match=r"shape \[40\]; MT10 states have shape \[39\]"):
        _observation(_info("state", (40,)), "addr")
    with pytest.raises(RuntimeError, match="square RGB"):
        _observation(_info("image", (64, 48, 3)), "addr")
    with pytest.raises(RuntimeError, match="6-d actions"):
        _observation(_info("state", (39,), action_dim=6), "addr")
    with pytest.raises(RuntimeError, match="'depth'"):
        _observation(_info("depth", (39,)), "addr")
