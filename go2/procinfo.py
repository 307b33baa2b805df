"""Facts about the running process, for summaries and the bench."""

from __future__ import annotations

import re
import resource
from dataclasses import dataclass
from typing import Any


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
    that keeps a 2 ms tick can then sleep closer to its deadline and spin less. A zero sleep
    (``time.sleep(0)``, which hands the GIL and the core over) waits out the slack too: ~56 µs
    each at 50 µs, ~6 µs at 1 ns. The slack is set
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


#: Names Zenoh's runtime gives its threads (the ``zenoh-runtime`` crate's pools: app, acc, net,
#: tx, rx, each numbered). :func:`realtime_io_threads` picks these and no other thread, so a native
#: thread of another library (a BLAS or OpenMP pool) never runs under SCHED_FIFO by accident.
ZENOH_THREAD_NAME = re.compile(r"^(app|acc|net|tx|rx)-\d+$")
#: SCHED_FIFO priority for those threads: above every normal thread, low among real-time ones
#: (Linux's own interrupt threads run at 50).
IO_THREAD_PRIORITY = 10


@dataclass(frozen=True)
class IoThreads:
    """What :func:`realtime_io_threads` did: the priority asked for (0: nothing asked), the threads
    now under SCHED_FIFO, and why none are, if the system refused."""

    priority: int
    threads: tuple[str, ...] = ()
    error: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"priority": self.priority, "policy": "SCHED_FIFO" if self.threads else "normal",
                "threads": list(self.threads), "error": self.error}


def check_io_priority(priority: Any) -> int:
    """``priority`` as an int in 0..99, else ValueError naming the field, its value and what is allowed."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
        raise ValueError(f"io_priority={priority!r}: allowed an integer 0 (off) to 99 (SCHED_FIFO priority)")
    return priority


def _zenoh_threads() -> list[tuple[int, str]]:
    """(thread id, name) of this process's Zenoh runtime threads (never the calling thread)."""
    import os
    import threading

    me = os.getpid()
    caller = threading.get_native_id()
    out = []
    for t in sorted(int(t) for t in os.listdir(f"/proc/{me}/task")):
        try:
            with open(f"/proc/{me}/task/{t}/comm") as f:
                name = f.read().strip()
        except OSError:
            continue  # the thread ended meanwhile
        if t not in (me, caller) and ZENOH_THREAD_NAME.match(name):
            out.append((t, name))
    return out


def normal_io_threads() -> int:
    """Put this process's Zenoh threads back under the normal scheduler (SCHED_OTHER; needs no
    privilege). Zenoh's runtimes are process-wide and outlive a session, so a process that raised
    them for one measurement calls this after it. Returns how many threads were set."""
    import os

    n = 0
    for tid, _name in _zenoh_threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            n += 1
        except (ProcessLookupError, PermissionError):
            continue
    return n


def realtime_io_threads(priority: int = IO_THREAD_PRIORITY) -> IoThreads:
    """Run this process's Zenoh I/O threads under SCHED_FIFO at ``priority`` (0: leave them alone).

    A state or command crosses two processes' I/O threads: the sender's hands the sample to the
    socket, the receiver's takes it and runs the callback. Woken on a core where a control loop is
    computing, a normal (SCHED_OTHER) thread waits for the scheduler to preempt that loop, and on
    two cores there often is no free one. Measured here (one-way, a 288-byte sample, the sender
    computing after each put, both processes on the 2-core machine): 0.32 / 0.66 ms p50 for
    0.2 / 0.5 ms of computing, and a p90 of 2.25 ms for 2 ms of it; with both processes' I/O
    threads under SCHED_FIFO, 0.18-0.20 ms p50 and 0.25 ms p90 in each case. A SCHED_FIFO thread
    preempts a normal one at once; these threads only move bytes and then sleep again, and Linux
    still keeps 5 % of each second for normal threads (``sched_rt_runtime_us``). The control
    threads themselves stay normal.

    Call it once the Zenoh session is open (its threads exist then); threads started later
    inherit the policy of the thread that starts them. Needs CAP_SYS_NICE or an RLIMIT_RTPRIO of at
    least ``priority`` (``ulimit -r``, ``limits.conf``'s ``rtprio``, compose ``cap_add: [SYS_NICE]``);
    where refused, nothing changes and ``error`` says why (the caller reports it)."""
    import os
    import sys

    priority = check_io_priority(priority)
    if priority == 0:
        return IoThreads(priority=0)
    if not sys.platform.startswith("linux"):
        return IoThreads(priority, error=f"SCHED_FIFO for I/O threads needs Linux (this is {sys.platform})")
    done: list[str] = []
    try:
        threads = _zenoh_threads()
    except OSError as exc:
        return IoThreads(priority, error=f"cannot list this process's threads: {exc}")
    for tid, name in threads:
        try:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError:
            return IoThreads(
                priority, tuple(done),
                f"SCHED_FIFO priority {priority} refused (EPERM): needs CAP_SYS_NICE or ulimit -r >= {priority}",
            )
        except ProcessLookupError:
            continue
        done.append(name)
    if not done:
        return IoThreads(priority, error="no Zenoh I/O thread found in this process")
    return IoThreads(priority, tuple(done))


def report_io_threads(who: str, res: IoThreads) -> dict[str, Any]:
    """``res`` for a process summary; a refusal is also written to stderr, in one line."""
    import sys

    if res.error is not None:
        print(f"{who}: I/O threads stay under the normal scheduler: {res.error}", file=sys.stderr, flush=True)
    return res.to_dict()
