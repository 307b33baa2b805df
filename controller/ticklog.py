"""The controller's per-tick log, packed on the control thread and written by another process.

The control loop hands each tick over as one frame of raw bytes (:meth:`TickPacker.pack`): the
received state's and the sent command's wire bytes, one fixed float64 block of the tick's numbers
(estimate, CoM model, reference, e, δf, f, the command's values, the tick's timing) and a short
list of the tick's other records (mode, QP status, the rare events). A separate writer process
(:mod:`go2.logwriter`) turns each frame back into exactly the records the in-process log
wrote (:func:`unpack`: same topics, same order, same JSON bytes), encodes them, compresses and
writes the MCAP file. Building JSON, compressing and writing thus never run on the control core.
"""

from __future__ import annotations

import base64
import pickle
import struct
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np

from controller.so3 import rot_to_quat
from go2 import wire
from go2.mcaplog import log_array as _arr

#: Float64 slots of the fixed block: (name, size), in order.
_LAYOUT = (
    ("timing", 2),  # recv_to_send_us, cpu_us
    ("cmd", 5 * 12),  # the command's p_des, v_des, kp, kd, t_ff (the controller's values, before the wire)
    ("est", 3 + 3 + 4 + 3 + 4),  # p, v, quat, w, contact
    ("com", 3 + 3 + 3 + 1 + 2),  # p_com, p_com_model, v_com, mass_kg, offset_yaw_m
    ("ref", 3 + 3 + 9 + 4 + 4),  # p_com_d, v_com_d, R_d (row-major), support, load
    ("e", 12),
    ("du", 12),
    ("u", 12),
)
_SLOT: dict[str, tuple[int, int]] = {}
_n = 0
for _name, _size in _LAYOUT:
    _SLOT[_name] = (_n, _n + _size)
    _n += _size
N_BLOCK = _n

#: Record codes of the topic list (a record that is neither is sent as its built dict).
_EST, _COM, _REF, _E, _DU, _U = range(6)
_LEN = struct.Struct("<I")


class TickPacker:
    """Packs one tick into a frame (bytes with a 4-byte length prefix) for the writer process."""

    def __init__(self) -> None:
        from controller import core  # noqa: PLC0415 (the writer process does not need the controller)

        self._block = np.zeros(N_BLOCK)
        self._core = core

    def pack(
        self,
        t: float,
        msg: wire.State,
        payload: bytes,
        seq: int,
        cmd_payload: bytes,
        jc: Any,
        lat_us: float,
        cpu_us: float,
        faults: list[dict],
        footholds: bytes | None,
        records: dict[str, dict | Callable[[], dict]],
    ) -> bytes:
        """The frame of one tick: its records (the state, the command, the timing, the
        controller's own) as raw values."""
        b = self._block
        b[0] = lat_us
        b[1] = cpu_us
        c0 = _SLOT["cmd"][0]
        for i, a in enumerate((jc.p_des, jc.v_des, jc.kp, jc.kd, jc.t_ff)):
            b[c0 + 12 * i : c0 + 12 * (i + 1)] = a
        topics: list[tuple[str, Any]] = []
        for topic, v in records.items():
            topics.append((topic, self._pack_record(v)))
        body = (t, msg.seq, payload, seq, cmd_payload, faults, footholds, b.tobytes(), topics)
        data = pickle.dumps(body, protocol=pickle.HIGHEST_PROTOCOL)
        return _LEN.pack(len(data)) + data

    def _pack_record(self, v: Any) -> Any:
        """A record's code after its numbers went into the block, or the record built (a dict)."""
        if not isinstance(v, partial):
            return v
        f, b, core = v.func, self._block, self._core
        if f is core._estimate_record:
            (est,) = v.args
            s = _SLOT["est"][0]
            b[s : s + 3] = est.p_base_world
            b[s + 3 : s + 6] = est.v_base_world
            b[s + 6 : s + 10] = est.quat_wxyz
            b[s + 10 : s + 13] = est.w_base
            b[s + 13 : s + 17] = est.contact
            return _EST
        if f is core._com_model_record:
            p_com, ms, payload = v.args
            s = _SLOT["com"][0]
            b[s : s + 3] = p_com
            b[s + 3 : s + 6] = ms.p_com_world
            b[s + 6 : s + 9] = ms.v_com_world
            b[s + 9] = payload.mass_kg
            b[s + 10 : s + 12] = payload.offset_yaw_m
            return _COM
        if f is core._reference_record:
            plan, out = v.args
            ref = out.ref
            s = _SLOT["ref"][0]
            b[s : s + 3] = ref.p_com_world
            b[s + 3 : s + 6] = ref.v_com_world
            b[s + 6 : s + 15] = np.reshape(ref.R_world_base, 9)
            b[s + 15 : s + 19] = plan.support
            b[s + 19 : s + 23] = plan.load
            return (_REF, plan.pair or "", plan.phase.value)
        if f is core._e_record:
            s = _SLOT["e"][0]
            b[s : s + 12] = np.reshape(v.args[0].e, 12)
            return _E
        if f is core._du_record:
            out = v.args[0]
            s = _SLOT["du"][0]
            b[s : s + 12] = np.reshape(out.delta_f, 12)
            return (_DU, out.source)
        if f is core._u_record:
            s = _SLOT["u"][0]
            b[s : s + 12] = np.reshape(v.args[0].f_world, 12)
            return _U
        return v()  # another record (the QP's status, the collector's): built here, small


def _block_arr(block: np.ndarray, name: str, a: int = 0, b: int | None = None) -> np.ndarray:
    s, e = _SLOT[name]
    return block[s + a : s + (b if b is not None else e - s)]


def _unpack_record(code: Any, block: np.ndarray) -> dict:
    if isinstance(code, dict):
        return code
    kind = code[0] if isinstance(code, tuple) else code
    if kind == _EST:
        return {
            "p": _arr(_block_arr(block, "est", 0, 3)),
            "v": _arr(_block_arr(block, "est", 3, 6)),
            "quat": _arr(_block_arr(block, "est", 6, 10)),
            "w": _arr(_block_arr(block, "est", 10, 13)),
            "contact": _block_arr(block, "est", 13, 17) != 0.0,
        }
    if kind == _COM:
        return {
            "p_com": _arr(_block_arr(block, "com", 0, 3)),
            "p_com_model": _arr(_block_arr(block, "com", 3, 6)),
            "v_com": _arr(_block_arr(block, "com", 6, 9)),
            "mass_kg": float(_block_arr(block, "com", 9, 10)[0]),
            "offset_yaw_m": _block_arr(block, "com", 10, 12).tolist(),
        }
    if kind == _REF:
        _k, pair, phase = code
        return {
            "p_com_d": _arr(_block_arr(block, "ref", 0, 3)),
            "v_com_d": _arr(_block_arr(block, "ref", 3, 6)),
            "quat_d": _arr(rot_to_quat(_block_arr(block, "ref", 6, 15).reshape(3, 3))),
            "pair": pair,
            "phase": phase,
            "support": [bool(x) for x in _block_arr(block, "ref", 15, 19)],
            "load": _arr(_block_arr(block, "ref", 19, 23)),
        }
    if kind == _E:
        return {"e": _arr(_block_arr(block, "e"))}
    if kind == _DU:
        return {"du": _arr(_block_arr(block, "du")), "source": code[1]}
    if kind == _U:
        return {"f_world": _arr(_block_arr(block, "u"))}
    raise ValueError(f"tick log frame: record code {code!r} is not allowed")


def unpack(data: bytes) -> tuple[float, list[tuple[str, dict]]]:
    """A frame's body (without its length prefix) as ``(t, [(topic, message), ...])``: the tick's
    records, built, in the order they are stored (/fault decisions, new footholds, /lowstate,
    /lowcmd, /timing, then the controller's own records)."""
    t, state_seq, payload, seq, cmd_payload, faults, footholds, block_b, topics = pickle.loads(data)
    block = np.frombuffer(block_b, dtype=np.float64)
    out: list[tuple[str, dict]] = [("/fault", rec) for rec in faults]
    if footholds is not None:
        out.append(("/footholds", {"raw": footholds.decode()}))
    msg = wire.decode_state(payload)
    out.append(("/lowstate", lowstate_record(msg, payload)))
    c = _block_arr(block, "cmd")
    out.append((
        "/lowcmd",
        {
            "seq": seq,
            "ack": state_seq,
            "raw": base64.b64encode(cmd_payload).decode(),
            "p_des": _arr(c[0:12]),
            "v_des": _arr(c[12:24]),
            "kp": _arr(c[24:36]),
            "kd": _arr(c[36:48]),
            "t_ff": _arr(c[48:60]),
        },
    ))
    out.append(("/timing", {"recv_to_send_us": float(block[0]), "cpu_us": float(block[1]), "state_seq": state_seq}))
    out.extend((topic, _unpack_record(code, block)) for topic, code in topics)
    return t, out


def lowstate_record(msg: wire.State, payload: bytes) -> dict:
    """The ``/lowstate`` record: the state's decoded values and its raw wire bytes."""
    return {
        "seq": msg.seq,
        "tick": msg.tick,
        "raw": base64.b64encode(payload).decode(),
        "q": _arr(msg.q),
        "dq": _arr(msg.dq),
        "tau": _arr(msg.tau),
        "flags": np.asarray(msg.flags),
        "quat": _arr(msg.quat),
        "gyro": _arr(msg.gyro),
        "acc": _arr(msg.acc),
        "foot_force": _arr(msg.foot_force),
    }
