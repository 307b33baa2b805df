"""The low-level interface of ``shared/WIRE.md``: CAN frames between simulator and controller.

One module defines every byte. A message is the concatenation of 16-byte Linux SocketCAN
``struct can_frame`` records (u32 can_id LE, u8 len = 8, u8 pad, u8 res0, u8 len8_dlc = 0,
8 data bytes): header first, CRC last, every other expected frame exactly once in between,
in any order. Motor frames use the MIT Mini-Cheetah big-endian bit fields; every other field
is little-endian. ``go2/go2.dbc`` describes the same frames for ``cantools`` and CAN tools.

Encoding and decoding are vectorised (numpy bit operations over the 12 motor frames and
precompiled ``struct.Struct`` for the rest). The decoder brings a message into canonical
order first (already so in the common case: one struct unpack of the 18 record heads and a
tuple compare), then reads every field at its fixed offset and validates in bulk; only a
message that fails a bulk check goes through the record-by-record diagnosis that names the
drop. About 10-15 µs per message to decode or encode a command (CPython, numpy 2).

Rounding is round-half-to-even (``numpy.rint``, the same as Python's ``round``).

Validation order (the first failing check names the drop kind, so every rejected message has
exactly one kind):

0. ``malformed``: not a CAN message at all: an empty payload, a length that is not a multiple
   of 16 (a truncated payload counts here), or a first record whose can_id is no frame id of
   WIRE.md in either direction (random bytes).
1. ``bad_dlc``: a record whose ``len`` is not 8 or whose ``len8_dlc`` is not 0.
2. ``unknown_id``: a can_id that is not a frame of this message direction (the other
   direction's frames, ids with EFF/RTR/ERR flag bits, anything else).
3. ``repeated_frame``: a can_id present more than once.
4. ``missing_frame``: an expected frame absent (header and CRC included).
5. ``malformed``: header not first or CRC not last.
6. ``crc``: CRC-32 of the preceding records or their count differs from the CRC record.
7. ``malformed``: nonzero pad/res0, MOTOR_STATE B0 not the motor index, reserved flag bits or
   reserved IMU bytes nonzero, quaternion norm above 1.5.
8. ``nan``: a decoded value that is not a finite number. The integer fields of WIRE.md
   cannot decode to NaN, with one exception kept on purpose: a quaternion of norm below 0.5
   (all zeros is what an uninitialised IMU reports) is no rotation, and normalising it gives
   NaN (0/0) or amplified noise; it is dropped as ``nan``. Commands never drop as ``nan``.

``Receiver`` adds ``stale_seq``: a seq not greater than the last accepted one, except a peer
restart (seq 0, or a backward jump of more than 1000), which is accepted. ``restarts`` counts
a restart when the seq actually moves back; seq 0 repeated (the simulator republishing its
first state message while it waits for a controller) is accepted without counting a restart.

Sender policy (the simulator's command receiver; docs/wire-safety.md). The wire has no
authentication: anyone on the bus can send a valid message. Two rules keep a stray or second
sender from taking the robot from a live controller:

- takeover (``takeover_quiet_s``): a restart is accepted only once the current sender has been
  quiet that long (the watchdog time, 20 ms: the motors are damped by then); before that it is
  dropped as ``stale_seq`` and counted in ``restarts_refused``.
- forward jump (``max_forward_jump``): a seq more than that far ahead of the last accepted one
  is held, not accepted, and dropped as ``stale_seq`` (``jumps_held``); the next message is
  accepted if it follows the live stream (last + 1 ...) or confirms the jump (held + 1 ...).
  One forged future seq therefore never locks the live controller out.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numba import njit, types

from go2.constants import N_MOTORS

# --- Frame ids --------------------------------------------------------------------------
CMD_HEADER_ID = 0x010
STATE_HEADER_ID = 0x011
MOTOR_CMD_BASE = 0x100
MOTOR_STATE_BASE = 0x200
IMU_QUAT_ID = 0x300
IMU_GYRO_ID = 0x301
IMU_ACC_ID = 0x302
FOOT_FORCE_ID = 0x310
CRC_ID = 0x7F0

RECORD_SIZE = 16
DLC = 8
#: The DBC that describes every frame (package data next to this module).
DBC_PATH = Path(__file__).with_name("go2.dbc")

# --- MOTOR_STATE flags (B7) -------------------------------------------------------------
FLAG_TORQUE_CLAMPED = 1
FLAG_AT_LIMIT = 2
FLAG_DAMPING = 4
FLAGS_MASK = FLAG_TORQUE_CLAMPED | FLAG_AT_LIMIT | FLAG_DAMPING

# --- Field ranges (linear packing over [lo, hi] in b bits) ------------------------------
P_RANGE = (-12.5, 12.5)  # p_des [rad], 16 bit
V_RANGE = (-45.0, 45.0)  # v_des [rad/s], 12 bit
KP_RANGE = (0.0, 500.0)  # kp [N·m/rad], 12 bit
KD_RANGE = (0.0, 10.0)  # kd [N·m·s/rad], 12 bit
T_RANGE = (-50.0, 50.0)  # t_ff [N·m], 12 bit
Q_RANGE = (-12.5, 12.5)  # q [rad], 16 bit
DQ_RANGE = (-45.0, 45.0)  # dq [rad/s], 12 bit
TAU_STATE_RANGE = (-50.0, 50.0)  # applied torque [N·m], 12 bit
P_BITS, V_BITS, KP_BITS, KD_BITS, T_BITS = 16, 12, 12, 12, 12
Q_BITS, DQ_BITS, TAU_STATE_BITS = 16, 12, 12
TEMPERATURE_RANGE = (0, 255)  # [°C], u8

# --- Little-endian i16 fields: value = raw * LSB, raw in [-32768, 32767] -----------------
QUAT_LSB = 1.0 / 32767.0  # [-]
GYRO_LSB = 0.001  # [rad/s]
ACC_LSB = 0.002  # [m/s²]
FOOT_FORCE_LSB = 0.1  # [N]
I16_MIN, I16_MAX = -32768, 32767
QUAT_RANGE = (I16_MIN * QUAT_LSB, I16_MAX * QUAT_LSB)
GYRO_RANGE = (I16_MIN * GYRO_LSB, I16_MAX * GYRO_LSB)
ACC_RANGE = (I16_MIN * ACC_LSB, I16_MAX * ACC_LSB)
FOOT_FORCE_RANGE = (I16_MIN * FOOT_FORCE_LSB, I16_MAX * FOOT_FORCE_LSB)
QUAT_NORM_MIN = 0.5  # below: dropped as "nan" (no rotation)
QUAT_NORM_MAX = 1.5  # above: dropped as "malformed"

U32_MAX = 0xFFFFFFFF
RESTART_JUMP = 1000  # a backward seq jump larger than this is a peer restart

DROP_KINDS: tuple[str, ...] = (
    "crc",
    "missing_frame",
    "repeated_frame",
    "unknown_id",
    "bad_dlc",
    "stale_seq",
    "nan",
    "malformed",
)


class WireError(ValueError):
    """The encoder refuses a value (NaN/inf, wrong shape, out of an integer range)."""


class DecodeError(Exception):
    """A message that must be dropped; ``kind`` is one of ``DROP_KINDS``."""

    def __init__(self, kind: str, message: str) -> None:
        if kind not in DROP_KINDS:
            raise ValueError(f"kind: {kind!r} is not one of {', '.join(DROP_KINDS)}")
        super().__init__(f"{kind}: {message}")
        self.kind = kind


@dataclass(slots=True)
class Command:
    """Controller → simulator. Arrays float64 (12,), interface motor order (FR, FL, RR, RL).

    seq: message counter; ack: seq of the state message answered; p_des [rad];
    v_des [rad/s]; kp [N·m/rad]; kd [N·m·s/rad]; t_ff [N·m].
    """

    seq: int
    ack: int
    p_des: np.ndarray
    v_des: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    t_ff: np.ndarray


@dataclass(slots=True)
class State:
    """Simulator → controller.

    seq: message counter; tick: simulated time [100 µs]; q [rad], dq [rad/s], tau applied
    torque [N·m]: float64 (12,); temperature [°C] and flags (FLAG_*): uint8 (12,);
    quat (4,) w, x, y, z; gyro (3,) [rad/s, body]; acc (3,) specific force [m/s², body];
    foot_force (4,) [N], order FR, FL, RR, RL.
    """

    seq: int
    tick: int
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    temperature: np.ndarray
    flags: np.ndarray
    quat: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray
    foot_force: np.ndarray


# --- Record layouts ---------------------------------------------------------------------
# head: the first 8 bytes of a record (can_id, len, pad, res0, len8_dlc) as one LE u64.
_REC = np.dtype([("head", "<u8"), ("data", ">u8")])
_REC_FIELDS = np.dtype(
    [("id", "<u4"), ("len", "u1"), ("pad", "u1"), ("res0", "u1"), ("dlc", "u1"), ("data", "V8")]
)
_HEAD = struct.Struct("<IBBBB")
_REC_U32X2 = struct.Struct("<IBBBBII")  # header / CRC record
_DATA_U32X2 = struct.Struct("<II")
_HDR_DATA = struct.Struct("<8xII")  # one header record: skip the head, seq and ack/tick
# IMU_QUAT, IMU_GYRO, IMU_ACC, FOOT_FORCE records, contiguous, with their record heads.
_IMU_TAIL = struct.Struct("<IBBBB4hIBBBB3hHIBBBB3hHIBBBB4h")


def _head(can_id: int) -> int:
    return can_id | (DLC << 32)


def _per_motor(column: np.ndarray) -> np.ndarray:
    """A (fields, 1) column of per-field constants repeated for every motor: (fields, 12).

    Elementwise numpy operations on operands of equal shape skip broadcasting, which on these
    tiny arrays costs about as much as the arithmetic; the values (and results) are the same.
    """
    return np.ascontiguousarray(np.broadcast_to(column, (len(column), N_MOTORS)))


_CMD_IDS = (CMD_HEADER_ID, *range(MOTOR_CMD_BASE, MOTOR_CMD_BASE + N_MOTORS), CRC_ID)
_STATE_IDS = (
    STATE_HEADER_ID,
    *range(MOTOR_STATE_BASE, MOTOR_STATE_BASE + N_MOTORS),
    IMU_QUAT_ID,
    IMU_GYRO_ID,
    IMU_ACC_ID,
    FOOT_FORCE_ID,
    CRC_ID,
)
_CMD_HEADS = np.array([_head(i) for i in _CMD_IDS], dtype="<u8")
_STATE_HEADS = np.array([_head(i) for i in _STATE_IDS], dtype="<u8")
_N_CMD = len(_CMD_IDS)  # 14 records, 224 bytes
_N_STATE = len(_STATE_IDS)  # 18 records, 288 bytes

# MOTOR_CMD word (big-endian u64): p<<48 | v<<36 | kp<<24 | kd<<12 | t.
_CMD_FIELDS = ("p_des", "v_des", "kp", "kd", "t_ff")
_CMD_SHIFT = _per_motor(np.array([48, 36, 24, 12, 0], dtype=np.uint64)[:, None])
_CMD_MASK = _per_motor(np.array([0xFFFF, 0xFFF, 0xFFF, 0xFFF, 0xFFF], dtype=np.uint64)[:, None])
_CMD_LO = _per_motor(np.array([P_RANGE[0], V_RANGE[0], KP_RANGE[0], KD_RANGE[0], T_RANGE[0]])[:, None])
_CMD_HI = _per_motor(np.array([P_RANGE[1], V_RANGE[1], KP_RANGE[1], KD_RANGE[1], T_RANGE[1]])[:, None])
_CMD_SPAN = _CMD_HI - _CMD_LO
_CMD_UMAX = _CMD_MASK.astype(np.float64)
#: The 12 MOTOR_CMD records with their heads filled in; encode_command copies it and sets data.
_CMD_MOTOR_RECORDS = np.zeros(N_MOTORS, dtype=_REC)
_CMD_MOTOR_RECORDS["head"] = _CMD_HEADS[1:13]

# MOTOR_STATE word: idx<<56 | q<<40 | dq<<28 | tau<<16 | temperature<<8 | flags.
# Decoder rows q, dq, tau (the index, temperature and flags bytes are read as bytes).
_ST_SHIFT = _per_motor(np.array([40, 28, 16], dtype=np.uint64)[:, None])
_ST_MASK = _per_motor(np.array([0xFFFF, 0xFFF, 0xFFF], dtype=np.uint64)[:, None])
_ST_LO = _per_motor(np.array([Q_RANGE[0], DQ_RANGE[0], TAU_STATE_RANGE[0]])[:, None])
_ST_HI = _per_motor(np.array([Q_RANGE[1], DQ_RANGE[1], TAU_STATE_RANGE[1]])[:, None])
_ST_SPAN = _ST_HI - _ST_LO
_ST_UMAX = _ST_MASK.astype(np.float64)
# Encoder rows q, dq, tau, temperature (temperature: (x - 0) * 255 / 255, rounded, clamped).
_ST_ENC_SHIFT = _per_motor(np.array([40, 28, 16, 8], dtype=np.uint64)[:, None])
_ST_ENC_LO = np.vstack((_ST_LO, np.full(N_MOTORS, float(TEMPERATURE_RANGE[0]))))
_ST_ENC_HI = np.vstack((_ST_HI, np.full(N_MOTORS, float(TEMPERATURE_RANGE[1]))))
_ST_ENC_SPAN = _ST_ENC_HI - _ST_ENC_LO
_ST_ENC_UMAX = np.vstack((_ST_UMAX, np.full(N_MOTORS, 255.0)))
_ST_INDEX_WORD = np.arange(N_MOTORS, dtype=np.uint64) << np.uint64(56)
#: The 12 MOTOR_STATE records with their heads filled in; encode_state copies it and sets data.
_ST_MOTOR_RECORDS = np.zeros(N_MOTORS, dtype=_REC)
_ST_MOTOR_RECORDS["head"] = _STATE_HEADS[1:13]

_IMU_LSB = np.array([QUAT_LSB] * 4 + [GYRO_LSB] * 3 + [ACC_LSB] * 3 + [FOOT_FORCE_LSB] * 4)
_IMU_RAW_MIN = np.full(len(_IMU_LSB), float(I16_MIN))
_IMU_RAW_MAX = np.full(len(_IMU_LSB), float(I16_MAX))
_IMU_FIELDS = ("quat",) * 4 + ("gyro",) * 3 + ("acc",) * 3 + ("foot_force",) * 4
_IMU_COMPONENT = (0, 1, 2, 3, 0, 1, 2, 0, 1, 2, 0, 1, 2, 3)
_ST_FLOAT_FIELDS = ("q", "dq", "tau", "temperature")

# --- Canonical message layout -----------------------------------------------------------
# The decoder first brings a message into canonical order (WIRE.md's table order, which is
# also ascending can_id: header, motors 0..11, [IMU_QUAT, IMU_GYRO, IMU_ACC, FOOT_FORCE,] CRC).
# There every field sits at a fixed byte offset and is read straight from the payload.
_CMD_HEADS_TUPLE = tuple(int(h) for h in _CMD_HEADS)
_STATE_HEADS_TUPLE = tuple(int(h) for h in _STATE_HEADS)
_CMD_HEADS_STRUCT = struct.Struct("<" + "Q8x" * _N_CMD)  # every record head, skipping data
_STATE_HEADS_STRUCT = struct.Struct("<" + "Q8x" * _N_STATE)
_MOTOR_DATA = RECORD_SIZE + 8  # byte offset of motor 0's data bytes (record 1)
#: Byte k of every motor frame's data (B0 motor index, B7 flags), as a slice of the payload.
_MOTOR_B0 = slice(_MOTOR_DATA, _MOTOR_DATA + N_MOTORS * RECORD_SIZE, RECORD_SIZE)
_MOTOR_B7 = slice(_MOTOR_DATA + 7, _MOTOR_DATA + 7 + N_MOTORS * RECORD_SIZE, RECORD_SIZE)
_MOTOR_INDEX_BYTES = bytes(range(N_MOTORS))
#: Index of motor i's data word in the payload read as 8-byte words: 2 words a record.
_MOTOR_WORD = np.arange(N_MOTORS) * (RECORD_SIZE // 8) + _MOTOR_DATA // 8
_CMD_WORD_INDEX = np.tile(_MOTOR_WORD, (len(_CMD_FIELDS), 1))  # a row per MOTOR_CMD field
_ST_WORD_INDEX = np.tile(_MOTOR_WORD, (3, 1))  # a row per MOTOR_STATE field q, dq, tau
#: Bytes B6 (temperature) and B7 (flags) of every MOTOR_STATE, (2, 12), into the payload bytes.
_ST_TEMP_FLAGS_INDEX = np.array([_MOTOR_WORD * 8 + 6, _MOTOR_WORD * 8 + 7])
#: The 14 i16 of IMU_QUAT (4), IMU_GYRO (3), IMU_ACC (3), FOOT_FORCE (4), into the payload
#: read as i16 (records 13..16; 8 i16 a record, data from the 5th).
_IMU_I16_INDEX = np.array([(13 + r) * 8 + 4 + c for r, n in enumerate((4, 3, 3, 4)) for c in range(n)])
#: seq, tick (record 0); IMU_QUAT w, x, y, z (record 13, bytes 216..223); the reserved u16 of
#: IMU_GYRO (bytes 238..239) and IMU_ACC (bytes 254..255).
_ST_SCALARS = struct.Struct("<8xII" "200x4h" "14xH" "14xH")
# --- Compiled kernels of the per-tick paths ---------------------------------------------
# numba, cached on disk and compiled at import (explicit signatures): the numpy code's arithmetic
# in the same order per value (no fast-math; each value one chain of IEEE operations), so bytes
# and values are those of the numpy path bit for bit (tests/test_wire_compiled.py compares them).
# Numpy on these 12-motor arrays spends most of its time dispatching; here a message is one call.
# The constants below are read by the kernels as globals (frozen into the compiled code).
_K_CMD_WORD = np.ascontiguousarray(_CMD_WORD_INDEX, dtype=np.int64)
_K_ST_WORD = np.ascontiguousarray(_ST_WORD_INDEX, dtype=np.int64)
_K_ST_TF = np.ascontiguousarray(_ST_TEMP_FLAGS_INDEX, dtype=np.int64)
_K_IMU = np.ascontiguousarray(_IMU_I16_INDEX, dtype=np.int64)
_K_U64 = np.uint64
#: A message's bytes as numpy sees them (``np.frombuffer`` of bytes: read-only).
_K_BYTES = types.Array(types.uint8, 1, "C", readonly=True)
_K_F8_2 = types.float64[:, ::1]


@njit(cache=True, nogil=True)
def _k_motor_values(buf, word_index, shift, mask, span, umax, lo):  # type: ignore[no-untyped-def]
    """:func:`_motor_values` compiled: x[r, c] = ((word >> shift) & mask) * span / umax + lo."""
    rows, cols = word_index.shape
    out = np.empty((rows, cols))
    for r in range(rows):
        for c in range(cols):
            off = word_index[r, c] * 8
            w = _K_U64(0)
            for b in range(8):
                w = (w << _K_U64(8)) | _K_U64(buf[off + b])
            u = (w >> shift[r, c]) & mask[r, c]
            out[r, c] = np.float64(u) * span[r, c] / umax[r, c] + lo[r, c]
    return out


@njit(types.Tuple((_K_F8_2, types.uint8[:, ::1], types.float64[::1]))(_K_BYTES), cache=True, nogil=True)
def _k_state_values(buf):  # type: ignore[no-untyped-def]
    """The motor values (3, 12), temperature and flags bytes (2, 12) and the IMU/foot values (14,)
    of a canonical state message: what decode_state read with numpy."""
    x = _k_motor_values(buf, _K_ST_WORD, _ST_SHIFT, _ST_MASK, _ST_SPAN, _ST_UMAX, _ST_LO)
    tf = np.empty((2, N_MOTORS), dtype=np.uint8)
    for r in range(2):
        for c in range(N_MOTORS):
            tf[r, c] = buf[_K_ST_TF[r, c]]
    imu = np.empty(_K_IMU.shape[0])
    for k in range(_K_IMU.shape[0]):
        off = _K_IMU[k] * 2
        v = np.int64(buf[off]) | (np.int64(buf[off + 1]) << 8)
        if v >= 32768:
            v -= 65536
        imu[k] = np.float64(v) * _IMU_LSB[k]
    return x, tf, imu


@njit(_K_F8_2(_K_BYTES), cache=True, nogil=True)
def _k_command_values(buf):  # type: ignore[no-untyped-def]
    return _k_motor_values(buf, _K_CMD_WORD, _CMD_SHIFT, _CMD_MASK, _CMD_SPAN, _CMD_UMAX, _CMD_LO)


@njit(types.boolean(_K_F8_2, types.uint8[::1]), cache=True, nogil=True)
def _k_pack_command(x, out):  # type: ignore[no-untyped-def]
    """The 12 MOTOR_CMD data words of x (5, 12) (:func:`_pack_linear`, shifted, OR-ed), stored
    big-endian into records 1..12 of ``out``; False (nothing stored) if a value is not finite."""
    rows, cols = x.shape
    for r in range(rows):
        for c in range(cols):
            if not np.isfinite(x[r, c]):
                return False
    for c in range(cols):
        w = _K_U64(0)
        for r in range(rows):
            lo, hi = _CMD_LO[r, c], _CMD_HI[r, c]
            v = x[r, c]
            v = v if v > lo else lo
            v = v if v < hi else hi
            w |= _K_U64(np.rint((v - lo) * _CMD_UMAX[r, c] / _CMD_SPAN[r, c])) << _CMD_SHIFT[r, c]
        off = (1 + c) * RECORD_SIZE + 8
        for b in range(8):
            out[off + 7 - b] = np.uint8(w & _K_U64(0xFF))
            w >>= _K_U64(8)
    return True


@njit(types.boolean(_K_F8_2, types.Array(types.int64, 1, "A"), types.float64[::1], types.uint8[::1]),
      cache=True, nogil=True)
def _k_pack_state(x, flags, imu, out):  # type: ignore[no-untyped-def]
    """encode_state's records 1..16 of x (4, 12) (q, dq, tau, temperature), flags (12,) and the
    IMU/foot values (14,) into ``out`` (:func:`_pack_linear` and the i16 clamp, value for value);
    False (nothing stored) if a value is not finite or a flag has a reserved bit."""
    rows, cols = x.shape
    for r in range(rows):
        for c in range(cols):
            if not np.isfinite(x[r, c]):
                return False
    for k in range(imu.shape[0]):
        if not np.isfinite(imu[k]):
            return False
    for c in range(cols):
        if flags[c] < 0 or flags[c] & ~FLAGS_MASK:
            return False
    for c in range(cols):
        w = _K_U64(0)
        for r in range(rows):
            lo, hi = _ST_ENC_LO[r, c], _ST_ENC_HI[r, c]
            v = x[r, c]
            v = v if v > lo else lo
            v = v if v < hi else hi
            w |= _K_U64(np.rint((v - lo) * _ST_ENC_UMAX[r, c] / _ST_ENC_SPAN[r, c])) << _ST_ENC_SHIFT[r, c]
        w = w | _ST_INDEX_WORD[c] | _K_U64(flags[c])
        off = (1 + c) * RECORD_SIZE + 8
        for b in range(8):
            out[off + 7 - b] = np.uint8(w & _K_U64(0xFF))
            w >>= _K_U64(8)
    k = 0
    for r, n in enumerate((4, 3, 3, 4)):
        for c in range(n):
            v = np.rint(imu[k] / _IMU_LSB[k])
            v = v if v > _IMU_RAW_MIN[k] else _IMU_RAW_MIN[k]
            v = v if v < _IMU_RAW_MAX[k] else _IMU_RAW_MAX[k]
            u = np.int64(v) & 0xFFFF
            off = (13 + r) * RECORD_SIZE + 8 + 2 * c
            out[off] = np.uint8(u & 0xFF)
            out[off + 1] = np.uint8(u >> 8)
            k += 1
    return True


#: Header, 12 MOTOR_STATE and 4 IMU/foot records of a state with zero seq, tick and data.
_ST_BODY_TEMPLATE = np.frombuffer(
    _REC_U32X2.pack(STATE_HEADER_ID, DLC, 0, 0, 0, 0, 0)
    + _ST_MOTOR_RECORDS.tobytes()
    + _IMU_TAIL.pack(
        IMU_QUAT_ID, DLC, 0, 0, 0, 0, 0, 0, 0, IMU_GYRO_ID, DLC, 0, 0, 0, 0, 0, 0, 0,
        IMU_ACC_ID, DLC, 0, 0, 0, 0, 0, 0, 0, FOOT_FORCE_ID, DLC, 0, 0, 0, 0, 0, 0, 0,
    ),
    dtype=np.uint8,
).copy()
#: Header and 12 MOTOR_CMD records of a command with zero seq, ack and data (encode_command fills them).
_CMD_BODY_TEMPLATE = np.frombuffer(
    _REC_U32X2.pack(CMD_HEADER_ID, DLC, 0, 0, 0, 0, 0) + _CMD_MOTOR_RECORDS.tobytes(), dtype=np.uint8
).copy()
_SEQ_ACK = struct.Struct("<II")


# --- Encoder ----------------------------------------------------------------------------
def _u32(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise WireError(f"{name}: {value!r} is not an integer; allowed 0..{U32_MAX}")
    v = int(value)
    if not 0 <= v <= U32_MAX:
        raise WireError(f"{name}: {v} is out of range; allowed 0..{U32_MAX}")
    return v


def _stack(names: tuple[str, ...], arrays: tuple[object, ...], size: int) -> np.ndarray:
    """Stack float arrays of shape (size,) into (len(names), size); refuse shape and NaN/inf."""
    try:
        x = np.array(arrays, dtype=np.float64)
    except (ValueError, TypeError):
        x = None
    if x is None or x.shape != (len(names), size):
        for name, a in zip(names, arrays, strict=True):
            try:
                shape = np.shape(np.asarray(a, dtype=np.float64))
            except (ValueError, TypeError):
                raise WireError(f"{name}: {a!r} is not numeric; allowed a float array ({size},)") from None
            if shape != (size,):
                raise WireError(f"{name}: shape {shape} is not allowed; allowed ({size},)")
        raise WireError(f"{', '.join(names)}: cannot stack; allowed float arrays ({size},)")
    finite = np.isfinite(x)
    if not finite.all():
        row, col = (int(k[0]) for k in np.nonzero(~finite))
        raise WireError(f"{names[row]}[{col}]: {x[row, col]} is not finite; allowed a finite float")
    return x


def _stack_named(
    names: tuple[str, ...], components: tuple[int, ...], arrays: tuple[object, ...]
) -> np.ndarray:
    """Concatenate small float arrays (IMU, foot force) into one (14,) vector; refuse bad input."""
    sizes = {"quat": 4, "gyro": 3, "acc": 3, "foot_force": 4}
    parts = []
    for name, a in zip(("quat", "gyro", "acc", "foot_force"), arrays, strict=True):
        try:
            v = np.asarray(a, dtype=np.float64)
        except (ValueError, TypeError):
            raise WireError(f"{name}: {a!r} is not numeric; allowed a float array ({sizes[name]},)") from None
        if v.shape != (sizes[name],):
            raise WireError(f"{name}: shape {v.shape} is not allowed; allowed ({sizes[name]},)")
        parts.append(v)
    x = np.concatenate(parts)
    finite = np.isfinite(x)
    if not finite.all():
        k = int(np.nonzero(~finite)[0][0])
        raise WireError(f"{names[k]}[{components[k]}]: {x[k]} is not finite; allowed a finite float")
    return x


def _pack_linear(x: np.ndarray, lo: np.ndarray, hi: np.ndarray, span: np.ndarray, umax: np.ndarray):
    """u = round((clamp(x, lo, hi) - lo) * (2^b - 1) / (hi - lo)), as uint64; x finite.

    The clamp is ``minimum(maximum(x, lo), hi)``, which is ``np.clip`` without its dispatch
    overhead (the two can differ only in the sign of a zero, which the cast to uint64 erases).
    """
    return np.rint((np.minimum(np.maximum(x, lo), hi) - lo) * umax / span).astype(np.uint64)


def encode_command(cmd: Command) -> bytes:
    """Command → concatenated 16-byte records: CMD_HEADER, MOTOR_CMD 0..11, CRC (224 bytes).

    Values outside a field's range are clamped to it; NaN/inf or a wrong shape raise WireError.
    One compiled call packs the motor records (:func:`_k_pack_command`); a
    command it refuses goes through :func:`_encode_command_numpy`, which names the bad field.
    """
    seq = _u32("seq", cmd.seq)
    ack = _u32("ack", cmd.ack)
    try:
        x = np.array((cmd.p_des, cmd.v_des, cmd.kp, cmd.kd, cmd.t_ff), dtype=np.float64)
    except (ValueError, TypeError):
        x = None
    if x is not None and x.shape == (len(_CMD_FIELDS), N_MOTORS):
        out = _CMD_BODY_TEMPLATE.copy()
        if _k_pack_command(x, out):
            _SEQ_ACK.pack_into(out, 8, seq, ack)
            body = out.tobytes()
            return body + _REC_U32X2.pack(CRC_ID, DLC, 0, 0, 0, zlib.crc32(body), _N_CMD - 1)
    return _encode_command_numpy(cmd)


def _encode_command_numpy(cmd: Command) -> bytes:
    """:func:`encode_command` in numpy (the reference of the compiled path; it names a bad field)."""
    seq = _u32("seq", cmd.seq)
    ack = _u32("ack", cmd.ack)
    x = _stack(_CMD_FIELDS, (cmd.p_des, cmd.v_des, cmd.kp, cmd.kd, cmd.t_ff), N_MOTORS)
    u = _pack_linear(x, _CMD_LO, _CMD_HI, _CMD_SPAN, _CMD_UMAX)
    rec = _CMD_MOTOR_RECORDS.copy()
    rec["data"] = np.bitwise_or.reduce(u << _CMD_SHIFT, axis=0)
    body = _REC_U32X2.pack(CMD_HEADER_ID, DLC, 0, 0, 0, seq, ack) + rec.tobytes()
    return body + _REC_U32X2.pack(CRC_ID, DLC, 0, 0, 0, zlib.crc32(body), _N_CMD - 1)


def encode_state(st: State) -> bytes:
    """State → records: STATE_HEADER, MOTOR_STATE 0..11, IMU_QUAT, IMU_GYRO, IMU_ACC, FOOT_FORCE,
    CRC (288 bytes).

    Linear and i16 fields are clamped to their ranges; temperature is rounded and clamped to
    0..255 °C; flags must be integers using only bits 0..2. NaN/inf, a wrong shape or bad flags
    raise WireError.
    """
    seq = _u32("seq", st.seq)
    tick = _u32("tick", st.tick)
    try:
        x = np.array((st.q, st.dq, st.tau, st.temperature), dtype=np.float64)
        imu = np.concatenate((st.quat, st.gyro, st.acc, st.foot_force), dtype=np.float64)
        flags = np.asarray(st.flags)
    except (ValueError, TypeError):
        x = None
    if (
        x is not None
        and x.shape == (len(_ST_FLOAT_FIELDS), N_MOTORS)
        and imu.shape == (len(_IMU_LSB),)
        and flags.shape == (N_MOTORS,)
        and (np.issubdtype(flags.dtype, np.integer) or flags.dtype == bool)
        and np.shape(st.quat) == (4,)
        and np.shape(st.gyro) == (3,)
        and np.shape(st.acc) == (3,)
    ):
        out = _ST_BODY_TEMPLATE.copy()
        if _k_pack_state(x, flags.astype(np.int64), imu, out):  # compiled; refused: the numpy path names why
            _SEQ_ACK.pack_into(out, 8, seq, tick)
            body = out.tobytes()
            return body + _REC_U32X2.pack(CRC_ID, DLC, 0, 0, 0, zlib.crc32(body), _N_STATE - 1)
    return _encode_state_numpy(st)


def _encode_state_numpy(st: State) -> bytes:
    """:func:`encode_state` in numpy (the reference of the compiled path; it names a bad field)."""
    seq = _u32("seq", st.seq)
    tick = _u32("tick", st.tick)
    x = _stack(_ST_FLOAT_FIELDS, (st.q, st.dq, st.tau, st.temperature), N_MOTORS)
    flags = np.asarray(st.flags)
    if flags.shape != (N_MOTORS,) or not (np.issubdtype(flags.dtype, np.integer) or flags.dtype == bool):
        raise WireError(
            f"flags: shape {flags.shape} dtype {flags.dtype} is not allowed; allowed integer ({N_MOTORS},)"
        )
    flags_u = flags.astype(np.uint64)  # negative values wrap to huge ones, caught below
    bad = flags_u & ~np.uint64(FLAGS_MASK)
    if bad.any():
        k = int(np.nonzero(bad)[0][0])
        raise WireError(f"flags[{k}]: {int(flags[k])} is not allowed; allowed bits 0..2 (0..{FLAGS_MASK})")
    imu = _stack_named(_IMU_FIELDS, _IMU_COMPONENT, (st.quat, st.gyro, st.acc, st.foot_force))

    u = _pack_linear(x, _ST_ENC_LO, _ST_ENC_HI, _ST_ENC_SPAN, _ST_ENC_UMAX)
    words = np.bitwise_or.reduce(u << _ST_ENC_SHIFT, axis=0) | _ST_INDEX_WORD | flags_u
    rec = _ST_MOTOR_RECORDS.copy()
    rec["data"] = words
    # i16 fields: clamp(round(x / LSB), I16_MIN, I16_MAX), the clamp as in _pack_linear.
    raw = np.minimum(np.maximum(np.rint(imu / _IMU_LSB), _IMU_RAW_MIN), _IMU_RAW_MAX).astype(np.int64).tolist()
    tail = _IMU_TAIL.pack(
        IMU_QUAT_ID, DLC, 0, 0, 0, *raw[0:4],
        IMU_GYRO_ID, DLC, 0, 0, 0, *raw[4:7], 0,
        IMU_ACC_ID, DLC, 0, 0, 0, *raw[7:10], 0,
        FOOT_FORCE_ID, DLC, 0, 0, 0, *raw[10:14],
    )  # fmt: skip
    body = _REC_U32X2.pack(STATE_HEADER_ID, DLC, 0, 0, 0, seq, tick) + rec.tobytes() + tail
    return body + _REC_U32X2.pack(CRC_ID, DLC, 0, 0, 0, zlib.crc32(body), _N_STATE - 1)


# --- Decoder ----------------------------------------------------------------------------
_ALL_IDS = frozenset(
    [CMD_HEADER_ID, STATE_HEADER_ID, IMU_QUAT_ID, IMU_GYRO_ID, IMU_ACC_ID, FOOT_FORCE_ID, CRC_ID]
    + [MOTOR_CMD_BASE + i for i in range(N_MOTORS)]
    + [MOTOR_STATE_BASE + i for i in range(N_MOTORS)]
)


def _records(payload: bytes) -> np.ndarray:
    n = len(payload)
    if n == 0 or n % RECORD_SIZE:
        raise DecodeError("malformed", f"payload length {n} is not a positive multiple of {RECORD_SIZE}")
    first = int.from_bytes(payload[:4], "little")
    if first not in _ALL_IDS:
        raise DecodeError("malformed", f"first record can_id 0x{first:X} is no frame of WIRE.md (not a CAN message)")
    return np.frombuffer(payload, dtype=_REC)


def _check_structure(payload: bytes, expected_ids: tuple[int, ...], header_id: int) -> np.ndarray:
    """Slow path: name what is wrong, or return the permutation into canonical (sorted) order."""
    f = np.frombuffer(payload, dtype=_REC_FIELDS)
    bad_len = (f["len"] != DLC) | (f["dlc"] != 0)
    if bad_len.any():
        k = int(np.nonzero(bad_len)[0][0])
        raise DecodeError(
            "bad_dlc", f"record {k} len {int(f['len'][k])} len8_dlc {int(f['dlc'][k])}; allowed 8 and 0"
        )
    ids = f["id"]
    known = np.isin(ids, expected_ids)
    if not known.all():
        k = int(np.nonzero(~known)[0][0])
        raise DecodeError("unknown_id", f"record {k} can_id 0x{int(ids[k]):X} is not a frame of this message")
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise DecodeError("repeated_frame", f"can_id 0x{int(uniq[counts > 1][0]):X} appears more than once")
    if len(uniq) != len(expected_ids):
        missing = sorted(set(expected_ids) - {int(i) for i in uniq})
        raise DecodeError("missing_frame", f"can_id {', '.join(f'0x{i:X}' for i in missing)} missing")
    if int(ids[0]) != header_id or int(ids[-1]) != CRC_ID:
        raise DecodeError(
            "malformed",
            f"first/last can_id 0x{int(ids[0]):X}/0x{int(ids[-1]):X}; allowed header first, CRC last",
        )
    return np.argsort(ids, kind="stable")


def _check_crc(payload: bytes, n_records: int) -> None:
    crc, count = _DATA_U32X2.unpack_from(payload, (n_records - 1) * RECORD_SIZE + 8)
    body = memoryview(payload)[: (n_records - 1) * RECORD_SIZE]
    actual = zlib.crc32(body)
    if crc != actual or count != n_records - 1:
        raise DecodeError(
            "crc", f"CRC 0x{crc:08X} count {count}; computed 0x{actual:08X} over {n_records - 1} frames"
        )


def _check_reserved(rec: np.ndarray) -> None:
    """Heads that differ from the canonical ones only in pad/res0 bytes: reject them."""
    pad = (rec["head"] >> np.uint64(40)) & np.uint64(0xFFFF)
    if pad.any():
        k = int(np.nonzero(pad)[0][0])
        raise DecodeError("malformed", f"record {k} pad/res0 0x{int(pad[k]):04X}; allowed 0")


def _canonical(
    payload: bytes, heads: struct.Struct, expected: tuple[int, ...], ids: tuple[int, ...], header_id: int
) -> bytes:
    """The payload's records in canonical order (validated up to the CRC), or raise DecodeError.

    Fast path: a message already in canonical order with every head as expected (one struct
    unpack and a tuple compare) needs only its CRC checked. Anything else goes through the
    detailed checks, which name the first failure, and comes back reordered.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise DecodeError("malformed", f"payload of type {type(payload).__name__}; allowed bytes")
    payload = bytes(payload)
    if len(payload) == heads.size and heads.unpack(payload) == expected:
        _check_crc(payload, len(expected))
        return payload
    rec = _records(payload)
    perm = _check_structure(payload, ids, header_id)
    _check_crc(payload, len(rec))
    _check_reserved(rec)
    return rec[perm].tobytes()


def _motor_values(
    payload: bytes,
    index: np.ndarray,
    shift: np.ndarray,
    mask: np.ndarray,
    span: np.ndarray,
    umax: np.ndarray,
    lo: np.ndarray,
) -> np.ndarray:
    """Linear motor fields of a canonical payload, a row per field: x = u * (hi - lo) / (2^b - 1) + lo.

    All arguments but the payload are (fields, 12) constants; ``index`` picks each motor's data
    word from the payload read as big-endian u64.
    """
    # Each row: the 12 motor words, converted to native byte order (bit operations on it are
    # cheaper than on the big-endian view).
    words = np.frombuffer(payload, dtype=">u8").take(index).astype(np.uint64)
    return ((words >> shift) & mask).astype(np.float64) * span / umax + lo


def _decode_state_values(p: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The numpy reference of :func:`_k_state_values` (tests compare the two)."""
    x = _motor_values(p, _ST_WORD_INDEX, _ST_SHIFT, _ST_MASK, _ST_SPAN, _ST_UMAX, _ST_LO)
    temp_flags = np.frombuffer(p, dtype=np.uint8).take(_ST_TEMP_FLAGS_INDEX)
    imu = np.frombuffer(p, dtype="<i2").take(_IMU_I16_INDEX) * _IMU_LSB
    return x, temp_flags, imu


def decode_command(payload: bytes) -> Command:
    """Records → Command (values quantised as on the wire). Raises DecodeError."""
    p = _canonical(payload, _CMD_HEADS_STRUCT, _CMD_HEADS_TUPLE, _CMD_IDS, CMD_HEADER_ID)
    seq, ack = _HDR_DATA.unpack_from(p)
    x = _k_command_values(np.frombuffer(p, dtype=np.uint8))  # compiled _motor_values
    return Command(seq=seq, ack=ack, p_des=x[0], v_des=x[1], kp=x[2], kd=x[3], t_ff=x[4])


def decode_state(payload: bytes) -> State:
    """Records → State (values quantised as on the wire). Raises DecodeError.

    Each check after the CRC is one bulk test on the canonical payload (a bytes compare, a
    max, integer arithmetic); only a failing one looks for the frame to name.
    """
    p = _canonical(payload, _STATE_HEADS_STRUCT, _STATE_HEADS_TUPLE, _STATE_IDS, STATE_HEADER_ID)
    seq, tick, qw, qx, qy, qz, gyro_reserved, acc_reserved = _ST_SCALARS.unpack_from(p)
    index = p[_MOTOR_B0]
    if index != _MOTOR_INDEX_BYTES:
        k = next(i for i, b in enumerate(index) if b != i)
        raise DecodeError("malformed", f"MOTOR_STATE_{k} B0 motor index {index[k]}; allowed {k}")
    flags = p[_MOTOR_B7]
    if max(flags) > FLAGS_MASK:  # FLAGS_MASK is bits 0..2: a byte above it has a reserved bit
        k = next(i for i, b in enumerate(flags) if b & ~FLAGS_MASK)
        raise DecodeError("malformed", f"MOTOR_STATE_{k} flags 0x{flags[k]:02X}; allowed bits 0..2")
    if gyro_reserved or acc_reserved:
        raise DecodeError(
            "malformed", f"IMU_GYRO/IMU_ACC reserved bytes {gyro_reserved}/{acc_reserved}; allowed 0"
        )
    norm = (qw * qw + qx * qx + qy * qy + qz * qz) ** 0.5 * QUAT_LSB
    if norm < QUAT_NORM_MIN:
        raise DecodeError(
            "nan", f"quaternion norm {norm:.4f} cannot be normalised; allowed >= {QUAT_NORM_MIN}"
        )
    if norm > QUAT_NORM_MAX:
        raise DecodeError("malformed", f"quaternion norm {norm:.4f}; allowed <= {QUAT_NORM_MAX}")
    # One compiled call (_k_state_values) reads what _decode_state_values reads with numpy.
    x, temp_flags, imu = _k_state_values(np.frombuffer(p, dtype=np.uint8))
    return State(
        seq=seq,
        tick=tick,
        q=x[0],
        dq=x[1],
        tau=x[2],
        temperature=temp_flags[0],
        flags=temp_flags[1],
        quat=imu[0:4],
        gyro=imu[4:7],
        acc=imu[7:10],
        foot_force=imu[10:14],
    )


def quantise_command(cmd: Command) -> Command:
    """The Command the receiver decodes from ``encode_command(cmd)`` (clamped and quantised)."""
    return decode_command(encode_command(cmd))


def quantise_state(st: State) -> State:
    """The State the receiver decodes from ``encode_state(st)`` (may raise DecodeError, e.g. zero quat)."""
    return decode_state(encode_state(st))


# --- Records <-> frames -----------------------------------------------------------------
def split_records(payload: bytes) -> list[tuple[int, bytes]]:
    """Records → [(can_id, 8 data bytes)] in payload order. Raises DecodeError("bad_dlc", ...)
    for a length not a multiple of 16 or a record whose len is not 8 or len8_dlc not 0."""
    payload = bytes(payload)
    n = len(payload)
    if n % RECORD_SIZE:
        raise DecodeError("bad_dlc", f"payload length {n} is not a multiple of {RECORD_SIZE}")
    out = []
    for off in range(0, n, RECORD_SIZE):
        can_id, length, _pad, _res0, len8 = _HEAD.unpack_from(payload, off)
        if length != DLC or len8 != 0:
            raise DecodeError(
                "bad_dlc", f"record {off // RECORD_SIZE} len {length} len8_dlc {len8}; allowed 8 and 0"
            )
        out.append((can_id, payload[off + 8 : off + RECORD_SIZE]))
    return out


def join_records(frames: Iterable[tuple[int, bytes]]) -> bytes:
    """[(can_id, data)] → concatenated records.

    data of 0..8 bytes is written with len = len(data), zero padded to 8, so a frame with a
    short DLC reaches the decoder (which drops it as ``bad_dlc``) instead of failing here.
    can_id outside 0..2^32-1 or data longer than 8 bytes raise WireError.
    """
    parts = []
    for k, (can_id, data) in enumerate(frames):
        data = bytes(data)
        if len(data) > DLC:
            raise WireError(f"frames[{k}].data: {len(data)} bytes is not allowed; allowed 0..{DLC}")
        cid = _u32(f"frames[{k}].can_id", can_id)
        parts.append(_HEAD.pack(cid, len(data), 0, 0, 0) + data.ljust(DLC, b"\0"))
    return b"".join(parts)


# --- Receiver ---------------------------------------------------------------------------
class Receiver:
    """Stateful, never raises, never blocks: validates messages of one direction and counts drops by kind.

    counts: drops by kind (every DROP_KINDS key, from 0); accepted: messages returned;
    restarts: peer restarts seen; last_seq: seq of the last accepted message (None before).
    """

    def __init__(
        self,
        kind: Literal["command", "state"],
        takeover_quiet_s: float | None = None,
        max_forward_jump: int | None = None,
    ) -> None:
        if kind not in ("command", "state"):
            raise WireError(f"kind: {kind!r} is not allowed; allowed 'command', 'state'")
        if takeover_quiet_s is not None and not takeover_quiet_s >= 0:
            raise WireError(f"takeover_quiet_s: {takeover_quiet_s!r} is not allowed; allowed a number >= 0 [s]")
        if max_forward_jump is not None and (not isinstance(max_forward_jump, int) or max_forward_jump < 1):
            raise WireError(f"max_forward_jump: {max_forward_jump!r} is not allowed; allowed an integer >= 1")
        self.kind = kind
        self.takeover_quiet_s = takeover_quiet_s
        self.max_forward_jump = max_forward_jump
        self.restarts_refused = 0
        self.jumps_held = 0
        self._last_t: float | None = None  # now_s of the last accepted message
        self._held: int | None = None  # seq of a held forward jump
        self._decode = decode_command if kind == "command" else decode_state
        self.counts: dict[str, int] = {}
        self.accepted = 0
        self.restarts = 0
        self.last_seq: int | None = None
        self.last_error: str | None = None
        self.reset()

    def reset(self) -> None:
        """Zero the counters and forget the last seq."""
        self.counts = dict.fromkeys(DROP_KINDS, 0)
        self.accepted = 0
        self.restarts = 0
        self.restarts_refused = 0
        self.jumps_held = 0
        self.last_seq = None
        self.last_error = None
        self._last_t = None
        self._held = None

    def _drop(self, kind: str, message: str) -> None:
        self.counts[kind] += 1
        self.last_error = message

    def accept(self, payload: bytes, now_s: float = 0.0) -> Command | State | None:
        """The decoded message, or None (dropped and counted by kind). ``now_s`` [s]: the clock of
        the takeover rule (the simulator passes simulated time)."""
        try:
            msg = self._decode(payload)
        except DecodeError as e:
            self._drop(e.kind, str(e))
            return None
        seq = msg.seq
        last = self.last_seq
        if last is not None and seq <= last:
            if seq == 0 or last - seq > RESTART_JUMP:
                quiet = self.takeover_quiet_s
                if quiet is not None and self._last_t is not None and now_s - self._last_t < quiet - 1e-12:
                    self.restarts_refused += 1
                    self._drop(
                        "stale_seq",
                        f"stale_seq: restart to seq {seq} while seq {last} came {now_s - self._last_t:.4f} s ago; "
                        f"allowed after {quiet} s of quiet",
                    )
                    return None
                if seq < last:
                    self.restarts += 1
                self._held = None
            else:
                self._drop("stale_seq", f"stale_seq: seq {seq} after {last}; allowed > {last}")
                return None
        elif last is not None and self.max_forward_jump is not None and seq - last > self.max_forward_jump:
            held = self._held
            if held is None or not 0 < seq - held <= self.max_forward_jump:
                self._held = seq
                self.jumps_held += 1
                self._drop(
                    "stale_seq",
                    f"stale_seq: seq {seq} jumps {seq - last} ahead of {last}; held until the next message "
                    f"confirms it (allowed <= {self.max_forward_jump} ahead)",
                )
                return None
            self._held = None  # confirmed: the sender did jump
        self.last_seq = seq
        self._last_t = now_s
        self.accepted += 1
        return msg
