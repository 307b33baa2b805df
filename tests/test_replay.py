"""`ultraslow replay`: a lockstep run replayed offline reproduces its commands exactly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from go2.mcaplog import LogError
from tools.replay import replay

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def stand_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("replay") / "run"
    cmd = [
        sys.executable,
        "-m",
        "tools.cli",
        "run",
        "--scenario",
        "flat",
        "--policy",
        "stand",
        "--duration",
        "1.5",
        "--out",
        str(out),
        "--json",
    ]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    return out


def test_replay_of_lockstep_run_is_exact(stand_run: Path) -> None:
    res = replay(stand_run / "run.mcap")
    assert res.ticks >= 700
    assert res.identical_commands == res.ticks
    assert all(v == 0.0 for v in res.max_abs_diff.values())


def test_replay_cli_json(stand_run: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "tools.cli", "replay", str(stand_run / "run.mcap"), "--json"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert d["zero_difference"] is True
    # the in-process step timing of every replayed tick (issue 3's per-tick figure)
    assert 0.0 < d["step_us_p50"] <= d["step_us_p99"] <= d["step_us_max"]


def test_replay_refuses_a_truth_log(stand_run: Path) -> None:
    with pytest.raises(LogError):
        replay(stand_run / "truth.mcap")
    out = subprocess.run(
        [sys.executable, "-m", "tools.cli", "replay", str(stand_run / "truth.mcap")],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
