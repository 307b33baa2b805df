"""What a user meets when things go wrong: a lost controller, faults in lockstep, transport errors,
cut logs, exit codes and progress."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from go2.mcaplog import McapLog, is_cut, read_messages, recover
from go2.scenario import load_scenario
from tools.run import EXIT_FAILED, EXIT_OK, Progress, RunOptions, exit_code, launch, outcome, stopped_from_outside

REPO = Path(__file__).resolve().parents[1]
PY = [sys.executable, "-m", "tools.cli"]


def _cli(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(PY + list(args), cwd=REPO, capture_output=True, text=True, timeout=timeout)


# ---- 1. lockstep: a lost controller, and faults that cost simulated time only --------------------


@pytest.mark.timeout(900)
def test_lockstep_run_ends_soon_after_the_controller_is_killed(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = subprocess.Popen(
        PY + ["run", "--scenario", "balance", "--policy", "vbl", "--duration", "30", "--out", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while not (out / "run.mcap").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(3.0)
        pid = json.loads((out / "processes.json").read_text())["controller"]["pid"]
        os.kill(pid, signal.SIGKILL)
        t_kill = time.monotonic()
        stdout, _ = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == EXIT_FAILED, stdout
    assert "controller lost at t = " in stdout, stdout
    sim = json.loads((out / "sim_summary.json").read_text())
    assert sim["stop_reason"] == "controller_lost"
    # The simulator stopped within 2 s of wall time of the kill (it was 30 min before: one tick
    # per lockstep timeout), after its tail of damped motors.
    assert os.path.getmtime(out / "sim_summary.json") - (time.time() - (time.monotonic() - t_kill)) < 2.0
    assert sim["sim_s"] < 29.0 and sim["counters"]["watchdog_events"] == 1
    rep = json.loads((out / "report.json").read_text())
    assert rep["controller_lost_at_s"] == pytest.approx(sim["controller_lost_at_s"])
    assert rep["outcome"].startswith("controller lost at t = ")
    assert "killed by SIGKILL" in rep["outcome"] and "watchdog" in rep["outcome"]
    assert rep["processes"]["controller"]["pid"] == pid
    ctl_log = (out / "controller.log").read_text().splitlines()
    assert ctl_log[0].startswith("$ ultraslow controller") and "killed by SIGKILL" in ctl_log[-1]
    assert rep["policy"] == "vbl" and rep["tick_latency_us_p50"] is not None  # from the log's /timing
    assert "outcome" in stdout and "controller lost" in stdout.split("outcome", 1)[1].splitlines()[0]
    # Both logs open with the mcap library's own reader, in log-time order.
    from mcap.reader import make_reader

    for name in ("truth.mcap", "run.mcap"):
        with open(out / name, "rb") as f:
            n = sum(1 for _ in make_reader(f).iter_messages(log_time_order=True))
        assert n == sum(1 for _ in read_messages(out / name)) > 100, name
    # The controller's log is written by its own writer process (go2.logwriter), which finishes the
    # file when the controller dies; a log cut all the same is recovered by `run` and listed here.
    assert rep.get("logs_recovered") in (None, [], ["run.mcap"]) and rep["logs_cut"] == []


@pytest.mark.timeout(900)
def test_lockstep_faults_never_wait_out_a_timeout(tmp_path: Path) -> None:
    """Drop, latency and corruption on both directions in lockstep: every lost or delayed message
    costs the robot simulated time, never the wall-clock timeout (5 s here, so one would show)."""
    sc = load_scenario(
        "balance", ["faults.drop_rate=0.05", "faults.latency_ms=4", "faults.corrupt_rate=0.05"], seed=None
    )
    seen: list[Progress] = []
    rep, rc = launch(
        RunOptions(scenario=sc, policy="vbl", duration_s=1.0, out_dir=tmp_path / "f", lockstep_timeout_s=5.0,
                   plots=False),
        progress=lambda pr: seen.append(Progress(pr.t_s, pr.duration_s, pr.support, pr.steps)),
    )
    sim = json.loads((tmp_path / "f" / "sim_summary.json").read_text())
    ctl = json.loads((tmp_path / "f" / "controller_summary.json").read_text())
    assert rc == EXIT_OK and not rep["fell"], rep["outcome"]
    assert sim["counters"]["lockstep_timeouts"] == 0
    inj_cmd = sim["faults_injected"]
    assert inj_cmd["dropped"] > 0 and inj_cmd["corrupted"] > 0 and inj_cmd["delayed"] > 0
    assert sim["frames_dropped"]["crc"] + sim["frames_dropped"]["bad_dlc"] + sim["frames_dropped"]["malformed"] > 0
    assert ctl["frames_dropped"]["crc"] + ctl["frames_dropped"]["bad_dlc"] + ctl["frames_dropped"]["malformed"] > 0
    # Progress was followed from the truth side channel, up to the end.
    assert seen and seen[-1].t_s == pytest.approx(1.0, abs=0.01) and seen[-1].support == "4 legs"
    assert all(a.t_s <= b.t_s for a, b in zip(seen, seen[1:], strict=False))


@pytest.mark.timeout(300)
def test_progress_follows_a_simulator_that_starts_late(tmp_path: Path) -> None:
    """The truth listener opens before the simulator listens (``launch`` starts it right after the
    processes); a short run that begins seconds later, in a gap of Zenoh's default reconnect
    backoff (1, 2, 4 s), is still followed to its end."""
    import threading

    from tools.run import _TruthWatch, free_tcp_endpoint

    endpoint = free_tcp_endpoint()
    watch = _TruthWatch(endpoint, 0.6)
    try:
        time.sleep(3.2)  # the default backoff tries at 0, 1, 3 and 7 s
        opts = RunOptions(scenario=load_scenario("balance", [], seed=None), policy="stand", duration_s=0.6,
                          out_dir=tmp_path / "late", endpoint=endpoint, plots=False)
        th = threading.Thread(target=launch, args=(opts,))
        th.start()
        while th.is_alive():
            watch.poll()
            time.sleep(0.1)
        th.join()
        final = watch.poll()
    finally:
        watch.close()
    assert final.t_s == pytest.approx(0.6, abs=0.01) and final.support == "4 legs"


def test_progress_counts_two_leg_phases() -> None:
    pr = Progress(duration_s=10.0)
    four, two, three = [True] * 4, [False, True, True, False], [True, True, True, False]
    for i, c in enumerate([four, four, three, two, two, three, four, two, four]):
        pr.take({"t": 0.1 * i, "feet_contact": c})
    assert pr.steps == 2 and pr.support == "4 legs" and pr.t_s == pytest.approx(0.8)
    pr.take({"t": 0.9, "feet_contact": two})
    assert pr.support == "FL+RR" and pr.steps == 3


# ---- 4. exit codes -------------------------------------------------------------------------------


def _procs(sim: int = 0, ctl: int = 0) -> dict:
    return {"sim": {"returncode": sim, "exit": "exited 0"}, "controller": {"returncode": ctl, "exit": "x"}}


def test_exit_code_is_zero_only_when_the_run_met_what_it_was_asked() -> None:
    assert exit_code({"fell": False, "processes": _procs()}) == EXIT_OK
    assert exit_code({"fell": True, "processes": _procs()}) == EXIT_FAILED
    assert exit_code({"fell": False, "controller_lost_at_s": 1.2, "processes": _procs(1, -9)}) == EXIT_FAILED
    assert exit_code({"fell": False, "processes": _procs(0, -9)}) == EXIT_FAILED
    assert exit_code({"fell": False, "processes": _procs()}, interrupted=True) == 130
    assert outcome({"fell": False}, _procs()) == "ok"
    line = outcome({"fell": True, "fell_at_s": 2.5, "fell_reason": "base below 0.15 m"}, _procs())
    assert line == "fell at t = 2.500 s (base below 0.15 m)"


def test_a_run_stopped_by_a_signal_from_outside_is_interrupted() -> None:
    # a terminal's Ctrl-C reaches the processes of a run launched from a worker thread: the simulator
    # stops early and exits 0, or (still importing) dies of SIGINT
    assert stopped_from_outside("signal", (0, 0))
    assert stopped_from_outside(None, (-signal.SIGINT, -signal.SIGINT)) and stopped_from_outside("duration", (0, 130))
    # ran to its end; the launcher's own SIGTERM to a lingering controller, a lost controller: not interrupted
    assert not stopped_from_outside("duration", (0, -signal.SIGTERM))
    assert not stopped_from_outside("controller_lost", (1, 0)) and not stopped_from_outside(None, (-signal.SIGKILL, 0))


@pytest.mark.timeout(900)
def test_run_exits_nonzero_when_the_robot_falls(tmp_path: Path) -> None:
    r = _cli(
        "run", "--scenario", "flat", "--policy", "stand", "--duration", "2.5", "--out", str(tmp_path / "fall"),
        "--set", "pushes=[{t_s: 1.0, force_n: [0, 600, 0], duration_s: 0.4}]", timeout=300,
    )
    rep = json.loads((tmp_path / "fall" / "report.json").read_text())
    assert rep["fell"], rep["outcome"]
    assert r.returncode == EXIT_FAILED, r.stdout + r.stderr
    assert r.stdout.splitlines()[-len(r.stdout.splitlines())].startswith("run:")
    assert "outcome                      fell at t = " in r.stdout


def test_sweep_gait_exits_nonzero_when_a_run_misses_its_targets(monkeypatch: pytest.MonkeyPatch,
                                                                tmp_path: Path) -> None:
    import tools.sweep
    from tools.cli import app

    def fake(cfg, on_start=None, on_done=None, engine=None):  # type: ignore[no-untyped-def]
        rows = [{"variant": "seed0", "policy": p, "pass": False, "failed": ["steps"], "rc": 0, "run_dir": "x"}
                for p in ("nn", "vbl")]
        return {"rows": rows, "table_md": "| table |"}

    monkeypatch.setattr(tools.sweep, "sweep_gait", fake)
    res = CliRunner().invoke(app, ["sweep-gait", "--variant", "seed0:seed=0", "--out", str(tmp_path), "--json"])
    assert res.exit_code == 1, res.output


# ---- 2. transport errors are one line ------------------------------------------------------------


def _one_error_line(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    assert "Traceback" not in r.stderr and " at /" not in lines[0], lines[0]
    return lines[0]


def test_bad_endpoint_is_one_line() -> None:
    line = _one_error_line(_cli("sim", "--endpoint", "garbage", "--connect-timeout", "1"))
    assert "--endpoint" in line and "'garbage'" in line and "tcp/127.0.0.1:7447" in line
    line = _one_error_line(_cli("controller", "--endpoint", "nowhere:1", "--connect-timeout", "1"))
    assert "--endpoint" in line


def test_busy_port_and_unknown_host_are_one_line() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        line = _one_error_line(_cli("sim", "--endpoint", f"tcp/127.0.0.1:{port}", "--connect-timeout", "1"))
    assert "Address already in use" in line and "another process" in line
    line = _one_error_line(_cli("sim", "--endpoint", "tcp/no-such-host.invalid:7447", "--connect-timeout", "1"))
    assert "no-such-host.invalid" in line


# ---- 3. cut logs ---------------------------------------------------------------------------------

_WRITE_AND_DIE = """
import os, sys
from go2.mcaplog import McapLog
log = McapLog(sys.argv[1], metadata={"policy": "vbl"}, flush_every_s=0.05)
for i in range(3000):
    if i % 2:
        log.write("/sim/truth", i * 0.002, {"t": i * 0.002, "k": i, "v": [1.0, 2.0]})
    else:
        log.write("/timing", i * 0.002, {"recv_to_send_us": 500.0, "cpu_us": 400.0, "state_seq": i})
os.kill(os.getpid(), 9)
"""


def _cut_log(path: Path) -> None:
    subprocess.run([sys.executable, "-c", _WRITE_AND_DIE, str(path)], cwd=REPO, check=False, timeout=60)
    assert path.is_file() and is_cut(path)


def test_a_cut_log_is_recovered_for_the_mcap_reader(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    p = tmp_path / "cut.mcap"
    _cut_log(p)
    before = list(read_messages(p))
    assert 2000 < len(before) <= 3000
    with open(p, "rb") as f:  # the library's usual reader finds no summary in a cut file
        try:
            n_lib = sum(1 for _ in make_reader(f).iter_messages(log_time_order=True))
        except Exception:
            n_lib = 0
    assert n_lib == 0
    r = _cli("log", "recover", str(p))
    assert r.returncode == 0 and "recovered" in r.stdout, r.stdout + r.stderr
    assert not is_cut(p)
    with open(p, "rb") as f:
        reader = make_reader(f)
        got = [(c.topic, m.log_time, m.data) for _s, c, m in reader.iter_messages(log_time_order=True)]
        assert reader.get_summary().statistics.message_count == len(before)
    assert [(t, round(ts * 1e9)) for t, ts, _ in before] == [(t, lt) for t, lt, _ in got]
    assert [m for _, _, m in before] == [json.loads(d) for _, _, d in got]
    assert recover(p) == len(before)  # a whole log is left alone


def test_report_says_a_log_is_cut(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    with McapLog(run / "truth.mcap") as log:
        for i in range(50):
            log.write("/sim/truth", i * 0.002, {
                "t": i * 0.002, "base_pos": [0, 0, 0.3], "base_quat": [1, 0, 0, 0], "base_linvel": [0, 0, 0],
                "base_angvel": [0, 0, 0], "com_pos": [0, 0, 0.3], "feet_pos": [[0, 0, 0]] * 4,
                "feet_contact": [True] * 4, "nonfoot_contact": False,
            })
    _cut_log(run / "run.mcap")
    r = _cli("report", str(run), "--json")
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["logs_cut"] == ["run.mcap"] and rep["policy"] == "vbl" and rep["tick_latency_us_p50"] == 500.0
    assert "run.mcap is cut" in r.stderr and "ultraslow log recover" in r.stderr
    assert "cut logs: run.mcap" in _cli("report", str(run)).stdout


# ---- 6. wire safety ------------------------------------------------------------------------------


def _cmd(seq: int, ack: int = 0) -> bytes:
    import numpy as np

    from go2 import wire

    z = np.zeros(12)
    return wire.encode_command(wire.Command(seq=seq, ack=ack, p_des=z, v_des=z, kp=z, kd=z, t_ff=z))


def _sim_receiver():  # type: ignore[no-untyped-def]
    from go2 import wire
    from sim_server.sim import WATCHDOG_S

    return wire.Receiver("command", takeover_quiet_s=WATCHDOG_S, max_forward_jump=wire.RESTART_JUMP)


def test_seq_zero_takes_over_only_after_the_live_controller_went_quiet() -> None:
    rx = _sim_receiver()
    t = 0.0
    for k in range(100):
        assert rx.accept(_cmd(k), t) is not None
        t += 0.002
    # A second sender starting at seq 0 while the controller is live: refused, the live one goes on.
    assert rx.accept(_cmd(0), t) is None and rx.restarts_refused == 1 and rx.counts["stale_seq"] == 1
    assert rx.accept(_cmd(100), t + 0.002) is not None
    # After the watchdog time of quiet (the motors are damped by then) a restart takes over.
    assert rx.accept(_cmd(0), t + 0.002 + 0.020) is not None and rx.restarts == 1
    assert rx.accept(_cmd(1), t + 0.024) is not None


def test_one_forged_future_seq_does_not_lock_the_controller_out() -> None:
    rx = _sim_receiver()
    for k in range(10):
        assert rx.accept(_cmd(k), k * 0.002) is not None
    assert rx.accept(_cmd(500_000), 0.02) is None and rx.jumps_held == 1
    for k in range(10, 20):  # the live controller is still obeyed, tick after tick
        assert rx.accept(_cmd(k), k * 0.002) is not None, k
    assert rx.last_seq == 19
    # A real jump (a sender that did move ahead) is taken on its second message.
    assert rx.accept(_cmd(900_000), 0.05) is None
    assert rx.accept(_cmd(900_001), 0.052) is not None and rx.last_seq == 900_001


def test_random_and_empty_payloads_are_malformed_not_bad_dlc() -> None:
    import random

    from go2 import wire

    rng = random.Random(3)
    for kind in ("command", "state"):
        rx = wire.Receiver(kind)  # type: ignore[arg-type]
        payloads = [b"", b"\x00" * 7] + [rng.randbytes(rng.randrange(1, 600)) for _ in range(200)]
        payloads += [rng.randbytes(16 * rng.randrange(1, 30)) for _ in range(200)]
        for p in payloads:
            assert rx.accept(p) is None
        assert rx.counts["malformed"] == len(payloads) and rx.counts["bad_dlc"] == 0, rx.counts


def test_the_receive_queue_is_bounded(tmp_path: Path) -> None:
    import zenoh

    from go2.transport import MAX_QUEUED_MESSAGES, LinkConfig, SimLink
    from tools.run import free_tcp_endpoint

    ep = free_tcp_endpoint()
    cfg = LinkConfig(sim_listen=(ep,), connect=(ep,), io_priority=0)
    with SimLink(cfg) as link:
        zc = zenoh.Config()
        zc.insert_json5("mode", '"peer"')
        zc.insert_json5("scouting/multicast/enabled", "false")
        zc.insert_json5("listen/endpoints", "[]")
        zc.insert_json5("connect/endpoints", json.dumps([ep]))
        with zenoh.open(zc) as other:
            pub = other.declare_publisher("go2/lowcmd", congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + 10
            while not pub.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.01)
            for _ in range(20):
                pub.put(b"\x00" * (8 * 1024 * 1024))  # 8 MB each: refused, never queued
            for k in range(MAX_QUEUED_MESSAGES + 100):
                pub.put(_cmd(k))
            deadline = time.monotonic() + 20
            while sum(link.rx_refused.values()) < 120 and time.monotonic() < deadline:
                time.sleep(0.05)
            pub.undeclare()
        assert link.rx_refused == {"oversize": 20, "queue_full": 100}
        assert len(link.drain_commands()) == MAX_QUEUED_MESSAGES


def test_faults_docstring_says_per_message() -> None:
    from go2.scenario import Faults

    doc = Faults.__doc__ or ""
    assert "per frame" not in doc and "whole command message" in doc


# ---- 8. --help and usage errors ------------------------------------------------------------------

_COMMANDS = ["sim", "controller", "run", "collect", "report", "replay", "train", "certify", "sweep-push",
             "sweep-gait", "bench", "log recover"]


@pytest.mark.parametrize("command", _COMMANDS)
def test_help_names_values_not_python_types(command: str) -> None:
    from tools.cli import app

    res = CliRunner().invoke(app, [*command.split(), "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    for label in ("<str>", "<int>", "<float>", "<path>", "<list[str]>", "<list[Path]>", "<Path>"):
        assert label not in res.output, (command, label)


def test_help_lists_choices_defaults_and_exit_codes() -> None:
    from tools.cli import app

    run = CliRunner().invoke(app, ["run", "--help"], env={"COLUMNS": "200"}).output
    assert "--clock [lockstep|realtime]" in run and "--policy [stand|vbl|nn]" in run
    assert "--transport [zenoh|can]" in run
    assert "--lockstep-timeout NUMBER" in run and "[default: 0.25]" in run
    assert "Exit codes: 0" in run and "1 the robot fell" in run
    assert "Exit codes: 0" in CliRunner().invoke(app, ["sweep-gait", "--help"]).output
    sim = CliRunner().invoke(app, ["sim", "--help"], env={"COLUMNS": "200"}).output
    assert "--zenoh-mode [peer|client]" in sim and "--can-interface [auto|socketcan|udp_multicast]" in sim


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "--duration", "abc"], "error: --duration: 'abc' is not allowed; allowed: a number"),
        (["sim", "--lockstep-timeout=x"], "error: --lockstep-timeout: 'x' is not allowed; allowed: a number"),
        (["run", "--io-priority", "1.5"], "error: --io-priority: '1.5' is not allowed; allowed: an integer"),
        (["run", "--bogus"], "error: No such option: --bogus"),
    ],
)
def test_bad_values_get_the_project_error_style(args: list[str], expected: str) -> None:
    r = _cli(*args, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith(expected), r.stderr


def test_train_and_replay_take_a_run_folder(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    for cmd in (["replay", str(empty)], ["train", str(empty), "--pair", "lfrh"]):
        r = _cli(*cmd, timeout=60)
        assert r.returncode == 2 and "holds no run.mcap" in r.stderr and "no such file" not in r.stderr, r.stderr
    run = tmp_path / "run"
    run.mkdir()
    _cut_log(run / "run.mcap")
    r = _cli("replay", str(run), timeout=60)
    assert "no such file" not in r.stderr and "holds no run.mcap" not in r.stderr, r.stderr


# ---- 5. progress on a terminal, quiet under --json -------------------------------------------------


@pytest.mark.timeout(900)
@pytest.mark.skipif(not Path("/usr/bin/script").exists(), reason="needs script(1) for a terminal")
def test_run_shows_progress_on_a_terminal_and_nothing_under_json(tmp_path: Path) -> None:
    def in_tty(extra: str) -> str:
        cmd = (f"{sys.executable} -m tools.cli run --scenario balance --policy stand --duration 0.6 "
               f"--out {tmp_path / 'r'} {extra}")
        res = subprocess.run(["script", "-qec", cmd, "/dev/null"], cwd=REPO, capture_output=True, timeout=300)
        return res.stdout.decode(errors="replace")

    shown = in_tty("")
    assert "/ 0.60 s" in shown and "steps 0" in shown and "4 legs" in shown
    assert "controller exited 0" not in shown and "outcome                      ok" in shown
    quiet = in_tty("--json")
    assert "/ 0.60 s" not in quiet and "steps 0" not in quiet
    assert json.loads(quiet[quiet.index("{"):])["fell"] is False


# ---- 9. measured tables live in docs written by their command -------------------------------------


def test_sweep_gait_writes_its_doc_headed_by_command_commit_and_date(monkeypatch: pytest.MonkeyPatch,
                                                                     tmp_path: Path) -> None:
    import tools.sweep
    from tools.cli import app
    from tools.docs import commit

    def fake(cfg, on_start=None, on_done=None, engine=None):  # type: ignore[no-untyped-def]
        rows = [{"variant": "seed0", "policy": "vbl", "pass": True, "failed": [], "rc": 0, "run_dir": "x"}]
        return {"rows": rows, "table_md": "| variant | policy |\n|---|---|\n| seed0 | vbl |"}

    monkeypatch.setattr(tools.sweep, "sweep_gait", fake)
    monkeypatch.setattr(sys, "argv", ["ultraslow", "sweep-gait", "--policies", "vbl", "--doc", "d.md"])
    doc = tmp_path / "docs" / "gait.md"
    res = CliRunner().invoke(app, ["sweep-gait", "--policies", "vbl", "--out", str(tmp_path / "o"),
                                   "--doc", str(doc)])
    assert res.exit_code == 0, res.output
    lines = doc.read_text().splitlines()
    assert lines[0].startswith("# Gait sweep")
    assert lines[2].startswith("Command: `ultraslow sweep-gait --policies vbl --doc d.md` · commit ")
    assert commit().split("+")[0] in lines[2] and time.strftime("%Y-%m-%d", time.gmtime()) in lines[2]
    assert "| seed0 | vbl |" in doc.read_text() and "1 of 1 runs pass." in doc.read_text()


def test_readme_is_a_manual_without_measurement_history() -> None:
    import re

    text = (REPO / "README.md").read_text()
    lines = text.splitlines()
    assert len(lines) <= 200, len(lines)
    assert "make demo" in "\n".join(lines[:8]) and "make test" in "\n".join(lines[:8])
    for doc in [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]:
        body = doc.read_text()
        assert not re.search(r"\bsessions?\b", body, re.IGNORECASE), doc
        assert not re.search(r"\b(first|second|third|fourth|fifth) (session|spell|try)\b", body), doc
    makefile = (REPO / "Makefile").read_text()
    for link in re.findall(r"\]\((docs/[^)#]+)", text):
        # a doc of this tree, the bench's doc, or a picture a make rule produces
        assert (REPO / link).is_file() or link == "docs/performance.md" or f"\n{link}:" in makefile, link
    # every measured doc says which command, commit and date produced it
    for doc in sorted((REPO / "docs").glob("*.md")):
        body = doc.read_text()
        if "|---" in body and doc.name not in ("deployment.md", "wire-safety.md", "cli.md", "campaigns.md"):
            assert re.search(r"^Command: `ultraslow [^`]+`.* · commit [0-9a-f]{7}", body, re.MULTILINE), doc
