"""The controller's log writer: a separate process that turns tick frames into the MCAP log.

The controller (:class:`LogWriter`) starts ``python -m controller.logwriter`` with a pipe as its
standard input and sends it a header frame (the file's path and metadata), then one frame per
tick (:class:`controller.ticklog.TickPacker`). This process rebuilds the tick's records
(:func:`controller.ticklog.unpack`), encodes, compresses and writes them with
:class:`go2.mcaplog.McapLog` (chunks flushed every 0.5 s of log time). It ends when the pipe
closes: the controller closed its log, or died (a ``kill -9`` of the controller leaves every tick
it sent in a finished file). A ``kill -9`` of this process leaves the file readable to its last
flush; the controller then goes on controlling and says in its summary that the log stopped.
Ctrl-C and SIGTERM are ignored here: the log ends with the controller's own end.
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
#: The writer's niceness: it yields the cores to the controller and the simulator.
WRITER_NICE = 10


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


def serve(inp: IO[bytes]) -> int:
    """Read frames from ``inp`` until it ends, writing the log; returns the frames written."""
    from controller.ticklog import unpack
    from go2.mcaplog import McapLog

    head = _read_frame(inp)
    if head is None:
        return 0
    hdr = pickle.loads(head)
    n = 0
    with McapLog(Path(hdr["path"]), metadata=hdr["metadata"], flush_every_s=hdr["flush_every_s"]) as log:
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
        serve(sys.stdin.buffer)
    except Exception as exc:  # noqa: BLE001 (one line, then a non-zero exit the controller reports)
        print(f"error: log writer: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        sys.exit(1)


class LogWriter:
    """The controller's side: starts the writer process and sends it frames.

    :meth:`send` blocks only when the pipe is full (the writer ~1 s behind). If the writer
    died, frames are counted as lost and control goes on; :meth:`close` says so."""

    def __init__(self, path: str | Path, metadata: dict[str, str], flush_every_s: float = 0.5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "controller.logwriter"], stdin=subprocess.PIPE, close_fds=True
            )
        except OSError as exc:
            raise LogWriterError(f"log writer: cannot start {sys.executable} -m controller.logwriter: {exc}") from None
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
        head = pickle.dumps({"path": str(self.path), "metadata": metadata, "flush_every_s": flush_every_s})
        self.send(_LEN.pack(len(head)) + head)
        self.frames = 0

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
