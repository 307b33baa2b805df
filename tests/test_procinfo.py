"""Process facts: the peak resident memory is the process's own, not its launcher's."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from go2.procinfo import peak_rss_mb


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
