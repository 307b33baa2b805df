"""Facts about the running process, for summaries and the bench."""

from __future__ import annotations

import resource


def peak_rss_mb() -> float:
    """Peak resident memory of this process [MiB]: Linux ``VmHWM``, else ``ru_maxrss``.

    Not ``ru_maxrss`` on Linux: at exec the kernel folds the old image's peak into it, and a
    process started by ``subprocess`` from a large Python parent begins as a fork of that parent:
    the bench's controller reported the bench process's 166 MB, not its own ~115 MB. ``VmHWM``
    belongs to the process's own memory map, which exec replaces."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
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


def quiet_gc(gen0_threshold: int = 20_000) -> None:
    """Keep the cyclic garbage collector out of a control loop's ticks.

    Call once, after setup and before the loop: everything allocated so far (the imported
    libraries, the models: some 10⁵ objects) moves to the permanent generation
    (``gc.freeze``), so a full collection no longer walks it — that walk took tens of ms, once
    every ~100 ticks. A higher generation-0 threshold makes the young collections rarer; the loop
    creates few reference cycles, and the collector still runs (nothing is switched off).
    """
    import gc

    gc.collect()
    gc.freeze()
    _, g1, g2 = gc.get_threshold()
    gc.set_threshold(gen0_threshold, g1, g2)


def prompt_threads(interval_s: float = 1e-4) -> None:
    """Let Zenoh's receive thread in within ``interval_s`` while the loop computes.

    A subscriber callback needs the GIL; CPython hands it over only when the running thread
    blocks or after the switch interval (5 ms by default). A state or command that arrived
    while the loop was busy (the simulator spinning to its tick, the controller storing its
    log) therefore waited up to 5 ms, and the real-time simulator counted the late commands as
    deadline misses. 100 µs bounds that wait at a small cost in thread switches.
    """
    import sys

    sys.setswitchinterval(interval_s)


#: ``prctl`` option of ``<linux/prctl.h>``: the process's timer slack [ns].
_PR_SET_TIMERSLACK = 29


def precise_timers(slack_ns: int = 1) -> bool:
    """Ask Linux to wake this thread's timed waits within ``slack_ns`` of their deadline.

    A normal thread's timer slack is 50 µs: the kernel may defer a ``time.sleep`` or ``select``
    timeout by that much to batch wake-ups, so a 1 ms sleep here overshot by ~75 µs median and
    ~95 µs p99, against ~20 / ~50 µs at 1 ns (measured on this project's 2-core machine). A loop
    that keeps a 2 ms tick can then sleep closer to its deadline and spin less. The slack is set
    for the calling thread and inherited by threads it starts later. Returns False where it
    cannot be set (not Linux); nothing else changes then.
    """
    import ctypes
    import sys

    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False
