"""The leg-odometry Kalman filter on filterpy: the reference for :mod:`estimator.kf`.

This is the estimator as it ran on the control path until its per-tick work was compiled
(:class:`estimator.kf.LegKalmanEstimator`): the same state, model and interface, with
``filterpy.kalman.KalmanFilter`` holding x, P, F, B, Q and running ``predict`` and ``update``
(Joseph form), per-contact-set H, R and index tables precomputed (``_ContactSet``), filterpy's
``inv`` hook on LAPACK's gesv (:func:`go2.gesv.inv`), and :meth:`FilterpyLegKalmanEstimator.prepare_next`
doing the measurement-free half of the next update ahead. The controller does not import it;
the tests compare the compiled filter with it (``tests/test_kf_compiled.py``) and it keeps the
old path callable for A/B timing.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from estimator.config import EstimatorConfig, EstimatorError
from estimator.filterpy_lean import kalman_filter_class
from estimator.kf import (
    N_X,
    Estimate,
    EstimatorState,
    LegKinematics,
    _default_kinematics,
    _read_only,
    _shaped,
    _stance_base_velocity_into,
    _transition,
    quat_to_rotation,
)
from go2 import gesv
from go2.constants import CONTROL_DT, GRAVITY, N_LEGS, N_MOTORS

KalmanFilter = kalman_filter_class()  # filterpy's, without scipy.stats (estimator.filterpy_lean)
_G_WORLD = np.array([0.0, 0.0, -GRAVITY])
_I3 = np.eye(3)
#: The estimator's per-tick feet buffer (25,) holds R·p_foot_base (4 × 3), the base velocity each
#: foot implies (4 × 3) and, at this index, a constant 0; measurement vectors and the swing-foot
#: re-initialisation are gathered from it with precomputed indices (``_ContactSet``).
_FEET_ZERO = 2 * 3 * N_LEGS


class _ContactSet(NamedTuple):
    """Everything about one set of stance feet that does not change from tick to tick.

    Measurement update (None when no foot is in stance):

    - H: measurement matrix (n_z, 18); R: its diagonal covariance (n_z, n_z).
    - z_index: (n_z, 1) indices into the per-tick feet buffer (see ``_FEET_ZERO``) that gather
      the measurement vector z in the row order of H.

    Swing-foot re-initialisation, x ← M x + b, P ← M P Mᵀ + D, with M the selection that
    replaces each swing foot's rows by the base position's (None when every foot is in stance):

    - reinit_rows: M as row indices into x, (18, 1).
    - reinit_index: M P Mᵀ as flat indices into P, (18, 18).
    - reinit_noise: D, the foot measurement noise on the swing feet's diagonal, (18, 18).
    - reinit_offset: b as indices into the per-tick feet buffer, (18, 1): a swing foot's rows
      gather its R·p_foot_base, every other row the buffer's constant zero.

    Attributes:
        contact: the contact flags (4,) bool, read-only (hand out copies).
    """

    contact: np.ndarray
    H: np.ndarray | None
    R: np.ndarray | None
    z_index: np.ndarray | None
    reinit_rows: np.ndarray | None
    reinit_index: np.ndarray | None
    reinit_noise: np.ndarray | None
    reinit_offset: np.ndarray | None


def _contact_set(mask: int, cfg: EstimatorConfig) -> _ContactSet:
    """The :class:`_ContactSet` of the feet whose bits are set in ``mask`` (bit i = foot i).

    H's rows: the stance feet's positions (3 each, foot order), then, with
    ``cfg.use_velocity_meas``, the base velocity each stance foot implies (3 each).
    """
    contact = _read_only(np.array([bool(mask >> i & 1) for i in range(N_LEGS)]))
    stance = np.flatnonzero(contact)
    swing = np.flatnonzero(~contact)
    H = R = z_index = None
    if stance.size:
        m = stance.size
        use_vel = cfg.use_velocity_meas
        n_z = 3 * m * (2 if use_vel else 1)
        H = np.zeros((n_z, N_X))
        r_diag = np.full(n_z, cfg.foot_meas_noise**2)
        z_index = np.empty((n_z, 1), dtype=np.intp)
        for k, i in enumerate(stance):
            rows = slice(3 * k, 3 * k + 3)
            H[rows, 0:3] = -_I3
            H[rows, 6 + 3 * i : 9 + 3 * i] = _I3
            z_index[rows, 0] = range(3 * i, 3 * i + 3)
            if use_vel:
                rows = slice(3 * (m + k), 3 * (m + k) + 3)
                H[rows, 3:6] = _I3
                r_diag[rows] = cfg.vel_meas_noise**2
                z_index[rows, 0] = range(3 * (N_LEGS + i), 3 * (N_LEGS + i) + 3)
        R = np.diag(r_diag)
    reinit_rows = reinit_index = reinit_noise = reinit_offset = None
    if swing.size:
        sel = np.arange(N_X)
        offset = np.full(N_X, _FEET_ZERO)
        noise_diag = np.zeros(N_X)
        for i in swing:
            rows = slice(6 + 3 * i, 9 + 3 * i)
            sel[rows] = range(3)
            offset[rows] = range(3 * i, 3 * i + 3)
            noise_diag[rows] = cfg.foot_meas_noise**2
        reinit_rows = sel.reshape(N_X, 1)
        reinit_index = sel[:, None] * N_X + sel[None, :]
        reinit_noise = np.diag(noise_diag)
        reinit_offset = offset.reshape(N_X, 1)
    return _ContactSet(contact, H, R, z_index, reinit_rows, reinit_index, reinit_noise, reinit_offset)


class _Prepared(NamedTuple):
    """The measurement-free half of the next update (:meth:`FilterpyLegKalmanEstimator.prepare_next`).

    mask: the contact set it assumed; Fx: F·x; K: the gain; P_post: P after predict and
    correction; P_next: after the swing feet's re-initialisation too. The filter's own x and P
    stay as the last update left them, so a step it was not prepared for just ignores it.
    """

    mask: int
    Fx: np.ndarray
    K: np.ndarray | None
    P_post: np.ndarray
    P_next: np.ndarray


class FilterpyLegKalmanEstimator:
    """Base position and velocity from IMU and leg odometry on filterpy (the module docstring;
    the model is :mod:`estimator.kf`'s).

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
        # F, B, Q of the nominal period live in the filter; predict() uses them unless told otherwise.
        self._kf = KalmanFilter(dim_x=N_X, dim_z=3, dim_u=3)
        self._kf.F, self._kf.B, self._kf.Q = _transition(self.dt, cfg)
        self._kf.inv = gesv.inv
        self._contact_sets = tuple(_contact_set(mask, cfg) for mask in range(1 << N_LEGS))
        self._contact_mask = 0  # contact flags as bits: bit i = foot i in stance
        self._t: float | None = None
        self._w_filt: np.ndarray | None = None
        self._initialized = False
        # Per-tick work buffers (contents are never handed out).
        self._inputs = np.empty(2 * N_MOTORS + 4 + 3 + 3 + N_LEGS)  # everything update() checks
        self._inputs_finite = np.empty(self._inputs.shape, dtype=bool)
        # The feet buffer (see _FEET_ZERO) and a view of its first 24 values as (2, 4, 3).
        self._feet_flat = np.zeros(_FEET_ZERO + 1)
        self._feet_meas = self._feet_flat[:_FEET_ZERO].reshape(2, N_LEGS, 3)
        self._prepared: _Prepared | None = None  # see prepare_next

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
        x = np.zeros(N_X)
        x[0:3] = p0
        x[6:] = (p0 + p_feet_rel).ravel()
        P = np.zeros((N_X, N_X))
        P[0:3, 0:3] = self.cfg.initial_pos_std**2 * _I3
        P[3:6, 3:6] = self.cfg.initial_vel_std**2 * _I3
        self._kf.x = x.reshape(N_X, 1)
        self._kf.P = P
        self._feet_meas[0] = p_feet_rel
        self._reinit_swing_feet(self._contact_sets[0])
        self._contact_mask = 0
        self._t = None
        self._w_filt = None
        self._initialized = True
        self._prepared = None

    def _reinit_swing_feet(self, cs: _ContactSet, prep: _Prepared | None = None) -> None:
        """Each swing foot's state ← p_base + R·p_foot_base, its covariance that of p_base plus
        the foot measurement noise (and its cross-covariances those of p_base).

        R·p_foot_base is read from the feet buffer (``self._feet_meas[0]``), which must be current.
        With ``prep`` the covariance is the one :meth:`prepare_next` made.
        """
        kf = self._kf
        kf.x = kf.x.take(cs.reinit_rows) + self._feet_flat.take(cs.reinit_offset)
        kf.P = prep.P_next if prep is not None else kf.P.take(cs.reinit_index) + cs.reinit_noise

    # ----------------------------------------------------------------------------------------
    @property
    def state(self) -> EstimatorState:
        """The filter memory (copies)."""
        if not self._initialized:
            raise EstimatorError("state: the filter has not been reset; call reset(q, quat) first")
        return EstimatorState(
            t=self._t,
            x=self._kf.x[:, 0].copy(),
            P=self._kf.P.copy(),
            contact=self._contact_sets[self._contact_mask].contact.copy(),
            w_filt=None if self._w_filt is None else self._w_filt.copy(),
        )

    @state.setter
    def state(self, s: EstimatorState) -> None:
        x = _shaped("state.x", s.x, (N_X,))
        P = _shaped("state.P", s.P, (N_X, N_X))
        contact = np.asarray(s.contact, dtype=bool)
        if contact.shape != (N_LEGS,):
            raise EstimatorError(f"state.contact: shape {contact.shape} is not allowed; use ({N_LEGS},)")
        self._kf.x = x.reshape(N_X, 1).copy()
        self._kf.P = P.copy()
        self._contact_mask = sum(1 << i for i in range(N_LEGS) if contact[i])
        self._t = None if s.t is None else float(s.t)
        self._w_filt = None if s.w_filt is None else _shaped("state.w_filt", s.w_filt, (3,)).copy()
        self._initialized = True
        self._prepared = None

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
        q = _shaped("q", q, (N_MOTORS,))
        dq = _shaped("dq", dq, (N_MOTORS,))
        quat = _shaped("quat", quat, (4,))
        gyro = _shaped("gyro", gyro, (3,))
        acc = _shaped("acc", acc, (3,))
        foot_force = _shaped("foot_force", foot_force, (N_LEGS,))
        # One finiteness check over all inputs, gathered into a preallocated buffer.
        np.concatenate((q, dq, quat, gyro, acc, foot_force), out=self._inputs)
        np.isfinite(self._inputs, out=self._inputs_finite)
        if np.count_nonzero(self._inputs_finite) != self._inputs.size:
            raise EstimatorError("update: a non-finite input is not allowed; every value must be finite")

        t = float(t)
        if self._t is None:
            dt = self.dt
        else:
            dt = t - self._t
            if not 0.0 < dt <= self.cfg.max_dt:
                raise EstimatorError(
                    f"t: step {dt!r} s from {self._t!r} is not allowed; use 0 < step <= {self.cfg.max_dt}"
                )
        self._t = t

        R = quat_to_rotation(quat)
        quat_unit = quat / math.sqrt(quat.dot(quat))
        w_base = self._filter_gyro(gyro, dt)

        kf = self._kf
        u = (R.dot(acc) + _G_WORLD).reshape(3, 1)
        mask = self._update_contact(foot_force)
        cs = self._contact_sets[mask]
        prep, self._prepared = self._prepared, None
        nominal = abs(dt - self.dt) <= 1e-9
        if prep is not None and not (nominal and prep.mask == mask):
            prep = None  # not the step it was prepared for: run in full
        # Predict with the world acceleration as input (F, B, Q set in the filter for dt = self.dt).
        if prep is not None:
            kf.x = prep.Fx + kf.B.dot(u)  # predict's ``dot(F, x) + dot(B, u)``, F·x done beforehand
        elif not nominal:
            F, B, Q = _transition(dt, self.cfg)
            kf.predict(u=u, B=B, F=F, Q=Q)
        else:
            kf.predict(u=u)

        # Kinematics, then the correction.
        p_feet_base = self.kin.feet_positions_base(q)
        np.dot(p_feet_base, R.T, out=self._feet_meas[0])  # R·p_foot_base (4, 3)
        if cs.H is not None:
            self._correct(cs, p_feet_base, q, dq, R, w_base, prep)
        if cs.reinit_rows is not None:
            self._reinit_swing_feet(cs, prep)

        x = kf.x[:, 0].copy()  # one fresh array; the Estimate's vectors are views of it
        return Estimate(
            t=t,
            p_base_world=x[0:3],
            v_base_world=x[3:6],
            R_world_base=R,
            quat_wxyz=quat_unit,
            w_base=w_base,
            contact=cs.contact.copy(),
            p_feet_world=x[6:].reshape(N_LEGS, 3),
        )

    def prepare_next(self) -> bool:
        """Do now the part of the next :meth:`update` that needs no measurement; returns whether
        it did (not before the first update).

        A Kalman filter's covariance and gain do not depend on the measurements: filterpy's
        ``predict`` (without input) gives F·x and P⁻ = F P Fᵀ + Q, and its ``update`` with a zero
        innovation gives K and the corrected P, for the contact set of this update and the
        nominal period. A control loop calls this once its command is out; the next update then
        only applies predict's input term and K to its innovation (~70 µs less on the way from
        a state to its command, measured on this project's machine). If that update has another
        contact set or period, it ignores this and runs in full. Either way the results are those
        of the plain update, bit for bit (the same operations in the same order)."""
        if not self._initialized or self._t is None:
            return False
        kf = self._kf
        mask = self._contact_mask
        cs = self._contact_sets[mask]
        x0, P0 = kf.x, kf.P
        kf.predict()  # no input: x = F·x; P⁻ = F P Fᵀ + Q
        Fx = kf.x
        K = None
        if cs.H is not None:
            kf.R = cs.R
            try:
                kf.update(cs.H.dot(Fx), H=cs.H)  # zero innovation: x stays F·x; K and P are set
            except np.linalg.LinAlgError:
                kf.x, kf.P = x0, P0
                return False  # the update itself will report it
            K = kf.K
        P_post = kf.P
        P_next = P_post.take(cs.reinit_index) + cs.reinit_noise if cs.reinit_rows is not None else P_post
        kf.x, kf.P = x0, P0  # the filter stays as the last update left it until the next one
        self._prepared = _Prepared(mask, Fx, K, P_post, P_next)
        return True

    def _update_contact(self, foot_force: np.ndarray) -> int:
        """Advance the contact hysteresis (as :func:`contact_hysteresis`); the new flags as bits."""
        on, off = self.cfg.contact_on_n, self.cfg.contact_off_n
        prev = self._contact_mask
        mask = 0
        for i, f in enumerate(foot_force.tolist()):
            if (f >= off) if prev >> i & 1 else (f > on):
                mask |= 1 << i
        self._contact_mask = mask
        return mask

    def _filter_gyro(self, gyro: np.ndarray, dt: float) -> np.ndarray:
        """The body angular velocity to use (a fresh array): gyro, low-passed if configured."""
        fc = self.cfg.gyro_lpf_hz
        if fc <= 0.0:
            return gyro.copy()
        if self._w_filt is None:
            self._w_filt = gyro.copy()
        else:
            alpha = dt / (dt + 1.0 / (2.0 * math.pi * fc))
            self._w_filt = self._w_filt + alpha * (gyro - self._w_filt)
        return self._w_filt.copy()

    def _correct(
        self,
        cs: _ContactSet,
        p_feet_base: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
        R: np.ndarray,
        w_base: np.ndarray,
        prep: _Prepared | None = None,
    ) -> None:
        """Measurement update with the stance feet's positions (and velocities).

        ``self._feet_meas[0]`` already holds R·p_foot_base of all four feet; the velocities go
        into ``self._feet_meas[1]`` and z is gathered from the feet buffer with ``cs.z_index``.
        """
        if self.cfg.use_velocity_meas:
            J = self.kin.feet_jacobians_base(q)  # (4, 3, 3)
            _stance_base_velocity_into(self._feet_meas[1], R, w_base, p_feet_base, J, dq.reshape(N_LEGS, 3))
        z = self._feet_flat.take(cs.z_index)  # (n_z, 1), a fresh array
        kf = self._kf
        if prep is not None:
            # filterpy's update with the gain it computed beforehand (prepare_next): the same
            # ``y = z − H·x`` and ``x + K·y``, and the covariance it left then.
            kf.y = z - cs.H.dot(kf.x)
            kf.x = kf.x + prep.K.dot(kf.y)
            kf.z = z
            kf.P = prep.P_post
            return
        kf.R = cs.R  # set, not passed: update() then skips its scalar-R test
        try:
            kf.update(z, H=cs.H)
        except np.linalg.LinAlgError:
            raise EstimatorError("update: innovation covariance is singular; check noise config") from None
