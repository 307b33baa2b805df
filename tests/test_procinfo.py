"""Process facts: the peak resident memory is the process's own, not its launcher's; timer
slack; the Zenoh I/O threads' real-time priority."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from go2.procinfo import peak_rss_mb

REPO = Path(__file__).resolve().parents[1]


def test_peak_rss_of_a_child_is_its_own_not_the_parents() -> None:
    """A child started by subprocess begins as a fork of its parent; ``ru_maxrss`` then reports
    the parent's size (Linux folds it in at exec), ``peak_rss_mb`` must not."""
    big = np.ones(300 * 2**20 // 8)  # 300 MiB resident in this (the parent) process
    assert peak_rss_mb() >= 300
    out = subprocess.run(
        [sys.executable, "-c", "from go2.procinfo import peak_rss_mb; print(peak_rss_mb())"],
        capture_output=True, text=True, timeout=60, check=True,
    )
    child = float(out.stdout)
    assert 5 < child < 150, child  # a bare interpreter with numpy, far below the parent's 300 MiB
    del big


def test_precise_timers_sets_the_threads_timer_slack() -> None:
    # Read back with prctl(PR_GET_TIMERSLACK) in a child, so this test process keeps its own.
    code = (
        "import ctypes, sys; from go2.procinfo import precise_timers\n"
        "linux = sys.platform.startswith('linux')\n"
        "get = (lambda: ctypes.CDLL(None).prctl(30, 0, 0, 0, 0)) if linux else (lambda: -1)\n"
        "before = get(); ok = precise_timers(1000); print(ok, before, get())"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    ok, before, after = out.stdout.split()
    if not sys.platform.startswith("linux"):
        assert ok == "False"
        return
    assert ok == "True" and after == "1000", (before, out.stdout)


_IO_CHILD = r"""
import json, os, resource, sys, threading
import zenoh
from go2.procinfo import _zenoh_threads, normal_io_threads, realtime_io_threads
if sys.argv[1] == "drop" and os.geteuid() == 0:
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    os.setgid(65534)
    os.setuid(65534)  # nobody: no CAP_SYS_NICE, rtprio limit 0
conf = zenoh.Config()
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
s = zenoh.open(conf)
# Zenoh's runtimes start threads as they need them: wait until the set has stood still for 1 s.
import time
seen, still, t_end = None, 0.0, time.monotonic() + 10.0
while still < 1.0 and time.monotonic() < t_end:
    now = sorted(n for _, n in _zenoh_threads())
    still = still + 0.1 if now == seen else 0.0
    seen = now
    time.sleep(0.1)
ev = threading.Event()
t = threading.Thread(target=ev.wait)
t.start()
res = realtime_io_threads(5)
zt = _zenoh_threads()
out = dict(
    res=res.to_dict(),
    pol={n: os.sched_getscheduler(i) for i, n in zt},
    prio={n: os.sched_getparam(i).sched_priority for i, n in zt},
    main=os.sched_getscheduler(0),
    py=os.sched_getscheduler(t.native_id),
)
out["back"] = normal_io_threads()
out["after"] = {n: os.sched_getscheduler(i) for i, n in _zenoh_threads()}
ev.set()
t.join()
s.close()
print(json.dumps(out))
"""


def _io_child(mode: str) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", _IO_CHILD, mode], capture_output=True, text=True, timeout=60, cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO is Linux's")
def test_realtime_io_threads_raises_zenohs_threads_only_and_normal_io_threads_lowers_them() -> None:
    out = _io_child("as_is")
    fifo, other = os.SCHED_FIFO, os.SCHED_OTHER
    assert out["pol"], "a Zenoh session has runtime threads named app-N, net-N, acc-N..."
    assert out["main"] == other and out["py"] == other  # the caller and Python's own threads stay normal
    res = out["res"]
    raised = set(res["threads"])
    if res["error"] is None:
        # every thread it named is under SCHED_FIFO at 5 (a thread Zenoh started since may be there too)
        assert res["policy"] == "SCHED_FIFO" and raised and raised <= set(out["pol"])
        assert {out["pol"][n] for n in raised} == {fifo} and {out["prio"][n] for n in raised} == {5}
    else:  # no permission here: reported, and nothing changed
        assert "CAP_SYS_NICE" in res["error"] and set(out["pol"].values()) == {other}
    # lowered again: at least the threads it raised, and none is left under SCHED_FIFO
    assert out["back"] >= len(raised) and out["after"] and set(out["after"].values()) == {other}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SCHED_FIFO is Linux's")
def test_realtime_io_threads_refused_says_why_in_one_line_and_changes_nothing() -> None:
    if os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 5:
        pytest.skip("this user may raise threads to SCHED_FIFO 5 and cannot drop that right")
    out = _io_child("drop")
    res = out["res"]
    assert res["policy"] == "normal" and res["threads"] == []
    assert res["error"] == "SCHED_FIFO priority 5 refused (EPERM): needs CAP_SYS_NICE or ulimit -r >= 5"
    assert set(out["pol"].values()) == {os.SCHED_OTHER}


def test_io_priority_outside_0_to_99_is_refused_with_the_field_and_the_range() -> None:
    from go2.procinfo import IoThreads, check_io_priority, realtime_io_threads
    from go2.transport import LinkConfig, TransportError

    assert realtime_io_threads(0) == IoThreads(priority=0)  # off: nothing looked at or changed
    for bad in (-1, 100, 2.5, True, "10"):
        with pytest.raises(ValueError, match=r"^io_priority=.*: allowed an integer 0 \(off\) to 99"):
            check_io_priority(bad)
        with pytest.raises(TransportError, match=r"^LinkConfig\.io_priority=.*allowed an integer 0 \(off\) to 99"):
            LinkConfig(io_priority=bad)  # type: ignore[arg-type]
    res = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "--io-priority", "120"], capture_output=True, text=True,
        timeout=60, cwd=REPO,
    )
    assert res.returncode == 2
    assert res.stderr.strip() == "error: --io-priority: 120 is not allowed; allowed: 0 (off) to 99"
