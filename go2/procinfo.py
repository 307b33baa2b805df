"""Facts about the running process, for summaries and the bench."""

from __future__ import annotations

import resource


def peak_rss_mb() -> float:
    """Peak resident memory of this process [MiB] (Linux ``ru_maxrss`` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
