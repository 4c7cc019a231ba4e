"""The skill numbers (codes used, share per code, task/instruction–code NMI) on hand-made records,
and their command line on a results.json."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from skilldiffuser_client.skill_stats import (
    entropy_bits,
    format_skills,
    main,
    mutual_information_bits,
    normalised_mi,
    results_skill_stats,
    skill_stats,
)

TASKS = ("reach", "push", "open")


def _rec(task: str, skills: list[int], instruction: str | None = None) -> dict:
    return dict(task=task, instruction=instruction or f"{task} it", skills=skills,
                replan_steps=list(range(0, 3 * len(skills), 3)), success=False, steps=3 * len(skills))


def test_entropy_and_mutual_information():
    assert entropy_bits([]) == 0.0 and entropy_bits([0, 0]) == 0.0 and entropy_bits([5]) == 0.0
    assert entropy_bits([1, 1, 1, 1]) == pytest.approx(2.0)
    assert entropy_bits([3, 1]) == pytest.approx(-(0.75 * math.log2(0.75) + 0.25 * math.log2(0.25)))
    assert mutual_information_bits(np.eye(4)) == pytest.approx(2.0)
    assert mutual_information_bits(np.ones((3, 5))) == pytest.approx(0.0, abs=1e-12)
    assert mutual_information_bits(np.zeros((2, 2))) == 0.0
    assert normalised_mi(np.eye(3) * 7) == pytest.approx(1.0)
    assert normalised_mi(np.array([[4, 0], [0, 0]])) == 0.0  # both entropies 0


def test_task_aligned_codes_give_nmi_one():
    # task i always chooses code 2i; two phrasings per task, so instructions split each task
    recs = [_rec(t, [2 * i] * 3, f"{t} {v}") for i, t in enumerate(TASKS) for v in ("a", "b")]
    s = skill_stats(recs, num_codes=8)
    assert s["num_codes"] == 8 and s["replans"] == 18 and s["codes_used"] == 3
    assert s["share_per_code"] == {"0": pytest.approx(1 / 3), "2": pytest.approx(1 / 3),
                                   "4": pytest.approx(1 / 3)}
    assert s["code_entropy_bits"] == pytest.approx(math.log2(3))
    assert s["task_code_nmi"] == pytest.approx(1.0)
    # I(instruction; code) = H(code) = log 3, H(instruction) = log 6
    assert s["instruction_code_nmi"] == pytest.approx(math.sqrt(math.log(3) / math.log(6)))
    assert s["per_task"] == {t: dict(code=2 * i, share=1.0, replans=6) for i, t in enumerate(TASKS)}


def test_one_code_for_everything_gives_zero():
    s = skill_stats([_rec(t, [5, 5, 5, 5]) for t in TASKS], num_codes=20)
    assert s["codes_used"] == 1 and s["share_per_code"] == {"5": 1.0}
    assert s["code_entropy_bits"] == 0.0 and s["task_code_nmi"] == 0.0 and s["instruction_code_nmi"] == 0.0
    assert s["per_task"]["push"] == dict(code=5, share=1.0, replans=4)


def test_independent_codes_give_nmi_near_zero():
    exact = skill_stats([_rec(t, [0, 1, 2, 3]) for t in TASKS], num_codes=4)  # same mix in every task
    assert exact["task_code_nmi"] == pytest.approx(0.0, abs=1e-12)
    assert exact["code_entropy_bits"] == pytest.approx(2.0)
    assert exact["per_task"]["reach"] == dict(code=0, share=0.25, replans=4)  # ties: lowest code
    rng = np.random.default_rng(0)
    drawn = [_rec(t, rng.integers(0, 8, 100).tolist()) for t in TASKS for _ in range(20)]
    s = skill_stats(drawn, num_codes=8)
    assert s["codes_used"] == 8 and s["task_code_nmi"] < 0.005 and s["instruction_code_nmi"] < 0.005


def test_partial_alignment_is_between():
    # reach and push share code 1; open has its own code 7
    s = skill_stats([_rec("reach", [1, 1]), _rec("push", [1, 1]), _rec("open", [7, 7])], num_codes=8)
    assert 0.0 < s["task_code_nmi"] < 1.0
    assert s["task_code_nmi"] == pytest.approx(
        entropy_bits([4, 2]) / math.sqrt(entropy_bits([1, 1, 1]) * entropy_bits([4, 2])))


def test_no_skills_and_no_replans():
    assert skill_stats([_rec("reach", [0, 0])], num_codes=0) is None  # a model without skills
    s = skill_stats([_rec("reach", [])], num_codes=4)
    assert s["codes_used"] == 0 and s["replans"] == 0 and s["share_per_code"] == {}
    assert s["task_code_nmi"] == 0.0 and s["per_task"]["reach"] == dict(code=None, share=0.0, replans=0)
    assert skill_stats([_rec("reach", [0, 6])])["num_codes"] == 7  # no codebook size: highest + 1


def test_format_skills():
    s = skill_stats([_rec(t, [i]) for i, t in enumerate(TASKS)], num_codes=20)
    assert format_skills(s) == ("skills: 3 of 20 codes used, task–code NMI 1.00, instruction–code NMI "
                                "1.00, code entropy 1.58 bits (3 replans)")


def _results(num_skills: int | None, recs: list[dict]) -> dict:
    out = dict(policy="server" if num_skills is not None else "random", tasks={}, episodes=recs)
    if num_skills is not None:
        out["server"] = dict(num_skills=num_skills, planner="skill_diffuser" if num_skills else "flat_bc")
    return out


def test_results_skill_stats():
    recs = [_rec(t, [i, i]) for i, t in enumerate(TASKS)]
    stats, line = results_skill_stats(_results(8, recs))
    assert stats == skill_stats(recs, 8) and line == format_skills(stats)
    assert results_skill_stats(_results(0, recs)) == (None, "skills: none (flat_bc has no skill codes)")
    assert results_skill_stats(_results(None, recs))[0] is None
    assert results_skill_stats({"expert": True, "episodes": []})[1] == \
        "skills: none (policy 'expert' chooses no skills)"


def test_cli(tmp_path, capsys):
    recs = [_rec(t, [i, i, 3]) for i, t in enumerate(TASKS)]
    path = tmp_path / "results.json"
    path.write_text(json.dumps(_results(8, recs)))
    assert main([str(path)]) == 0
    line, _, body = capsys.readouterr().out.partition("\n")
    assert line == format_skills(skill_stats(recs, 8)) and json.loads(body) == skill_stats(recs, 8)
    assert "skills" not in json.loads(path.read_text())
    assert main([str(path), "--write"]) == 0
    on_disk = json.loads(path.read_text())
    assert on_disk["skills"] == skill_stats(recs, 8) and list(on_disk)[-2:] == ["skills", "episodes"]
    base = tmp_path / "baseline.json"
    base.write_text(json.dumps(_results(0, recs)))
    capsys.readouterr()
    assert main([str(path), str(base)]) == 0
    out = capsys.readouterr().out
    assert f"# {base}\nskills: none (flat_bc has no skill codes)\nnull" in out
