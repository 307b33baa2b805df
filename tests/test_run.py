"""`ultraslow run`: two OS processes, logs, report, determinism, clean stops."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from go2.mcaplog import read_messages

REPO = Path(__file__).resolve().parents[1]
REPORT_KEYS = {
    "fell",
    "duration_s",
    "wall_s",
    "realtime_factor",
    "deadline_miss_rate",
    "frames_dropped",
    "scenario",
    "seed",
    "policy",
}


def _run(out: Path, *args: str, timeout: float = 180) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "tools.cli", "run", "--out", str(out), "--json", *args]
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)


def _truth_digest(path: Path) -> tuple[int, str]:
    h = hashlib.sha256()
    n = 0
    for topic, t, msg in read_messages(path):
        h.update(json.dumps([topic, t, msg], sort_keys=True).encode())
        n += 1
    return n, h.hexdigest()


@pytest.mark.parametrize("transport", ["zenoh", "can"])
def test_run_stand_writes_logs_and_report(tmp_path: Path, transport: str) -> None:
    out = tmp_path / transport
    res = _run(out, "--scenario", "flat", "--policy", "stand", "--duration", "2", "--transport", transport)
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads(res.stdout)
    assert REPORT_KEYS <= rep.keys()
    assert rep["fell"] is False
    assert rep["policy"] == "stand" and rep["scenario"] == "flat"
    assert abs(rep["duration_s"] - 2.0) < 0.01
    assert rep["realtime_factor"] > 0
    assert sum(rep["frames_dropped"].values()) == 0
    assert 0.22 <= rep["base_height_final_m"] <= 0.34
    for f in ("run.mcap", "truth.mcap", "report.json", "scenario.yaml"):
        assert (out / f).is_file(), f
    topics = {t for t, _, _ in read_messages(out / "run.mcap")}
    assert {"/lowstate", "/lowcmd", "/mode", "/timing"} <= topics
    assert rep["processes"]["sim"]["returncode"] == 0
    assert rep["processes"]["controller"]["returncode"] == 0
    # The host's share of each tick: the simulator's physics wall time, the controller's CPU time
    # from state to command (one thread's CPU time never exceeds the wall time of the same span,
    # bar the µs between reading the two clocks).
    assert 0.0 < rep["sim_physics_us_p50"] <= rep["sim_physics_us_p99"]
    assert 0.0 < rep["tick_cpu_us_p50"] <= rep["tick_cpu_us_p99"]
    assert rep["tick_cpu_us_p50"] <= rep["tick_latency_us_p50"] + 5.0
    # Both processes say what became of their Zenoh I/O threads' priority (--io-priority 10).
    for name in ("sim_summary.json", "controller_summary.json"):
        io = json.loads((out / name).read_text())["io_threads"]
        assert io["priority"] == 10, (name, io)
        assert (io["policy"] == "SCHED_FIFO" and io["threads"] and io["error"] is None) or (
            io["policy"] == "normal" and "CAP_SYS_NICE" in io["error"]
        ), (name, io)


def test_lockstep_runs_are_deterministic(tmp_path: Path) -> None:
    digests = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        res = _run(out, "--scenario", "flat", "--policy", "stand", "--duration", "1.5", "--seed", "7")
        assert res.returncode == 0, res.stdout + res.stderr
        digests.append(_truth_digest(out / "truth.mcap"))
    assert digests[0][0] >= 750
    assert digests[0] == digests[1]


def test_lockstep_gait_with_appearing_pegs_is_repeatable(tmp_path: Path) -> None:
    """The pegs course's first step (pegs rising at 3-5.5 s, the first lift at ~8 s), twice: the
    footholds reach the controller in order with the states, so both runs command the same bytes
    and the simulator's truth is identical."""
    digests, cmds = [], []
    for k in range(2):
        out = tmp_path / f"g{k}"
        res = _run(out, "--scenario", "pegs", "--policy", "vbl", "--duration", "10")
        assert res.returncode == 0, res.stdout + res.stderr
        digests.append(_truth_digest(out / "truth.mcap"))
        cmds.append([m["raw"] for _, _, m in read_messages(out / "run.mcap", ["/lowcmd"])])
        assert [m for _, _, m in read_messages(out / "run.mcap", ["/footholds"])], "no footholds logged"
    assert len(cmds[0]) >= 4900
    assert cmds[0] == cmds[1]
    assert digests[0] == digests[1]


def test_ctrl_c_stops_both_processes_and_keeps_logs(tmp_path: Path) -> None:
    out = tmp_path / "int"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "--out",
            str(out),
            "--scenario",
            "flat",
            "--policy",
            "stand",
            "--duration",
            "600",
            "--clock",
            "realtime",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    # The log file is opened before the link is up: wait until ticks are being written to it
    # (a slow start-up on a loaded host took more than 1.5 s from there to the first tick).
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (
        (out / "run.mcap").exists() and (out / "run.mcap").stat().st_size > 64_000
    ):
        time.sleep(0.1)
    time.sleep(2.0)
    os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole process group
    stdout, _ = p.communicate(timeout=60)
    assert p.returncode == 130, stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["duration_s"] > 0.5
    assert rep["processes"]["sim"]["returncode"] == 0
    assert rep["processes"]["controller"]["returncode"] == 0
    assert sum(1 for _ in read_messages(out / "run.mcap")) > 100
