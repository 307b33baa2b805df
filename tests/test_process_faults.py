"""Process faults: a controller killed with kill -9, the watchdog, a restarted controller, and run's exit code."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from go2.constants import CONTROL_DT
from go2.mcaplog import read_messages
from tools.run import free_tcp_endpoint

REPO = Path(__file__).resolve().parents[1]
PY = [sys.executable, "-m", "tools.cli"]


def _wait_for(path: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert path.exists(), f"{path} never appeared"


def _sim_time(truth: Path) -> float:
    last = 0.0
    for _topic, t, _msg in read_messages(truth, ["/sim/truth"]):
        last = t
    return last


def test_killed_controller_is_damped_by_watchdog_and_a_restart_reattaches(tmp_path: Path) -> None:
    ep = free_tcp_endpoint()
    common = ["--scenario", "flat", "--endpoint", ep]
    sim_out, c1_out, c2_out = tmp_path / "sim", tmp_path / "c1", tmp_path / "c2"
    sim = subprocess.Popen(
        PY + ["sim", *common, "--duration", "8", "--clock", "realtime", "--out", str(sim_out), "--json"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    c1 = subprocess.Popen(
        PY + ["controller", *common, "--out", str(c1_out)],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait_for(c1_out / "run.mcap")
        time.sleep(2.5)  # stand up
        os.kill(c1.pid, signal.SIGKILL)
        c1.wait(timeout=10)
        time.sleep(0.3)  # a few hundred ms without commands: damping, the robot sags but still stands
        c2 = subprocess.Popen(
            PY + ["controller", *common, "--out", str(c2_out), "--json"],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        sim_stdout, _ = sim.communicate(timeout=60)
        c2_stdout, _ = c2.communicate(timeout=30)
    finally:
        for p in (sim, c1):
            if p.poll() is None:
                p.kill()
    assert sim.returncode == 0, sim_stdout
    assert c2.returncode == 0, c2_stdout
    summary = json.loads((sim_out / "sim_summary.json").read_text())
    assert summary["counters"]["watchdog_events"] >= 1
    assert summary["counters"]["controller_restarts"] >= 1
    # Watchdog engaged within 20 ms of simulated time after the last command.
    truth = [m for _tp, _t, m in read_messages(sim_out / "truth.mcap", ["/sim/truth"])]
    first_damp = next(m for m in truth if m["damping"])
    assert 0.020 - 1e-9 <= first_damp["cmd_age_s"] <= 0.020 + 0.002 + 1e-9, first_damp["cmd_age_s"]
    # The killed controller's log is readable up to (about) the kill: it may lose what was not yet
    # on disk, at most one flush interval (0.5 s of log time) plus the deferred backlog (2000
    # messages, ~140 ticks). Counted against the simulated time of its last command, not wall time
    # (a loaded machine runs the lockstep slower).
    ticks_sent = (first_damp["t"] - first_damp["cmd_age_s"]) / CONTROL_DT
    n1 = sum(1 for _ in read_messages(c1_out / "run.mcap", ["/lowcmd"]))
    assert ticks_sent > 100 and ticks_sent - 400 <= n1 <= ticks_sent + 2, (n1, ticks_sent)
    # The restarted controller stood the robot back up.
    final = [m for _tp, _t, m in read_messages(sim_out / "truth.mcap", ["/sim/truth"])][-1]
    assert 0.22 <= final["base_pos"][2] <= 0.34, final["base_pos"]
    assert not final["damping"]


def test_run_reports_a_killed_controller_and_exits_nonzero(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = subprocess.Popen(
        PY
        + [
            "run",
            "--scenario",
            "flat",
            "--policy",
            "stand",
            "--duration",
            "6",
            "--clock",
            "realtime",
            "--out",
            str(out),
            "--json",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    _wait_for(out / "run.mcap")
    time.sleep(2.0)
    pids = subprocess.run(
        ["pgrep", "-f", f"tools.cli controller .*{out}"], capture_output=True, text=True
    ).stdout.split()
    assert pids, "controller process not found"
    os.kill(int(pids[0]), signal.SIGKILL)
    stdout, _ = p.communicate(timeout=60)
    assert p.returncode == 1, stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["processes"]["controller"]["exit"] == "killed by SIGKILL"
    assert rep["processes"]["sim"]["returncode"] == 0
    assert rep["watchdog_events"] >= 1
    assert _sim_time(out / "truth.mcap") > 5.9
