"""A log writer process: MCAP logs built, compressed and written off a control loop's process.

A loop (:class:`LogWriter`) starts ``python -m go2.logwriter`` with a pipe as its standard input
and sends it a header frame (the file's path, metadata and how to read the frames that follow),
then one frame per tick: the controller's tick frames (:class:`controller.ticklog.TickPacker`,
read back by :func:`controller.ticklog.unpack`), or plain records (:func:`records_frame`: the
simulator's truth). This process turns each frame into its records and writes them with
:class:`go2.mcaplog.McapLog` (chunks flushed every 0.5 s of log time). It ends when the pipe
closes: the loop closed its log, or died (a ``kill -9`` of the loop's process leaves every tick it
sent in a finished file). A ``kill -9`` of this process leaves the file readable to its last
flush; the loop goes on and says in its summary that the log stopped. Ctrl-C and SIGTERM are
ignored here: the log ends with the loop's own end.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

_LEN = struct.Struct("<I")
#: Pipe capacity asked for (Linux F_SETPIPE_SZ; ~500 ticks of frames): the writer may fall behind
#: for about a second before a tick's send waits for it.
PIPE_BYTES = 1 << 20
_F_SETPIPE_SZ = 1031
#: The writer's niceness: it yields the cores to the loops a little, and still keeps up with them
#: on a busy host (a full pipe would make a lockstep loop wait for it).
WRITER_NICE = 5
#: [s] How long the loop waits at start for the writer to have imported and opened its file.
READY_TIMEOUT_S = 120.0


class LogWriterError(RuntimeError):
    """The log writer process could not be started or did not end."""


def _read_exact(f: IO[bytes], n: int) -> bytes | None:
    chunks: list[bytes] = []
    while n > 0:
        got = f.read(n)
        if not got:
            return None  # end of the pipe (a frame cut short by the controller's death is dropped)
        chunks.append(got)
        n -= len(got)
    return b"".join(chunks)


def _read_frame(f: IO[bytes]) -> bytes | None:
    head = _read_exact(f, _LEN.size)
    if head is None:
        return None
    return _read_exact(f, _LEN.unpack(head)[0])


def records_frame(t: float, records: list[tuple[str, dict[str, Any]]]) -> bytes:
    """A frame of plain records ``[(topic, message)]`` at log time ``t`` [s] (for ``unpack=None``)."""
    data = pickle.dumps((t, records), protocol=pickle.HIGHEST_PROTOCOL)
    return _LEN.pack(len(data)) + data


def _records_unpack(data: bytes) -> tuple[float, list[tuple[str, dict[str, Any]]]]:
    return pickle.loads(data)


def serve(inp: IO[bytes], ready: IO[bytes] | None = None) -> int:
    """Read frames from ``inp`` until it ends, writing the log; returns the frames written.
    Once the file is open and everything imported, one byte on ``ready`` says so."""
    import importlib

    from go2.mcaplog import McapLog

    head = _read_frame(inp)
    if head is None:
        return 0
    hdr = pickle.loads(head)
    unpack = _records_unpack
    if hdr["unpack"]:
        mod, name = hdr["unpack"].split(":")
        unpack = getattr(importlib.import_module(mod), name)
    n = 0
    with McapLog(Path(hdr["path"]), metadata=hdr["metadata"], flush_every_s=hdr["flush_every_s"]) as log:
        if ready is not None:
            ready.write(b"R")
            ready.flush()
        while (data := _read_frame(inp)) is not None:
            t, records = unpack(data)
            for topic, obj in records:
                log.write(topic, t, obj)
            n += 1
    return n


def main() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        os.nice(WRITER_NICE)
    except OSError:
        pass
    try:
        serve(sys.stdin.buffer, sys.stdout.buffer)
    except Exception as exc:  # noqa: BLE001 (one line, then a non-zero exit the controller reports)
        print(f"error: log writer: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        sys.exit(1)


class LogWriter:
    """The loop's side: starts the writer process and sends it frames.

    :meth:`send` blocks only when the pipe is full (the writer ~1 s behind). If the writer
    died, frames are counted as lost and control goes on; :meth:`close` says so."""

    def __init__(
        self, path: str | Path, metadata: dict[str, str], flush_every_s: float = 0.5, unpack: str | None = None
    ) -> None:
        """unpack: ``"module:function"`` that turns a frame's body into ``(t, [(topic, message)])``
        in the writer process (None: frames of :func:`records_frame`)."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "go2.logwriter"], stdin=subprocess.PIPE, stdout=subprocess.PIPE, close_fds=True
            )
        except OSError as exc:
            raise LogWriterError(f"log writer: cannot start {sys.executable} -m go2.logwriter: {exc}") from None
        assert self.proc.stdin is not None
        self._fd = self.proc.stdin.fileno()
        try:
            import fcntl  # noqa: PLC0415

            fcntl.fcntl(self._fd, _F_SETPIPE_SZ, PIPE_BYTES)
        except (ImportError, OSError):
            pass  # the default capacity (64 KiB, ~30 ticks)
        self.frames = 0
        self.lost = 0
        self.error = ""
        head = pickle.dumps(
            {"path": str(self.path), "metadata": metadata, "flush_every_s": flush_every_s, "unpack": unpack}
        )
        self.send(_LEN.pack(len(head)) + head)
        self.frames = 0
        self._wait_ready(READY_TIMEOUT_S)

    def _wait_ready(self, timeout_s: float) -> None:
        """Wait until the writer says it is ready (before the loop's first tick, so that its
        start-up never fills the pipe while the loop runs)."""
        import select  # noqa: PLC0415

        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        r, _w, _x = select.select([fd], [], [], timeout_s)
        got = os.read(fd, 1) if r else b""
        if got != b"R":
            self.proc.kill()
            self.proc.wait()
            why = "exited" if r else f"not ready within {timeout_s:g} s"
            raise LogWriterError(f"log writer for {str(self.path)!r}: {why} (exit {self.proc.returncode})")

    @property
    def alive(self) -> bool:
        return not self.error

    def send(self, frame: bytes) -> None:
        """Hand one frame (length prefix included) to the writer."""
        if self.error:
            self.lost += 1
            return
        view = memoryview(frame)
        try:
            while view:
                view = view[os.write(self._fd, view) :]
        except OSError as exc:  # BrokenPipeError: the writer died
            self.error = f"log writer stopped after {self.frames} ticks ({type(exc).__name__})"
            self.lost += 1
            return
        self.frames += 1

    def close(self, timeout_s: float = 60.0) -> dict[str, Any]:
        """Close the pipe, wait for the writer to finish the file; its exit and CPU time."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        deadline = time.monotonic() + timeout_s
        rusage = None
        status = None
        while time.monotonic() < deadline:
            pid, status, rusage = os.wait4(self.proc.pid, os.WNOHANG)
            if pid != 0:
                break
            time.sleep(0.01)
        else:
            self.proc.kill()
            _pid, status, rusage = os.wait4(self.proc.pid, 0)
            self.error = self.error or f"log writer did not finish within {timeout_s} s (killed)"
        self.proc.returncode = os.waitstatus_to_exitcode(status)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        rc = self.proc.returncode
        if rc != 0 and not self.error:
            self.error = f"log writer exited with {rc} after {self.frames} ticks sent (the log may end before them)"
        return {
            "frames": self.frames,
            "frames_lost": self.lost,
            "exit_code": rc,
            "cpu_s": (rusage.ru_utime + rusage.ru_stime) if rusage is not None else None,
            "error": self.error,
        }


if __name__ == "__main__":
    main()
