"""Linear leg-odometry Kalman filter for the Go2 base: position and velocity in the world frame.

The design follows the seed paper ("linear position-velocity Kalman filter") in the form of MIT
Cheetah's ``PositionVelocityEstimator``: orientation is not estimated but taken from the IMU
quaternion, which makes the translational model linear.

State (18): x = [p_base_world (3), v_base_world (3), p_foot_world FR, FL, RR, RL (4 × 3)].
The four feet are states (MIT's choice) so that a foot's stance position is learnt from its own
measurements instead of being latched once at touchdown; a stance foot is a random walk with a
small density ``foot_process_noise``.

- Input: world acceleration a = R·acc_body + g with g = (0, 0, −9.81) m/s², acc the
  accelerometer's specific force; p ← p + v·dt + a·dt²/2, v ← v + a·dt.
- Position measurement of a stance foot i: R·p_foot_base_i(q) = p_foot_world_i − p_base_world.
- Velocity measurement of a stance foot i (a stance foot does not move in the world):
  v_base_world = −R(ω × p_foot_base_i + J_i q̇_i), ω the body angular velocity.
- A foot in swing gives no measurement; after every update its state is re-initialised to the
  kinematic position p_base + R·p_foot_base with the matching covariance (rows of p, plus the
  measurement noise), so that at touchdown it starts where the leg says it is.

Contact comes from the foot normal force with hysteresis (:func:`contact_hysteresis`).
The filter estimates the **base** (trunk frame origin); the controller computes the whole-robot
CoM from this pose and the joint angles with its own model.

**The per-tick work is compiled.** filterpy's ``KalmanFilter`` (``predict``, then ``update`` in
Joseph form) is the reference formulation, kept callable in :mod:`estimator.kf_filterpy` and
compared with this one in ``tests/test_kf_compiled.py``. Here the same equations run in three
fixed-size numba kernels (``cache=True, nogil=True``, explicit signatures, so they are compiled,
or loaded from numba's cache, when this module is imported, never inside a tick) on arrays the
filter allocates once: the state x (18,), P (18, 18), the prepared step and the work buffers.

- ``_k_begin``: the inputs' finiteness, the quaternion → R, the gyro low-pass, the world
  acceleration input and the contact hysteresis.
- ``_k_prepare``: everything that needs no measurement. A Kalman filter's covariance and gain do
  not depend on the measurements, so for a contact set and a period: F·x, P⁻ = F P Fᵀ + Q,
  S = H P⁻ Hᵀ + R, K = P⁻ Hᵀ S⁻¹ (a Cholesky solve: S is symmetric positive definite),
  P = (I − K H) P⁻ (I − K H)ᵀ + K R Kᵀ (Joseph form, its upper triangle mirrored, so P is
  exactly symmetric) and the swing feet's re-initialisation of P. F, H and B are used through
  their structure (F = I + dt on the p-v block, H rows of ±1 on a foot and the base, B two
  diagonal blocks): their products are the gathers and differences that a dense product with
  those matrices computes, without the multiplications by 0 and 1.
- ``_k_apply``: the measurement half: x⁻ = F·x + B u, R·p_foot_base, the stance velocities,
  the innovation y = z − H x⁻, x = x⁻ + K y and the swing feet's re-initialisation of x.

:meth:`LegKalmanEstimator.prepare_next` (called by the controller once its command is out) runs
``_k_prepare`` for the present contact set and the nominal period; the next :meth:`update` then
runs ``_k_begin`` and ``_k_apply`` only, or ``_k_prepare`` first when the contact set or the
period changed. Both ways give bit-identical results (the same kernels on the same values).
Against filterpy the results agree to rounding: the compiled sums run in their own order (no
fast-math, no FMA contraction) where OpenBLAS blocks and vectorises its products, and the gain
comes from a Cholesky solve where filterpy inverts S by LU (gesv); the tests bound x to 1e-12 of
max(1, max|x|) and P to 1e-10 of its largest element, over thousands of random steps and
contact sets and a closed-loop run, where the measured differences are 1e-13 and 2e-14 at most.
The quaternion → R map and the gyro filter are the Python formulas' operations, bit for bit;
the unit quaternion divides by the square root of that same sum of squares (numpy's dot, which
the filterpy version used, may round its sum differently: ≤ 1 ulp apart).

Measured on this project's shared 2-core machine (heavily loaded), the filterpy version
(:class:`estimator.kf_filterpy.FilterpyLegKalmanEstimator`) → this one, median CPU time per call:
inside a replay of the 17 s lockstep balance logs (both filters side by side on every tick, the
leg kinematics' memo cleared before each so both pay its trig, ≈ 25 µs of the update), update
112-119 → 53-57 µs and prepare_next 93-95 → 27 µs; in a hot loop, update 37 → 16 µs (8 µs of it
the kinematics) and prepare_next 37 → 12 µs. The controller's state-to-command path is 50-70 µs
shorter per tick (paired replay), its commands unchanged bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numba import njit, types

from estimator.config import EstimatorConfig, EstimatorError
from go2.constants import CONTROL_DT, E_P, E_R, E_V, E_W, GRAVITY, N_E, N_LEGS, N_MOTORS

N_X = 6 + 3 * N_LEGS  #: filter state size: p, v, four feet
N_Z_MAX = 2 * 3 * N_LEGS  #: the most measurements of one update: position and velocity of four feet
_G_WORLD = np.array([0.0, 0.0, -GRAVITY])
_I3 = np.eye(3)
_F64 = np.dtype(np.float64)

class LegKinematics(Protocol):
    """What the filter needs from leg kinematics (``go2.kinematics`` satisfies it).

    A kinematics that also has ``feet_kinematics_base(q)``, returning both results of one
    evaluation as ``(positions, Jacobians)`` (``go2.kinematics`` does), is called through it."""

    def feet_positions_base(self, q: np.ndarray) -> np.ndarray:
        """Foot-sphere centres in the base frame [m], (4, 3), interface order, from q (12,) [rad]."""
        ...

    def feet_jacobians_base(self, q: np.ndarray) -> np.ndarray:
        """d p_foot_base / d q_leg [m/rad], (4, 3, 3), interface order."""
        ...


def _default_kinematics() -> LegKinematics:
    try:
        from go2 import kinematics  # noqa: PLC0415  (optional until that module exists)
    except ImportError as exc:
        raise EstimatorError(
            f"kinematics: go2.kinematics cannot be imported ({exc}); pass an object with "
            "feet_positions_base(q) and feet_jacobians_base(q)"
        ) from None
    return kinematics  # type: ignore[return-value]


def quat_to_rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix R_world_base (3, 3) from a quaternion w, x, y, z (normalised here)."""
    w, x, y, z = np.asarray(quat_wxyz, dtype=float).tolist()  # Python floats: cheaper arithmetic
    n2 = w * w + x * x + y * y + z * z
    if not n2 > 1e-12:
        norm = math.sqrt(max(n2, 0.0))
        raise EstimatorError(f"quat: norm {norm:.3g} is not allowed; use a unit quaternion")
    s = 2.0 / n2
    return np.array(  # row by row (a flat list is quicker to convert than nested ones)
        [
            1.0 - s * (y * y + z * z), s * (x * y - w * z), s * (x * z + w * y),
            s * (x * y + w * z), 1.0 - s * (x * x + z * z), s * (y * z - w * x),
            s * (x * z - w * y), s * (y * z + w * x), 1.0 - s * (x * x + y * y),
        ]
    ).reshape(3, 3)


def rotation_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector log(R)^∨ [rad], (3,), angle in [0, π]."""
    c = 0.5 * (np.trace(R) - 1.0)
    axis_sin = 0.5 * np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # sin θ · k
    s = float(np.linalg.norm(axis_sin))
    angle = math.atan2(s, c)  # well conditioned at 0 and π, unlike acos
    if angle < 1e-6:
        return axis_sin  # sin θ ≈ θ
    if angle < math.pi - 1e-3:
        return axis_sin * (angle / s)
    # Near π: (R + Rᵀ)/2 = c·I + (1 − c)·k kᵀ gives the axis k; the sign from R − Rᵀ.
    c = max(c, -1.0)
    kkt = (0.5 * (R + R.T) - c * _I3) / (1.0 - c)
    j = int(np.argmax(np.diag(kkt)))
    axis = kkt[:, j] / math.sqrt(max(kkt[j, j], 1e-300))
    axis /= np.linalg.norm(axis)
    if axis @ axis_sin < 0.0:
        axis = -axis
    return axis * angle


def contact_hysteresis(
    contact_prev: np.ndarray, foot_force: np.ndarray, on_n: float, off_n: float
) -> np.ndarray:
    """Contact flags (4,) bool: a swing foot lands when its force exceeds ``on_n`` [N]; a
    stance foot lifts when its force falls below ``off_n`` [N]; between the two it keeps its flag."""
    return np.where(contact_prev, foot_force >= off_n, foot_force > on_n)


def _hat(w: np.ndarray) -> np.ndarray:
    """Skew matrix [w]^ (3, 3): [w]^ p = w × p."""
    wx, wy, wz = np.asarray(w, dtype=float).tolist()
    return np.array([0.0, -wz, wy, wz, 0.0, -wx, -wy, wx, 0.0]).reshape(3, 3)


def stance_base_velocity(
    R_world_base: np.ndarray, w_base: np.ndarray, p_foot_base: np.ndarray, J_foot_base: np.ndarray,
    dq_leg: np.ndarray,
) -> np.ndarray:
    """Base velocity [m/s, world] implied by stationary stance feet: −R(ω × p_foot + J q̇).

    One foot or a stack of n feet (leading axis):

    Args:
        R_world_base: base orientation (3, 3).
        w_base: body angular velocity (3,) [rad/s].
        p_foot_base: foot positions in the base frame (3,) or (n, 3) [m].
        J_foot_base: their Jacobians d p_foot_base / d q_leg (3, 3) or (n, 3, 3) [m/rad].
        dq_leg: the legs' joint velocities (3,) or (n, 3) [rad/s].
    Returns:
        (3,) or (n, 3).
    """
    p_foot_base = np.asarray(p_foot_base, dtype=float)
    out = np.empty(p_foot_base.shape)
    _stance_base_velocity_into(
        out, np.asarray(R_world_base, dtype=float), w_base, p_foot_base,
        np.asarray(J_foot_base, dtype=float), np.asarray(dq_leg, dtype=float),
    )
    return out


def _stance_base_velocity_into(
    out: np.ndarray, R_world_base: np.ndarray, w_base: np.ndarray, p_foot_base: np.ndarray,
    J_foot_base: np.ndarray, dq_leg: np.ndarray,
) -> None:
    """:func:`stance_base_velocity` of float64 arrays, written into ``out`` (C-contiguous float64,
    the shape of ``p_foot_base``): the estimator's per-tick form, without a temporary result."""
    # ndarray.dot rather than @: the same BLAS products with less call overhead.
    v_foot_base = p_foot_base.dot(_hat(w_base).T)
    v_foot_base += (J_foot_base @ dq_leg[..., None])[..., 0]
    np.dot(v_foot_base, R_world_base.T, out=out)
    np.negative(out, out=out)


@dataclass(frozen=True)
class Estimate:
    """The filter's output for one tick.

    Attributes:
        t: time stamp [s].
        p_base_world: base (trunk frame origin) position [m], (3,).
        v_base_world: base velocity [m/s], world frame, (3,).
        R_world_base: base orientation, (3, 3).
        quat_wxyz: base orientation as a unit quaternion w, x, y, z, (4,).
        w_base: body angular velocity [rad/s], base frame, (3,).
        contact: contact flags, interface order FR, FL, RR, RL, (4,) bool.
        p_feet_world: foot-sphere centres [m], (4, 3): the filter's state for stance feet,
            the kinematic position p_base + R·p_foot_base for swing feet.
    """

    t: float
    p_base_world: np.ndarray
    v_base_world: np.ndarray
    R_world_base: np.ndarray
    quat_wxyz: np.ndarray
    w_base: np.ndarray
    contact: np.ndarray
    p_feet_world: np.ndarray

    def as_vector(self) -> np.ndarray:
        """12 values for logging, in the error-state layout of ``go2.constants``:
        [p_base_world (m), v_base_world (m/s), log(R_world_base)^∨ (rad, rotation vector),
        w_base (rad/s, body)]."""
        out = np.empty(N_E)
        out[E_P] = self.p_base_world
        out[E_V] = self.v_base_world
        out[E_R] = rotation_log(self.R_world_base)
        out[E_W] = self.w_base
        return out


@dataclass(frozen=True)
class EstimatorState:
    """The filter's memory, enough to log, replay and restore it (arrays are copies).

    Attributes:
        t: time of the last update [s], or None before the first update after a reset.
        x: filter state (18,): p_base_world, v_base_world, p_foot_world × 4 [m, m/s].
        P: its covariance (18, 18).
        contact: contact hysteresis flags (4,) bool.
        w_filt: low-passed gyro [rad/s] (3,), or None before the first sample.
    """

    t: float | None
    x: np.ndarray
    P: np.ndarray
    contact: np.ndarray
    w_filt: np.ndarray | None


def _shaped(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float64 array of ``shape``; a one-line error naming ``name`` otherwise.

    A float64 ndarray of the right shape (what the controller passes every tick) is returned as
    it is, without conversion or copy.
    """
    if type(value) is np.ndarray and value.dtype == _F64 and value.shape == shape:
        return value
    a = np.asarray(value, dtype=float)
    if a.shape != shape:
        raise EstimatorError(f"{name}: shape {a.shape} is not allowed; use {shape}")
    return a


def _read_only(a: np.ndarray) -> np.ndarray:
    """``a``, marked read-only (constants shared between ticks)."""
    a.flags.writeable = False
    return a


def _transition(dt: float, cfg: EstimatorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """F (18, 18), B (18, 3) and Q (18, 18) for period dt [s]; Q's foot blocks are the stance value."""
    F = np.eye(N_X)
    F[0:3, 3:6] = dt * _I3
    B = np.zeros((N_X, 3))
    B[0:3] = 0.5 * dt * dt * _I3
    B[3:6] = dt * _I3
    q_a = cfg.accel_noise**2
    Q = np.zeros((N_X, N_X))
    Q[0:3, 0:3] = (q_a * dt**3 / 3.0 + cfg.base_process_noise**2 * dt) * _I3
    Q[0:3, 3:6] = Q[3:6, 0:3] = q_a * dt**2 / 2.0 * _I3
    Q[3:6, 3:6] = q_a * dt * _I3
    Q[6:, 6:] = cfg.foot_process_noise**2 * dt * np.eye(3 * N_LEGS)
    return F, B, Q


class _Transition:
    """:func:`_transition` of one period in the form the kernels take: F's p-v entry, B's two
    diagonal values and Q (checked against the structure the kernels assume)."""

    __slots__ = ("f_pv", "b_p", "b_v", "Q")

    def __init__(self, dt: float, cfg: EstimatorConfig) -> None:
        F, B, Q = _transition(dt, cfg)
        self.f_pv, self.b_p, self.b_v = float(F[0, 3]), float(B[0, 0]), float(B[3, 0])
        F_s = np.eye(N_X)
        F_s[0:3, 3:6] = self.f_pv * _I3
        B_s = np.zeros((N_X, 3))
        B_s[0:3], B_s[3:6] = self.b_p * _I3, self.b_v * _I3
        if not (np.array_equal(F, F_s) and np.array_equal(B, B_s)):
            raise AssertionError("_transition: F or B lost the structure the compiled kernels assume")
        self.Q = _read_only(np.ascontiguousarray(Q))


# --- Contact sets ------------------------------------------------------------------------------
# A contact set is a 4-bit mask (bit i = foot i in stance). Its measurement rows: for the k-th
# stance foot i, position rows 3k + c (H = +1 at the foot's column 6 + 3i + c, −1 at the base's c)
# and, with velocity measurements, rows 3m + 3k + c (m stance feet; H = +1 at v's column 3 + c).
N_MASKS = 1 << N_LEGS
#: Stance feet in order, (16, 4), −1 past the mask's count; and the count, (16,).
_K_STANCE = np.full((N_MASKS, N_LEGS), -1, dtype=np.int64)
_K_N_STANCE = np.zeros(N_MASKS, dtype=np.int64)
#: H's +1 and −1 columns of each measurement row, (16, 24); −1 where a row has no −1 (velocity).
_K_H_PLUS = np.full((N_MASKS, N_Z_MAX), -1, dtype=np.int64)
_K_H_MINUS = np.full((N_MASKS, N_Z_MAX), -1, dtype=np.int64)
#: The swing feet's re-initialisation as a selection of x's rows, (16, 18): a swing foot's rows
#: take the base position's, every other row its own.
_K_SEL = np.tile(np.arange(N_X, dtype=np.int64), (N_MASKS, 1))
#: The contact flags of each mask, (4,) bool, read-only (hand out copies).
_CONTACT = tuple(_read_only(np.array([bool(mask >> i & 1) for i in range(N_LEGS)])) for mask in range(N_MASKS))
for _mask in range(N_MASKS):
    _stance = [i for i in range(N_LEGS) if _mask >> i & 1]
    _m = len(_stance)
    _K_N_STANCE[_mask] = _m
    for _k, _i in enumerate(_stance):
        _K_STANCE[_mask, _k] = _i
        for _c in range(3):
            _K_H_PLUS[_mask, 3 * _k + _c] = 6 + 3 * _i + _c
            _K_H_MINUS[_mask, 3 * _k + _c] = _c
            _K_H_PLUS[_mask, 3 * _m + 3 * _k + _c] = 3 + _c
    for _i in range(N_LEGS):
        if not _mask >> _i & 1:
            _K_SEL[_mask, 6 + 3 * _i : 9 + 3 * _i] = range(3)
del _mask, _stance, _m, _k, _i, _c

# --- Compiled kernels --------------------------------------------------------------------------
# Explicit signatures: numba compiles them (or loads them from its on-disk cache) when this module
# is imported and compiles nothing later (a call with other types raises TypeError). Inputs are
# read-only, any-layout float64 arrays (a C-contiguous or writable array converts to them);
# every other array is one the filter allocated, C-contiguous. The tables above are globals,
# frozen into the compiled code.
_RO1 = types.Array(types.float64, 1, "A", readonly=True)
_RO2 = types.Array(types.float64, 2, "A", readonly=True)
_RO3 = types.Array(types.float64, 3, "A", readonly=True)
_RC2 = types.Array(types.float64, 2, "C", readonly=True)
_F1 = types.float64[::1]
_F2 = types.float64[:, ::1]
_F3 = types.float64[:, :, ::1]
#: Layout of ``par`` (the configuration the kernels read) and of ``out`` (one update's results).
_PAR_R_POS, _PAR_R_VEL, _PAR_USE_VEL, _PAR_ON, _PAR_OFF, _PAR_LPF_HZ = range(6)
_N_PAR = 6
_OUT_X, _OUT_R, _OUT_QUAT, _OUT_W = 0, N_X, N_X + 9, N_X + 13
_N_OUT = N_X + 16
#: ``_k_begin``'s refusals (a contact mask, >= 0, otherwise).
_BAD_SHAPE, _BAD_INPUT, _BAD_STEP, _BAD_QUAT = -4, -1, -2, -3
_N_X = N_X  # as a compile-time constant of the kernels


@njit(types.boolean(_RO1), cache=True, nogil=True)
def _k_finite(a):  # type: ignore[no-untyped-def]
    for k in range(a.shape[0]):
        if not np.isfinite(a[k]):
            return False
    return True


@njit(
    types.int64(_RO1, _RO1, _RO1, _RO1, _RO1, _RO1, types.float64, types.boolean, types.int64, types.boolean,
                _F1, _F1, _F1, _F1),
    cache=True, nogil=True,
)
def _k_begin(q, dq, quat, gyro, acc, foot_force, dt, dt_ok, mask_prev, w_filt_set, par, w_filt, u, out):  # type: ignore[no-untyped-def]
    """Check the inputs, then the tick's measurement-independent values: R and the unit
    quaternion into ``out``, the body rate (low-passed in ``w_filt`` if configured) into ``out``,
    the world acceleration input into ``u``; returns the new contact mask, or a refusal (nothing
    changed): ``_BAD_SHAPE`` (an input of the wrong length), ``_BAD_INPUT`` (a non-finite
    value), ``_BAD_STEP`` (``dt_ok`` false), ``_BAD_QUAT`` (norm² <= 1e-12)."""
    if not (q.shape[0] == N_MOTORS and dq.shape[0] == N_MOTORS and quat.shape[0] == 4 and gyro.shape[0] == 3
            and acc.shape[0] == 3 and foot_force.shape[0] == N_LEGS):
        return _BAD_SHAPE
    if not (_k_finite(q) and _k_finite(dq) and _k_finite(quat) and _k_finite(gyro) and _k_finite(acc)
            and _k_finite(foot_force)):
        return _BAD_INPUT
    if not dt_ok:
        return _BAD_STEP
    # quat_to_rotation's arithmetic, operation for operation.
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    n2 = w * w + x * x + y * y + z * z
    if not n2 > 1e-12:
        return _BAD_QUAT
    s = 2.0 / n2
    r = _OUT_R
    out[r + 0] = 1.0 - s * (y * y + z * z)
    out[r + 1] = s * (x * y - w * z)
    out[r + 2] = s * (x * z + w * y)
    out[r + 3] = s * (x * y + w * z)
    out[r + 4] = 1.0 - s * (x * x + z * z)
    out[r + 5] = s * (y * z - w * x)
    out[r + 6] = s * (x * z - w * y)
    out[r + 7] = s * (y * z + w * x)
    out[r + 8] = 1.0 - s * (x * x + y * y)
    norm = math.sqrt(n2)
    for k in range(4):
        out[_OUT_QUAT + k] = quat[k] / norm
    # Body rate: the gyro, or its first-order low-pass (LegKalmanEstimator._filter_gyro's formula).
    fc = par[_PAR_LPF_HZ]
    if fc <= 0.0:
        for k in range(3):
            out[_OUT_W + k] = gyro[k]
    else:
        if w_filt_set:
            alpha = dt / (dt + 1.0 / (2.0 * math.pi * fc))
            for k in range(3):
                w_filt[k] = w_filt[k] + alpha * (gyro[k] - w_filt[k])
        else:
            for k in range(3):
                w_filt[k] = gyro[k]
        for k in range(3):
            out[_OUT_W + k] = w_filt[k]
    # World acceleration u = R·acc + g.
    for i in range(3):
        u[i] = (out[r + 3 * i] * acc[0] + out[r + 3 * i + 1] * acc[1] + out[r + 3 * i + 2] * acc[2]) + _G_WORLD[i]
    # Contact hysteresis (contact_hysteresis): a stance foot stays down while f >= off, a swing
    # foot lands when f > on.
    on, off = par[_PAR_ON], par[_PAR_OFF]
    mask = 0
    for i in range(N_LEGS):
        f = foot_force[i]
        if (f >= off) if (mask_prev >> i) & 1 else (f > on):
            mask |= 1 << i
    return mask


@njit(types.boolean(types.int64, types.float64, _RC2, _F1, _F1, _F2, _F1, _F2, _F2, _F3), cache=True, nogil=True)
def _k_prepare(mask, f_pv, Q, par, x, P, Fx, KT, P_next, W):  # type: ignore[no-untyped-def]
    """The measurement-free half of an update for contact set ``mask`` and the period whose F has
    p-v entry ``f_pv`` and noise ``Q``, from the filter's x and P (left unchanged): F·x into
    ``Fx``, the gain's transpose Kᵀ into ``KT`` (its first n_z rows), the corrected and
    re-initialised covariance into ``P_next``. ``W`` (6, 24, 24) is work space. False if S is not
    positive definite (nothing usable was written).

    Each sum runs over its terms in index order; the loops are arranged so that the innermost one
    runs along a row for independent results (numba vectorises those without reordering a sum)."""
    n = _N_X
    Pm, T, L, AT, AP, row = W[0], W[1], W[2], W[3], W[4], W[5]
    # Predict: Fx = F x; P⁻ = (F P) Fᵀ + Q, F = I + f_pv on rows 0..2, columns 3..5.
    for i in range(n):
        Fx[i] = x[i]
    for i in range(3):
        Fx[i] = x[i] + f_pv * x[3 + i]
    for i in range(n):
        for j in range(n):
            Pm[i, j] = P[i, j]
    for i in range(3):
        for j in range(n):
            Pm[i, j] = P[i, j] + f_pv * P[3 + i, j]
    for i in range(n):
        for j in range(3):
            Pm[i, j] = Pm[i, j] + f_pv * Pm[i, 3 + j]
        for j in range(n):
            Pm[i, j] = Pm[i, j] + Q[i, j]
    m = _K_N_STANCE[mask]
    n_pos = 3 * m
    n_z = 2 * n_pos if par[_PAR_USE_VEL] != 0.0 else n_pos
    r_pos, r_vel = par[_PAR_R_POS], par[_PAR_R_VEL]
    hp, hm = _K_H_PLUS[mask], _K_H_MINUS[mask]
    if n_z > 0:
        # T = (P⁻ Hᵀ)ᵀ (n_z, 18): T[r, a] is P⁻[a, hp[r]] − P⁻[a, hm[r]].
        for r in range(n_z):
            p, q = hp[r], hm[r]
            if q >= 0:
                for a in range(n):
                    T[r, a] = Pm[a, p] - Pm[a, q]
            else:
                for a in range(n):
                    T[r, a] = Pm[a, p]
        # S = H (P⁻ Hᵀ) + R, then its Cholesky factor L (lower triangle, in place).
        for r in range(n_z):
            p, q = hp[r], hm[r]
            if q >= 0:
                for c in range(n_z):
                    L[r, c] = T[c, p] - T[c, q]
            else:
                for c in range(n_z):
                    L[r, c] = T[c, p]
            L[r, r] = L[r, r] + (r_pos if r < n_pos else r_vel)
        for j in range(n_z):
            d = L[j, j]
            for k in range(j):
                d = d - L[j, k] * L[j, k]
            if not d > 0.0:
                return False
            d = math.sqrt(d)
            L[j, j] = d
            for i in range(j + 1, n_z):
                v = L[i, j]
                for k in range(j):
                    v = v - L[i, k] * L[j, k]
                L[i, j] = v / d
        # K = P⁻ Hᵀ S⁻¹, i.e. S Kᵀ = T: L W = T (forward), then Lᵀ Kᵀ = W (backward).
        for r in range(n_z):
            for a in range(n):
                KT[r, a] = T[r, a]
            for k in range(r):
                s = L[r, k]
                for a in range(n):
                    KT[r, a] = KT[r, a] - s * KT[k, a]
            d = L[r, r]
            for a in range(n):
                KT[r, a] = KT[r, a] / d
        for r in range(n_z - 1, -1, -1):
            for k in range(r + 1, n_z):
                s = L[k, r]
                for a in range(n):
                    KT[r, a] = KT[r, a] - s * KT[k, a]
            d = L[r, r]
            for a in range(n):
                KT[r, a] = KT[r, a] / d
        # Aᵀ = (I − K H)ᵀ: (K H)ᵀ's row j gathers the rows of Kᵀ whose H row has ±1 at column j.
        for j in range(n):
            for a in range(n):
                AT[j, a] = 0.0
        for r in range(n_z):
            p, q = hp[r], hm[r]
            for a in range(n):
                AT[p, a] = AT[p, a] + KT[r, a]
            if q >= 0:
                for a in range(n):
                    AT[q, a] = AT[q, a] - KT[r, a]
        for j in range(n):
            for a in range(n):
                AT[j, a] = (1.0 if a == j else 0.0) - AT[j, a]
        # A P⁻, row by row as sums of P⁻'s rows (A is the identity on the swing feet's columns).
        for a in range(n):
            for j in range(n):
                AP[a, j] = 0.0
            for k in range(n):
                s = AT[k, a]
                if s != 0.0:
                    for j in range(n):
                        AP[a, j] = AP[a, j] + s * Pm[k, j]
        # P = (A P⁻) Aᵀ + (K R) Kᵀ, row a from its upper triangle, mirrored; into P⁻ (no longer read).
        s1, s2 = row[0], row[1]
        for a in range(n):
            for b in range(n):
                s1[b] = 0.0
                s2[b] = 0.0
            for k in range(n):
                s = AP[a, k]
                for b in range(a, n):
                    s1[b] = s1[b] + s * AT[k, b]
            for r in range(n_z):
                s = KT[r, a] * (r_pos if r < n_pos else r_vel)
                for b in range(a, n):
                    s2[b] = s2[b] + s * KT[r, b]
            for b in range(a, n):
                v = s1[b] + s2[b]
                Pm[a, b] = v
                Pm[b, a] = v
    # Swing feet: P ← M P Mᵀ + D (M selects the base rows for a swing foot's; D its noise).
    sel = _K_SEL[mask]
    for a in range(n):
        for b in range(n):
            P_next[a, b] = Pm[sel[a], sel[b]]
    for i in range(N_LEGS):
        if not (mask >> i) & 1:
            for c in range(3):
                j = 6 + 3 * i + c
                P_next[j, j] = P_next[j, j] + r_pos
    return True


@njit(
    types.void(types.int64, types.float64, types.float64, _F1, _RO1, _RO2, _RO3, _F1, _F1, _F2, _F2, _F1, _F2,
               _F2, _F1),
    cache=True, nogil=True,
)
def _k_apply(mask, b_p, b_v, par, dq, p_feet_base, J, u, Fx, KT, P_next, x, P, feet, out):  # type: ignore[no-untyped-def]
    """The measurement half of an update prepared by ``_k_prepare`` (Fx, Kᵀ, P_next) for ``mask``:
    x⁻ = F·x + B u, the stance feet's measurements from ``p_feet_base`` (4, 3), ``J`` (4, 3, 3)
    and ``dq``, x = x⁻ + K (z − H x⁻), the swing feet re-initialised; P ← P_next; x into ``out``.
    ``feet`` (4, 24) is work space: R·p_foot_base, the implied base velocities, the innovation,
    K times it."""
    n = _N_X
    r0 = _OUT_R
    for i in range(n):
        x[i] = Fx[i]
    for i in range(3):
        x[i] = Fx[i] + b_p * u[i]
        x[3 + i] = Fx[3 + i] + b_v * u[i]
    # R·p_foot_base of the four feet (the swing feet's re-initialisation needs them too).
    for i in range(N_LEGS):
        p0, p1, p2 = p_feet_base[i, 0], p_feet_base[i, 1], p_feet_base[i, 2]
        for c in range(3):
            feet[0, 3 * i + c] = p0 * out[r0 + 3 * c] + p1 * out[r0 + 3 * c + 1] + p2 * out[r0 + 3 * c + 2]
    m = _K_N_STANCE[mask]
    n_pos = 3 * m
    use_vel = par[_PAR_USE_VEL] != 0.0
    n_z = 2 * n_pos if use_vel else n_pos
    if n_z > 0:
        y, ky = feet[2], feet[3]
        w0, w1, w2 = out[_OUT_W], out[_OUT_W + 1], out[_OUT_W + 2]
        for k in range(m):
            i = _K_STANCE[mask, k]
            for c in range(3):  # z − H x⁻ of the position rows
                y[3 * k + c] = feet[0, 3 * i + c] - (x[6 + 3 * i + c] - x[c])
            if use_vel:
                # −R(ω × p + J q̇) (stance_base_velocity), then z − H x⁻ of the velocity rows.
                p0, p1, p2 = p_feet_base[i, 0], p_feet_base[i, 1], p_feet_base[i, 2]
                d0, d1, d2 = dq[3 * i], dq[3 * i + 1], dq[3 * i + 2]
                v0 = (p1 * -w2 + p2 * w1) + (J[i, 0, 0] * d0 + J[i, 0, 1] * d1 + J[i, 0, 2] * d2)
                v1 = (p0 * w2 + p2 * -w0) + (J[i, 1, 0] * d0 + J[i, 1, 1] * d1 + J[i, 1, 2] * d2)
                v2 = (p0 * -w1 + p1 * w0) + (J[i, 2, 0] * d0 + J[i, 2, 1] * d1 + J[i, 2, 2] * d2)
                for c in range(3):
                    vb = -(v0 * out[r0 + 3 * c] + v1 * out[r0 + 3 * c + 1] + v2 * out[r0 + 3 * c + 2])
                    feet[1, 3 * i + c] = vb
                    y[n_pos + 3 * k + c] = vb - x[3 + c]
        for a in range(n):
            ky[a] = 0.0
        for r in range(n_z):
            s = y[r]
            for a in range(n):
                ky[a] = ky[a] + KT[r, a] * s
        for a in range(n):
            x[a] = x[a] + ky[a]
    for i in range(N_LEGS):
        if not (mask >> i) & 1:
            for c in range(3):
                x[6 + 3 * i + c] = x[c] + feet[0, 3 * i + c]
    for a in range(n):
        for b in range(n):
            P[a, b] = P_next[a, b]
        out[_OUT_X + a] = x[a]


class LegKalmanEstimator:
    """Base position and velocity from IMU and leg odometry (see the module docstring).

    Args:
        cfg: noise, contact and reset configuration.
        dt: nominal control period [s]; F, B, Q are precomputed for it.
        kinematics: leg kinematics (``feet_positions_base``, ``feet_jacobians_base``);
            ``go2.kinematics`` when None.
    """

    def __init__(self, cfg: EstimatorConfig, dt: float = CONTROL_DT, kinematics: LegKinematics | None = None):
        if not (isinstance(dt, int | float) and 0.0 < dt <= cfg.max_dt):
            raise EstimatorError(f"dt: {dt!r} is not allowed; use 0 < dt <= max_dt = {cfg.max_dt}")
        self.cfg = cfg
        self.dt = float(dt)
        self.kin: LegKinematics = kinematics if kinematics is not None else _default_kinematics()
        # Positions and Jacobians from one call where the kinematics offers it (go2.kinematics).
        self._kin_both = getattr(self.kin, "feet_kinematics_base", None)
        self._max_dt = float(cfg.max_dt)
        self._use_vel = bool(cfg.use_velocity_meas)
        self._nominal = _Transition(self.dt, cfg)
        par = np.zeros(_N_PAR)
        par[_PAR_R_POS] = cfg.foot_meas_noise**2
        par[_PAR_R_VEL] = cfg.vel_meas_noise**2
        par[_PAR_USE_VEL] = 1.0 if self._use_vel else 0.0
        par[_PAR_ON], par[_PAR_OFF] = cfg.contact_on_n, cfg.contact_off_n
        par[_PAR_LPF_HZ] = cfg.gyro_lpf_hz
        self._par = par
        # The filter's memory and every per-tick buffer, allocated once (contents never handed out).
        self._x = np.zeros(N_X)
        self._P = np.zeros((N_X, N_X))
        self._w_filt = np.zeros(3)
        self._w_filt_set = False  # whether _w_filt holds a sample (else the next gyro starts it)
        self._contact_mask = 0  # contact flags as bits: bit i = foot i in stance
        self._t: float | None = None
        self._initialized = False
        self._u = np.zeros(3)
        self._Fx = np.zeros(N_X)  # the prepared step (_k_prepare): F·x, Kᵀ, P_next
        self._KT = np.zeros((N_Z_MAX, N_X))  # Kᵀ
        self._P_next = np.zeros((N_X, N_X))
        self._prep_mask = -1  # the contact set the prepared step is for; -1: none (see prepare_next)
        self._work = np.zeros((6, N_Z_MAX, N_Z_MAX))
        self._feet = np.zeros((4, N_Z_MAX))
        self._no_jacobians = _read_only(np.zeros((N_LEGS, 3, 3)))  # when no velocity is measured
        self._warm_up()

    def _warm_up(self) -> None:
        """Call each kernel once on scratch values, before any tick: numba compiled them when the
        module was imported (explicit signatures); this runs their first calls here too."""
        z12, z4, z3 = np.zeros(N_MOTORS), np.zeros(4), np.zeros(3)
        out = np.zeros(_N_OUT)
        _k_begin(z12, z12, z4, z3, z3, z4, self.dt, True, 0, False, self._par, np.zeros(3), np.zeros(3), out)
        _k_prepare(N_MASKS - 1, self._nominal.f_pv, self._nominal.Q, self._par, np.zeros(N_X),
                   np.zeros((N_X, N_X)), self._Fx, self._KT, self._P_next, self._work)
        _k_apply(N_MASKS - 1, 0.0, 0.0, self._par, z12, np.zeros((N_LEGS, 3)), self._no_jacobians, z3, self._Fx,
                 self._KT, self._P_next, np.zeros(N_X), np.zeros((N_X, N_X)), self._feet, out)
        _k_finite(z3)

    # ----------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray, quat: np.ndarray, p_base_world_init: np.ndarray | None = None) -> None:
        """Start the filter from joint angles q (12,) [rad] and IMU quaternion (4,) w, x, y, z.

        Without ``p_base_world_init`` the base is at x = y = 0 and, with
        ``cfg.reset_from_kinematics``, at the height that puts the four foot-sphere centres on
        average at ``reset_ground_height + foot_radius``; otherwise at ``cfg.initial_height``.
        Velocity zero, all feet in swing until their forces say otherwise.
        """
        q = _shaped("q", q, (N_MOTORS,))
        R = quat_to_rotation(_shaped("quat", quat, (4,)))
        p_feet_rel = self.kin.feet_positions_base(q) @ R.T  # (4, 3) world-frame offsets
        if p_base_world_init is not None:
            p0 = _shaped("p_base_world_init", p_base_world_init, (3,)).copy()
        elif self.cfg.reset_from_kinematics:
            z_feet = self.cfg.reset_ground_height + self.cfg.foot_radius
            p0 = np.array([0.0, 0.0, z_feet - float(np.mean(p_feet_rel[:, 2]))])
        else:
            p0 = np.array([0.0, 0.0, self.cfg.initial_height])
        P = np.zeros((N_X, N_X))
        P[0:3, 0:3] = self.cfg.initial_pos_std**2 * _I3
        P[3:6, 3:6] = self.cfg.initial_vel_std**2 * _I3
        # Every foot in swing: its state p_base + R·p_foot_base, its covariance that of p_base
        # plus the foot measurement noise (as _k_prepare re-initialises a swing foot).
        sel = _K_SEL[0]
        self._x[:] = 0.0
        self._x[0:3] = p0
        self._x[6:] = (p0 + p_feet_rel).ravel()
        self._P[:] = P[np.ix_(sel, sel)]
        self._P[6:, 6:] += self.cfg.foot_meas_noise**2 * np.eye(3 * N_LEGS)
        self._contact_mask = 0
        self._t = None
        self._w_filt_set = False
        self._initialized = True
        self._prep_mask = -1

    # ----------------------------------------------------------------------------------------
    @property
    def state(self) -> EstimatorState:
        """The filter memory (copies)."""
        if not self._initialized:
            raise EstimatorError("state: the filter has not been reset; call reset(q, quat) first")
        return EstimatorState(
            t=self._t,
            x=self._x.copy(),
            P=self._P.copy(),
            contact=_CONTACT[self._contact_mask].copy(),
            w_filt=self._w_filt.copy() if self._w_filt_set else None,
        )

    @state.setter
    def state(self, s: EstimatorState) -> None:
        x = _shaped("state.x", s.x, (N_X,))
        P = _shaped("state.P", s.P, (N_X, N_X))
        contact = np.asarray(s.contact, dtype=bool)
        if contact.shape != (N_LEGS,):
            raise EstimatorError(f"state.contact: shape {contact.shape} is not allowed; use ({N_LEGS},)")
        w_filt = None if s.w_filt is None else _shaped("state.w_filt", s.w_filt, (3,))
        self._x[:] = x
        self._P[:] = P
        self._contact_mask = sum(1 << i for i in range(N_LEGS) if contact[i])
        self._t = None if s.t is None else float(s.t)
        self._w_filt_set = w_filt is not None
        if w_filt is not None:
            self._w_filt[:] = w_filt
        self._initialized = True
        self._prep_mask = -1

    # ----------------------------------------------------------------------------------------
    def update(
        self,
        t: float,
        q: np.ndarray,
        dq: np.ndarray,
        quat: np.ndarray,
        gyro: np.ndarray,
        acc: np.ndarray,
        foot_force: np.ndarray,
    ) -> Estimate:
        """One control tick: predict with the IMU, correct with the stance feet.

        Before any ``reset`` the first call resets from its own q and quat.

        Args:
            t: time stamp [s]; the step is t − t_previous (``dt`` on the first tick).
            q: joint angles (12,) [rad], interface order.
            dq: joint velocities (12,) [rad/s].
            quat: IMU orientation (4,) w, x, y, z (world ← base).
            gyro: body angular velocity (3,) [rad/s].
            acc: body specific force (3,) [m/s²] (≈ +9.81 up when at rest).
            foot_force: foot normal forces (4,) [N], interface order.
        """
        if not self._initialized:
            self.reset(q, quat)
        t = float(t)
        t_prev = self._t
        dt = self.dt if t_prev is None else t - t_prev
        dt_ok = t_prev is None or 0.0 < dt <= self._max_dt
        out = np.empty(_N_OUT)  # this tick's results; the Estimate's arrays are views of it
        try:  # float64 arrays (what the controller passes) go to the kernel as they are
            mask = _k_begin(q, dq, quat, gyro, acc, foot_force, dt, dt_ok, self._contact_mask, self._w_filt_set,
                            self._par, self._w_filt, self._u, out)
        except TypeError:  # anything else (lists, other dtypes, other ranks): converted, then checked
            mask = _BAD_SHAPE
        if mask == _BAD_SHAPE:
            q = _shaped("q", q, (N_MOTORS,))
            dq = _shaped("dq", dq, (N_MOTORS,))
            quat = _shaped("quat", quat, (4,))
            gyro = _shaped("gyro", gyro, (3,))
            acc = _shaped("acc", acc, (3,))
            foot_force = _shaped("foot_force", foot_force, (N_LEGS,))
            mask = _k_begin(q, dq, quat, gyro, acc, foot_force, dt, dt_ok, self._contact_mask, self._w_filt_set,
                            self._par, self._w_filt, self._u, out)
        if mask < 0:
            self._refuse(mask, t, dt, quat)
        self._t = t
        self._w_filt_set = self._par[_PAR_LPF_HZ] > 0.0
        self._contact_mask = mask
        nominal = abs(dt - self.dt) <= 1e-9
        tr = self._nominal
        if not (nominal and self._prep_mask == mask):  # no step prepared for this one: prepare it now
            if not nominal:  # a late state (rare): F, B, Q of this step, made now
                tr = _Transition(dt, self.cfg)
            if not _k_prepare(mask, tr.f_pv, tr.Q, self._par, self._x, self._P, self._Fx, self._KT, self._P_next,
                              self._work):
                self._prep_mask = -1
                raise EstimatorError("update: innovation covariance is singular; check noise config")
        self._prep_mask = -1
        if not (self._use_vel and mask):
            p_feet_base, J = self.kin.feet_positions_base(q), self._no_jacobians
        elif self._kin_both is not None:
            p_feet_base, J = self._kin_both(q)
        else:
            p_feet_base, J = self.kin.feet_positions_base(q), self.kin.feet_jacobians_base(q)
        p_feet_base = _shaped("kinematics positions", p_feet_base, (N_LEGS, 3))
        J = _shaped("kinematics Jacobians", J, (N_LEGS, 3, 3))
        _k_apply(mask, tr.b_p, tr.b_v, self._par, dq, p_feet_base, J, self._u, self._Fx, self._KT, self._P_next,
                 self._x, self._P, self._feet, out)
        return Estimate(
            t=t,
            p_base_world=out[0:3],
            v_base_world=out[3:6],
            R_world_base=out[_OUT_R:_OUT_QUAT].reshape(3, 3),
            quat_wxyz=out[_OUT_QUAT:_OUT_W],
            w_base=out[_OUT_W:_N_OUT],
            contact=_CONTACT[mask].copy(),
            p_feet_world=out[6:N_X].reshape(N_LEGS, 3),
        )

    def _refuse(self, code: int, t: float, dt: float, quat: np.ndarray) -> None:
        """Raise the one-line error of ``_k_begin``'s refusal ``code``."""
        if code == _BAD_INPUT:
            raise EstimatorError("update: a non-finite input is not allowed; every value must be finite")
        if code == _BAD_STEP:
            raise EstimatorError(
                f"t: step {dt!r} s from {self._t!r} is not allowed; use 0 < step <= {self.cfg.max_dt}"
            )
        self._t = t  # as the step was accepted before the quaternion was read
        quat_to_rotation(quat)  # raises the quaternion's error
        raise AssertionError(f"_k_begin: unknown refusal {code}")  # pragma: no cover

    def prepare_next(self) -> bool:
        """Do now the part of the next :meth:`update` that needs no measurement; returns whether
        it did (not before the first update).

        A Kalman filter's covariance and gain do not depend on the measurements: for the contact
        set of the last update and the nominal period, ``_k_prepare`` computes F·x, the gain and
        the next covariance (module docstring). A control loop calls this once its command is
        out; the next update then only applies the input and the gain to its innovation. If that
        update has another contact set or period, it prepares its own step instead. Either way
        the results are the same, bit for bit (the same kernel on the same values)."""
        if not self._initialized or self._t is None:
            return False
        tr = self._nominal
        mask = self._contact_mask
        ok = _k_prepare(mask, tr.f_pv, tr.Q, self._par, self._x, self._P, self._Fx, self._KT, self._P_next,
                        self._work)
        self._prep_mask = mask if ok else -1  # a failure: the update itself will report it
        return bool(ok)
