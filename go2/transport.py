"""Transports that carry WIRE.md messages between the simulator and the controller.

A message is a ``bytes`` payload: the concatenation of 16-byte SocketCAN records (u32 can_id
LE, u8 len, pad, res0, len8_dlc, 8 data bytes), header record first, CRC record (id 0x7F0)
last. This module moves payloads and never decodes fields (that is ``go2.wire``'s job); the
one exception is documented in :class:`CanAssembler` (both directions share the CRC id).

Two carriers, chosen by :class:`LinkConfig.transport`:

- ``zenoh`` (default): one Zenoh sample per message on ``<prefix>/lowstate`` (sim →
  controller) and ``<prefix>/lowcmd`` (controller → sim). The simulator listens on
  ``sim_listen``; the controller (and any tool) connects to ``connect``. In ``client`` mode
  both sides connect to a Zenoh router at ``connect`` and ``sim_listen`` is not used.
- ``can`` (python-can): every record is one CAN 2.0A frame on a bus (``socketcan`` on
  ``vcan0``/``can0`` where the kernel has it, ``udp_multicast`` otherwise); the receiver
  assembles a message from its header frame to the CRC frame.

The side channels ``<prefix>/sim/truth`` and ``<prefix>/terrain/footholds`` (JSON) are not CAN
traffic: on a real robot perception and motion capture sit on a separate network, so in CAN
mode they still travel over Zenoh and a CAN link also holds a Zenoh session for them.

:class:`FaultyLink` wraps either link's receive side and injects drops, bit flips, latency,
jitter and an outage window, deterministically from a seed and the message sequence.
:func:`measure_rtt` times command → state round trips between two OS processes.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import queue
import random
import re
import socket
import struct
import subprocess
import sys
import time
import weakref
import zlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import zenoh

from go2.procinfo import (
    IO_THREAD_PRIORITY,
    IoThreads,
    check_io_priority,
    normal_io_threads,
    realtime_io_threads,
)

__all__ = [
    "CAN_ID_CMD_HEADER",
    "CAN_ID_CRC",
    "CAN_ID_STATE_HEADER",
    "RECORD_SIZE",
    "CanAssembler",
    "ControllerLink",
    "FaultConfig",
    "FaultInjector",
    "FaultyLink",
    "KeyExprs",
    "LinkConfig",
    "MAX_MESSAGE_BYTES",
    "MAX_QUEUED_MESSAGES",
    "SimLink",
    "TransportError",
    "TruthListener",
    "config_from_json",
    "config_to_json",
    "join_record",
    "measure_rtt",
    "raw_command_ack",
    "resolve_can_interface",
    "split_records",
    "udp_multicast_port",
]

# --- wire framing constants (WIRE.md); defined here so this module does not depend on go2.wire ---
RECORD_SIZE = 16  # bytes per SocketCAN struct can_frame record
_RECORD = struct.Struct("<IBBBB8s")
CAN_ID_CMD_HEADER = 0x010
CAN_ID_STATE_HEADER = 0x011
CAN_ID_CRC = 0x7F0
_CMD_BODY_IDS = range(0x100, 0x200)  # MOTOR_CMD 0x100 + i
_STATE_BODY_IDS = range(0x200, 0x400)  # MOTOR_STATE 0x200 + i, IMU 0x300.., FOOT_FORCE 0x310
_CAN_EFF_FLAG = 0x80000000  # SocketCAN extended-frame flag in can_id
_CAN_EFF_MASK = 0x1FFFFFFF
_CAN_SFF_MASK = 0x7FF

_UDP_MULTICAST_DEFAULT_GROUP = "239.74.163.2"  # python-can's IPv4 default (administrative scope)
_CAN_STALE_S = 0.05  # [s] wall: a message in progress this long without its CRC is handed over
_CAN_RCVBUF_BYTES = 4 * 1024 * 1024  # socket receive buffer asked for (the kernel caps it)
_FORBIDDEN_KEY_CHARS = set("*$#?") | {" "}
_CAN_MAX_RECORDS = 64  # frames a message in progress may hold (a WIRE.md message has 14 or 18)

Transport = Literal["zenoh", "can"]
ZenohMode = Literal["peer", "client"]
CanInterface = Literal["auto", "socketcan", "udp_multicast"]


class TransportError(RuntimeError):
    """Root exception of the transport layer; messages are one line."""


# ==========================================================================================
# Configuration
# ==========================================================================================


@dataclass(frozen=True)
class LinkConfig:
    """How the simulator and the controller reach each other.

    transport: ``zenoh`` or ``can`` for lowstate/lowcmd (truth and footholds always Zenoh).
    prefix: key-expression prefix, e.g. ``go2`` gives ``go2/lowstate``.
    zenoh_mode: ``peer`` (simulator listens, others connect) or ``client`` (all connect to a
        router at ``connect``).
    sim_listen: Zenoh endpoints the simulator listens on (peer mode).
    connect: Zenoh endpoints the controller and tools connect to (the simulator too in
        client mode).
    can_interface: ``auto`` picks ``socketcan`` when ``/sys/class/net/<can_channel>`` exists,
        else ``udp_multicast``.
    can_channel: SocketCAN interface name, or for udp_multicast a multicast group address; a
        name that is not an IP address falls back to the group 239.74.163.2.
    can_port: UDP port of the udp_multicast bus's states; its commands use ``can_port + 1``
        (:func:`udp_multicast_port`). Not part of the brief's API; added so that independent
        runs and tests do not share a bus.
    io_priority: SCHED_FIFO priority (1-99) the simulator and the controller give their Zenoh
        I/O threads once the link is up (:meth:`SimLink.raise_io_priority`), so a state or command
        moves at once instead of when a busy control loop's time slice ends; 0 leaves them
        under the normal scheduler. See :func:`go2.procinfo.realtime_io_threads`.
    """

    transport: Transport = "zenoh"
    prefix: str = "go2"
    zenoh_mode: ZenohMode = "peer"
    sim_listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    can_interface: CanInterface = "auto"
    can_channel: str = "vcan0"
    can_port: int = 43113
    io_priority: int = IO_THREAD_PRIORITY

    def __post_init__(self) -> None:
        if self.transport not in ("zenoh", "can"):
            raise TransportError(f"LinkConfig.transport={self.transport!r}: allowed 'zenoh', 'can'")
        if self.zenoh_mode not in ("peer", "client"):
            raise TransportError(f"LinkConfig.zenoh_mode={self.zenoh_mode!r}: allowed 'peer', 'client'")
        if self.can_interface not in ("auto", "socketcan", "udp_multicast"):
            raise TransportError(
                f"LinkConfig.can_interface={self.can_interface!r}: "
                "allowed 'auto', 'socketcan', 'udp_multicast'"
            )
        p = self.prefix
        if (
            not isinstance(p, str)
            or not p
            or p.startswith("/")
            or p.endswith("/")
            or "//" in p
            or _FORBIDDEN_KEY_CHARS & set(p)
        ):
            raise TransportError(
                f"LinkConfig.prefix={p!r}: allowed a non-empty key expression without wildcards "
                "('*', '$', '#', '?', spaces) or leading/trailing/double '/'"
            )
        for name in ("sim_listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, tuple) or not all(isinstance(e, str) and "/" in e for e in eps):
                raise TransportError(
                    f"LinkConfig.{name}={eps!r}: allowed a tuple of Zenoh endpoints like 'tcp/127.0.0.1:7447'"
                )
        if not self.connect:
            raise TransportError("LinkConfig.connect=(): allowed at least one endpoint")
        if self.zenoh_mode == "peer" and not self.sim_listen:
            raise TransportError("LinkConfig.sim_listen=(): allowed at least one endpoint in peer mode")
        if not isinstance(self.can_port, int) or not 1 <= self.can_port <= 65534:
            raise TransportError(
                f"LinkConfig.can_port={self.can_port!r}: allowed an integer in 1..65534 "
                "(udp_multicast carries commands on can_port + 1)"
            )
        if not isinstance(self.can_channel, str) or not self.can_channel:
            raise TransportError(f"LinkConfig.can_channel={self.can_channel!r}: allowed a non-empty string")
        try:
            check_io_priority(self.io_priority)
        except ValueError as exc:
            raise TransportError(f"LinkConfig.{exc}") from None


@dataclass(frozen=True)
class KeyExprs:
    """The four Zenoh key expressions under one prefix."""

    lowstate: str
    lowcmd: str
    truth: str
    footholds: str

    @staticmethod
    def for_prefix(prefix: str) -> KeyExprs:
        return KeyExprs(
            lowstate=f"{prefix}/lowstate",
            lowcmd=f"{prefix}/lowcmd",
            truth=f"{prefix}/sim/truth",
            footholds=f"{prefix}/terrain/footholds",
        )


# ==========================================================================================
# Zenoh plumbing
# ==========================================================================================


_RUST_LOCATION = re.compile(r"\s+at /\S+?\.rs:\d+\.?")


def _one_line(exc: BaseException) -> str:
    """The first line of an exception's text without the Rust source locations Zenoh appends."""
    text = str(exc).strip().splitlines()
    first = text[0] if text else type(exc).__name__
    first = _RUST_LOCATION.sub("", first).strip()
    if "Address already in use" in first:
        first += " (another process, such as a second `ultraslow sim`, listens there: pick another --endpoint)"
    return first


_CONNECT_RETRY = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}


def _zenoh_config(cfg: LinkConfig, role: Literal["sim", "client"]) -> zenoh.Config:
    """Zenoh session config for the simulator (``sim``) or anyone that connects (``client``)."""
    zc = zenoh.Config()
    zc.insert_json5("mode", json.dumps(cfg.zenoh_mode))
    zc.insert_json5("scouting/multicast/enabled", "false")
    if cfg.zenoh_mode == "peer":
        if role == "sim":
            zc.insert_json5("listen/endpoints", json.dumps(list(cfg.sim_listen)))
        else:
            # Connect out only; do not open a listening port on every interface.
            zc.insert_json5("listen/endpoints", "[]")
            zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    else:
        zc.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
    if role == "client":
        # A side that starts before the simulator listens keeps trying: Zenoh's default backoff
        # (1 s doubling to 4 s) can sleep through a whole short lockstep run; 0.1 s to 0.5 s costs
        # nothing on a local link.
        zc.insert_json5("connect/retry", json.dumps(_CONNECT_RETRY))
    return zc


def _open_session(cfg: LinkConfig, role: Literal["sim", "client"]) -> zenoh.Session:
    try:
        return zenoh.open(_zenoh_config(cfg, role))
    except Exception as exc:  # zenoh.ZError and config errors
        eps = cfg.sim_listen if (role == "sim" and cfg.zenoh_mode == "peer") else cfg.connect
        what = "listen on" if (role == "sim" and cfg.zenoh_mode == "peer") else "connect to"
        raise TransportError(
            f"zenoh: {role} session ({cfg.zenoh_mode} mode) cannot {what} {list(eps)}: {_one_line(exc)}"
        ) from None


def _callback(fn: Callable[[zenoh.Sample], None]) -> Any:
    """A subscriber callback run on Zenoh's own receive thread (no hop through a Python thread)."""
    try:
        return zenoh.handlers.Callback(fn, indirect=False)
    except TypeError:  # ``indirect`` is marked unstable upstream; fall back to the default
        return zenoh.handlers.Callback(fn)


class _ZenohSide:
    """One Zenoh session with its publishers and queue-backed subscribers; closes exactly once."""

    def __init__(self, cfg: LinkConfig, role: Literal["sim", "client"]) -> None:
        self.keys = KeyExprs.for_prefix(cfg.prefix)
        self.session = _open_session(cfg, role)
        self._entities: list[Any] = []
        # Close the session even if the owner forgets (at garbage collection or interpreter exit):
        # an open Zenoh session can keep a Python process alive after main returns.
        self._finalizer = weakref.finalize(self, _close_session, self.session, self._entities)

    def publisher(self, key: str, realtime: bool) -> zenoh.Publisher:
        try:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
                express=realtime,  # no batching: send at once
            )
        except Exception as exc:
            raise TransportError(f"zenoh: cannot declare publisher {key!r}: {_one_line(exc)}") from None
        self._entities.append(pub)
        return pub

    def subscribe(self, key: str, fn: Callable[[zenoh.Sample], None]) -> None:
        try:
            sub = self.session.declare_subscriber(key, _callback(fn))
        except Exception as exc:
            raise TransportError(f"zenoh: cannot declare subscriber {key!r}: {_one_line(exc)}") from None
        self._entities.append(sub)

    def close(self) -> None:
        self._finalizer()


def _close_session(session: zenoh.Session, entities: list[Any]) -> None:
    for ent in reversed(entities):
        with contextlib.suppress(Exception):
            ent.undeclare()
    entities.clear()
    with contextlib.suppress(Exception):
        session.close()


def _let_zenoh_send() -> None:
    """Give the core away once after a put. zenoh-python hands the sample to one of Zenoh's own
    threads, which must be scheduled before the bytes leave; a sender that goes on computing
    keeps it waiting for the scheduler. Measured here (a 288-byte sample, one way, the sender
    computing after the put, I/O threads under the normal scheduler): 0.66 ms p50 with 0.5 ms of
    computing, 0.21 ms with one zero sleep between. It is not the GIL: with 50 ms of computing the
    sample still took ~0.48 ms. A zero sleep lets that thread run: at Linux's default 50 µs timer
    slack it lasts ~56 µs, long enough for it. SCHED_FIFO I/O threads
    (:func:`go2.procinfo.realtime_io_threads`, 0.18 ms p50 without the sleep) preempt the sender
    at once and do not need it; the processes that get them shorten the sleep to ~6 µs
    (:func:`go2.procinfo.precise_timers`)."""
    time.sleep(0)


def _queue_get(q: queue.SimpleQueue[Any], timeout_s: float) -> Any | None:
    try:
        if timeout_s <= 0.0:
            return q.get_nowait()
        return q.get(timeout=timeout_s)
    except queue.Empty:
        return None


def _queue_drain(q: queue.SimpleQueue[Any]) -> list[Any]:
    out = []
    while True:
        try:
            out.append(q.get_nowait())
        except queue.Empty:
            return out


def _check_timeout(timeout_s: float) -> float:
    t = float(timeout_s)
    if math.isnan(t) or t < 0.0:
        raise TransportError(f"timeout_s={timeout_s!r}: allowed a number >= 0 [s]")
    return t


def _check_payload(payload: bytes, what: str) -> bytes:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise TransportError(f"{what}: payload of type {type(payload).__name__}: allowed bytes")
    return bytes(payload)


# ==========================================================================================
# CAN plumbing
# ==========================================================================================


def split_records(payload: bytes) -> list[tuple[int, bytes]]:
    """Split a payload into ``(can_id, data)`` pairs, one per 16-byte record.

    can_id keeps SocketCAN flag bits (extended 0x80000000); data has ``len`` bytes (at most 8).
    Raises :class:`TransportError` if the length is not a multiple of 16.
    """
    n, rem = divmod(len(payload), RECORD_SIZE)
    if rem:
        raise TransportError(f"payload length {len(payload)}: allowed a multiple of {RECORD_SIZE} bytes")
    out = []
    for can_id, dlc, _pad, _res0, _len8, data in _RECORD.iter_unpack(payload):
        out.append((can_id, data[: min(dlc, 8)]))
    return out


def join_record(can_id: int, data: bytes) -> bytes:
    """One 16-byte SocketCAN record for a received frame (data padded with zeros to 8 bytes)."""
    return _RECORD.pack(can_id, len(data), 0, 0, 0, bytes(data).ljust(8, b"\0"))


def _direction_of(can_id: int) -> int | None:
    """CAN_ID_CMD_HEADER for command-direction ids, CAN_ID_STATE_HEADER for state ids, else None."""
    if can_id == CAN_ID_CMD_HEADER or can_id in _CMD_BODY_IDS:
        return CAN_ID_CMD_HEADER
    if can_id == CAN_ID_STATE_HEADER or can_id in _STATE_BODY_IDS:
        return CAN_ID_STATE_HEADER
    return None


@dataclass
class CanAssembler:
    """Pure core that rebuilds messages of one direction from a stream of CAN frames.

    rx_header: header id of the messages to assemble (0x010 at the simulator, 0x011 at the
    controller). A header frame starts a message; the CRC frame (0x7F0) ends it. Frames of the
    other direction are ignored. Unknown ids inside a message are kept (the decoder counts
    them). A header arriving before the CRC hands the message in progress over as it is.

    Both directions share the CRC id, so the assembler tracks which direction has a message
    open. When both have (frames of two senders interleaved on the bus), it reads the one frame
    it must: the CRC frame is ours when its CRC-32 and frame count match the frames we hold
    (frame counts alone can coincide). A CRC that matches neither is taken as the other
    direction's; ours is then handed over without its CRC at the next header, and the decoder
    drops and counts it either way.
    """

    rx_header: int
    records: list[bytes] = field(default_factory=list)
    t_start_s: float = 0.0
    other_open: bool = False
    counters: dict[str, int] = field(
        default_factory=lambda: {"frames": 0, "other": 0, "orphan": 0, "incomplete": 0, "stray_crc": 0}
    )

    def __post_init__(self) -> None:
        if self.rx_header not in (CAN_ID_CMD_HEADER, CAN_ID_STATE_HEADER):
            raise TransportError(
                f"CanAssembler.rx_header={self.rx_header:#x}: allowed {CAN_ID_CMD_HEADER:#x}, "
                f"{CAN_ID_STATE_HEADER:#x}"
            )

    @property
    def in_progress(self) -> bool:
        return bool(self.records)

    def feed(self, can_id: int, data: bytes, t_s: float = 0.0) -> bytes | None:
        """Take one frame; return a finished (or interrupted) message payload, else None.

        t_s: receive time [s] (any clock), used by :meth:`flush_stale`.
        """
        self.counters["frames"] += 1
        sff = can_id & _CAN_SFF_MASK if not can_id & _CAN_EFF_FLAG else None
        rec = join_record(can_id, data)
        if sff == self.rx_header:
            out = self._hand_over_incomplete()
            self.records = [rec]
            self.t_start_s = t_s
            return out
        if sff == CAN_ID_CRC:
            ours = self.in_progress
            if ours and self.other_open:
                crc, count = struct.unpack("<II", bytes(data[:8]).ljust(8, b"\0"))
                ours = count == len(self.records) and crc == zlib.crc32(b"".join(self.records))
            if ours:
                self.records.append(rec)
                out = b"".join(self.records)
                self.records = []
                return out
            if self.other_open:
                self.other_open = False
                self.counters["other"] += 1
            else:
                self.counters["stray_crc"] += 1
            return None
        direction = _direction_of(sff) if sff is not None else None
        if direction is not None and direction != self.rx_header:
            if sff in (CAN_ID_CMD_HEADER, CAN_ID_STATE_HEADER):
                self.other_open = True
            self.counters["other"] += 1
            return None
        if self.in_progress:
            self.records.append(rec)  # ours, or an unknown id the decoder will count
            if len(self.records) >= _CAN_MAX_RECORDS:  # no CRC in sight: hand it over, bounded
                return self._hand_over_incomplete()
        else:
            self.counters["orphan"] += 1  # a frame without its header: the message is lost
        return None

    def flush_stale(self, t_s: float, max_age_s: float = _CAN_STALE_S) -> bytes | None:
        """Hand over a message whose CRC has not come within max_age_s [s] of its header."""
        if self.in_progress and t_s - self.t_start_s > max_age_s:
            return self._hand_over_incomplete()
        return None

    def _hand_over_incomplete(self) -> bytes | None:
        if not self.records:
            return None
        out = b"".join(self.records)
        self.records = []
        self.counters["incomplete"] += 1
        return out


def _is_multicast_ip(text: str) -> bool:
    for fam in (socket.AF_INET, socket.AF_INET6):
        try:
            raw = socket.inet_pton(fam, text)
        except OSError:
            continue
        return (raw[0] & 0xF0) == 0xE0 if fam == socket.AF_INET else raw[0] == 0xFF
    return False


def resolve_can_interface(cfg: LinkConfig) -> tuple[str, str]:
    """``(interface, channel)`` python-can will open for this config."""
    iface = cfg.can_interface
    if iface == "auto":
        iface = "socketcan" if os.path.exists(f"/sys/class/net/{cfg.can_channel}") else "udp_multicast"
    if iface == "udp_multicast":
        group = cfg.can_channel if _is_multicast_ip(cfg.can_channel) else _UDP_MULTICAST_DEFAULT_GROUP
        return iface, group
    return iface, cfg.can_channel


if TYPE_CHECKING:
    import can


def _can() -> Any:
    """python-can, imported on first use: only CAN links need it (~4 MB the controller saves)."""
    import can  # noqa: PLC0415

    return can


CanDirection = Literal["state", "cmd"]


def udp_multicast_port(cfg: LinkConfig, direction: CanDirection) -> int:
    """The UDP port that carries ``direction``'s frames on a udp_multicast bus: states (simulator
    → controller) on ``can_port``, commands (controller → simulator) on ``can_port + 1``.

    A SocketCAN socket does not receive the frames it sent itself (python-can's
    ``receive_own_messages`` is off). A udp_multicast bus does: multicast loopback, which two
    processes on one host need, hands every datagram to every member of the group, its sender
    included. On one port each side would read, frame by frame, everything it sent the tick
    before (18 state frames in the simulator, 14 command frames in the controller: ~15 µs each
    in python-can, on the path from one state to its command). One port per direction keeps
    SocketCAN's view: each side reads only the other's frames. A sniffer opens both.
    """
    return cfg.can_port + (1 if direction == "cmd" else 0)


def _open_can_bus(cfg: LinkConfig, direction: CanDirection = "state", *, send_only: bool = False) -> can.BusABC:
    """A python-can bus for ``direction``'s frames (on SocketCAN the one bus carries both).

    send_only (udp_multicast): the bus is only sent on; it leaves the multicast group, so the
    kernel does not queue its own frames back to it (nothing would read them).
    """
    iface, channel = resolve_can_interface(cfg)
    port = udp_multicast_port(cfg, direction)
    try:
        if iface == "udp_multicast":
            bus = _can().Bus(interface="udp_multicast", channel=channel, port=port, fd=False)
            # Private attribute of python-can's bus; both tweaks are skipped if it moves.
            sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
            if sock is not None:
                with contextlib.suppress(OSError):
                    if send_only:
                        _leave_group(sock, channel)
                    else:
                        # A bigger socket buffer absorbs bursts while the process is busy.
                        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _CAN_RCVBUF_BYTES)
            return bus
        return _can().Bus(interface="socketcan", channel=channel, receive_own_messages=False, fd=False)
    except Exception as exc:
        raise TransportError(
            f"can: cannot open interface {iface!r} channel {channel!r}"
            f"{f' port {port}' if iface == 'udp_multicast' else ''}: {_one_line(exc)}"
        ) from None


#: Linux socket options (``<linux/in.h>``, ``<linux/in6.h>``) the socket module may not name:
#: 0 limits a socket's multicast to the groups it joined itself.
_IP_MULTICAST_ALL = getattr(socket, "IP_MULTICAST_ALL", 49)
_IPV6_MULTICAST_ALL = getattr(socket, "IPV6_MULTICAST_ALL", 29)


def _leave_group(sock: socket.socket, group: str) -> None:
    """Stop ``sock`` receiving ``group``: drop the membership python-can took, and (Linux) the
    default that still hands a socket bound to the group's port every group any socket joined."""
    if ":" in group:
        mreq6 = socket.inet_pton(socket.AF_INET6, group) + struct.pack("@I", 0)
        sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_LEAVE_GROUP, mreq6)
        if sys.platform.startswith("linux"):
            sock.setsockopt(socket.IPPROTO_IPV6, _IPV6_MULTICAST_ALL, 0)
    else:
        mreq = socket.inet_aton(group) + struct.pack("@I", socket.INADDR_ANY)
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, mreq)
        if sys.platform.startswith("linux"):
            sock.setsockopt(socket.IPPROTO_IP, _IP_MULTICAST_ALL, 0)


class _CanSide:
    """A python-can bus that sends payloads frame by frame and assembles received messages.

    On udp_multicast, a receive bus on the port of the direction it reads and a send-only bus on
    the other (:func:`udp_multicast_port`); on SocketCAN one bus does both.
    """

    def __init__(self, cfg: LinkConfig, rx_header: int) -> None:
        rx_dir: CanDirection = "state" if rx_header == CAN_ID_STATE_HEADER else "cmd"
        tx_dir: CanDirection = "cmd" if rx_dir == "state" else "state"
        self.bus = _open_can_bus(cfg, rx_dir)
        self._tx_bus = self.bus
        if resolve_can_interface(cfg)[0] == "udp_multicast":
            try:
                self._tx_bus = _open_can_bus(cfg, tx_dir, send_only=True)
            except BaseException:
                _shutdown_bus(self.bus)
                raise
        self.assembler = CanAssembler(rx_header=rx_header)
        self._ready: deque[bytes] = deque()
        buses = (self.bus,) if self._tx_bus is self.bus else (self.bus, self._tx_bus)
        self._finalizer = weakref.finalize(self, _shutdown_buses, buses)

    def send(self, payload: bytes) -> None:
        for can_id, data in split_records(payload):
            ext = bool(can_id & _CAN_EFF_FLAG)
            msg = _can().Message(
                arbitration_id=can_id & (_CAN_EFF_MASK if ext else _CAN_SFF_MASK),
                data=data,
                is_extended_id=ext,
                is_fd=False,
            )
            try:
                self._tx_bus.send(msg)
            except _can().CanError as exc:
                raise TransportError(f"can: send of frame {can_id:#x} failed: {_one_line(exc)}") from None

    def _take(self, msg: can.Message) -> None:
        can_id = msg.arbitration_id | (_CAN_EFF_FLAG if msg.is_extended_id else 0)
        out = self.assembler.feed(can_id, bytes(msg.data), time.monotonic())
        if out is not None:
            self._ready.append(out)

    def _recv_frame(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout=timeout_s)
        except _can().CanError as exc:
            raise TransportError(f"can: receive failed: {_one_line(exc)}") from None

    def recv(self, timeout_s: float) -> bytes | None:
        deadline = time.monotonic() + timeout_s
        while not self._ready:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                msg = self._recv_frame(0.0)
                if msg is None:
                    stale = self.assembler.flush_stale(time.monotonic())
                    return stale
            else:
                msg = self._recv_frame(remaining)
            if msg is not None:
                self._take(msg)
        return self._ready.popleft()

    def take_until(self, deadline: float) -> None:
        """Read frames as they arrive until ``deadline`` (``time.monotonic()``), keeping whole
        messages for the next :meth:`recv` or :meth:`drain`: a loop that waits for its tick
        reads the other side's frames while they come, not all at once when the tick starts."""
        while (remaining := deadline - time.monotonic()) > 0.0:
            msg = self._recv_frame(remaining)
            if msg is not None:
                self._take(msg)

    def poll(self) -> bool:
        """Take the frames already received (never blocks); True when a whole message is ready."""
        while not self._ready and (msg := self._recv_frame(0.0)) is not None:
            self._take(msg)
        return bool(self._ready)

    def drain(self) -> list[bytes]:
        while (msg := self._recv_frame(0.0)) is not None:
            self._take(msg)
        stale = self.assembler.flush_stale(time.monotonic())
        if stale is not None:
            self._ready.append(stale)
        out = list(self._ready)
        self._ready.clear()
        return out

    def close(self) -> None:
        self._finalizer()


def _shutdown_bus(bus: can.BusABC) -> None:
    with contextlib.suppress(Exception):
        bus.shutdown()


def _shutdown_buses(buses: tuple[can.BusABC, ...]) -> None:
    for bus in buses:
        _shutdown_bus(bus)


# ==========================================================================================
# Links
# ==========================================================================================


#: Largest message a link takes [bytes]: 64 records (a WIRE.md message has 14 or 18). Bigger
#: samples are refused before they are copied (an 8 MB sample would otherwise be queued whole).
MAX_MESSAGE_BYTES = 64 * RECORD_SIZE
#: Messages a link queues before it refuses more (~0.5 s of traffic; a loop drains it every tick).
MAX_QUEUED_MESSAGES = 256


class _Link:
    """Shared machinery: a Zenoh session always, a CAN bus in CAN mode.

    The receive queue is bounded: a message over ``MAX_MESSAGE_BYTES`` or one that finds
    ``MAX_QUEUED_MESSAGES`` waiting is refused and counted in ``rx_refused`` (``oversize``,
    ``queue_full``), so a flood or a huge sample cannot grow the receiver's memory.
    """

    _role: Literal["sim", "client"]
    _rx_key: str
    _rx_header: int

    def __init__(self, cfg: LinkConfig) -> None:
        self.cfg = cfg
        self._closed = False
        self._zenoh = _ZenohSide(cfg, self._role)
        self.keys = self._zenoh.keys
        self._rx: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        self.rx_refused: dict[str, int] = {"oversize": 0, "queue_full": 0}
        self._can: _CanSide | None = None
        try:
            if cfg.transport == "can":
                self._can = _CanSide(cfg, self._rx_header)
            else:
                key = getattr(self.keys, self._rx_key)
                self._zenoh.subscribe(key, self._on_sample)
        except BaseException:
            self._zenoh.close()
            raise

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Zenoh's receive thread: queue a message, unless it is too big or the queue is full."""
        payload = sample.payload
        if len(payload) > MAX_MESSAGE_BYTES:
            self.rx_refused["oversize"] += 1
        elif self._rx.qsize() >= MAX_QUEUED_MESSAGES:
            self.rx_refused["queue_full"] += 1
        else:
            self._rx.put(payload.to_bytes())

    # --- receive ---
    def _recv(self, timeout_s: float) -> bytes | None:
        self._check_open()
        t = _check_timeout(timeout_s)
        if self._can is not None:
            return self._can.recv(t)
        return _queue_get(self._rx, t)

    def _drain(self) -> list[bytes]:
        self._check_open()
        if self._can is not None:
            return self._can.drain()
        return _queue_drain(self._rx)

    def _pending(self) -> bool:
        """A received message is waiting (never blocks): the cue for a loop to stop background work."""
        if self._can is not None:
            return self._can.poll()
        return not self._rx.empty()

    # --- send ---
    def _send(self, pub: zenoh.Publisher | None, payload: bytes, what: str) -> None:
        self._check_open()
        data = _check_payload(payload, what)
        if self._can is not None:
            self._can.send(data)
            return
        assert pub is not None
        try:
            pub.put(data)
        except Exception as exc:
            raise TransportError(f"zenoh: {what} put failed: {_one_line(exc)}") from None
        _let_zenoh_send()

    def _put(self, pub: zenoh.Publisher, payload: bytes, what: str) -> None:
        self._check_open()
        data = _check_payload(payload, what)
        try:
            pub.put(data)
        except Exception as exc:
            raise TransportError(f"zenoh: {what} put failed: {_one_line(exc)}") from None
        _let_zenoh_send()

    @staticmethod
    def _wait_matching(pub: zenoh.Publisher | None, timeout_s: float) -> bool:
        if pub is None:
            return True  # a CAN bus has no discovery: frames go out whether anyone listens
        deadline = time.monotonic() + _check_timeout(timeout_s)
        while True:
            status: Any = pub.matching_status  # a MatchingStatus at runtime (the stub says bool)
            if bool(getattr(status, "matching", status)):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)

    @property
    def can_counters(self) -> dict[str, int]:
        """Frame counters of the CAN assembler (empty in Zenoh mode)."""
        return dict(self._can.assembler.counters) if self._can is not None else {}

    def raise_io_priority(self) -> IoThreads:
        """Put this process's Zenoh I/O threads under SCHED_FIFO at ``cfg.io_priority`` (0: none),
        once the link is up (the session's threads exist then); idempotent. The result says which
        threads, or why none (no permission): the caller reports it."""
        self._check_open()
        return realtime_io_threads(self.cfg.io_priority)

    def _check_open(self) -> None:
        if self._closed:
            raise TransportError(f"{type(self).__name__} is closed: allowed only before close()")

    def close(self) -> None:
        """Undeclare everything and close the Zenoh session and the CAN bus; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._can is not None:
            self._can.close()
        self._zenoh.close()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SimLink(_Link):
    """The simulator's end: sends state, receives commands, publishes truth and footholds."""

    _role = "sim"
    _rx_key = "lowcmd"
    _rx_header = CAN_ID_CMD_HEADER

    def __init__(self, cfg: LinkConfig) -> None:
        super().__init__(cfg)
        try:
            self._pub_state = (
                self._zenoh.publisher(self.keys.lowstate, realtime=True) if cfg.transport == "zenoh" else None
            )
            self._pub_truth = self._zenoh.publisher(self.keys.truth, realtime=False)
            # Footholds on the state's priority and express, so they keep their order with the states.
            self._pub_footholds = self._zenoh.publisher(self.keys.footholds, realtime=True)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> SimLink:
        return self

    def send_state(self, payload: bytes) -> None:
        """Send one state message (concatenated 16-byte records)."""
        self._send(self._pub_state, payload, "send_state")

    def recv_command(self, timeout_s: float) -> bytes | None:
        """Next command payload in arrival order, or None after timeout_s [s] (0: do not wait)."""
        return self._recv(timeout_s)

    def drain_commands(self) -> list[bytes]:
        """Every command payload pending, oldest first; never blocks."""
        return self._drain()

    def wait(self, timeout_s: float) -> None:
        """Let ``timeout_s`` [s] pass, receiving meanwhile: on CAN the command frames are read as
        they arrive (otherwise all of a command's 14 frames would be read when the loop next
        drains); on Zenoh the receive thread does that anyway and this sleeps."""
        self._check_open()
        t = _check_timeout(timeout_s)
        if self._can is not None:
            self._can.take_until(time.monotonic() + t)
        else:
            time.sleep(t)

    def publish_truth(self, payload: bytes) -> None:
        """Publish ground truth JSON bytes on ``<prefix>/sim/truth`` (always Zenoh)."""
        self._put(self._pub_truth, payload, "publish_truth")

    def publish_footholds(self, payload: bytes) -> None:
        """Publish footholds JSON bytes on ``<prefix>/terrain/footholds`` (always Zenoh)."""
        self._put(self._pub_footholds, payload, "publish_footholds")

    def wait_for_peer(self, timeout_s: float) -> bool:
        """True once a controller subscribes to lowstate (Zenoh), at once on CAN; False on timeout."""
        self._check_open()
        return self._wait_matching(self._pub_state, timeout_s)


class ControllerLink(_Link):
    """The controller's end: sends commands, receives state, keeps the newest footholds."""

    _role = "client"
    _rx_key = "lowstate"
    _rx_header = CAN_ID_STATE_HEADER

    def __init__(self, cfg: LinkConfig) -> None:
        super().__init__(cfg)
        self._footholds: bytes | None = None
        try:
            self._pub_cmd = (
                self._zenoh.publisher(self.keys.lowcmd, realtime=True) if cfg.transport == "zenoh" else None
            )
            self._zenoh.subscribe(self.keys.footholds, self._on_footholds)
        except BaseException:
            self.close()
            raise

    def __enter__(self) -> ControllerLink:
        return self

    def _on_footholds(self, sample: zenoh.Sample) -> None:
        self._footholds = sample.payload.to_bytes()

    def send_command(self, payload: bytes) -> None:
        """Send one command message (concatenated 16-byte records)."""
        self._send(self._pub_cmd, payload, "send_command")

    def recv_state(self, timeout_s: float) -> bytes | None:
        """Next state payload in arrival order, or None after timeout_s [s] (0: do not wait)."""
        return self._recv(timeout_s)

    def drain_states(self) -> list[bytes]:
        """Every state payload pending, oldest first; never blocks."""
        return self._drain()

    def state_pending(self) -> bool:
        """A state (or, on CAN, all of its frames) has arrived and waits; never blocks."""
        return self._pending()

    def latest_footholds(self) -> bytes | None:
        """Newest footholds JSON seen so far, or None; never blocks."""
        return self._footholds

    def wait_for_peer(self, timeout_s: float) -> bool:
        """True once a simulator subscribes to lowcmd (Zenoh), at once on CAN; False on timeout."""
        self._check_open()
        return self._wait_matching(self._pub_cmd, timeout_s)


class TruthListener:
    """For tools and tests: collects ``<prefix>/sim/truth`` and footholds with receive times.

    Items are ``(t_recv_s, payload)`` with t_recv_s from ``time.monotonic()`` [s]. Connects like
    the controller does (to ``cfg.connect``), whatever ``cfg.transport`` is.
    """

    def __init__(self, cfg: LinkConfig) -> None:
        self.cfg = cfg
        self._closed = False
        self._zenoh = _ZenohSide(cfg, "client")
        self.keys = self._zenoh.keys
        self._truth: queue.SimpleQueue[tuple[float, bytes]] = queue.SimpleQueue()
        self._footholds: queue.SimpleQueue[tuple[float, bytes]] = queue.SimpleQueue()
        self._latest_footholds: bytes | None = None
        truth_q, foot_q = self._truth, self._footholds

        def on_footholds(s: zenoh.Sample) -> None:
            payload = s.payload.to_bytes()
            self._latest_footholds = payload
            foot_q.put((time.monotonic(), payload))

        try:
            self._zenoh.subscribe(
                self.keys.truth, lambda s: truth_q.put((time.monotonic(), s.payload.to_bytes()))
            )
            self._zenoh.subscribe(self.keys.footholds, on_footholds)
        except BaseException:
            self.close()
            raise

    def recv_truth(self, timeout_s: float) -> tuple[float, bytes] | None:
        """Next truth sample, or None after timeout_s [s]."""
        return _queue_get(self._truth, _check_timeout(timeout_s))

    def drain_truth(self) -> list[tuple[float, bytes]]:
        return _queue_drain(self._truth)

    def recv_footholds(self, timeout_s: float) -> tuple[float, bytes] | None:
        """Next footholds sample, or None after timeout_s [s]."""
        return _queue_get(self._footholds, _check_timeout(timeout_s))

    def drain_footholds(self) -> list[tuple[float, bytes]]:
        return _queue_drain(self._footholds)

    def latest_footholds(self) -> bytes | None:
        return self._latest_footholds

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._zenoh.close()

    def __enter__(self) -> TruthListener:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ==========================================================================================
# Fault injection
# ==========================================================================================


@dataclass(frozen=True)
class FaultConfig:
    """Faults on a receive side.

    drop_rate: probability a whole message is dropped [0, 1].
    corrupt_rate: probability one random bit of a message is flipped [0, 1].
    latency_ms: delay from arrival to release [ms]; jitter_ms: uniform ± spread on it [ms].
    outage_ms / outage_at_s: every message arriving in [outage_at_s, outage_at_s + outage_ms/1000)
        [s on the clock given to FaultyLink] is dropped; no outage when outage_at_s is None.
    seed: the random stream; the faults are a function of the seed and the message sequence.
    """

    drop_rate: float = 0.0
    corrupt_rate: float = 0.0
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    outage_ms: float = 0.0
    outage_at_s: float | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("drop_rate", "corrupt_rate"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and 0.0 <= v <= 1.0):
                raise TransportError(f"FaultConfig.{name}={v!r}: allowed a number in [0, 1]")
        for name in ("latency_ms", "jitter_ms", "outage_ms"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise TransportError(f"FaultConfig.{name}={v!r}: allowed a finite number >= 0 [ms]")
        if self.outage_at_s is not None and not (
            isinstance(self.outage_at_s, int | float) and math.isfinite(self.outage_at_s)
        ):
            raise TransportError(
                f"FaultConfig.outage_at_s={self.outage_at_s!r}: allowed a finite time [s] or None"
            )
        if not isinstance(self.seed, int):
            raise TransportError(f"FaultConfig.seed={self.seed!r}: allowed an integer")


def fault_config_for(faults: Any, seed: int) -> FaultConfig:
    """The transport's FaultConfig from a scenario's ``faults`` section (go2.scenario.Faults)."""
    return FaultConfig(
        drop_rate=faults.drop_rate,
        corrupt_rate=faults.corrupt_rate,
        latency_ms=faults.latency_ms,
        jitter_ms=faults.jitter_ms,
        outage_ms=faults.outage_ms,
        outage_at_s=faults.outage_at_s,
        seed=seed,
    )


class FaultInjector:
    """Pure core of :class:`FaultyLink`: decides each message's fate and holds delayed ones.

    Each admitted message draws exactly four uniforms from ``random.Random(seed)`` (drop,
    corrupt, bit position, jitter) whatever happens to it, so the outcome of message k depends
    only on the seed, k and its arrival time. Released messages keep their arrival order (a
    delaying link is still FIFO): release_k = max(arrival_k + delay_k, release_{k-1}).
    """

    def __init__(self, cfg: FaultConfig) -> None:
        self.cfg = cfg
        self._rng = random.Random(cfg.seed)
        self._held: deque[tuple[float, bytes]] = deque()
        self._last_release_s = -math.inf
        self.counters: dict[str, int] = {
            "received": 0,
            "dropped": 0,
            "outage_dropped": 0,
            "corrupted": 0,
            "delayed": 0,
            "delivered": 0,
        }

    def in_outage(self, t_s: float) -> bool:
        at = self.cfg.outage_at_s
        return at is not None and at <= t_s < at + self.cfg.outage_ms * 1e-3

    def admit(self, payload: bytes, t_arrival_s: float) -> None:
        """Take one message that arrived at t_arrival_s [s]."""
        u_drop, u_corrupt, u_bit, u_jitter = (self._rng.random() for _ in range(4))
        self.counters["received"] += 1
        if self.in_outage(t_arrival_s):
            self.counters["outage_dropped"] += 1
            return
        if u_drop < self.cfg.drop_rate:
            self.counters["dropped"] += 1
            return
        if u_corrupt < self.cfg.corrupt_rate and payload:
            bit = min(int(u_bit * len(payload) * 8), len(payload) * 8 - 1)
            buf = bytearray(payload)
            buf[bit >> 3] ^= 1 << (bit & 7)
            payload = bytes(buf)
            self.counters["corrupted"] += 1
        delay_s = max(0.0, self.cfg.latency_ms + self.cfg.jitter_ms * (2.0 * u_jitter - 1.0)) * 1e-3
        release_s = max(t_arrival_s + delay_s, self._last_release_s)
        self._last_release_s = release_s
        if release_s > t_arrival_s:
            self.counters["delayed"] += 1
        self._held.append((release_s, payload))

    def pop_due(self, t_s: float) -> bytes | None:
        """The oldest held message whose release time is <= t_s [s], else None."""
        if self._held and self._held[0][0] <= t_s:
            self.counters["delivered"] += 1
            return self._held.popleft()[1]
        return None

    @property
    def n_held(self) -> int:
        return len(self._held)


def raw_command_ack(payload: bytes) -> int | None:
    """The ack word of a payload whose first record is a command header, else None.

    Read from the bytes as they arrived, before any injected fault: the simulator's lockstep
    clock uses it to know that the answer to a state has reached the link (and then been
    dropped, corrupted or delayed by :class:`FaultInjector`), so that an injected loss costs the
    robot a tick and not a wall-clock timeout. It is never used to accept a command."""
    if len(payload) < RECORD_SIZE:
        return None
    can_id, _dlc, _pad, _res0, _len8, data = _RECORD.unpack_from(payload, 0)
    if can_id != CAN_ID_CMD_HEADER:
        return None
    return int(struct.unpack_from("<I", data, 4)[0])


class FaultyLink:
    """Wraps a link's receive side with :class:`FaultInjector`; everything else passes through.

    clock: time base [s] for arrival and release (simulated time in lockstep, ``time.monotonic``
    in realtime). ``timeout_s`` of the receive calls is wall time. With a simulated clock a
    delayed message is released only once simulated time passes its release time.

    Whatever the injector does with a message, its arrival is recorded: ``arrivals`` counts
    them, ``last_arrival_wall`` is the ``time.monotonic()`` of the newest and ``max_raw_ack`` the
    largest ack of a command header as it arrived (:func:`raw_command_ack`; -1 before any).
    """

    _POLL_S = 0.0005  # [s] wall: how often held messages are rechecked while waiting

    def __init__(self, link: SimLink | ControllerLink, cfg: FaultConfig, clock: Callable[[], float]) -> None:
        if not isinstance(link, SimLink | ControllerLink):
            raise TransportError(
                f"FaultyLink link of type {type(link).__name__}: allowed SimLink, ControllerLink"
            )
        self.link = link
        self.cfg = cfg
        self.clock = clock
        self.injector = FaultInjector(cfg)
        self.arrivals = 0
        self.last_arrival_wall = time.monotonic()
        self.max_raw_ack = -1

    def _admit(self, payload: bytes) -> None:
        self.arrivals += 1
        self.last_arrival_wall = time.monotonic()
        ack = raw_command_ack(payload)
        if ack is not None and ack > self.max_raw_ack:
            self.max_raw_ack = ack
        self.injector.admit(payload, self.clock())

    def answered(self, seq: int) -> bool:
        """A command answering state ``seq`` (or a later one) has reached the link, whatever the
        injected faults then did with it."""
        return self.max_raw_ack >= seq

    def wait_arrival(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` [s wall] for one message to reach the link and admit it to the
        injector (it is released by :meth:`drain` once due); True if one came."""
        got = self.link._recv(_check_timeout(timeout_s))
        if got is None:
            return False
        self._admit(got)
        return True

    @property
    def counters(self) -> dict[str, int]:
        """What was injected: received, dropped, outage_dropped, corrupted, delayed, delivered."""
        return dict(self.injector.counters)

    def _admit_all(self, payloads: list[bytes]) -> None:
        for p in payloads:
            self._admit(p)

    def recv(self, timeout_s: float) -> bytes | None:
        """Next released message, or None after timeout_s [s] of wall time."""
        deadline = time.monotonic() + _check_timeout(timeout_s)
        while True:
            self._admit_all(self.link._drain())
            out = self.injector.pop_due(self.clock())
            if out is not None:
                return out
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            wait = min(remaining, self._POLL_S) if self.injector.n_held else remaining
            got = self.link._recv(wait)
            if got is not None:
                self._admit(got)

    def drain(self) -> list[bytes]:
        """Every released message pending, oldest first; never blocks."""
        self._admit_all(self.link._drain())
        out = []
        now = self.clock()
        while (p := self.injector.pop_due(now)) is not None:
            out.append(p)
        return out

    def recv_command(self, timeout_s: float) -> bytes | None:
        self._expect(SimLink, "recv_command")
        return self.recv(timeout_s)

    def drain_commands(self) -> list[bytes]:
        self._expect(SimLink, "drain_commands")
        return self.drain()

    def recv_state(self, timeout_s: float) -> bytes | None:
        self._expect(ControllerLink, "recv_state")
        return self.recv(timeout_s)

    def drain_states(self) -> list[bytes]:
        self._expect(ControllerLink, "drain_states")
        return self.drain()

    def state_pending(self) -> bool:
        """A state arrived on the wrapped link (a held, delayed one is released by recv_state)."""
        self._expect(ControllerLink, "state_pending")
        return self.link._pending()

    def _expect(self, kind: type, method: str) -> None:
        if not isinstance(self.link, kind):
            raise TransportError(
                f"FaultyLink.{method} on a {type(self.link).__name__}: allowed on a {kind.__name__}"
            )

    def __getattr__(self, name: str) -> Any:
        if name == "link":  # not yet set (during construction or unpickling)
            raise AttributeError(name)
        # send_*, publish_*, latest_footholds, wait_for_peer, close, ... of the wrapped link.
        return getattr(self.link, name)

    def __enter__(self) -> FaultyLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.link.close()


# ==========================================================================================
# Round-trip benchmark
# ==========================================================================================

_N_CMD_BODY = 12  # 14 records = 224 bytes
# 18 records = 288 bytes: header, 12 motors, 3 IMU, foot force, CRC
_STATE_BODY_IDS_LIST = [0x200 + i for i in range(12)] + [0x300, 0x301, 0x302, 0x310]
_STOP_SEQ = 0xFFFFFFFF


def _synthetic_message(header_id: int, body_ids: list[int], seq: int, word2: int) -> bytes:
    """A WIRE.md-shaped payload (header, body frames, CRC record) with zero body data."""
    recs = [_RECORD.pack(header_id, 8, 0, 0, 0, struct.pack("<II", seq, word2))]
    recs += [_RECORD.pack(i, 8, 0, 0, 0, bytes(8)) for i in body_ids]
    body = b"".join(recs)
    crc = _RECORD.pack(CAN_ID_CRC, 8, 0, 0, 0, struct.pack("<II", zlib.crc32(body), len(recs)))
    return body + crc


def _header_seq(payload: bytes) -> int | None:
    if len(payload) < RECORD_SIZE:
        return None
    return struct.unpack_from("<I", payload, 8)[0]


def _echo_server(cfg: LinkConfig, idle_limit_s: float) -> None:
    """Child process of :func:`measure_rtt`: answer every command with a 288-byte state."""
    with SimLink(cfg) as link:
        last = time.monotonic()
        raised = False
        while time.monotonic() - last < idle_limit_s:
            cmd = link.recv_command(0.2)
            if cmd is None:
                continue
            last = time.monotonic()
            seq = _header_seq(cmd)
            if seq is None:
                continue
            if seq == _STOP_SEQ:
                break
            if not raised:  # the first command: the link is up, its I/O threads exist
                link.raise_io_priority()
                raised = True
            link.send_state(_synthetic_message(CAN_ID_STATE_HEADER, _STATE_BODY_IDS_LIST, seq, seq))


def config_to_json(cfg: LinkConfig) -> str:
    """LinkConfig as a JSON object (for passing to another process)."""
    return json.dumps(dataclasses.asdict(cfg))


def config_from_json(text: str) -> LinkConfig:
    """Inverse of :func:`config_to_json`; unknown fields are refused."""
    raw = json.loads(text)
    names = {f.name for f in dataclasses.fields(LinkConfig)}
    if not isinstance(raw, dict) or set(raw) - names:
        extra = sorted(set(raw) - names) if isinstance(raw, dict) else raw
        raise TransportError(f"LinkConfig JSON fields {extra!r}: allowed {sorted(names)}")
    for k in ("sim_listen", "connect"):
        if k in raw and isinstance(raw[k], list):
            raw[k] = tuple(raw[k])
    return LinkConfig(**raw)


def _echo_main(cfg_json: str, idle_limit_s: str) -> None:
    _echo_server(config_from_json(cfg_json), float(idle_limit_s))


def _spawn_echo_server(cfg: LinkConfig, idle_limit_s: float) -> subprocess.Popen[bytes]:
    pkg_root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env["PYTHONPATH"] = pkg_root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    code = "import sys; from go2.transport import _echo_main; _echo_main(sys.argv[1], sys.argv[2])"
    return subprocess.Popen(
        [sys.executable, "-c", code, config_to_json(cfg), str(idle_limit_s)],
        env=env,
        stdin=subprocess.DEVNULL,
    )


def _spawn_load(n: int) -> list[subprocess.Popen[bytes]]:
    """``n`` processes that only spin (normal priority): every core busy, as in a control run."""
    return [
        subprocess.Popen([sys.executable, "-c", "while True: pass"], stdin=subprocess.DEVNULL)
        for _ in range(n)
    ]


def measure_rtt(
    cfg: LinkConfig, n: int, timeout_s: float = 1.0, startup_timeout_s: float = 20.0, load_procs: int = 0
) -> dict[str, Any]:
    """Time n round trips: this process sends a 224-byte command, a child process replies 288 bytes.

    The child (a fresh interpreter) runs a :class:`SimLink`, this process a :class:`ControllerLink`;
    both give their Zenoh I/O threads ``cfg.io_priority`` once the link is up (and this process
    puts its own back to the normal scheduler at the end). ``load_procs`` spinning processes keep
    the cores busy meanwhile (0: an idle machine). Returns ``{"transport", "interface", "n",
    "lost", "load_procs", "io_threads", "p50_us", "p90_us", "p99_us", "mean_us", "min_us",
    "max_us"}`` (round-trip times in µs). Raises TransportError if the child never answers.
    """
    if not isinstance(n, int) or n < 1:
        raise TransportError(f"measure_rtt n={n!r}: allowed an integer >= 1")
    if not isinstance(load_procs, int) or load_procs < 0:
        raise TransportError(f"measure_rtt load_procs={load_procs!r}: allowed an integer >= 0")
    child = _spawn_echo_server(cfg, idle_limit_s=10.0)
    rtts: list[float] = []
    lost = 0
    load: list[subprocess.Popen[bytes]] = []
    io: IoThreads | None = None
    try:
        with ControllerLink(cfg) as link:
            # Handshake: ping until the child answers (it needs a moment to import and open).
            deadline = time.monotonic() + startup_timeout_s
            while True:
                link.send_command(_synthetic_message(CAN_ID_CMD_HEADER, list(range(0x100, 0x10C)), 0, 0))
                if link.recv_state(0.05) is not None:
                    break
                if time.monotonic() > deadline or child.poll() is not None:
                    raise TransportError(
                        f"measure_rtt: no echo from the simulator side within {startup_timeout_s} s "
                        f"(transport={cfg.transport})"
                    )
            io = link.raise_io_priority()
            load = _spawn_load(load_procs)
            time.sleep(0.05 + 0.2 * bool(load_procs))  # the spinners started
            link.drain_states()
            cmd_ids = list(range(0x100, 0x100 + _N_CMD_BODY))
            for k in range(1, n + 1):
                cmd = _synthetic_message(CAN_ID_CMD_HEADER, cmd_ids, k, k)
                t0 = time.perf_counter()
                link.send_command(cmd)
                t_end = time.monotonic() + timeout_s
                got = False
                while (remaining := t_end - time.monotonic()) > 0.0:
                    st = link.recv_state(remaining)
                    if st is not None and _header_seq(st) == k:
                        rtts.append(time.perf_counter() - t0)
                        got = True
                        break
                lost += not got
            link.send_command(_synthetic_message(CAN_ID_CMD_HEADER, cmd_ids, _STOP_SEQ, 0))
            interface = resolve_can_interface(cfg)[0] if cfg.transport == "can" else "zenoh"
    finally:
        for p in load:
            p.kill()
            p.wait()
        if io is not None and io.threads:
            normal_io_threads()
        try:
            child.wait(5.0)
        except subprocess.TimeoutExpired:
            child.terminate()
            child.wait(2.0)
    if not rtts:
        raise TransportError(f"measure_rtt: all {n} round trips lost (transport={cfg.transport})")
    us = sorted(r * 1e6 for r in rtts)

    def pct(p: float) -> float:
        return us[min(len(us) - 1, int(round(p / 100.0 * (len(us) - 1))))]

    return {
        "transport": cfg.transport,
        "interface": interface,
        "n": n,
        "lost": lost,
        "load_procs": load_procs,
        "io_threads": io.to_dict() if io is not None else {},
        "p50_us": pct(50),
        "p90_us": pct(90),
        "p99_us": pct(99),
        "mean_us": sum(us) / len(us),
        "min_us": us[0],
        "max_us": us[-1],
    }
