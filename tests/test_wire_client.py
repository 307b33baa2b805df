"""A client written only from WIRE.md drives `ultraslow sim --clock lockstep`.

Nothing from the project is imported here on purpose: the encoder, the decoder and the Zenoh
session are written from the spec, as a third party would. The Go2 must stand on joint PD to
the home pose (base height 0.22-0.34 m after 3 s) and collapse with zero gains.
"""

from __future__ import annotations

import json
import os
import queue
import struct
import subprocess
import sys
import time
import zlib
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")

REPO = Path(__file__).resolve().parents[1]
HOME = [0.0, 0.9, -1.8] * 4  # FR, FL, RR, RL × (hip, thigh, calf)


def _u(x: float, lo: float, hi: float, bits: int) -> int:
    x = min(max(x, lo), hi)
    return int(round((x - lo) * ((1 << bits) - 1) / (hi - lo)))


def _f(u: int, lo: float, hi: float, bits: int) -> float:
    return u * (hi - lo) / ((1 << bits) - 1) + lo


def _record(can_id: int, data: bytes) -> bytes:
    return struct.pack("<IBBBB", can_id, 8, 0, 0, 0) + data


def encode_command(seq: int, ack: int, p: list[float], kp: float, kd: float) -> bytes:
    recs = [_record(0x010, struct.pack("<II", seq, ack))]
    for i in range(12):
        pu = _u(p[i], -12.5, 12.5, 16)
        vu = _u(0.0, -45.0, 45.0, 12)
        kpu = _u(kp, 0.0, 500.0, 12)
        kdu = _u(kd, 0.0, 10.0, 12)
        tu = _u(0.0, -50.0, 50.0, 12)
        data = bytes(
            [
                pu >> 8,
                pu & 0xFF,
                vu >> 4,
                ((vu & 0xF) << 4) | (kpu >> 8),
                kpu & 0xFF,
                kdu >> 4,
                ((kdu & 0xF) << 4) | (tu >> 8),
                tu & 0xFF,
            ]
        )
        recs.append(_record(0x100 + i, data))
    body = b"".join(recs)
    return body + _record(0x7F0, struct.pack("<II", zlib.crc32(body), len(recs)))


def decode_state(payload: bytes) -> tuple[int, int, list[float]]:
    """(seq, tick, q[12]) after checking the CRC; raises ValueError on a bad message."""
    n = len(payload) // 16
    recs = [payload[16 * k : 16 * k + 16] for k in range(n)]
    ids = [struct.unpack_from("<I", r)[0] for r in recs]
    if ids[0] != 0x011 or ids[-1] != 0x7F0:
        raise ValueError("bad framing")
    crc, count = struct.unpack_from("<II", recs[-1], 8)
    if crc != zlib.crc32(b"".join(recs[:-1])) or count != n - 1:
        raise ValueError("bad crc")
    seq, tick = struct.unpack_from("<II", recs[0], 8)
    q = [0.0] * 12
    for r, cid in zip(recs, ids, strict=True):
        if 0x200 <= cid < 0x20C:
            d = r[8:]
            q[d[0]] = _f((d[1] << 8) | d[2], -12.5, 12.5, 16)
    return seq, tick, q


def _drive(kp: float, kd: float, sim_seconds: float) -> float:
    """Run the sim on its default endpoint, command PD to home; return base height at the end."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    sim = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "sim",
            "--clock",
            "lockstep",
            "--scenario",
            "flat",
            "--duration",
            str(sim_seconds + 0.5),
            "--connect-timeout",
            "20",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", '["tcp/127.0.0.1:7447"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    states: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    truth: dict = {}
    session = zenoh.open(conf)
    try:
        sub = session.declare_subscriber("go2/lowstate", lambda s: states.put(s.payload.to_bytes()))
        tsub = session.declare_subscriber(
            "go2/sim/truth", lambda s: truth.update(json.loads(s.payload.to_bytes()))
        )
        pub = session.declare_publisher("go2/lowcmd")
        seq = 0
        deadline = time.monotonic() + 120
        last_tick = 0
        while last_tick * 1e-4 < sim_seconds and time.monotonic() < deadline:
            try:
                payload = states.get(timeout=1.0)
            except queue.Empty:
                if sim.poll() is not None:
                    break
                continue
            try:
                sseq, last_tick, _q = decode_state(payload)
            except ValueError:
                continue
            seq += 1
            pub.put(encode_command(seq, sseq, HOME, kp, kd))
        time.sleep(0.2)
        height = float(truth["base_pos"][2]) if truth else float("nan")
        sub.undeclare()
        tsub.undeclare()
        pub.undeclare()
    finally:
        session.close()
        try:
            sim.wait(timeout=30)
        except subprocess.TimeoutExpired:
            sim.kill()
            sim.wait()
    assert last_tick * 1e-4 >= sim_seconds, f"simulation stopped early at {last_tick * 1e-4:.2f} s"
    return height


def test_spec_client_stands_the_go2_with_pd() -> None:
    h = _drive(kp=60.0, kd=2.0, sim_seconds=3.0)
    assert 0.22 <= h <= 0.34, f"base height {h:.3f} m after 3 s of PD to home"


def test_spec_client_zero_gains_collapse() -> None:
    h = _drive(kp=0.0, kd=0.0, sim_seconds=3.0)
    assert h < 0.18, f"base height {h:.3f} m with zero gains: did not collapse"
