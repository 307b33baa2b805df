"""MCAP logs that survive a crash and open in Foxglove.

Every channel carries a JSON schema (``jsonschema`` encoding, JSON messages), so Foxglove
plots any field. Chunks are closed and the file flushed at least every ``flush_every_s``
of log time: a process killed with ``kill -9`` leaves a file readable up to its last flush.
The reader tolerates such a truncated file and refuses a foreign or damaged one with one
line (:class:`LogError`).
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Channel, Header, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

PROFILE = "ultraslow"
_MAGIC = b"\x89MCAP0\r\n"


class LogError(ValueError):
    """A log file that cannot be read: missing, foreign, or damaged before any message."""


def _number_schema(title: str) -> dict[str, Any]:
    return {"type": "number", "title": title}


def schema_for(example: dict[str, Any], title: str) -> dict[str, Any]:
    """A JSON schema describing ``example``'s fields (numbers, bools, strings, arrays, objects)."""

    def describe(v: Any, name: str) -> dict[str, Any]:
        if isinstance(v, bool):
            return {"type": "boolean"}
        if isinstance(v, int | float):
            return _number_schema(name)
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


def _clean(obj: Any) -> Any:
    """Replace non-finite floats (not valid JSON) by None."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    return obj


class McapLog:
    """Writer of JSON channels; one instance per file. Channels are declared on first write."""

    def __init__(
        self,
        path: str | Path,
        *,
        flush_every_s: float = 0.5,
        chunk_size: int = 512 * 1024,
        metadata: dict[str, str] | None = None,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library="ultraslow")
        if metadata:
            self._writer.add_metadata("ultraslow", metadata)
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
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
            self._seq[topic] = 0
        return cid

    def write(self, topic: str, t_s: float, obj: dict[str, Any]) -> None:
        """Log ``obj`` on ``topic`` at log time ``t_s`` [s] (simulated or wall time, per file)."""
        cid = self._channel(topic, obj)
        t_ns = int(round(t_s * 1e9))
        data = json.dumps(_clean(obj), separators=(",", ":")).encode()
        self._seq[topic] += 1
        self._writer.add_message(
            channel_id=cid, log_time=t_ns, data=data, publish_time=t_ns, sequence=self._seq[topic]
        )
        if self._last_flush_ns is None:
            self._last_flush_ns = t_ns
        elif t_ns - self._last_flush_ns >= self._flush_every_ns:
            self.flush()
            self._last_flush_ns = t_ns

    def flush(self) -> None:
        """Close the current chunk and push it to disk (survives kill -9 from here on)."""
        if not self._closed:
            self._writer.flush()
            self._file.flush()

    def close(self) -> None:
        if not self._closed:
            self._writer.finish()
            self._file.close()
            self._closed = True

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_messages(
    path: str | Path, topics: Iterable[str] | None = None
) -> Iterator[tuple[str, float, dict[str, Any]]]:
    """Yield ``(topic, log_time_s, message)`` in file order.

    A file cut short (a killed process) is read up to its last complete chunk. A file that is
    missing, not MCAP, not written by ultraslow, or unreadable from the start raises
    :class:`LogError` with one line.
    """
    p = Path(path)
    if not p.is_file():
        raise LogError(f"log {str(p)!r}: no such file")
    with open(p, "rb") as f:
        head = f.read(len(_MAGIC))
        if head != _MAGIC:
            raise LogError(f"log {str(p)!r}: not an MCAP file (bad magic bytes)")
        f.seek(0)
        want = set(topics) if topics is not None else None
        reader = StreamReader(f, skip_magic=False, emit_chunks=False, validate_crcs=True)
        channels: dict[int, str] = {}
        n = 0
        try:
            for record in reader.records:
                if isinstance(record, Header):
                    if record.profile != PROFILE:
                        raise LogError(
                            f"log {str(p)!r}: profile {record.profile!r} is not {PROFILE!r} (foreign MCAP file)"
                        )
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id)
                    if topic is None:
                        raise LogError(
                            f"log {str(p)!r}: message on undeclared channel {record.channel_id} (damaged file)"
                        )
                    if want is not None and topic not in want:
                        continue
                    try:
                        obj = json.loads(record.data)
                    except ValueError:
                        raise LogError(
                            f"log {str(p)!r}: message {n} on {topic!r} is not JSON (damaged file)"
                        ) from None
                    n += 1
                    yield topic, record.log_time / 1e9, obj
        except LogError:
            raise
        except (McapError, EOFError, ValueError, KeyError, OSError, struct.error):
            # Truncated tail (kill -9) or a damaged chunk: keep what was read up to there.
            return


def read_topics(path: str | Path, topics: Iterable[str]) -> dict[str, list[tuple[float, dict[str, Any]]]]:
    """All messages of ``topics`` grouped by topic: ``{topic: [(t_s, msg), ...]}``."""
    wanted = list(topics)
    out: dict[str, list[tuple[float, dict[str, Any]]]] = {t: [] for t in wanted}
    for topic, t, obj in read_messages(path, wanted):
        out[topic].append((t, obj))
    return out
