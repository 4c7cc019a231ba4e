"""A short soak of the real server (scripts/soak.py; the 5-minute figures are in docs/deploy.md):
unary and stream episodes churning for 30 s with no error, every reply at its step and finite, the
server's memory flat and a clean SIGTERM exit."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_short_soak(binary, tmp_path):
    out = tmp_path / "soak.json"
    r = subprocess.run([sys.executable, str(REPO / "scripts" / "soak.py"), "--binary", str(binary),
                        "--checkpoint", str(REPO / "models" / "mt10-state"), "--episodes", "16",
                        "--episode-steps", "40", "--duration", "30", "--warmup", "8",
                        "--max-rss-growth-mib", "32", "--json", str(out)],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    report = json.loads(out.read_text())
    assert report["stream_episodes"] == 8 and report["episodes_run"] > 16  # episodes ended and restarted
    assert report["replan"]["n"] > 0 and report["step"]["n"] > report["replan"]["n"]
