"""Facts about the running process, for summaries and the bench."""

from __future__ import annotations

import resource


def peak_rss_mb() -> float:
    """Peak resident memory of this process [MiB] (Linux ``ru_maxrss`` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class StopOnSignals:
    """SIGINT and SIGTERM set ``flag`` instead of raising, so a process loop can close its logs.

    ``restore()`` puts the previous handlers back (call it in the loop's ``finally``).
    """

    def __init__(self) -> None:
        import signal

        self.flag = False
        self._signal = signal
        self._old = {s: signal.signal(s, self._handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def _handler(self, signum: int, frame: object) -> None:
        self.flag = True

    def restore(self) -> None:
        for s, h in self._old.items():
            self._signal.signal(s, h)
