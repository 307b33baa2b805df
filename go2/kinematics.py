"""Go2 leg kinematics in closed form, interface order FR, FL, RR, RL.

Chain per leg (base frame x forward, y left, z up; go2_facts.md):
hip joint at ``HIP_OFFSET[leg]`` about x (q0) → thigh joint at (0, ±0.0955, 0) about y (q1,
+ for left legs) → calf joint at (0, 0, −0.213) about y (q2) → foot-sphere centre at
(−0.002, 0, −0.213) in the calf frame. With c/s for cos/sin and q12 = q1 + q2:

    a_x = −L1 s1 + fx c12 + fz s12,   a_z = −L1 c1 − fx s12 + fz c12
    p_foot_base = hip + (a_x, d c0 − a_z s0, d s0 + a_z c0)

These run every 2 ms tick (the robot model, the estimator, every swing leg's IK). The four
legs' positions and Jacobians (:func:`feet_kinematics_base` and its two halves) and the IK
(:func:`leg_ik`) run as compiled numba kernels (cached on disk, compiled at import): the
scalar Python code they replace, kept here as the reference (``_feet_eval_reference``,
``_leg_ik_reference``), operation for operation in the same order (libm's trigonometry, no
fast-math), so the values are the same bit for bit (tests/test_kinematics_compiled.py). The
single-leg helpers stay in Python: scalar ``math`` on Python floats.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, types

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
# Per leg: hip offset x, y, z [m] and the signed thigh offset d [m], as Python floats.
_LEG_CONST = tuple((h[0], h[1], h[2], d) for h, d in zip(_HIP, _D, strict=True))
_HOME = tuple(tuple(float(v) for v in HOME_Q[3 * k : 3 * k + 3]) for k in range(4))
_RANGE = tuple(
    tuple((float(JOINT_RANGE[3 * k + j, 0]), float(JOINT_RANGE[3 * k + j, 1])) for j in range(3))
    for k in range(4)
)
_RANGE_TOL = 1e-9  # [rad] slack on joint limits when judging an IK solution
_TWO_PI = 2.0 * math.pi
# A joint range (with its slack) this much narrower than 2π holds at most one angle + 2πk, far
# beyond the rounding of angle + 2πk for the bounded angles (atan2/acos sums) the IK wraps [rad].
_NARROW_RANGE = _TWO_PI - 1e-6
# IK: the knee law's denominator 2 L1 L2 [m²] and the reach bounds [m].
_TWO_L1L2 = 2.0 * _L1 * _L2
_REACH_MIN, _REACH_MAX = abs(_L1 - _L2), _L1 + _L2


def _check_leg(leg: int) -> None:
    if not (isinstance(leg, (int, np.integer)) and 0 <= leg < 4):
        raise KinematicsError(f"leg: {leg!r} is not allowed (0..3 = FR, FL, RR, RL)")


def _leg_into(leg: int, q0: float, q1: float, q2: float, pos: list[float] | None, jac: list[float] | None) -> None:
    """Append one leg's foot centre [m] (3 values) to ``pos`` and its foot Jacobian [m/rad]
    (9 values, row-major 3×3, columns hip, thigh, calf) to ``jac``; ``None`` skips either.

    Position: the module docstring's formula. Jacobian: d/dq0 is the rotation about x of
    (a_x, d, a_z); d/dq1 = Rx(q0) (a_z, 0, −a_x); d/dq2 = Rx(q0) (b_z, 0, −b_x), with b the
    calf→foot vector in the thigh-joint plane.
    """
    hx, hy, hz, d = _LEG_CONST[leg]
    c0, s0 = math.cos(q0), math.sin(q0)
    c1, s1 = math.cos(q1), math.sin(q1)
    q12 = q1 + q2
    c12, s12 = math.cos(q12), math.sin(q12)
    if pos is not None:
        ax = -_L1 * s1 + _FX * c12 + _FZ * s12
        az = -_L1 * c1 - _FX * s12 + _FZ * c12
        pos += (hx + ax, hy + d * c0 - az * s0, hz + d * s0 + az * c0)
    if jac is not None:
        bx = _FX * c12 + _FZ * s12
        bz = -_FX * s12 + _FZ * c12
        ax = -_L1 * s1 + bx
        az = -_L1 * c1 + bz
        jac += (
            0.0, az, bz,
            -d * s0 - az * c0, ax * s0, bx * s0,
            d * c0 - az * s0, -ax * c0, -bx * c0,
        )  # fmt: skip


def foot_position_base(leg: int, q_leg: np.ndarray) -> np.ndarray:
    """Foot-sphere centre in the base frame [m], (3,). leg 0..3 = FR, FL, RR, RL; q_leg [rad]."""
    _check_leg(leg)
    pos: list[float] = []
    _leg_into(leg, float(q_leg[0]), float(q_leg[1]), float(q_leg[2]), pos, None)
    return np.array(pos)


def foot_jacobian_base(leg: int, q_leg: np.ndarray) -> np.ndarray:
    """d p_foot_base / d q_leg [m/rad], (3, 3); columns hip, thigh, calf."""
    _check_leg(leg)
    jac: list[float] = []
    _leg_into(leg, float(q_leg[0]), float(q_leg[1]), float(q_leg[2]), None, jac)
    return np.array(jac).reshape(3, 3)


# --- Compiled kernels ---------------------------------------------------------------------
# The constants as arrays, read by the kernels as globals (frozen into the compiled code).
_K_LEG = np.array(_LEG_CONST, dtype=np.float64)  # (4, 4): hip x, y, z, d [m]
_K_RANGE = np.array(_RANGE, dtype=np.float64)  # (4, 3, 2): joint ranges [rad]


@njit(types.void(types.Array(types.float64, 1, "C", readonly=True), types.float64[:, ::1], types.float64[:, :, ::1]),
      cache=True, nogil=True)
def _k_feet(q, pos, jac):  # type: ignore[no-untyped-def]
    """:func:`_leg_into` of the four legs, compiled: positions (4, 3) and Jacobians (4, 3, 3) of
    the 12 angles q into ``pos``, ``jac``, each value the same chain of operations."""
    for leg in range(4):
        hx, hy, hz, d = _K_LEG[leg, 0], _K_LEG[leg, 1], _K_LEG[leg, 2], _K_LEG[leg, 3]
        q0, q1, q2 = q[3 * leg], q[3 * leg + 1], q[3 * leg + 2]
        c0, s0 = math.cos(q0), math.sin(q0)
        c1, s1 = math.cos(q1), math.sin(q1)
        q12 = q1 + q2
        c12, s12 = math.cos(q12), math.sin(q12)
        ax = -_L1 * s1 + _FX * c12 + _FZ * s12
        az = -_L1 * c1 - _FX * s12 + _FZ * c12
        pos[leg, 0] = hx + ax
        pos[leg, 1] = hy + d * c0 - az * s0
        pos[leg, 2] = hz + d * s0 + az * c0
        bx = _FX * c12 + _FZ * s12
        bz = -_FX * s12 + _FZ * c12
        ax = -_L1 * s1 + bx
        az = -_L1 * c1 + bz
        jac[leg, 0, 0], jac[leg, 0, 1], jac[leg, 0, 2] = 0.0, az, bz
        jac[leg, 1, 0], jac[leg, 1, 1], jac[leg, 1, 2] = -d * s0 - az * c0, ax * s0, bx * s0
        jac[leg, 2, 0], jac[leg, 2, 1], jac[leg, 2, 2] = d * c0 - az * s0, -ax * c0, -bx * c0


@njit(types.float64(types.float64, types.float64, types.float64, types.float64), cache=True, nogil=True)
def _k_wrap(angle, lo, hi, guess):  # type: ignore[no-untyped-def]
    """:func:`_wrap_into_range` compiled; NaN for None (angle is finite)."""
    lo_tol, hi_tol = lo - _RANGE_TOL, hi + _RANGE_TOL
    if lo_tol <= angle <= hi_tol and hi_tol - lo_tol < _NARROW_RANGE:
        return angle + 0.0
    best = math.nan
    k0 = math.floor((lo - angle) / _TWO_PI)
    for k in (k0, k0 + 1, k0 + 2):
        a = angle + k * _TWO_PI
        if lo_tol <= a <= hi_tol and (math.isnan(best) or abs(a - guess) < abs(best - guess)):
            best = a
    return best


#: :func:`_k_leg_ik`'s outcomes: the solution, or why there is none (leg_ik's error messages);
#: IK_BAD_INPUT: :func:`k_swing_ik` was given a leg outside 0..3 or arrays of other sizes.
IK_OK, IK_NOT_FINITE, IK_NEAR_AXIS, IK_OUT_OF_REACH, IK_OUT_OF_RANGE, IK_BAD_INPUT = 0, 1, 2, 3, 4, 5


@njit(types.int64(types.int64, types.float64, types.float64, types.float64, types.float64, types.float64,
                  types.float64, types.float64[::1]), cache=True, nogil=True)
def _k_leg_ik(leg, px, py, pz, g0, g1, g2, out):  # type: ignore[no-untyped-def]
    """:func:`_leg_ik_reference` compiled: the joint angles into ``out`` (3,) and IK_OK, or the
    IK_* code of its error (``out`` untouched). The candidates' costs are x·x where the
    reference squares with ``** 2`` (libm's pow): the same value to the last bit but for a
    rounding of the pow in a few cases in 10⁴, which could only matter for two candidates of
    equal cost."""
    hx, hy, hz, d = _K_LEG[leg, 0], _K_LEG[leg, 1], _K_LEG[leg, 2], _K_LEG[leg, 3]
    rx = px - hx
    ry = py - hy
    rz = pz - hz
    if not (math.isfinite(rx) and math.isfinite(ry) and math.isfinite(rz)):
        return IK_NOT_FINITE
    ryz2 = ry * ry + rz * rz
    az2 = ryz2 - d * d
    if az2 < 0.0:
        return IK_NEAR_AXIS
    r2 = rx * rx + az2
    c_knee = (r2 - _L1 * _L1 - _L2 * _L2) / _TWO_L1L2
    if not -1.0 - 1e-12 <= c_knee <= 1.0 + 1e-12:
        return IK_OUT_OF_REACH
    c_knee = c_knee if c_knee > -1.0 else -1.0  # max(-1.0, c_knee)
    c_knee = c_knee if c_knee < 1.0 else 1.0  # min(1.0, c_knee)
    knee = math.acos(c_knee)
    calf = np.empty((2, 3))
    n_calf = 0
    for q2_raw in (-knee - _GAMMA, knee - _GAMMA):
        q2 = _k_wrap(q2_raw, _K_RANGE[leg, 2, 0], _K_RANGE[leg, 2, 1], g2)
        if not math.isnan(q2):
            c2, s2 = math.cos(q2), math.sin(q2)
            wx = _FX * c2 + _FZ * s2
            wz = -_L1 - _FX * s2 + _FZ * c2
            calf[n_calf, 0] = q2
            calf[n_calf, 1] = math.atan2(wz, wx)
            calf[n_calf, 2] = (q2 - g2) * (q2 - g2)
            n_calf += 1
    found = False
    b0 = b1 = b2 = 0.0
    best_cost = math.inf
    az_abs = math.sqrt(az2)
    hip_dir = math.atan2(rz, ry)
    for az in (-az_abs, az_abs):
        q0 = _k_wrap(hip_dir - math.atan2(az, d), _K_RANGE[leg, 0, 0], _K_RANGE[leg, 0, 1], g0)
        if math.isnan(q0):
            continue
        cost0 = (q0 - g0) * (q0 - g0)
        thigh_dir = math.atan2(az, rx)
        for j in range(n_calf):
            q1 = _k_wrap(calf[j, 1] - thigh_dir, _K_RANGE[leg, 1, 0], _K_RANGE[leg, 1, 1], g1)
            if math.isnan(q1):
                continue
            cost = cost0 + (q1 - g1) * (q1 - g1) + calf[j, 2]
            if cost < best_cost:
                found, b0, b1, b2, best_cost = True, q0, q1, calf[j, 0], cost
    if not found:
        return IK_OUT_OF_RANGE
    out[0], out[1], out[2] = b0, b1, b2
    return IK_OK


@njit(types.int64(types.int64, types.Array(types.float64, 1, "A", readonly=True),
                  types.Array(types.float64, 1, "A", readonly=True), types.float64[::1]), cache=True, nogil=True)
def k_swing_ik(leg, p_foot_base, q, out):  # type: ignore[no-untyped-def]
    """:func:`_k_leg_ik` of a swing leg from arrays: target p_foot_base (3,) [m, base frame], the
    12 measured angles q as the guess (the leg's three), the angles into ``out`` (3,); the IK_*
    code. (A kernel of this module: numba's disk cache would not see a change of the IK in a
    kernel of another module that called it.)"""
    if not 0 <= leg < 4 or q.shape[0] != 12 or p_foot_base.shape[0] != 3:
        return IK_BAD_INPUT
    r = 3 * leg
    return _k_leg_ik(leg, p_foot_base[0], p_foot_base[1], p_foot_base[2], q[r], q[r + 1], q[r + 2], out)


#: The last evaluation of the four legs: (q bytes, positions, Jacobians), both read-only. One
#: control tick asks for the same q's feet three times (the estimator's positions and Jacobians,
#: the controller's model).
_LAST: list = [b"", None, None]


def _feet_eval(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (4, 3) and Jacobians (4, 3, 3) of the 12 angles q, read-only (memo of the last q)."""
    qa = np.asarray(q, dtype=float)
    key = qa.tobytes()
    if key == _LAST[0]:
        return _LAST[1], _LAST[2]
    if qa.shape != (12,):
        p, J = _feet_eval_reference(qa)  # its error for a wrong shape
    else:
        p, J = np.empty((4, 3)), np.empty((4, 3, 3))
        _k_feet(np.ascontiguousarray(qa), p, J)
    p.flags.writeable = False
    J.flags.writeable = False
    _LAST[:] = [key, p, J]
    return p, J


def _feet_eval_reference(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (4, 3) and Jacobians (4, 3, 3) in Python (:func:`_k_feet`'s reference)."""
    v = np.asarray(q, dtype=float).tolist()
    pos: list[float] = []
    jac: list[float] = []
    for leg in range(4):
        _leg_into(leg, v[3 * leg], v[3 * leg + 1], v[3 * leg + 2], pos, jac)
    return np.array(pos).reshape(4, 3), np.array(jac).reshape(4, 3, 3)


def feet_positions_base(q: np.ndarray) -> np.ndarray:
    """All four foot centres in the base frame [m], (4, 3), from the 12 joint angles (interface order)."""
    return _feet_eval(q)[0].copy()


def feet_jacobians_base(q: np.ndarray) -> np.ndarray:
    """All four foot Jacobians in the base frame [m/rad], (4, 3, 3)."""
    return _feet_eval(q)[1].copy()


def feet_kinematics_base(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(feet_positions_base(q), feet_jacobians_base(q))`` from one evaluation of the leg trig.

    The same values as the two separate calls; (4, 3) [m] and (4, 3, 3) [m/rad], fresh arrays.
    """
    p, J = _feet_eval(q)
    return p.copy(), J.copy()


def _wrap_into_range(angle: float, lo: float, hi: float, guess: float) -> float | None:
    """The representative angle + 2πk inside [lo, hi] closest to ``guess``; None if none is.

    Candidates are k = k0, k0 + 1, k0 + 2 with k0 = ⌊(lo − angle) / 2π⌋; the first of equally
    close ones wins. Fast path: on a range narrower than 2π (every Go2 joint) that already holds
    ``angle``, k = 0 is among the candidates and the only one in range (the others are 2π away),
    so it is the answer without the search (``+ 0.0``: that candidate, bit for bit).
    """
    lo_tol, hi_tol = lo - _RANGE_TOL, hi + _RANGE_TOL
    if lo_tol <= angle <= hi_tol and hi_tol - lo_tol < _NARROW_RANGE:
        return angle + 0.0
    best = None
    k0 = math.floor((lo - angle) / _TWO_PI)
    for k in (k0, k0 + 1, k0 + 2):
        a = angle + k * _TWO_PI
        if lo_tol <= a <= hi_tol and (best is None or abs(a - guess) < abs(best - guess)):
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
        g0, g1, g2 = _HOME[leg]
    else:
        g0, g1, g2 = float(q_guess[0]), float(q_guess[1]), float(q_guess[2])
    out = np.empty(3)
    code = _k_leg_ik(int(leg), float(p_foot_base[0]), float(p_foot_base[1]), float(p_foot_base[2]), g0, g1, g2, out)
    if code != IK_OK:
        raise ik_error(int(leg), p_foot_base, code)
    return out


def ik_error(leg: int, p_foot_base: np.ndarray, code: int) -> KinematicsError:
    """The KinematicsError of an IK outcome ``code`` (IK_*) of a target p_foot_base [m, base frame]."""
    if code == IK_NOT_FINITE:
        return KinematicsError(f"p_foot_base: {tuple(p_foot_base)!r} is not allowed (finite)")
    if code == IK_NEAR_AXIS:
        return KinematicsError(f"{_where(leg, p_foot_base)}: closer than {abs(_D[leg]):.4f} m to the hip axis")
    if code == IK_OUT_OF_REACH:
        hx, hy, hz, d = _LEG_CONST[leg]
        rx, ry, rz = float(p_foot_base[0]) - hx, float(p_foot_base[1]) - hy, float(p_foot_base[2]) - hz
        r2 = rx * rx + (ry * ry + rz * rz - d * d)
        return KinematicsError(
            f"{_where(leg, p_foot_base)}: distance {math.sqrt(r2):.4f} m "
            f"outside reach [{_REACH_MIN:.4f}, {_REACH_MAX:.4f}] m"
        )
    return KinematicsError(f"{_where(leg, p_foot_base)}: every solution is outside the joint ranges")


def _leg_ik_reference(leg: int, p_foot_base: np.ndarray, q_guess: np.ndarray | None = None) -> np.ndarray:
    """:func:`leg_ik` in Python (the reference of :func:`_k_leg_ik`)."""
    _check_leg(leg)
    if q_guess is None:
        g0, g1, g2 = _HOME[leg]
    else:
        g0, g1, g2 = float(q_guess[0]), float(q_guess[1]), float(q_guess[2])
    hx, hy, hz, d = _LEG_CONST[leg]
    rx = float(p_foot_base[0]) - hx
    ry = float(p_foot_base[1]) - hy
    rz = float(p_foot_base[2]) - hz
    if not (math.isfinite(rx) and math.isfinite(ry) and math.isfinite(rz)):
        raise KinematicsError(f"p_foot_base: {tuple(p_foot_base)!r} is not allowed (finite)")

    # Knee: |(a_x, a_z)|² = L1² + L2² + 2 L1 L2 cos(q2 + γ).
    ryz2 = ry * ry + rz * rz
    az2 = ryz2 - d * d
    if az2 < 0.0:
        raise KinematicsError(f"{_where(leg, p_foot_base)}: closer than {abs(d):.4f} m to the hip axis")
    r2 = rx * rx + az2
    c_knee = (r2 - _L1 * _L1 - _L2 * _L2) / _TWO_L1L2
    if not -1.0 - 1e-12 <= c_knee <= 1.0 + 1e-12:
        raise KinematicsError(
            f"{_where(leg, p_foot_base)}: distance {math.sqrt(r2):.4f} m "
            f"outside reach [{_REACH_MIN:.4f}, {_REACH_MAX:.4f}] m"
        )
    c_knee = min(1.0, max(-1.0, c_knee))
    knee = math.acos(c_knee)
    r_hip, r_thigh, r_calf = _RANGE[leg]
    # The calf angle does not depend on the hip branch: wrap both knee signs once.
    calf: list[tuple[float, float, float]] = []
    for q2_raw in (-knee - _GAMMA, knee - _GAMMA):
        q2 = _wrap_into_range(q2_raw, r_calf[0], r_calf[1], g2)
        if q2 is not None:
            # Knee vector in the thigh frame, for q1 from angle(a) = angle(w) − q1 in (x, z).
            c2, s2 = math.cos(q2), math.sin(q2)
            wx = _FX * c2 + _FZ * s2
            wz = -_L1 - _FX * s2 + _FZ * c2
            calf.append((q2, math.atan2(wz, wx), (q2 - g2) ** 2))
    best: tuple[float, float, float] | None = None
    best_cost = math.inf
    az_abs = math.sqrt(az2)
    hip_dir = math.atan2(rz, ry)
    for az in (-az_abs, az_abs):
        q0 = _wrap_into_range(hip_dir - math.atan2(az, d), r_hip[0], r_hip[1], g0)
        if q0 is None:
            continue
        cost0 = (q0 - g0) ** 2
        thigh_dir = math.atan2(az, rx)
        for q2, w_dir, cost2 in calf:
            q1 = _wrap_into_range(w_dir - thigh_dir, r_thigh[0], r_thigh[1], g1)
            if q1 is None:
                continue
            cost = cost0 + (q1 - g1) ** 2 + cost2
            if cost < best_cost:
                best, best_cost = (q0, q1, q2), cost
    if best is None:
        raise KinematicsError(f"{_where(leg, p_foot_base)}: every solution is outside the joint ranges")
    return np.array(best)


__all__ = [
    "IK_BAD_INPUT",
    "IK_NEAR_AXIS",
    "IK_NOT_FINITE",
    "IK_OK",
    "IK_OUT_OF_RANGE",
    "IK_OUT_OF_REACH",
    "KinematicsError",
    "feet_jacobians_base",
    "feet_kinematics_base",
    "feet_positions_base",
    "foot_jacobian_base",
    "foot_position_base",
    "ik_error",
    "k_swing_ik",
    "leg_ik",
]
