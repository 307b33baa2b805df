"""Crash-safe MCAP logs: ``kill -9`` of either process, truncation, foreign and damaged files.

The rule (``go2.mcaplog.read_messages``): a file cut short — the tail of a killed writer,
no closing magic — is read up to its last complete record, silently; anything else that is
wrong (empty, not MCAP, foreign profile, cut before the header, a chunk failing its CRC
or sizes, records past the end of a closed file) raises ``LogError`` with one line, even in
the middle of a file, after the messages before the damage were yielded. ``ultraslow
report`` turns a ``LogError`` into exit code 2 and one line on stderr.
"""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import psutil
import pytest
from mcap.writer import Writer

from go2.mcaplog import PROFILE, LogError, McapLog, read_messages

REPO = Path(__file__).resolve().parents[1]
MAGIC = b"\x89MCAP0\r\n"
KILL_AT_S = 4.0  # simulated seconds before the kill
FLUSH_LAG_S = 1.0  # what a kill may lose: up to one flush period (0.5 s) plus scheduling


def _ultraslow(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


def _truth(t: float) -> dict:
    z = 0.30 + 0.001 * np.sin(t)
    return {
        "seq": int(round(t * 500)),
        "t": t,
        "base_pos": [0.0, 0.0, z],
        "base_quat": [1.0, 0.0, 0.0, 0.0],
        "base_linvel": [0.0, 0.0, 0.0],
        "base_angvel": [0.0, 0.0, 0.0],
        "com_pos": [0.01, 0.0, z],
        "feet_pos": [[0.19, -0.14, 0.02], [0.19, 0.14, 0.02], [-0.19, -0.14, 0.02], [-0.19, 0.14, 0.02]],
        "feet_contact": [True, True, True, True],
        "nonfoot_contact": False,
        "damping": False,
    }


def _write_truth(run_dir: Path, seconds: float = 3.0) -> Path:
    """A run folder with a closed truth.mcap of synthetic truth at 500 Hz (several chunks)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "truth.mcap"
    with McapLog(path, metadata={"clock": "lockstep"}) as log:
        for k in range(int(seconds * 500)):
            log.write("/sim/truth", k / 500, _truth(k / 500))
            if k % 250 == 0:
                log.write("/terrain/footholds", k / 500, {"t": k / 500, "pegs": []})
    return path


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the data-section records, up to DataEnd."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, length))
        if opcode == 0x0F:
            break
        pos += 9 + length
    return out


def _chunks(data: bytes) -> list[tuple[int, int]]:
    return [(off, length) for off, op, length in _records(data) if op == 0x06]


def _flip(data: bytes, at: int) -> bytes:
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1 :]


def _foreign(profile: str) -> bytes:
    import io

    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile=profile, library="someone-else")
    sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
    cid = w.register_channel(topic="/sim/truth", message_encoding="json", schema_id=sid)
    for k in range(10):
        w.add_message(channel_id=cid, log_time=k, data=json.dumps(_truth(k / 500)).encode(), publish_time=k)
    w.finish()
    return buf.getvalue()


# ---- kill -9 of a running process -------------------------------------------------------------
def _last_truth_t(path: Path) -> float:
    try:
        ts = [t for topic, t, _ in read_messages(path, ["/sim/truth"])]
    except LogError:
        return -1.0
    return ts[-1] if ts else -1.0


def _start_run(out: Path) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", "--scenario", "flat", "--policy", "stand", "--clock", "realtime",
         "--duration", "60", "--out", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True,
    )


def _child(launcher: subprocess.Popen[str], role: str) -> psutil.Process:
    for p in psutil.Process(launcher.pid).children():
        cmd = p.cmdline()
        if "tools.cli" in cmd and cmd[cmd.index("tools.cli") + 1] == role:
            return p
    raise AssertionError(f"no {role} process under the launcher")


def _run_until(out: Path, t_s: float) -> subprocess.Popen[str]:
    launcher = _start_run(out)
    deadline = time.monotonic() + 90
    while _last_truth_t(out / "truth.mcap") < t_s:
        if launcher.poll() is not None or time.monotonic() > deadline:
            launcher.kill()
            raise AssertionError(f"run did not reach {t_s} s: {launcher.communicate()[0]}")
        time.sleep(0.25)
    return launcher


def _report_json(run_dir: Path) -> dict:
    res = _ultraslow("report", str(run_dir), "--json")
    assert res.returncode == 0, res.stdout + res.stderr
    assert "Traceback" not in res.stderr
    return json.loads(res.stdout)


def test_kill9_controller_leaves_readable_run_log_and_a_report(tmp_path: Path) -> None:
    out = tmp_path / "ctl-killed"
    launcher = _run_until(out, KILL_AT_S)
    try:
        _child(launcher, "controller").send_signal(signal.SIGKILL)
        time.sleep(2.0)  # the simulator goes on, its watchdog switching the motors to damping
        os.killpg(launcher.pid, signal.SIGINT)  # then Ctrl-C: the simulator closes truth.mcap
        stdout, _ = launcher.communicate(timeout=60)
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
    assert launcher.returncode == 130, stdout
    ctl_t = [t for topic, t, _ in read_messages(out / "run.mcap") if topic == "/lowstate"]
    truth = [(t, m["damping"]) for _, t, m in read_messages(out / "truth.mcap", ["/sim/truth"])]
    # The kill, in simulated time: the watchdog trips 20 ms after the last command and stays
    # tripped to the end (on a loaded machine it may also have tripped briefly before).
    assert truth[-1][1], "the watchdog should be engaged once the controller is gone"
    last_cmd = max(i for i, (_, damping) in enumerate(truth) if not damping)
    t_trip = truth[last_cmd + 1][0]
    assert t_trip >= KILL_AT_S - 0.1
    assert 0.0 <= t_trip - ctl_t[-1] <= FLUSH_LAG_S, (t_trip, ctl_t[-1])
    processes = json.loads((out / "processes.json").read_text())
    assert processes["controller"]["exit"] == "killed by SIGKILL"
    rep = _report_json(out)
    assert rep["duration_s"] >= t_trip
    res = _ultraslow("report", str(out))
    assert res.returncode == 0 and "duration_s" in res.stdout, res.stdout + res.stderr


def test_kill9_simulator_leaves_truth_readable_to_its_last_second(tmp_path: Path) -> None:
    out = tmp_path / "sim-killed"
    launcher = _run_until(out, KILL_AT_S)
    try:
        _child(launcher, "sim").send_signal(signal.SIGKILL)
        stdout, _ = launcher.communicate(timeout=60)  # the controller ends on its own: no more states
    finally:
        if launcher.poll() is None:
            os.killpg(launcher.pid, signal.SIGKILL)
    assert launcher.returncode == 1, stdout
    processes = json.loads((out / "processes.json").read_text())
    assert processes["sim"]["exit"] == "killed by SIGKILL"
    assert processes["controller"]["returncode"] == 0
    truth_t = [t for _, t, _ in read_messages(out / "truth.mcap", ["/sim/truth"])]
    ctl_t = [t for topic, t, _ in read_messages(out / "run.mcap") if topic == "/lowstate"]
    # The controller saw states until the kill; truth.mcap lost at most its last flush period.
    assert ctl_t[-1] >= KILL_AT_S
    assert 0.0 <= ctl_t[-1] - truth_t[-1] <= FLUSH_LAG_S, (ctl_t[-1], truth_t[-1])
    rep = _report_json(out)
    assert abs(rep["duration_s"] - (truth_t[-1] - truth_t[0])) < 1e-6
    assert json.loads((out / "report.json").read_text())["duration_s"] == rep["duration_s"]


# ---- the writer flushes: what a kill at any moment leaves -------------------------------------
def test_unclosed_log_has_its_header_at_once_and_messages_up_to_the_last_flush(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    log = McapLog(path, flush_every_s=0.5)
    try:
        assert list(read_messages(path)) == []  # a kill right now leaves a valid, empty log
        for k in range(200):  # 0.0 .. 0.398 s: below one flush period
            log.write("/x", k / 500, {"k": k})
        assert list(read_messages(path)) == []
        for k in range(200, 700):  # to 1.398 s: flushes at 0.5 and 1.0 s
            log.write("/x", k / 500, {"k": k})
        seen = [m["k"] for _, _, m in read_messages(path)]
        assert seen == list(range(len(seen))) and 500 <= len(seen) < 700
    finally:
        log.close()
    assert [m["k"] for _, _, m in read_messages(path)] == list(range(700))


def test_every_truncation_reads_a_prefix_without_error(tmp_path: Path) -> None:
    data = _write_truth(tmp_path / "full", seconds=2.0).read_bytes()
    full = list(read_messages(tmp_path / "full" / "truth.mcap"))
    header_end = _records(data)[0][0] + 9 + _records(data)[0][2]
    chunk_ends = [off + 9 + length for off, length in _chunks(data)]
    cuts = sorted({*np.linspace(header_end, len(data) - 1, 40).astype(int).tolist(), *chunk_ends, len(data) - 4})
    p = tmp_path / "cut.mcap"
    previous = 0
    for cut in cuts:
        p.write_bytes(data[:cut])
        got = list(read_messages(p))
        assert got == full[: len(got)], cut
        assert len(got) >= previous
        previous = len(got)
        if cut in chunk_ends:  # a cut right after a flush keeps that whole chunk
            assert got and got[-1] == full[len(got) - 1]
    assert previous == len(full)  # cut inside the summary: every message is there
    for cut in (len(MAGIC), len(MAGIC) + 5, header_end - 1):
        p.write_bytes(data[:cut])
        with pytest.raises(LogError, match="before its MCAP header"):
            list(read_messages(p))


# ---- foreign and damaged files: LogError, report exit 2, one line -----------------------------
def _mid_chunk_flip(data: bytes) -> bytes:
    off, length = _chunks(data)[2]
    return _flip(data, off + 9 + length // 2)


def _killed_file_with_mid_chunk_flip(data: bytes) -> bytes:
    last_off, last_len = _chunks(data)[-1]
    return _mid_chunk_flip(data)[: last_off + last_len // 2]


def _closed_file_chunk_length_flip(data: bytes) -> bytes:
    off, _ = _chunks(data)[1]
    return _flip(data, off + 1 + 6)  # a high byte of the record length: runs past the end


DAMAGE: dict[str, Callable[[bytes], bytes]] = {
    "zero_length": lambda d: b"",
    "random_bytes": lambda d: np.random.default_rng(1).integers(0, 256, 4096, dtype=np.uint8).tobytes(),
    "random_after_magic": lambda d: MAGIC + np.random.default_rng(2).integers(0, 256, 4096, dtype=np.uint8).tobytes(),
    "magic_only": lambda d: d[: len(MAGIC)],
    "truncated_header": lambda d: d[: len(MAGIC) + 9 + 5],
    "flipped_byte_in_chunk": _mid_chunk_flip,
    "flipped_byte_in_chunk_of_killed_file": _killed_file_with_mid_chunk_flip,
    "chunk_length_past_end_of_closed_file": _closed_file_chunk_length_flip,
    "flipped_profile": lambda d: d.replace(PROFILE.encode(), b"ultraslpw", 1),
    "foreign_ros1": lambda d: _foreign("ros1"),
    "foreign_no_profile": lambda d: _foreign(""),
}
ERROR_WORDS = {
    "zero_length": "empty file",
    "random_bytes": "not an MCAP file",
    "foreign_ros1": "foreign",
    "foreign_no_profile": "foreign",
    "flipped_profile": "foreign",
    "flipped_byte_in_chunk": "damaged",
    "flipped_byte_in_chunk_of_killed_file": "damaged",
    "chunk_length_past_end_of_closed_file": "damaged",
    "truncated_header": "before its MCAP header",
}


@pytest.mark.parametrize("case", sorted(DAMAGE))
def test_foreign_or_damaged_log_gives_one_line_log_error_and_report_exit_2(tmp_path: Path, case: str) -> None:
    run = tmp_path / "run"
    good = _write_truth(run).read_bytes()
    full = list(read_messages(run / "truth.mcap"))
    (run / "truth.mcap").write_bytes(DAMAGE[case](good))
    got: list = []
    with pytest.raises(LogError) as err:
        for item in read_messages(run / "truth.mcap"):
            got.append(item)
    msg = str(err.value)
    assert "\n" not in msg and str(run / "truth.mcap") in msg
    assert ERROR_WORDS.get(case, "") in msg
    assert got == full[: len(got)]  # whatever came before the damage is genuine
    if case.startswith("flipped_byte_in_chunk"):
        assert len(got) > 0 and f"after {len(got)} messages" in msg  # stops at the damage, says so
    res = _ultraslow("report", str(run))
    assert res.returncode == 2, res.stdout + res.stderr
    assert "Traceback" not in res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: log "), res.stderr


def test_missing_log_and_folder_are_log_errors(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no such file"):
        list(read_messages(tmp_path / "nope.mcap"))
    (tmp_path / "empty-run").mkdir()
    res = _ultraslow("report", str(tmp_path / "empty-run"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr


def test_deferred_log_stores_in_pump_and_close_with_numpy_fields(tmp_path: Path) -> None:
    """The controller's deferred log: messages encoded at write (later changes to an array do not
    leak in), stored only by pump/close, numpy arrays as JSON arrays, NaN as null."""
    path = tmp_path / "d.mcap"
    log = McapLog(path, deferred=True)
    a = np.array([1.0, 2.5, np.nan], dtype=np.float64)
    log.write("/x", 0.002, {"a": a, "f32": np.array([0.1], dtype=np.float32), "b": np.array([True, False])})
    a[0] = 99.0  # after the write: must not show in the log
    for k in range(9):
        log.write("/y", 0.004 + 0.002 * k, {"k": k, "v": np.arange(3.0)[::-1]})  # strided view
    assert log.pending == 10
    calls = iter([False, False, False, True])
    assert log.pump(lambda: next(calls)) == 3  # stops when the loop's input arrived
    assert log.pending == 7
    assert log.pump(lambda: False, max_messages=2) == 2
    log.close()
    msgs = list(read_messages(path))
    assert [t for t, _, _ in msgs] == ["/x"] + ["/y"] * 9
    assert msgs[0][2] == {"a": [1.0, 2.5, None], "f32": [0.1], "b": [True, False]}
    assert [m["k"] for _, _, m in msgs[1:]] == list(range(9))
    assert msgs[1][2]["v"] == [2.0, 1.0, 0.0]


def test_write_later_builds_in_pump_in_order_and_counts_towards_the_backlog(tmp_path: Path) -> None:
    """write_later hands a tick's records over as one builder: nothing is built at the call, the
    pump builds it and stores its records one by one (stop() is asked between them), in order
    with the plain writes, and a waiting builder weighs on the backlog bound. Without deferred
    mode it is stored at once."""
    built = []

    def tick(k: int) -> list[tuple[str, dict]]:
        built.append(k)
        return [("/a", {"k": k}), ("/b", {"k": k, "v": np.arange(2.0)}), ("/a", {"k": -k})]

    path = tmp_path / "w.mcap"
    log = McapLog(path, deferred=True)
    log.write("/a", 0.002, {"k": 100})
    for k in range(3):
        log.write_later(0.004 + 0.002 * k, partial(tick, k))
    assert built == [] and log.pending == 4
    calls = iter([False, False, False, True])
    assert log.pump(lambda: next(calls)) == 2  # the plain message, the first builder run, its first record
    assert built == [0]
    log.max_backlog = 16  # two builders (2 × 16) plus two records: over it, whatever stop() says
    assert log.pump(lambda: True) >= 2 and built == [0, 1]
    log.close()
    msgs = list(read_messages(path))
    assert [(tp, m["k"]) for tp, _, m in msgs] == [("/a", 100)] + [
        rec for k in range(3) for rec in (("/a", k), ("/b", k), ("/a", -k))
    ]
    assert msgs[2][2]["v"] == [0.0, 1.0]
    assert [t for _, t, _ in msgs][1:4] == [0.004] * 3

    eager = McapLog(tmp_path / "e.mcap")
    eager.write_later(0.002, partial(tick, 7))
    assert built[-1] == 7
    eager.close()
    assert [m["k"] for _, _, m in read_messages(tmp_path / "e.mcap")] == [7, 7, -7]


def test_deferred_log_backlog_is_bounded(tmp_path: Path) -> None:
    """A loop whose input is always already there still gets its log stored: beyond
    max_backlog waiting messages the pump catches up whatever stop() says."""
    log = McapLog(tmp_path / "b.mcap", deferred=True)
    log.max_backlog = 5
    for k in range(12):
        log.write("/y", 0.002 * (k + 1), {"k": k})
    assert log.pump(lambda: True) == 7 and log.pending == 5
    assert log.pump(lambda: True) == 0
    log.close()
    assert [m["k"] for _, _, m in read_messages(tmp_path / "b.mcap")] == list(range(12))


def test_report_summary_shows_an_unrecorded_key_as_a_dash() -> None:
    """Logs of older versions lack the newer keys (None in the report): the text says '-', not 'None'."""
    from tools.report import format_side_by_side, format_summary

    text = format_summary({"fell": False, "tick_cpu_us_p50": None, "sim_physics_us_p99": 812.5})
    lines = {ln.split()[0]: ln.split()[1] for ln in text.splitlines()}
    assert lines == {"outcome": "ok", "fell": "False", "tick_cpu_us_p50": "-", "sim_physics_us_p99": "812.5"}
    both = format_side_by_side({"tick_cpu_us_p50": None}, {"tick_cpu_us_p50": 640.0}, ["old", "new"])
    assert both.splitlines()[1].split() == ["tick_cpu_us_p50", "-", "640"]
