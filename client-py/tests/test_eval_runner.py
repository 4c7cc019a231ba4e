"""The one evaluation runner: ``--instructions FILE`` for LOReL, progress shaped for where it goes,
and Ray tasks giving the process pool's results — without a server (the reference policies)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest

from skilldiffuser_client import cli
from skilldiffuser_client.progress import Progress

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def _comparable(r: dict) -> dict:
    """results.json minus what may differ between two runs of the same episodes (where they ran
    and where they were written)."""
    config = {k: v for k, v in r["config"].items() if k not in ("out", "ray", "workers")}
    return {**r, "config": config}


def test_lorel_instructions_file(tmp_path, capsys):
    """The example file's phrasings replace the listed tasks' own, keep their starts, and are
    reported per instruction and per category (list → ``custom``, object → its categories)."""
    base = ["lorel", "--policy", "random", "--repeats", "2", "--workers", "1",
            "--tasks", "open drawer", "turn faucet left", "--categories", "seen"]
    assert cli.eval_main([*base, "--out", str(tmp_path / "own")]) == 0
    assert cli.eval_main([*base, "--instructions", str(EXAMPLES / "instructions-lorel.json"),
                          "--out", str(tmp_path / "file")]) == 0
    text = capsys.readouterr().out
    given = json.loads((EXAMPLES / "instructions-lorel.json").read_text())
    r = _results(tmp_path / "file")
    assert r["config"]["instructions"] == given
    assert list(r["instructions"]["open drawer"]) == given["open drawer"]
    faucet = [s for phrasings in given["turn faucet left"].values() for s in phrasings]
    assert list(r["instructions"]["turn faucet left"]) == faucet
    assert set(r["rephrase"]["categories"]) == {"custom", "polite", "terse"}
    assert r["protocol"]["instructions"] == 5 and r["tasks"]["open drawer"]["n"] == 4
    assert "'yank the drawer open'" in text and "polite" in text
    # every phrasing of a task runs from the same starts with the same seeds as the suite's own
    own = {(e["task"], e["repeat"]): e["episode_seed"] for e in _results(tmp_path / "own")["episodes"]}
    assert {(e["task"], e["repeat"]): e["episode_seed"] for e in r["episodes"]} == own


@pytest.mark.parametrize("content, message", [
    ('["open drawer"]', "JSON object mapping a task"),
    ('{"fly away": ["x"]}', "unknown lorel tasks"),
    ('{"open drawer": "pull it"}', "non-empty list of non-empty strings"),
    ('{"open drawer": {"polite": []}}', r"instructions\['open drawer'\]\['polite'\]"),
    ("{nope", "cannot read the instructions file"),
])
def test_bad_instructions_file(tmp_path, content, message):
    path = tmp_path / "ins.json"
    path.write_text(content)
    with pytest.raises(SystemExit, match=message):
        cli.eval_main(["lorel", "--policy", "random", "--repeats", "1", "--workers", "1",
                       "--instructions", str(path), "--out", str(tmp_path / "o")])


def test_progress_off_a_terminal():
    """One plain line per interval and a last one, no carriage-return frames."""
    out = io.StringIO()
    p = Progress(3, "eval x (y)", stream=out, every_s=3600)
    for ok in (True, False, True):
        p.update(ok)
    p.close()
    assert out.getvalue().splitlines() == [out.getvalue().strip()]
    assert out.getvalue().startswith("eval x (y): 3/3 episodes, 2 successes") and "\r" not in out.getvalue()
    out = io.StringIO()
    p = Progress(2, "eval", stream=out, every_s=0)
    p.update(False)
    p.update(False)
    assert len(out.getvalue().splitlines()) == 2 and "s left" in out.getvalue().splitlines()[0]


def test_progress_on_a_terminal():
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    out = Tty()
    p = Progress(2, "eval", stream=out)
    p.update(True)
    p.close()
    assert p.bar is not None and "\r" in out.getvalue() and "successes=1/1" in out.getvalue()


def test_ray_matches_the_process_pool(tmp_path):
    """Episodes as Ray tasks on a local 2-CPU Ray give the process pool's results.json."""
    ray = pytest.importorskip("ray")
    runs = [("lorel", "random", ["--tasks", "open drawer", "--categories", "seen", "human"]),
            ("lorel-compose", "expert", ["--tasks", "move black mug down",
                                         "close drawer and turn faucet left"])]
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        for suite, policy, extra in runs:
            argv = [suite, "--policy", policy, "--repeats", "2", "--seeds", "0", "1", *extra]
            assert cli.eval_main([*argv, "--workers", "2", "--out", str(tmp_path / f"{suite}-pool")]) == 0
            assert cli.eval_main([*argv, "--ray", "--out", str(tmp_path / f"{suite}-ray")]) == 0
            pool, on_ray = _results(tmp_path / f"{suite}-pool"), _results(tmp_path / f"{suite}-ray")
            assert on_ray["config"]["ray"] == "local" and len(on_ray["episodes"]) == len(pool["episodes"]) > 4
            assert _comparable(on_ray) == _comparable(pool)
    finally:
        ray.shutdown()
