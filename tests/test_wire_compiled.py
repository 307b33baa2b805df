"""The wire codec's compiled kernels give the numpy path's bytes and values bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from go2 import wire
from go2.wire import (
    _CMD_LO,
    _CMD_MASK,
    _CMD_SHIFT,
    _CMD_SPAN,
    _CMD_UMAX,
    _CMD_WORD_INDEX,
    _decode_state_values,
    _encode_command_numpy,
    _motor_values,
)

RANGES = [wire.P_RANGE, wire.V_RANGE, wire.KP_RANGE, wire.KD_RANGE, wire.T_RANGE]


def _random_command(rng: np.random.Generator, k: int) -> wire.Command:
    fields = []
    for lo, hi in RANGES:
        span = hi - lo
        x = rng.uniform(lo - 0.2 * span, hi + 0.2 * span, 12)  # some beyond the range: clamped
        # Exact quantisation midpoints (round half to even) and signed zeros on some motors.
        u = rng.integers(0, 4095, 12)
        x[:3] = lo + (u[:3] + 0.5) * span / 4095.0
        x[3] = -0.0
        x[4], x[5] = lo, hi
        fields.append(x)
    return wire.Command(k, k + 1, *fields)


def test_encode_command_compiled_equals_numpy_bytes() -> None:
    rng = np.random.default_rng(0)
    for k in range(3000):
        cmd = _random_command(rng, k)
        assert wire.encode_command(cmd) == _encode_command_numpy(cmd), k


def test_decode_compiled_equals_numpy_values() -> None:
    rng = np.random.default_rng(1)
    for k in range(1000):
        payload = wire.encode_command(_random_command(rng, k))
        cmd = wire.decode_command(payload)
        ref = _motor_values(payload, _CMD_WORD_INDEX, _CMD_SHIFT, _CMD_MASK, _CMD_SPAN, _CMD_UMAX, _CMD_LO)
        for i, f in enumerate(("p_des", "v_des", "kp", "kd", "t_ff")):
            a = getattr(cmd, f)
            assert a.dtype == ref.dtype and np.array_equal(a.view(np.uint64), ref[i].view(np.uint64)), (k, f)
        st = wire.State(
            seq=k, tick=3 * k, q=rng.uniform(-13, 13, 12), dq=rng.uniform(-50, 50, 12), tau=rng.uniform(-50, 50, 12),
            temperature=rng.integers(0, 256, 12).astype(np.uint8), flags=rng.integers(0, 8, 12).astype(np.uint8),
            quat=rng.normal(size=4), gyro=rng.uniform(-30, 30, 3), acc=rng.uniform(-80, 80, 3),
            foot_force=rng.uniform(-10, 500, 4),
        )
        st.quat /= np.linalg.norm(st.quat)
        payload = wire.encode_state(st)
        got = wire.decode_state(payload)
        x, tf, imu = _decode_state_values(payload)
        pairs = [(got.q, x[0]), (got.dq, x[1]), (got.tau, x[2]), (got.temperature, tf[0]), (got.flags, tf[1]),
                 (got.quat, imu[0:4]), (got.gyro, imu[4:7]), (got.acc, imu[7:10]), (got.foot_force, imu[10:14])]
        for a, b in pairs:
            assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), k


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_command_is_refused_with_the_numpy_paths_message(bad: float) -> None:
    cmd = _random_command(np.random.default_rng(2), 0)
    cmd.kd[7] = bad
    with pytest.raises(wire.WireError, match=r"kd\[7\]: .* is not finite"):
        wire.encode_command(cmd)


def test_encode_state_compiled_equals_numpy_bytes() -> None:
    from go2.wire import _encode_state_numpy

    rng = np.random.default_rng(3)
    for k in range(2000):
        st = wire.State(
            seq=k, tick=5 * k, q=rng.uniform(-15, 15, 12), dq=rng.uniform(-60, 60, 12), tau=rng.uniform(-60, 60, 12),
            temperature=rng.uniform(-20, 300, 12), flags=rng.integers(0, 8, 12).astype(np.uint8),
            quat=rng.uniform(-1.2, 1.2, 4), gyro=rng.uniform(-2000, 2000, 3), acc=rng.uniform(-400, 400, 3),
            foot_force=rng.uniform(-100, 3000, 4),
        )
        st.q[0], st.dq[1] = -0.0, 0.5 * wire.QUAT_LSB  # a signed zero; a value on a rounding midpoint
        st.quat[1] = 0.5 * wire.QUAT_LSB  # an i16 rounding midpoint
        assert wire.encode_state(st) == _encode_state_numpy(st), k


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [("tau", float("nan"), r"tau\[4\]: .* is not finite"), ("acc", float("inf"), r"acc\[1\]: .* is not finite"),
     ("flags", 9, r"flags\[4\]: 9 is not allowed")],
)
def test_bad_state_is_refused_with_the_numpy_paths_message(field: str, value: float, match: str) -> None:
    rng = np.random.default_rng(4)
    st = wire.State(0, 0, rng.normal(size=12), rng.normal(size=12), rng.normal(size=12), np.full(12, 30.0),
                    np.zeros(12, dtype=np.uint8), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), np.zeros(4))
    getattr(st, field)[4 if field != "acc" else 1] = value
    with pytest.raises(wire.WireError, match=match):
        wire.encode_state(st)
