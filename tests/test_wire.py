"""The wire codec of shared/WIRE.md: layout, quantisation, clamping, drops, DBC agreement, golden bytes."""

from __future__ import annotations

import json
import struct
import zlib
from importlib import resources
from pathlib import Path

import cantools
import numpy as np
import pytest

from go2 import wire
from go2.wire import (
    CMD_HEADER_ID,
    CRC_ID,
    DROP_KINDS,
    FOOT_FORCE_ID,
    IMU_ACC_ID,
    IMU_GYRO_ID,
    IMU_QUAT_ID,
    MOTOR_CMD_BASE,
    MOTOR_STATE_BASE,
    RECORD_SIZE,
    STATE_HEADER_ID,
    Command,
    DecodeError,
    Receiver,
    State,
    WireError,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    join_records,
    quantise_command,
    split_records,
)

GOLDEN = Path(__file__).parent / "data" / "golden_frames.json"

CMD_SPEC = {  # field: (range, bits)
    "p_des": (wire.P_RANGE, 16),
    "v_des": (wire.V_RANGE, 12),
    "kp": (wire.KP_RANGE, 12),
    "kd": (wire.KD_RANGE, 12),
    "t_ff": (wire.T_RANGE, 12),
}
STATE_LIN_SPEC = {"q": (wire.Q_RANGE, 16), "dq": (wire.DQ_RANGE, 12), "tau": (wire.TAU_STATE_RANGE, 12)}
STATE_I16_SPEC = {  # field: (lsb, size)
    "quat": (wire.QUAT_LSB, 4),
    "gyro": (wire.GYRO_LSB, 3),
    "acc": (wire.ACC_LSB, 3),
    "foot_force": (wire.FOOT_FORCE_LSB, 4),
}


def lsb(rng: tuple[float, float], bits: int) -> float:
    return (rng[1] - rng[0]) / (2**bits - 1)


def random_command(rng: np.random.Generator, margin: float = 0.0, seq: int = 1) -> Command:
    """Uniform over each range widened by ``margin`` × span on both sides."""
    vals = {}
    for f, ((lo, hi), _) in CMD_SPEC.items():
        pad = margin * (hi - lo)
        vals[f] = rng.uniform(lo - pad, hi + pad, 12)
    return Command(seq=seq, ack=max(seq - 1, 0), **vals)


def random_state(rng: np.random.Generator, margin: float = 0.0, seq: int = 1) -> State:
    vals = {}
    for f, ((lo, hi), _) in STATE_LIN_SPEC.items():
        pad = margin * (hi - lo)
        vals[f] = rng.uniform(lo - pad, hi + pad, 12)
    q = rng.normal(size=4)
    vals["quat"] = q / np.linalg.norm(q)
    for f, (step, n) in STATE_I16_SPEC.items():
        if f != "quat":
            vals[f] = rng.uniform(-32768 * step * (1 + margin), 32767 * step * (1 + margin), n)
    return State(
        seq=seq,
        tick=(seq * 20) % 2**32,
        temperature=rng.integers(0, 256, 12).astype(np.uint8),
        flags=rng.integers(0, 8, 12).astype(np.uint8),
        **vals,
    )


def reseal(records: list[tuple[int, bytes]]) -> bytes:
    """Join frames (the last one is replaced by a fresh CRC over the others): a sender's bug, not noise."""
    body = join_records(records[:-1])
    return body + join_records([(CRC_ID, struct.pack("<II", zlib.crc32(body), len(records) - 1))])


def reseal_raw(body: bytes) -> bytes:
    """Append a correct CRC record to arbitrary preceding records."""
    n = len(body) // RECORD_SIZE
    return body + join_records([(CRC_ID, struct.pack("<II", zlib.crc32(body), n))])


# --- Layout -------------------------------------------------------------------------------


def test_message_layout() -> None:
    cmd = encode_command(random_command(np.random.default_rng(1)))
    st = encode_state(random_state(np.random.default_rng(1)))
    assert len(cmd) == 14 * RECORD_SIZE
    assert len(st) == 18 * RECORD_SIZE
    assert [i for i, _ in split_records(cmd)] == [CMD_HEADER_ID, *range(0x100, 0x10C), CRC_ID]
    assert [i for i, _ in split_records(st)] == [
        STATE_HEADER_ID,
        *range(0x200, 0x20C),
        IMU_QUAT_ID,
        IMU_GYRO_ID,
        IMU_ACC_ID,
        FOOT_FORCE_ID,
        CRC_ID,
    ]
    for payload in (cmd, st):
        for k in range(0, len(payload), RECORD_SIZE):
            can_id, length, pad, res0, len8 = struct.unpack_from("<IBBBB", payload, k)
            assert (length, pad, res0, len8) == (8, 0, 0, 0)
        crc, count = struct.unpack_from("<II", payload, len(payload) - 8)
        assert crc == zlib.crc32(payload[:-RECORD_SIZE])
        assert count == len(payload) // RECORD_SIZE - 1


def test_zero_command_bytes_by_hand() -> None:
    """p = 0 → 32768 = 0x8000, v = 0 → 2048, kp = kd = 0, t = 0 → 2048: B0..B7 = 80 00 80 00 00 00 08 00."""
    z = np.zeros(12)
    payload = encode_command(Command(seq=7, ack=6, p_des=z, v_des=z, kp=z, kd=z, t_ff=z))
    frames = split_records(payload)
    assert frames[0] == (CMD_HEADER_ID, bytes.fromhex("0700000006000000"))
    for i in range(12):
        assert frames[1 + i] == (MOTOR_CMD_BASE + i, bytes.fromhex("8000800000000800"))


def test_command_bit_layout_by_hand() -> None:
    """Each field at its range end lights exactly its bits of the MIT layout."""
    lo = {f: np.full(12, r[0]) for f, (r, _) in CMD_SPEC.items()}
    cases = {  # field at its maximum, others at minimum → expected data bytes
        "p_des": "ffff000000000000",
        "v_des": "0000fff000000000",
        "kp": "0000000fff000000",
        "kd": "0000000000fff000",
        "t_ff": "0000000000000fff",
    }
    for f, hexdata in cases.items():
        vals = dict(lo)
        vals[f] = np.full(12, CMD_SPEC[f][0][1])
        frames = split_records(encode_command(Command(seq=1, ack=0, **vals)))
        assert frames[5][1].hex() == hexdata, f


def test_state_bit_layout_by_hand() -> None:
    st = random_state(np.random.default_rng(2))
    st.q[3], st.dq[3], st.tau[3] = -12.5, 45.0, -50.0  # u = 0, 0xFFF, 0
    st.temperature[3], st.flags[3] = 0x2A, 5
    st.quat = np.array([1.0, 0.0, -1.0, 0.5])  # norm 1.5: encodes (decoder bound is tested elsewhere)
    st.gyro = np.array([0.001, -0.002, 0.0])
    st.acc = np.array([0.002, 0.0, -0.004])
    st.foot_force = np.array([0.1, -0.1, 3276.7, -3276.8])
    frames = dict(split_records(encode_state(st)))
    assert frames[MOTOR_STATE_BASE + 3].hex() == "030000fff0002a05"
    assert frames[IMU_QUAT_ID] == struct.pack("<4h", 32767, 0, -32767, 16384)
    assert frames[IMU_GYRO_ID] == struct.pack("<4h", 1, -2, 0, 0)
    assert frames[IMU_ACC_ID] == struct.pack("<4h", 1, 0, -2, 0)
    assert frames[FOOT_FORCE_ID] == struct.pack("<4h", 1, -1, 32767, -32768)


# --- Round trip, quantisation, clamping ------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_command_round_trip_half_lsb(seed: int) -> None:
    cmd = random_command(np.random.default_rng(seed), seq=seed + 3)
    dec = decode_command(encode_command(cmd))
    assert (dec.seq, dec.ack) == (cmd.seq, cmd.ack)
    for f, (r, bits) in CMD_SPEC.items():
        err = np.abs(getattr(dec, f) - getattr(cmd, f))
        assert err.max() <= 0.5 * lsb(r, bits) * (1 + 1e-9), f
        assert getattr(dec, f).dtype == np.float64 and getattr(dec, f).shape == (12,)


@pytest.mark.parametrize("seed", range(5))
def test_state_round_trip_half_lsb(seed: int) -> None:
    st = random_state(np.random.default_rng(seed), seq=seed + 3)
    dec = decode_state(encode_state(st))
    assert (dec.seq, dec.tick) == (st.seq, st.tick)
    for f, (r, bits) in STATE_LIN_SPEC.items():
        assert np.abs(getattr(dec, f) - getattr(st, f)).max() <= 0.5 * lsb(r, bits) * (1 + 1e-9), f
    for f, (step, _) in STATE_I16_SPEC.items():
        assert np.abs(getattr(dec, f) - getattr(st, f)).max() <= 0.5 * step * (1 + 1e-9), f
    np.testing.assert_array_equal(dec.temperature, st.temperature)
    np.testing.assert_array_equal(dec.flags, st.flags)
    assert dec.temperature.dtype == np.uint8 and dec.flags.dtype == np.uint8


def test_command_clamps_to_range_ends() -> None:
    big = {f: np.full(12, r[1] + 10 * (r[1] - r[0])) for f, (r, _) in CMD_SPEC.items()}
    small = {f: np.full(12, r[0] - 10 * (r[1] - r[0])) for f, (r, _) in CMD_SPEC.items()}
    at_hi = decode_command(encode_command(Command(seq=1, ack=0, **big)))
    at_lo = decode_command(encode_command(Command(seq=1, ack=0, **small)))
    for f, (r, _) in CMD_SPEC.items():
        np.testing.assert_allclose(getattr(at_hi, f), r[1], rtol=0, atol=1e-12)
        np.testing.assert_allclose(getattr(at_lo, f), r[0], rtol=0, atol=1e-12)
        exact = {k: np.full(12, rr[1]) for k, (rr, _) in CMD_SPEC.items()}
        assert encode_command(Command(seq=1, ack=0, **big)) == encode_command(Command(seq=1, ack=0, **exact))


def test_state_clamps_to_range_ends() -> None:
    st = random_state(np.random.default_rng(3))
    for f, (r, _) in STATE_LIN_SPEC.items():
        setattr(st, f, np.array([r[1] + 1.0] * 6 + [r[0] - 1e6] * 6))
    st.temperature = np.array([-5.0, 300.0, 29.6] * 4)
    st.gyro = np.array([1e3, -1e3, 0.0])
    st.acc = np.array([100.0, -100.0, 9.81])
    st.foot_force = np.array([1e4, -1e4, 0.0, 1.0])
    dec = decode_state(encode_state(st))
    for f, (r, _) in STATE_LIN_SPEC.items():
        np.testing.assert_allclose(getattr(dec, f), [r[1]] * 6 + [r[0]] * 6, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(dec.temperature, [0, 255, 30] * 4)
    np.testing.assert_allclose(dec.gyro[:2], [wire.GYRO_RANGE[1], wire.GYRO_RANGE[0]])
    np.testing.assert_allclose(dec.acc[:2], [wire.ACC_RANGE[1], wire.ACC_RANGE[0]])
    np.testing.assert_allclose(dec.foot_force[:2], [wire.FOOT_FORCE_RANGE[1], wire.FOOT_FORCE_RANGE[0]])


def test_quantise_command_is_idempotent_and_what_receiver_gets() -> None:
    cmd = random_command(np.random.default_rng(4), margin=0.2)
    q1 = quantise_command(cmd)
    q2 = quantise_command(q1)
    for f in CMD_SPEC:
        np.testing.assert_array_equal(getattr(q1, f), getattr(q2, f))
    assert encode_command(q1) == encode_command(cmd)


# --- Encoder refusals -------------------------------------------------------------------------


@pytest.mark.parametrize("field", list(CMD_SPEC))
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_command_refuses_non_finite(field: str, bad: float) -> None:
    cmd = random_command(np.random.default_rng(5))
    getattr(cmd, field)[7] = bad
    with pytest.raises(WireError, match=rf"^{field}\[7\]: .*not finite"):
        encode_command(cmd)


@pytest.mark.parametrize("field", ["q", "dq", "tau", "temperature", "quat", "gyro", "acc", "foot_force"])
def test_state_refuses_non_finite(field: str) -> None:
    st = random_state(np.random.default_rng(6))
    arr = np.asarray(getattr(st, field), dtype=np.float64).copy()
    arr[2] = np.nan
    setattr(st, field, arr)
    with pytest.raises(WireError, match=rf"^{field}\[2\]: nan is not finite"):
        encode_state(st)


def test_encoder_refuses_shape_ints_and_flags() -> None:
    cmd = random_command(np.random.default_rng(7))
    cmd.kd = np.zeros(11)
    with pytest.raises(WireError, match=r"^kd: shape \(11,\)"):
        encode_command(cmd)
    for seq in (-1, 2**32, 1.5, True):
        with pytest.raises(WireError, match=r"^seq: "):
            encode_command(Command(seq=seq, ack=0, **{f: np.zeros(12) for f in CMD_SPEC}))
    st = random_state(np.random.default_rng(7))
    st.gyro = np.zeros(4)
    with pytest.raises(WireError, match=r"^gyro: shape \(4,\)"):
        encode_state(st)
    st = random_state(np.random.default_rng(7))
    st.flags = np.array([0] * 11 + [8])
    with pytest.raises(WireError, match=r"^flags\[11\]: 8"):
        encode_state(st)
    st.flags = np.array([0] * 11 + [-1])
    with pytest.raises(WireError, match=r"^flags\[11\]"):
        encode_state(st)


# --- Drops --------------------------------------------------------------------------------------


def _cmd_payload(seq: int = 10) -> bytes:
    return encode_command(random_command(np.random.default_rng(seq), seq=seq))


def _state_payload(seq: int = 10) -> bytes:
    return encode_state(random_state(np.random.default_rng(seq), seq=seq))


def _with_head(payload: bytes, record: int, **fields: int) -> bytes:
    """Rewrite fields of one record's head (can_id, len, pad, res0, len8) and reseal the CRC."""
    b = bytearray(payload)
    head = list(struct.unpack_from("<IBBBB", b, record * RECORD_SIZE))
    for k, v in fields.items():
        head[["can_id", "len", "pad", "res0", "len8"].index(k)] = v
    struct.pack_into("<IBBBB", b, record * RECORD_SIZE, *head)
    return reseal_raw(bytes(b[:-RECORD_SIZE]))


def _drop_cases() -> list[tuple[str, str, bytes]]:
    """(receiver kind, expected drop kind, payload): every drop kind on purpose, both directions."""
    cmd, st = _cmd_payload(), _state_payload()
    cmd_frames, st_frames = split_records(cmd), split_records(st)
    flipped = bytearray(cmd)
    flipped[3 * RECORD_SIZE + 9] ^= 0x10
    st_flipped = bytearray(st)
    st_flipped[15 * RECORD_SIZE + 8] ^= 0x01
    bad_index = [*st_frames]
    bad_index[4] = (bad_index[4][0], bytes([9]) + bad_index[4][1][1:])
    reserved_flags = [*st_frames]
    reserved_flags[2] = (reserved_flags[2][0], reserved_flags[2][1][:7] + b"\x08")
    zero_quat = random_state(np.random.default_rng(11), seq=11)
    zero_quat.quat = np.zeros(4)
    big_quat = random_state(np.random.default_rng(11), seq=11)
    big_quat.quat = np.array([1.0, 1.0, 0.5, 0.0])
    gyro_reserved = [*st_frames]
    gyro_reserved[14] = (IMU_GYRO_ID, gyro_reserved[14][1][:6] + b"\x01\x00")
    bad_count = cmd[:-8] + struct.pack("<II", zlib.crc32(cmd[:-RECORD_SIZE]), 12)
    return [
        ("command", "crc", bytes(flipped)),
        ("command", "crc", bad_count),
        ("state", "crc", bytes(st_flipped)),
        ("command", "missing_frame", reseal(cmd_frames[:5] + cmd_frames[6:])),
        ("command", "missing_frame", reseal_raw(cmd[:-RECORD_SIZE])[RECORD_SIZE:]),
        ("state", "missing_frame", reseal(st_frames[:14] + st_frames[15:])),
        ("command", "repeated_frame", reseal(cmd_frames[:5] + cmd_frames[4:])),
        ("state", "repeated_frame", reseal(st_frames[:1] + st_frames[:])),
        ("command", "unknown_id", _with_head(cmd, 3, can_id=0x555)),
        ("command", "unknown_id", _with_head(cmd, 3, can_id=MOTOR_STATE_BASE + 2)),
        ("state", "unknown_id", _with_head(st, 5, can_id=MOTOR_CMD_BASE + 4)),
        ("state", "unknown_id", _with_head(st, 5, can_id=(MOTOR_STATE_BASE + 4) | 0x80000000)),
        ("command", "malformed", cmd[:-1]),
        ("command", "malformed", b""),
        ("command", "malformed", bytes(range(224))),
        ("command", "bad_dlc", _with_head(cmd, 2, len=7)),
        ("state", "bad_dlc", _with_head(st, 2, len8=9)),
        ("state", "malformed", st + b"\x00"),
        ("state", "nan", encode_state(zero_quat)),
        ("state", "malformed", encode_state(big_quat)),
        ("state", "malformed", reseal(bad_index)),
        ("state", "malformed", reseal(reserved_flags)),
        ("state", "malformed", reseal(gyro_reserved)),
        ("command", "malformed", _with_head(cmd, 4, pad=1)),
        ("state", "malformed", _with_head(st, 16, res0=3)),
        ("command", "malformed", reseal(cmd_frames[1:3] + cmd_frames[:1] + cmd_frames[3:])),
        ("state", "malformed", st[RECORD_SIZE:-RECORD_SIZE] + st[:RECORD_SIZE] + st[-RECORD_SIZE:]),
        ("command", "malformed", cmd[-RECORD_SIZE:] + cmd[:-RECORD_SIZE]),
    ]


@pytest.mark.parametrize("case", range(len(_drop_cases())))
def test_every_drop_kind_counted(case: int) -> None:
    kind, drop, payload = _drop_cases()[case]
    rx = Receiver(kind)  # type: ignore[arg-type]
    assert set(rx.counts) == set(DROP_KINDS) and not any(rx.counts.values())
    assert rx.accept(payload) is None
    assert rx.counts[drop] == 1, (drop, rx.last_error)
    assert sum(rx.counts.values()) == 1 and rx.accepted == 0
    with pytest.raises(DecodeError) as info:
        (decode_command if kind == "command" else decode_state)(payload)
    assert info.value.kind == drop and str(info.value).startswith(drop)


def test_all_drop_kinds_covered() -> None:
    kinds = {d for _, d, _ in _drop_cases()} | {"stale_seq"}
    assert kinds == set(DROP_KINDS)


def test_wrong_direction_and_non_bytes() -> None:
    rx = Receiver("command")
    assert rx.accept(_state_payload()) is None and rx.counts["unknown_id"] == 1
    assert rx.accept("not bytes") is None and rx.counts["malformed"] == 1  # type: ignore[arg-type]
    assert rx.accept(bytearray(_cmd_payload(3))) is not None
    assert rx.accept(memoryview(_cmd_payload(4))) is not None
    with pytest.raises(WireError, match="kind"):
        Receiver("lowcmd")  # type: ignore[arg-type]


def test_reordered_middle_frames_accepted() -> None:
    cmd = random_command(np.random.default_rng(12), seq=12)
    frames = split_records(encode_command(cmd))
    mid = frames[1:-1][::-1]
    dec = decode_command(reseal([frames[0], *mid, frames[-1]]))
    ref = quantise_command(cmd)
    for f in CMD_SPEC:
        np.testing.assert_array_equal(getattr(dec, f), getattr(ref, f))
    st_frames = split_records(_state_payload(13))
    rng = np.random.default_rng(0)
    mid = [st_frames[1 + k] for k in rng.permutation(16)]
    dec_st = decode_state(reseal([st_frames[0], *mid, st_frames[-1]]))
    ref_st = decode_state(_state_payload(13))
    for f in ("q", "dq", "tau", "temperature", "flags", "quat", "gyro", "acc", "foot_force"):
        np.testing.assert_array_equal(getattr(dec_st, f), getattr(ref_st, f))


def test_state_drop_names_first_bad_motor_in_any_order() -> None:
    """The bulk checks of decode_state still name the first offending motor, canonical or reordered."""
    frames = split_records(_state_payload(14))
    bad = [*frames]
    for k in (7, 3):  # motors 7 and 3: B0 wrong; 3 is named
        bad[1 + k] = (bad[1 + k][0], bytes([0x20 + k]) + bad[1 + k][1][1:])
    for k, flag in ((9, 0x10), (5, 0x88)):  # motors 9 and 5: reserved flag bits; 5 is named
        data = frames[1 + k][1]
        frames[1 + k] = (frames[1 + k][0], data[:7] + bytes([flag]))
    cases = (
        (bad, "malformed: MOTOR_STATE_3 B0 motor index 35; allowed 3"),
        (frames, "malformed: MOTOR_STATE_5 flags 0x88; allowed bits 0..2"),
    )
    for recs, message in cases:
        for order in (recs, [recs[0], *recs[1:-1][::-1], recs[-1]]):
            with pytest.raises(DecodeError) as info:
                decode_state(reseal(order))
            assert str(info.value) == message


def test_decoded_arrays_are_fresh_and_writable() -> None:
    """Decoded arrays own their memory: writing one changes neither the payload nor a later decode."""
    payload = _state_payload(15)
    first, again = decode_state(payload), decode_state(payload)
    for f in ("q", "dq", "tau", "temperature", "flags", "quat", "gyro", "acc", "foot_force"):
        a = getattr(first, f)
        assert a.flags.writeable and a.dtype == (np.uint8 if f in ("temperature", "flags") else np.float64)
        a[...] = 0
        assert getattr(again, f).any() or f == "flags", f
    assert encode_state(decode_state(payload)) == payload
    cmd_payload = _cmd_payload(16)
    cmd = decode_command(cmd_payload)
    cmd.p_des[...] = 0.0
    assert encode_command(decode_command(cmd_payload)) == cmd_payload


# --- Stale and restart rules --------------------------------------------------------------------


def test_stale_and_restart_rules() -> None:
    rx = Receiver("command")
    seqs_accepted = [
        (5, True),
        (6, True),
        (6, False),  # repeat
        (3, False),  # small step back
        (7, True),
        (0, True),  # restart
        (0, True),  # republished first message: accepted, not a second restart
        (1, True),
        (2000, True),
        (1000, False),  # back by exactly 1000: stale
        (999, True),  # back by 1001: restart
        (2**32 - 1, True),
        (3, True),  # wrap-around: restart
    ]
    for seq, ok in seqs_accepted:
        assert (rx.accept(_cmd_payload(seq)) is not None) == ok, seq
        if ok:
            assert rx.last_seq == seq
    assert rx.accepted == 10
    assert rx.counts["stale_seq"] == 3
    assert rx.restarts == 3
    rx.reset()
    assert rx.accepted == 0 and rx.restarts == 0 and rx.last_seq is None and not any(rx.counts.values())
    assert rx.accept(_cmd_payload(5)) is not None  # after reset any seq is fresh


def test_first_message_seq_zero_is_not_a_restart() -> None:
    rx = Receiver("state")
    for _ in range(3):
        assert rx.accept(_state_payload(0)) is not None
    assert rx.restarts == 0 and rx.accepted == 3


# --- Records helpers ----------------------------------------------------------------------------


def test_split_join_round_trip_and_short_frames() -> None:
    st = _state_payload()
    assert join_records(split_records(st)) == st
    short = split_records(st)
    short[3] = (short[3][0], short[3][1][:6])
    with pytest.raises(DecodeError) as info:
        decode_state(join_records(short))
    assert info.value.kind == "bad_dlc"
    with pytest.raises(DecodeError) as info:
        split_records(join_records(short))
    assert info.value.kind == "bad_dlc"
    with pytest.raises(WireError, match=r"frames\[0\]\.data"):
        join_records([(0x100, bytes(9))])
    with pytest.raises(WireError, match=r"frames\[0\]\.can_id"):
        join_records([(-1, bytes(8))])
    with pytest.raises(DecodeError):
        split_records(st[:-3])


# --- Codec vs DBC -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def db() -> cantools.database.Database:
    path = resources.files("go2").joinpath("go2.dbc")
    assert Path(str(path)) == wire.DBC_PATH
    return cantools.database.load_file(str(path), strict=True)


_FLAG_SIGNALS = ("torque_clamped", "at_limit", "damping", "flags_reserved")


def test_dbc_has_every_frame(db: cantools.database.Database) -> None:
    ids = {m.frame_id for m in db.messages}
    expected = {CMD_HEADER_ID, STATE_HEADER_ID, IMU_QUAT_ID, IMU_GYRO_ID, IMU_ACC_ID, FOOT_FORCE_ID, CRC_ID}
    expected |= set(range(0x100, 0x10C)) | set(range(0x200, 0x20C))
    assert ids == expected
    for m in db.messages:
        assert m.length == 8
        for s in m.signals:
            # Motor frames are big-endian, except the flag bits of MOTOR_STATE B7 (bit 56 on).
            motor_field = m.frame_id in range(0x100, 0x10C) or (
                m.frame_id in range(0x200, 0x20C) and s.name not in _FLAG_SIGNALS
            )
            assert s.byte_order == ("big_endian" if motor_field else "little_endian"), (m.name, s.name)


def _check_command_vs_dbc(db: cantools.database.Database, cmd: Command) -> None:
    payload = encode_command(cmd)
    dec = decode_command(payload)
    for can_id, data in split_records(payload):
        sig = db.decode_message(can_id, data)
        if can_id == CMD_HEADER_ID:
            assert (sig["seq"], sig["ack"]) == (dec.seq, dec.ack)
        elif can_id == CRC_ID:
            assert sig["crc32"] == zlib.crc32(payload[:-RECORD_SIZE]) and sig["count"] == 13
        else:
            i = can_id - MOTOR_CMD_BASE
            for f in CMD_SPEC:
                assert sig[f] == pytest.approx(getattr(dec, f)[i], abs=1e-9), (f, i)
            # and the DBC encodes the codec's decoded values to the same bytes
            phys = {f: float(getattr(dec, f)[i]) for f in CMD_SPEC}
            assert db.encode_message(can_id, phys, strict=False) == data


def _check_state_vs_dbc(db: cantools.database.Database, st: State) -> None:
    payload = encode_state(st)
    dec = decode_state(payload)
    names = {
        IMU_QUAT_ID: ("quat", ("w", "x", "y", "z")),
        IMU_GYRO_ID: ("gyro", ("wx", "wy", "wz")),
        IMU_ACC_ID: ("acc", ("ax", "ay", "az")),
        FOOT_FORCE_ID: ("foot_force", ("FR", "FL", "RR", "RL")),
    }
    for can_id, data in split_records(payload):
        sig = db.decode_message(can_id, data)
        if can_id == STATE_HEADER_ID:
            assert sig["seq"] == dec.seq
            assert sig["tick"] == pytest.approx(dec.tick * 1e-4, abs=1e-9)
        elif can_id == CRC_ID:
            assert sig["crc32"] == zlib.crc32(payload[:-RECORD_SIZE]) and sig["count"] == 17
        elif can_id in names:
            field, sigs = names[can_id]
            for k, s in enumerate(sigs):
                assert sig[s] == pytest.approx(getattr(dec, field)[k], abs=1e-9), (field, k)
            if "reserved" in sig:
                assert sig["reserved"] == 0
        else:
            i = can_id - MOTOR_STATE_BASE
            assert sig["motor_index"] == i
            for f in STATE_LIN_SPEC:
                assert sig[f] == pytest.approx(getattr(dec, f)[i], abs=1e-9), (f, i)
            assert sig["temperature"] == dec.temperature[i]
            flags = sig["torque_clamped"] | sig["at_limit"] << 1 | sig["damping"] << 2
            assert flags == dec.flags[i] and sig["flags_reserved"] == 0


@pytest.mark.parametrize("seed", range(6))
def test_command_agrees_with_dbc(db: cantools.database.Database, seed: int) -> None:
    _check_command_vs_dbc(db, random_command(np.random.default_rng(100 + seed), margin=0.0, seq=seed))


@pytest.mark.parametrize("seed", range(6))
def test_state_agrees_with_dbc(db: cantools.database.Database, seed: int) -> None:
    _check_state_vs_dbc(db, random_state(np.random.default_rng(200 + seed), margin=0.0, seq=seed))


def test_edges_agree_with_dbc(db: cantools.database.Database) -> None:
    for end in (0, 1):
        vals = {f: np.full(12, r[end] + (1.0 if end else -1.0)) for f, (r, _) in CMD_SPEC.items()}
        _check_command_vs_dbc(db, Command(seq=2**32 - 1, ack=2**32 - 1, **vals))
        st = random_state(np.random.default_rng(9), margin=0.5, seq=2**32 - 1)
        for f, (r, _) in STATE_LIN_SPEC.items():
            setattr(st, f, np.full(12, r[end]))
        st.temperature = np.full(12, 255 * end)
        st.flags = np.full(12, 7 * end)
        st.quat = np.array([-1.0, 0.0, 0.0, 0.0]) if end else np.array([1.0, 0.0, 0.0, 0.0])
        _check_state_vs_dbc(db, st)


# --- Golden bytes -------------------------------------------------------------------------------


def _golden() -> list[dict]:
    return json.loads(GOLDEN.read_text())["messages"]


@pytest.mark.parametrize("msg", _golden(), ids=lambda m: m["name"])
def test_golden_frames(msg: dict) -> None:
    inp = {k: (np.array(v) if isinstance(v, list) else v) for k, v in msg["input"].items()}
    payload = bytes.fromhex(msg["hex"])
    if msg["kind"] == "command":
        assert encode_command(Command(**inp)) == payload
        dec = decode_command(payload)
    else:
        inp["temperature"] = inp["temperature"].astype(np.uint8)
        inp["flags"] = inp["flags"].astype(np.uint8)
        assert encode_state(State(**inp)) == payload
        dec = decode_state(payload)
    for k, v in msg["decoded"].items():
        np.testing.assert_array_equal(np.asarray(getattr(dec, k)), np.asarray(v), err_msg=k)
