"""Go2 leg kinematics in closed form (numpy only), interface order FR, FL, RR, RL.

Chain per leg (base frame x forward, y left, z up; go2_facts.md):
hip joint at ``HIP_OFFSET[leg]`` about x (q0) → thigh joint at (0, ±0.0955, 0) about y (q1,
+ for left legs) → calf joint at (0, 0, −0.213) about y (q2) → foot-sphere centre at
(−0.002, 0, −0.213) in the calf frame. With c/s for cos/sin and q12 = q1 + q2:

    a_x = −L1 s1 + fx c12 + fz s12,   a_z = −L1 c1 − fx s12 + fz c12
    p_foot_base = hip + (a_x, d c0 − a_z s0, d s0 + a_z c0)

These run every 2 ms tick: scalar ``math`` only, one array allocated per result.
"""

from __future__ import annotations

import math

import numpy as np

from go2.constants import FOOT_OFFSET, HIP_OFFSET, HOME_Q, JOINT_RANGE, LEGS, THIGH_LENGTH, THIGH_OFFSET_Y


class KinematicsError(ValueError):
    """Root exception of the kinematics: unreachable target, joint out of range, bad leg."""


_L1 = THIGH_LENGTH
_FX, _FZ = FOOT_OFFSET[0], FOOT_OFFSET[2]
_L2 = math.hypot(_FX, _FZ)  # effective calf length to the foot centre [m]
# (fx, fz) = Ry(gamma) (0, -L2): the foot's angular offset from the calf axis [rad].
_GAMMA = math.atan2(-_FX, -_FZ)
_HIP = tuple(tuple(float(v) for v in HIP_OFFSET[leg]) for leg in LEGS)
_D = tuple(THIGH_OFFSET_Y if leg[1] == "L" else -THIGH_OFFSET_Y for leg in LEGS)
_RANGE = tuple(
    tuple((float(JOINT_RANGE[3 * k + j, 0]), float(JOINT_RANGE[3 * k + j, 1])) for j in range(3))
    for k in range(4)
)
_RANGE_TOL = 1e-9  # [rad] slack on joint limits when judging an IK solution
_TWO_PI = 2.0 * math.pi


def _check_leg(leg: int) -> None:
    if not (isinstance(leg, (int, np.integer)) and 0 <= leg < 4):
        raise KinematicsError(f"leg: {leg!r} is not allowed (0..3 = FR, FL, RR, RL)")


def _fk_into(leg: int, q0: float, q1: float, q2: float, out: np.ndarray) -> None:
    c0, s0 = math.cos(q0), math.sin(q0)
    c1, s1 = math.cos(q1), math.sin(q1)
    q12 = q1 + q2
    c12, s12 = math.cos(q12), math.sin(q12)
    ax = -_L1 * s1 + _FX * c12 + _FZ * s12
    az = -_L1 * c1 - _FX * s12 + _FZ * c12
    d = _D[leg]
    h = _HIP[leg]
    out[0] = h[0] + ax
    out[1] = h[1] + d * c0 - az * s0
    out[2] = h[2] + d * s0 + az * c0


def _jac_into(leg: int, q0: float, q1: float, q2: float, out: np.ndarray) -> None:
    c0, s0 = math.cos(q0), math.sin(q0)
    c1, s1 = math.cos(q1), math.sin(q1)
    q12 = q1 + q2
    c12, s12 = math.cos(q12), math.sin(q12)
    bx = _FX * c12 + _FZ * s12  # calf→foot vector in the thigh-joint plane
    bz = -_FX * s12 + _FZ * c12
    ax = -_L1 * s1 + bx
    az = -_L1 * c1 + bz
    d = _D[leg]
    # d/dq0: rotation about x of (ax, d, az).
    out[0, 0] = 0.0
    out[1, 0] = -d * s0 - az * c0
    out[2, 0] = d * c0 - az * s0
    # d/dq1 = Rx(q0) (az, 0, -ax); d/dq2 = Rx(q0) (bz, 0, -bx).
    out[0, 1] = az
    out[1, 1] = ax * s0
    out[2, 1] = -ax * c0
    out[0, 2] = bz
    out[1, 2] = bx * s0
    out[2, 2] = -bx * c0


def foot_position_base(leg: int, q_leg: np.ndarray) -> np.ndarray:
    """Foot-sphere centre in the base frame [m], (3,). leg 0..3 = FR, FL, RR, RL; q_leg [rad]."""
    _check_leg(leg)
    out = np.empty(3)
    _fk_into(leg, float(q_leg[0]), float(q_leg[1]), float(q_leg[2]), out)
    return out


def foot_jacobian_base(leg: int, q_leg: np.ndarray) -> np.ndarray:
    """d p_foot_base / d q_leg [m/rad], (3, 3); columns hip, thigh, calf."""
    _check_leg(leg)
    out = np.empty((3, 3))
    _jac_into(leg, float(q_leg[0]), float(q_leg[1]), float(q_leg[2]), out)
    return out


def feet_positions_base(q: np.ndarray) -> np.ndarray:
    """All four foot centres in the base frame [m], (4, 3), from the 12 joint angles (interface order)."""
    out = np.empty((4, 3))
    for leg in range(4):
        _fk_into(leg, float(q[3 * leg]), float(q[3 * leg + 1]), float(q[3 * leg + 2]), out[leg])
    return out


def feet_jacobians_base(q: np.ndarray) -> np.ndarray:
    """All four foot Jacobians in the base frame [m/rad], (4, 3, 3)."""
    out = np.empty((4, 3, 3))
    for leg in range(4):
        _jac_into(leg, float(q[3 * leg]), float(q[3 * leg + 1]), float(q[3 * leg + 2]), out[leg])
    return out


def _wrap_into_range(angle: float, lo: float, hi: float, guess: float) -> float | None:
    """The representative angle + 2πk inside [lo, hi] closest to ``guess``; None if none is."""
    best = None
    k0 = math.floor((lo - angle) / _TWO_PI)
    for k in range(k0, k0 + 3):
        a = angle + k * _TWO_PI
        if lo - _RANGE_TOL <= a <= hi + _RANGE_TOL and (best is None or abs(a - guess) < abs(best - guess)):
            best = a
    return best


def _where(leg: int, p_foot_base: np.ndarray) -> str:
    x, y, z = (float(v) for v in p_foot_base[:3])
    return f"leg {LEGS[leg]} target p_foot_base ({x:.4f}, {y:.4f}, {z:.4f}) m"


def leg_ik(leg: int, p_foot_base: np.ndarray, q_guess: np.ndarray | None = None) -> np.ndarray:
    """Joint angles [rad] (3,) that put the foot centre at ``p_foot_base`` [m, base frame].

    Of the closed-form branches (two hip solutions, knee sign) the one within the joint ranges
    closest to ``q_guess`` (default: the home pose) is returned. Raises :class:`KinematicsError`
    if the target is out of reach or every solution violates a joint range.
    """
    _check_leg(leg)
    if q_guess is None:
        g0, g1, g2 = (float(v) for v in HOME_Q[3 * leg : 3 * leg + 3])
    else:
        g0, g1, g2 = float(q_guess[0]), float(q_guess[1]), float(q_guess[2])
    h = _HIP[leg]
    d = _D[leg]
    rx = float(p_foot_base[0]) - h[0]
    ry = float(p_foot_base[1]) - h[1]
    rz = float(p_foot_base[2]) - h[2]
    if not all(math.isfinite(v) for v in (rx, ry, rz)):
        raise KinematicsError(f"p_foot_base: {tuple(p_foot_base)!r} is not allowed (finite)")

    # Knee: |(a_x, a_z)|² = L1² + L2² + 2 L1 L2 cos(q2 + γ).
    ryz2 = ry * ry + rz * rz
    az2 = ryz2 - d * d
    if az2 < 0.0:
        raise KinematicsError(f"{_where(leg, p_foot_base)}: closer than {abs(d):.4f} m to the hip axis")
    r2 = rx * rx + az2
    c_knee = (r2 - _L1 * _L1 - _L2 * _L2) / (2.0 * _L1 * _L2)
    if not -1.0 - 1e-12 <= c_knee <= 1.0 + 1e-12:
        raise KinematicsError(
            f"{_where(leg, p_foot_base)}: distance {math.sqrt(r2):.4f} m "
            f"outside reach [{abs(_L1 - _L2):.4f}, {_L1 + _L2:.4f}] m"
        )
    c_knee = min(1.0, max(-1.0, c_knee))
    knee = math.acos(c_knee)
    r_hip, r_thigh, r_calf = _RANGE[leg]
    best: tuple[float, float, float] | None = None
    best_cost = math.inf
    az_abs = math.sqrt(az2)
    for az in (-az_abs, az_abs):
        q0 = _wrap_into_range(math.atan2(rz, ry) - math.atan2(az, d), r_hip[0], r_hip[1], g0)
        if q0 is None:
            continue
        for q2_raw in (-knee - _GAMMA, knee - _GAMMA):
            q2 = _wrap_into_range(q2_raw, r_calf[0], r_calf[1], g2)
            if q2 is None:
                continue
            # Knee vector in the thigh frame, then q1 from angle(a) = angle(w) − q1 in (x, z).
            c2, s2 = math.cos(q2), math.sin(q2)
            wx = _FX * c2 + _FZ * s2
            wz = -_L1 - _FX * s2 + _FZ * c2
            q1_raw = math.atan2(wz, wx) - math.atan2(az, rx)
            q1 = _wrap_into_range(q1_raw, r_thigh[0], r_thigh[1], g1)
            if q1 is None:
                continue
            cost = (q0 - g0) ** 2 + (q1 - g1) ** 2 + (q2 - g2) ** 2
            if cost < best_cost:
                best, best_cost = (q0, q1, q2), cost
    if best is None:
        raise KinematicsError(f"{_where(leg, p_foot_base)}: every solution is outside the joint ranges")
    return np.array(best)


__all__ = [
    "KinematicsError",
    "feet_jacobians_base",
    "feet_positions_base",
    "foot_jacobian_base",
    "foot_position_base",
    "leg_ik",
]
