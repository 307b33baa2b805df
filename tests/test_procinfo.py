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
