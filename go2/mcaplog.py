"""MCAP logs that survive a crash and open in Foxglove.

Every channel carries a JSON schema (``jsonschema`` encoding, JSON messages), so Foxglove
plots any field. Chunks are closed and the file flushed at least every ``flush_every_s``
of log time: a process killed with ``kill -9`` leaves a file readable up to its last flush
(the header is on disk from the start). The reader tolerates such a truncated tail and
refuses a foreign or damaged file with one line (:class:`LogError`), damage in the middle
included: it stops there rather than return a silently shortened log (see
:func:`read_messages`).
"""

from __future__ import annotations

import collections
import io
import json
import os
import struct
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Header, Message, Metadata
from mcap.writer import CompressionType, Writer

PROFILE = "ultraslow"
_MAGIC = b"\x89MCAP0\r\n"


class LogError(ValueError):
    """A log file that cannot be read: missing, empty, foreign, cut before its header, or damaged."""


def _number_schema(title: str) -> dict[str, Any]:
    return {"type": "number", "title": title}


def schema_for(example: dict[str, Any], title: str) -> dict[str, Any]:
    """A JSON schema describing ``example``'s fields (numbers, bools, strings, arrays, objects)."""

    def describe(v: Any, name: str) -> dict[str, Any]:
        if isinstance(v, bool | np.bool_):
            return {"type": "boolean"}
        if isinstance(v, int | float | np.number):
            return _number_schema(name)
        if isinstance(v, np.ndarray):
            if v.dtype == np.bool_:
                return {"type": "array", "items": {"type": "boolean"}}
            if v.ndim != 1 or not np.issubdtype(v.dtype, np.number):
                raise TypeError(f"log field {name!r}: arrays must be 1-D numeric or bool, got {v.dtype} {v.shape}")
            return {"type": "array", "items": _number_schema(name)}
        if isinstance(v, str):
            return {"type": "string"}
        if isinstance(v, list | tuple):
            items = describe(v[0], name) if v else {}
            return {"type": "array", "items": items}
        if isinstance(v, dict):
            return {
                "type": "object",
                "properties": {k: describe(x, k) for k, x in v.items()},
            }
        if v is None:
            return {"type": ["null", "number", "string"]}
        raise TypeError(f"log field {name!r}: type {type(v).__name__} is not JSON-encodable")

    schema = describe(example, title)
    schema["title"] = title
    return schema


#: JSON encoding of log messages: orjson writes numpy arrays directly (float32 arrays with their
#: own shortest repr: ~7 significant digits, enough for logs, the raw wire bytes carry the exact
#: values) and NaN/±inf as null (plain JSON has no such numbers), ~10× faster than ``json``.
_DUMPS_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def _default(v: Any) -> Any:
    """What orjson does not write itself: strided numpy arrays and numpy scalars."""
    if isinstance(v, np.ndarray):
        return np.ascontiguousarray(v)
    if isinstance(v, np.generic):
        return v.item()
    raise TypeError(f"type {type(v).__name__} is not JSON-encodable")


def log_array(a: Any) -> np.ndarray:
    """A log copy of an array: flattened float32 (~7 significant digits, enough for logs and plots;
    exact values travel beside it where they matter, e.g. the raw wire bytes of states and commands)."""
    return np.ravel(a).astype(np.float32)


def encode_message(obj: dict[str, Any]) -> bytes:
    """One log message as JSON bytes (what :meth:`McapLog.write` stores)."""
    return orjson.dumps(obj, default=_default, option=_DUMPS_OPTIONS)


#: Markers in the deferred queue in place of a channel id: a write_later's builder, one of its records.
_BUILD, _RECORD = -1, -2
#: Messages a waiting builder counts as towards ``max_backlog`` (a controller tick logs ~14).
_BUILD_WEIGHT = 16


class McapLog:
    """Writer of JSON channels; one instance per file. Channels are declared on first write."""

    def __init__(
        self,
        path: str | Path,
        *,
        flush_every_s: float = 0.5,
        chunk_size: int = 64 * 1024,
        metadata: dict[str, str] | None = None,
        deferred: bool = False,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="ultraslow")
        if metadata:
            self._writer.add_metadata("ultraslow", metadata)
        self._writer.flush()  # magic, header and metadata on disk at once: a kill leaves a valid head
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._pending: collections.deque[tuple[int, int, Any]] | None = collections.deque() if deferred else None
        self.max_backlog = 2000  # deferred messages (~0.5 MB, ~130 ticks of the controller's log)
        self._builders = 0  # write_later builders waiting (each counts as _BUILD_WEIGHT messages)
        self._flush_every_ns = int(flush_every_s * 1e9)
        self._last_flush_ns: int | None = None
        self._closed = False

    def _channel(self, topic: str, example: dict[str, Any]) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            title = topic.strip("/").replace("/", "_") or "root"
            sid = self._writer.register_schema(
                name=title, encoding="jsonschema", data=json.dumps(schema_for(example, title)).encode()
            )
            cid = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
            self._seq[cid] = 0
        return cid

    def write(self, topic: str, t_s: float, obj: dict[str, Any]) -> None:
        """Log ``obj`` on ``topic`` at log time ``t_s`` [s] (simulated or wall time, per file).

        With ``deferred`` the message is encoded now (so later changes to its arrays do not
        matter) and stored by :meth:`pump` or :meth:`close`; otherwise at once."""
        cid = self._channel(topic, obj)
        t_ns = int(round(t_s * 1e9))
        data = encode_message(obj)
        if self._pending is not None:
            self._pending.append((cid, t_ns, data))
        else:
            self._add(cid, t_ns, data)

    def write_later(self, t_s: float, build: Callable[[], Iterable[tuple[str, dict[str, Any]]]]) -> None:
        """Log the ``(topic, message)`` records that ``build()`` returns, at log time ``t_s`` [s],
        in their order; a message may be a function that returns it. In deferred mode ``build``
        runs in :meth:`pump` (or :meth:`close`), not now, and each record is built (a function's
        call), encoded and stored there in its turn, one at a time. So a control loop hands a
        whole tick's log over in one append, and building and encoding it waits, like storing,
        until the loop waits for its next input. ``build`` and the functions must read only
        values that nothing changes afterwards (fresh objects of that tick). Without deferred
        mode it all runs at once."""
        t_ns = int(round(t_s * 1e9))
        if self._pending is None:
            for record in build():
                self._add(*self._encode_record(record, t_ns))
        else:
            self._pending.append((_BUILD, t_ns, build))
            self._builders += 1

    def _encode_record(self, record: tuple[str, Any], t_ns: int) -> tuple[int, int, bytes]:
        """A write_later record ``(topic, message or function that returns it)`` as ``_add``'s arguments."""
        topic, obj = record
        if callable(obj):
            obj = obj()
        return self._channel(topic, obj), t_ns, encode_message(obj)

    def _add(self, cid: int, t_ns: int, data: bytes) -> None:
        seq = self._seq[cid] = self._seq[cid] + 1
        self._writer.add_message(channel_id=cid, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        if self._last_flush_ns is None:
            self._last_flush_ns = t_ns
        elif t_ns - self._last_flush_ns >= self._flush_every_ns:
            self.flush()
            self._last_flush_ns = t_ns

    @property
    def pending(self) -> int:
        """Entries waiting to be stored (deferred mode): encoded messages, and write_later builders."""
        return len(self._pending) if self._pending is not None else 0

    def pump(self, stop: Callable[[], bool], max_messages: int | None = None) -> int:
        """Store deferred messages until ``stop()`` is true, none are left, or ``max_messages``
        were stored; returns how many were stored. A control loop calls this while it waits
        for its next input, with ``stop`` saying that the input is there: the log then never
        delays a tick by more than a few messages (~10 µs each; a chunk's compression, ~0.1 ms
        at the default chunk size, when one closes it; a write_later record's building).
        Memory stays bounded: beyond ``max_backlog`` waiting messages the log catches up whatever
        ``stop()`` says (a loop that never waits long enough pays then in latency, not in memory)."""
        q = self._pending
        if q is None:
            return 0
        n = 0
        cap = self.max_backlog
        while q and (max_messages is None or n < max_messages) and (
            len(q) + (_BUILD_WEIGHT - 1) * self._builders > cap or not stop()
        ):
            cid, t_ns, data = q.popleft()
            if cid == _BUILD:  # a write_later: its records go to the front, encoded one by one
                self._builders -= 1
                q.extendleft((_RECORD, t_ns, rec) for rec in reversed(list(data())))
                continue
            if cid == _RECORD:
                cid, t_ns, data = self._encode_record(data, t_ns)
            self._add(cid, t_ns, data)
            n += 1
            if n % 8 == 0:
                time.sleep(0)  # give the GIL away: the input's receive callback needs it to arrive
        return n

    def flush(self) -> None:
        """Close the current chunk and push it to disk (survives kill -9 from here on)."""
        if not self._closed:
            self._writer.flush()
            self._file.flush()

    def close(self) -> None:
        if not self._closed:
            if self._pending:
                self.pump(lambda: False)
            self._writer.finish()
            self._file.close()
            self._closed = True

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Short(Exception):
    """A record body ended before one of its fields did."""


class _StrictStream(ReadDataStream):
    """A record body as a stream that refuses to read past its end (mcap's returns short reads)."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise _Short(f"field of {length} bytes runs past the end of its record")
        return data


# Failures of decoding one *complete* record (or chunk): damage, never truncation.
_DECODE_ERRORS: tuple[type[BaseException], ...] = (
    _Short, McapError, ValueError, struct.error, zstandard.ZstdError, RecursionError, RuntimeError, OverflowError,
)
MAX_CHUNK_BYTES = 256 * 1024 * 1024  # largest uncompressed chunk accepted (ours are ~512 KiB)


class _Damaged(Exception):
    def __init__(self, offset: int, what: str) -> None:
        super().__init__(what)
        self.offset, self.what = offset, what


def _decompress(chunk: Chunk, offset: int) -> bytes:
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise _Damaged(offset, f"chunk claims {size} uncompressed bytes (more than {MAX_CHUNK_BYTES})")
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        declared = zstandard.get_frame_parameters(chunk.data).content_size
        if declared not in (size, zstandard.CONTENTSIZE_UNKNOWN):
            raise _Damaged(offset, f"chunk's zstd frame holds {declared} bytes, its record says {size}")
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
    elif chunk.compression == "lz4":
        import lz4.frame

        data = lz4.frame.decompress(chunk.data)
    else:
        raise _Damaged(offset, f"chunk compression {chunk.compression!r} is not one of 'zstd', 'lz4', ''")
    if len(data) != size:
        raise _Damaged(offset, f"chunk decompresses to {len(data)} bytes, its record says {size}")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Damaged(offset, "chunk CRC mismatch")
    return data


def _chunk_records(data: bytes, offset: int) -> Iterator[Channel | Message]:
    """Channel and Message records of a decompressed chunk; anything inconsistent is damage."""
    pos = 0
    while pos < len(data):
        if len(data) - pos < 9:
            raise _Damaged(offset, "chunk ends inside a record prefix")
        opcode, length = struct.unpack_from("<BQ", data, pos)
        pos += 9
        if length > len(data) - pos:
            raise _Damaged(offset, f"record in chunk claims {length} bytes, {len(data) - pos} remain")
        body = data[pos : pos + length]
        pos += length
        if opcode == Opcode.CHANNEL:
            yield Channel.read(_StrictStream(io.BytesIO(body)))
        elif opcode == Opcode.MESSAGE:
            yield Message.read(_StrictStream(io.BytesIO(body)), length)
        # Schemas and unknown records inside a chunk carry nothing the reader needs.


def _finished(f: IO[bytes], size: int) -> bool:
    """True when the file ends with the closing magic (it was closed, not cut short)."""
    if size < 2 * len(_MAGIC):
        return False
    f.seek(size - len(_MAGIC))
    tail = f.read(len(_MAGIC))
    f.seek(len(_MAGIC))
    return tail == _MAGIC


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """Yield ``(topic, log_time_s, message)`` in file order.

    A file cut short (a killed process: no closing magic) is read up to its last complete
    record, silently. Everything else raises :class:`LogError` with one line: a missing or
    empty file, one that is not MCAP, not written by ultraslow (profile), cut before its
    header, or **damaged** anywhere — a chunk whose CRC, sizes or compression do not check
    out, a record that does not decode, a message that is not a JSON object, a data-section
    CRC mismatch, or a closed file whose records run past its end. Damage in the middle
    raises after the messages before it were yielded (``... after N messages``): a report
    over a silently shortened log would be wrong without notice, while a truncated tail is
    the normal result of ``kill -9`` (the writer flushes every ``flush_every_s``).
    The summary section after ``DataEnd`` is not read (it holds only indexes).
    """
    want = set(topics) if topics is not None else None
    for item in _walk(path, want):
        if item[0] == "message":
            yield item[1], item[2], item[3]


def read_metadata(path: str | Path) -> dict[str, str]:
    """The ``ultraslow`` metadata record of a log (scenario, policy, clock ...); {} if none.

    Metadata is written right after the header, so reading stops at the first chunk or
    message. Raises :class:`LogError` as :func:`read_messages` does for what comes before.
    """
    for item in _walk(path, set(), stop_at_data=True):
        if item[0] == "metadata" and item[1] == "ultraslow":
            return dict(item[2])
    return {}


def _walk(path: str | Path, want: set[str] | None, stop_at_data: bool = False) -> Iterator[tuple[Any, ...]]:
    """The file's records in order: ``("message", topic, t_s, obj)``, ``("metadata", name, dict)``.

    Implements the truncation/damage rule of :func:`read_messages`; ``stop_at_data`` ends the
    walk at the first chunk or message record.
    """
    p = Path(path)
    name = repr(str(p))
    if not p.is_file():
        raise LogError(f"log {name}: no such file")
    try:
        f = open(p, "rb")  # noqa: SIM115 (closed below)
        size = os.fstat(f.fileno()).st_size
    except OSError as exc:
        raise LogError(f"log {name}: cannot be read ({exc.strerror or exc})") from None
    with f:
        if size == 0:
            raise LogError(f"log {name}: empty file (0 bytes), not an MCAP file")
        if f.read(len(_MAGIC)) != _MAGIC:
            raise LogError(f"log {name}: not an MCAP file (bad magic bytes)")
        finished = _finished(f, size)
        channels: dict[int, str] = {}
        crc = zlib.crc32(_MAGIC)
        offset = len(_MAGIC)
        header = False
        n = 0
        try:
            while True:
                prefix = f.read(9)
                if len(prefix) < 9 or struct.unpack("<BQ", prefix)[1] > size - offset - 9:
                    # The file ends inside (or right before) this record.
                    if not header:
                        raise LogError(f"log {name}: cut short before its MCAP header ({size} bytes)")
                    if finished:
                        raise _Damaged(offset, "a record runs past the end of a closed file")
                    return  # truncated tail of a killed writer: keep what was read
                opcode, length = struct.unpack("<BQ", prefix)
                if stop_at_data and header and opcode in (Opcode.CHUNK, Opcode.MESSAGE):
                    return
                body = f.read(length)
                if len(body) != length:  # the file shrank while being read
                    return
                stream = _StrictStream(io.BytesIO(body))
                items: list[tuple[Any, ...]] = []
                try:
                    if not header and opcode != Opcode.HEADER:
                        raise _Damaged(offset, f"first record has opcode 0x{opcode:02x}, not a Header")
                    if opcode == Opcode.DATA_END:
                        end = DataEnd.read(stream)
                        if end.data_section_crc not in (0, crc):
                            raise _Damaged(offset, "data section CRC mismatch")
                        return
                    crc = zlib.crc32(body, zlib.crc32(prefix, crc))
                    records: Iterable[Channel | Message] = ()
                    if not header:
                        profile = Header.read(stream).profile
                        if profile != PROFILE:
                            raise LogError(
                                f"log {name}: profile {profile!r} is not {PROFILE!r} (a foreign MCAP file)"
                            )
                        header = True
                    elif opcode == Opcode.CHUNK:
                        records = list(_chunk_records(_decompress(Chunk.read(stream), offset), offset))
                    elif opcode == Opcode.CHANNEL:
                        records = (Channel.read(stream),)
                    elif opcode == Opcode.MESSAGE:
                        records = (Message.read(stream, length),)
                    elif opcode == Opcode.METADATA:
                        meta = Metadata.read(stream)
                        items.append(("metadata", meta.name, meta.metadata))
                    # Schemas, indexes, attachments: nothing the reader needs.
                    for rec in records:
                        if isinstance(rec, Channel):
                            channels[rec.id] = rec.topic
                            continue
                        topic = channels.get(rec.channel_id)
                        if topic is None:
                            raise _Damaged(offset, f"message on undeclared channel {rec.channel_id}")
                        if want is not None and topic not in want:
                            continue
                        obj = orjson.loads(rec.data)
                        if not isinstance(obj, dict):
                            raise _Damaged(offset, f"message on {topic!r} is JSON {type(obj).__name__}, not an object")
                        items.append(("message", topic, rec.log_time / 1e9, obj))
                except LogError:
                    raise
                except _DECODE_ERRORS as exc:
                    raise _Damaged(offset, f"{type(exc).__name__}: {_first_line(exc)}") from None
                for item in items:
                    n += item[0] == "message"
                    yield item
                offset += 9 + length
        except _Damaged as exc:
            raise LogError(f"log {name}: damaged at byte {exc.offset} after {n} messages ({exc.what})") from None


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0][:200] if lines else ""


def read_topics(path: str | Path, topics: Iterable[str]) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """All messages of ``topics`` grouped by topic: ``{topic: [(t_s, msg), ...]}``."""
    wanted = list(topics)
    out: dict[str, list[tuple[float, dict[str, Any]]]] = {t: [] for t in wanted}
    for topic, t, obj in read_messages(path, wanted):
        out[topic].append((t, obj))
    return out


def is_cut(path: str | Path) -> bool:
    """True when a log was cut short (its writer was killed before it closed the file): no closing
    magic. Such a file reads with :func:`read_messages` up to its last flush, but the mcap
    library's seeking reader (``mcap.reader.make_reader(f).iter_messages()``) finds no summary in
    it; :func:`recover` rewrites it as a closed file that every MCAP reader opens."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"log {str(p)!r}: no such file")
    with open(p, "rb") as f:
        return not _finished(f, os.fstat(f.fileno()).st_size)


def recover(path: str | Path) -> int:
    """Rewrite a cut log in place as a closed MCAP file (summary, indexes, closing magic) holding
    every message up to the last one written whole; returns how many. The messages are read with
    :func:`read_messages` and written again by :class:`McapLog` (same topics, log times, metadata
    and schemas, as the writer would have made them). A log that is not cut is left alone (returns
    its message count). Damage in the middle raises :class:`LogError` as :func:`read_messages`
    does, and the file is then left as it was."""
    p = Path(path)
    msgs = list(read_messages(p))  # raises LogError on damage, before anything changes
    if not is_cut(p):
        return len(msgs)
    tmp = p.with_name(p.name + ".recovering")
    try:
        with McapLog(tmp, metadata=read_metadata(p) or None, flush_every_s=3600.0) as log:
            for topic, t_s, obj in msgs:
                log.write(topic, t_s, obj)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, p)
    return len(msgs)
