"""Tests of the leg-odometry Kalman filter (``estimator.kf``) against trajectories with known truth.

Synthetic runs use a kinematics whose "joint angles" are the foot positions in the base frame
(J = I), so truth is exact by construction: feet are placed in the world, the base sways, and
q, q̇ and the IMU readings follow. One test runs the filter on MuJoCo data of the standing robot.
"""

from __future__ import annotations

import math
import timeit
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from estimator.config import EstimatorConfig, EstimatorError
from estimator.kf import (
    LegKalmanEstimator,
    contact_hysteresis,
    quat_to_rotation,
    rotation_log,
    stance_base_velocity,
)
from go2.constants import E_P, E_R, E_V, E_W, FOOT_RADIUS, GRAVITY

G_WORLD = np.array([0.0, 0.0, -GRAVITY])
DT = 0.002


class IdentityKinematics:
    """q (12,) is the four foot positions in the base frame; J = I."""

    def feet_positions_base(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, dtype=float).reshape(4, 3).copy()

    def feet_jacobians_base(self, q: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.eye(3), (4, 3, 3)).copy()


def hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


FEET_WORLD = np.array(  # sphere centres on flat ground at z = 0, interface order
    [[0.19, -0.14, FOOT_RADIUS], [0.19, 0.14, FOOT_RADIUS], [-0.19, -0.14, FOOT_RADIUS],
     [-0.19, 0.14, FOOT_RADIUS]]
)
AXIS = np.array([1.0, 0.6, 0.3]) / np.linalg.norm([1.0, 0.6, 0.3])


@dataclass
class Truth:
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    R: np.ndarray
    w: np.ndarray
    meas: list[dict] = field(default_factory=list)


def synthetic_run(
    T: float,
    seed: int = 0,
    acc_bias: np.ndarray | None = None,
    acc_noise: float = 0.05,
    gyro_noise: float = 0.002,
    q_noise: float = 2e-4,
    dq_noise: float = 0.01,
    force: Callable[[float], np.ndarray] | None = None,
    foot_world: Callable[[float], tuple[np.ndarray, np.ndarray]] | None = None,
) -> Truth:
    """A swaying base over fixed feet; IMU with noise and bias.

    force(t) -> (4,) foot normal forces [N] (default 60 N each);
    foot_world(t) -> ((4, 3) positions, (4, 3) velocities) to move feet (default fixed).
    """
    rng = np.random.default_rng(seed)
    bias = np.zeros(3) if acc_bias is None else acc_bias
    n = int(round(T / DT))
    ts = np.arange(n) * DT
    amp = np.array([0.03, 0.04, 0.01])
    om = 2 * np.pi * np.array([0.1, 0.15, 0.2])
    ph = np.array([0.0, 0.5, 1.0])
    th_amp, th_om = 0.08, 2 * np.pi * 0.25
    out = Truth(ts, np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3)))
    for k, t in enumerate(ts):
        p = np.array([0.0, 0.0, 0.28]) + amp * np.sin(om * t + ph)
        v = amp * om * np.cos(om * t + ph)
        a = -amp * om**2 * np.sin(om * t + ph)
        th = th_amp * math.sin(th_om * t)
        R = Rotation.from_rotvec(th * AXIS).as_matrix()
        w = th_amp * th_om * math.cos(th_om * t) * AXIS  # body = world for a fixed axis
        if foot_world is None:
            f, fd = FEET_WORLD, np.zeros((4, 3))
        else:
            f, fd = foot_world(t)
        p_b = (f - p) @ R  # rows R^T (f - p)
        dp_b = -(p_b @ hat(w).T) + (fd - v) @ R
        x, y, z, qw = Rotation.from_matrix(R).as_quat()
        out.p[k], out.v[k], out.R[k], out.w[k] = p, v, R, w
        out.meas.append(
            dict(
                t=float(t),
                q=p_b.ravel() + q_noise * rng.standard_normal(12),
                dq=dp_b.ravel() + dq_noise * rng.standard_normal(12),
                quat=np.array([qw, x, y, z]),
                gyro=w + gyro_noise * rng.standard_normal(3),
                acc=R.T @ (a - G_WORLD) + bias + acc_noise * rng.standard_normal(3),
                foot_force=np.full(4, 60.0) if force is None else force(t),
            )
        )
    return out


def run_filter(truth: Truth, cfg: EstimatorConfig | None = None, init_true: bool = True):
    est = LegKalmanEstimator(cfg or EstimatorConfig(), DT, kinematics=IdentityKinematics())
    m0 = truth.meas[0]
    est.reset(m0["q"], m0["quat"], truth.p[0] if init_true else None)
    return est, [est.update(**m) for m in truth.meas]


# ---------------------------------------------------------------------------------------------
def test_config_rejects_bad_values_with_field_name():
    with pytest.raises(EstimatorError, match="contact_off_n"):
        EstimatorConfig(contact_on_n=10.0, contact_off_n=10.0)
    with pytest.raises(EstimatorError, match="foot_meas_noise"):
        EstimatorConfig(foot_meas_noise=0.0)
    with pytest.raises(EstimatorError, match="accel_noise"):
        EstimatorConfig(accel_noise=float("nan"))
    with pytest.raises(EstimatorError, match="allowed: .*accel_noise"):
        EstimatorConfig.from_dict({"accel_nose": 1.0})
    assert EstimatorConfig.from_dict({"accel_noise": 0.3}).accel_noise == 0.3


def test_contact_hysteresis():
    on, off = 20.0, 10.0
    seq = [0.0, 15.0, 21.0, 15.0, 10.5, 9.0, 15.0, 25.0]
    want = [False, False, True, True, True, False, False, True]
    c = np.zeros(1, dtype=bool)
    got = []
    for f in seq:
        c = contact_hysteresis(c, np.array([f]), on, off)
        got.append(bool(c[0]))
    assert got == want


def test_drift_velocity_and_orientation_passthrough_20s():
    truth = synthetic_run(20.0, seed=1, acc_bias=np.array([0.05, -0.04, 0.06]))
    _, ests = run_filter(truth)
    p = np.array([e.p_base_world for e in ests])
    v = np.array([e.v_base_world for e in ests])
    drift = np.linalg.norm(p[-1] - truth.p[-1])
    err_max = np.abs(p - truth.p).max()
    v_rmse = math.sqrt(np.mean(np.sum((v - truth.v) ** 2, axis=1)))
    print(f"drift {drift * 1e3:.2f} mm, max |p err| {err_max * 1e3:.2f} mm, v RMSE {v_rmse:.4f} m/s")
    assert drift <= 0.02
    assert err_max <= 0.02
    assert v_rmse <= 0.05
    for e, m, R in zip(ests, truth.meas, truth.R, strict=True):
        np.testing.assert_array_equal(e.quat_wxyz, m["quat"] / np.linalg.norm(m["quat"]))
        np.testing.assert_allclose(e.R_world_base, R, atol=1e-12)
        np.testing.assert_array_equal(e.w_base, m["gyro"])
    assert all(e.contact.all() for e in ests)
    np.testing.assert_allclose(ests[-1].p_feet_world, FEET_WORLD, atol=0.02)


def test_reset_height_from_kinematics_and_as_vector_layout():
    truth = synthetic_run(0.1, seed=2, acc_noise=0.0, gyro_noise=0.0, q_noise=0.0, dq_noise=0.0)
    est, ests = run_filter(truth, init_true=False)
    # Feet sphere centres at z = radius ⇒ ground at 0 ⇒ the kinematic height is the true one.
    assert abs(ests[0].p_base_world[2] - truth.p[0, 2]) < 1e-3
    np.testing.assert_allclose(ests[0].p_base_world[:2], 0.0, atol=1e-3)
    e = ests[-1]
    vec = e.as_vector()
    assert vec.shape == (12,)
    np.testing.assert_array_equal(vec[E_P], e.p_base_world)
    np.testing.assert_array_equal(vec[E_V], e.v_base_world)
    np.testing.assert_allclose(Rotation.from_rotvec(vec[E_R]).as_matrix(), e.R_world_base, atol=1e-12)
    np.testing.assert_array_equal(vec[E_W], e.w_base)


def _lift_fr(t: float):
    """FR foot rises 5 cm (raised cosine) between 2 s and 4 s and comes back down."""
    f = FEET_WORLD.copy()
    fd = np.zeros((4, 3))
    if 2.0 <= t <= 4.0:
        s = (t - 2.0) / 2.0
        f[0, 2] += 0.025 * (1 - math.cos(2 * math.pi * s))
        fd[0, 2] = 0.025 * 2 * math.pi / 2.0 * math.sin(2 * math.pi * s)
    return f, fd


def test_lifted_foot_gives_no_measurement():
    def force(t):
        fr = 0.0 if 1.9 <= t <= 4.1 else 60.0
        return np.array([fr, 60.0, 60.0, 60.0])

    truth = synthetic_run(6.0, seed=3, force=force, foot_world=_lift_fr)
    _, ests = run_filter(truth)
    err = np.array([np.linalg.norm(e.p_base_world - p) for e, p in zip(ests, truth.p, strict=True)])
    lifted = (truth.t > 1.95) & (truth.t < 4.05)
    assert not any(e.contact[0] for e, lf in zip(ests, lifted, strict=True) if lf)
    assert ests[-1].contact.all()
    print(f"lift: max |p err| {err.max() * 1e3:.2f} mm")
    assert err.max() < 0.005
    # A swing foot's reported position is the kinematic one, i.e. its true height.
    k = int(np.argmin(np.abs(truth.t - 3.0)))
    assert abs(ests[k].p_feet_world[0, 2] - _lift_fr(3.0)[0][0, 2]) < 0.005

    # Contrast: the same motion with the foot wrongly reported in contact corrupts the base.
    truth_bad = synthetic_run(6.0, seed=3, foot_world=_lift_fr)
    _, ests_bad = run_filter(truth_bad)
    err_bad = max(np.linalg.norm(e.p_base_world - p) for e, p in zip(ests_bad, truth_bad.p, strict=True))
    assert err_bad > 2 * err.max()


def test_all_feet_in_air_half_second_predicts_only():
    def force(t):
        return np.zeros(4) if 3.0 <= t < 3.5 else np.full(4, 60.0)

    truth = synthetic_run(6.0, seed=4, acc_bias=np.array([0.05, 0.05, -0.05]), force=force)
    est, ests = run_filter(truth)
    air = (truth.t >= 3.0) & (truth.t < 3.5)
    assert not any(e.contact.any() for e, a in zip(ests, air, strict=True) if a)
    err = np.array([np.linalg.norm(e.p_base_world - p) for e, p in zip(ests, truth.p, strict=True)])
    verr = np.array([np.linalg.norm(e.v_base_world - v) for e, v in zip(ests, truth.v, strict=True)])
    print(f"air: max |p err| {err[air].max() * 1e3:.2f} mm, max |v err| {verr[air].max():.4f} m/s")
    assert np.isfinite(err).all()
    assert err[air].max() < 0.02
    assert verr[air].max() < 0.1
    assert verr[truth.t > 4.5].max() < 0.05  # recovered after landing
    P = est.state.P
    assert np.isfinite(P).all()
    np.testing.assert_allclose(P, P.T, atol=1e-15)
    assert np.linalg.eigvalsh(P).min() > 0.0


def test_state_restore_replays_identically():
    truth = synthetic_run(1.0, seed=5)
    est, _ = run_filter(truth)
    est2 = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    est.reset(truth.meas[0]["q"], truth.meas[0]["quat"], truth.p[0])
    for m in truth.meas[:200]:
        est.update(**m)
    saved = est.state
    a = [est.update(**m) for m in truth.meas[200:300]]
    est2.state = saved
    b = [est2.update(**m) for m in truth.meas[200:300]]
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.p_base_world, y.p_base_world)
        np.testing.assert_array_equal(x.v_base_world, y.v_base_world)
    np.testing.assert_array_equal(est.state.P, est2.state.P)


def test_bad_inputs_raise_one_line_errors():
    est = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    m = synthetic_run(0.01, seed=6).meas
    with pytest.raises(EstimatorError, match="state"):
        _ = est.state
    est.reset(m[0]["q"], m[0]["quat"])
    with pytest.raises(EstimatorError, match="q: shape"):
        est.update(**{**m[0], "q": np.zeros(11)})
    with pytest.raises(EstimatorError, match="non-finite"):
        est.update(**{**m[0], "acc": np.array([0.0, np.nan, 9.8])})
    est.update(**m[0])
    with pytest.raises(EstimatorError, match="t: step"):
        est.update(**{**m[1], "t": m[0]["t"]})
    with pytest.raises(EstimatorError, match="quat"):
        est.update(**{**m[1], "quat": np.zeros(4)})


def test_gyro_low_pass_reduces_noise_and_keeps_mean():
    cfg = EstimatorConfig(gyro_lpf_hz=10.0)
    truth = synthetic_run(2.0, seed=7, gyro_noise=0.02)
    _, ests = run_filter(truth, cfg)
    w = np.array([e.w_base for e in ests])[250:]
    raw = np.array([m["gyro"] for m in truth.meas])[250:]
    err_f = np.sqrt(np.mean((w - truth.w[250:]) ** 2))
    err_r = np.sqrt(np.mean((raw - truth.w[250:]) ** 2))
    assert err_f < 0.5 * err_r


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(lambda v: np.linalg.norm(v) > 0.1))
def test_quaternion_and_log_match_scipy(qv):
    q = np.array(qv)
    R = quat_to_rotation(q)
    R_ref = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-12)
    np.testing.assert_allclose(Rotation.from_rotvec(rotation_log(R)).as_matrix(), R, atol=1e-9)


def test_rotation_log_near_pi():
    for ang in (math.pi, math.pi - 1e-6, math.pi - 1e-3):
        rv = ang * AXIS
        R = Rotation.from_rotvec(rv).as_matrix()
        np.testing.assert_allclose(Rotation.from_rotvec(rotation_log(R)).as_matrix(), R, atol=1e-9)


def test_stance_velocity_relation_matches_truth():
    truth = synthetic_run(0.5, seed=8, acc_noise=0.0, gyro_noise=0.0, q_noise=0.0, dq_noise=0.0)
    for k in (0, 100, 200):
        m = truth.meas[k]
        for i in range(4):
            v = stance_base_velocity(truth.R[k], m["gyro"], m["q"][3 * i : 3 * i + 3], np.eye(3),
                                     m["dq"][3 * i : 3 * i + 3])
            np.testing.assert_allclose(v, truth.v[k], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# The per-tick fast path against the plain formulation of the same filter.


class ReferenceFilter:
    """The filter written plainly (fresh H and R each tick, filterpy's defaults, one foot at a time),
    as ``LegKalmanEstimator`` was before its per-tick work was precomputed."""

    def __init__(self, cfg: EstimatorConfig, kin, dt: float = DT):
        from filterpy.kalman import KalmanFilter

        from estimator.kf import _transition

        self.cfg, self.kin, self.dt = cfg, kin, dt
        self.kf = KalmanFilter(dim_x=18, dim_z=3, dim_u=3)
        self.F, self.B, self.Q = _transition(dt, cfg)
        self.contact = np.zeros(4, dtype=bool)
        self.t = None

    def reinit(self, i, p_rel):
        x, P = self.kf.x, self.kf.P
        s = slice(6 + 3 * i, 9 + 3 * i)
        x[s, 0] = x[0:3, 0] + p_rel
        P[s, :] = P[0:3, :]
        P[:, s] = P[:, 0:3]
        P[s, s] = P[0:3, 0:3] + self.cfg.foot_meas_noise**2 * np.eye(3)

    def reset(self, q, quat, p0):
        R = quat_to_rotation(quat)
        p_rel = self.kin.feet_positions_base(q) @ R.T
        x = np.zeros(18)
        x[0:3] = p0
        x[6:] = (p0 + p_rel).ravel()
        P = np.zeros((18, 18))
        P[0:3, 0:3] = self.cfg.initial_pos_std**2 * np.eye(3)
        P[3:6, 3:6] = self.cfg.initial_vel_std**2 * np.eye(3)
        self.kf.x, self.kf.P = x.reshape(18, 1), P
        for i in range(4):
            self.reinit(i, p_rel[i])

    def update(self, t, q, dq, quat, gyro, acc, foot_force):
        self.t = t
        R = quat_to_rotation(quat)
        self.kf.predict(u=(R @ acc + G_WORLD).reshape(3, 1), B=self.B, F=self.F, Q=self.Q)
        self.contact = contact_hysteresis(self.contact, foot_force, self.cfg.contact_on_n,
                                          self.cfg.contact_off_n)
        p_base = self.kin.feet_positions_base(q)
        p_rel = p_base @ R.T
        stance = np.flatnonzero(self.contact)
        m = stance.size
        if m:
            H = np.zeros((6 * m, 18))
            r = np.full(6 * m, self.cfg.foot_meas_noise**2)
            for k, i in enumerate(stance):
                H[3 * k : 3 * k + 3, 0:3] = -np.eye(3)
                H[3 * k : 3 * k + 3, 6 + 3 * i : 9 + 3 * i] = np.eye(3)
                H[3 * (m + k) : 3 * (m + k) + 3, 3:6] = np.eye(3)
                r[3 * (m + k) : 3 * (m + k) + 3] = self.cfg.vel_meas_noise**2
            v = stance_base_velocity(R, gyro, p_base, self.kin.feet_jacobians_base(q), dq.reshape(4, 3))
            z = np.concatenate((p_rel[stance].ravel(), v[stance].ravel()))
            self.kf.update(z.reshape(-1, 1), R=np.diag(r), H=H)
        for i in np.flatnonzero(~self.contact):
            self.reinit(int(i), p_rel[i])
        return self.kf.x[:, 0].copy()


def _stepping_force(t: float) -> np.ndarray:
    """Every contact set the filter meets in practice: all four, diagonal pairs, three, none."""
    phase = int(t / 0.05) % 6
    return [np.full(4, 60.0), np.array([60.0, 0.0, 0.0, 60.0]), np.array([0.0, 60.0, 60.0, 0.0]),
            np.array([60.0, 60.0, 0.0, 60.0]), np.zeros(4), np.array([15.0, 60.0, 60.0, 5.0])][phase]


def test_fast_path_matches_plain_formulation():
    truth = synthetic_run(1.2, seed=10, force=_stepping_force)
    est = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    ref = ReferenceFilter(EstimatorConfig(), IdentityKinematics())
    m0 = truth.meas[0]
    est.reset(m0["q"], m0["quat"], truth.p[0])
    ref.reset(m0["q"], m0["quat"], truth.p[0])
    seen = set()
    for m in truth.meas:
        e = est.update(**m)
        x_ref = ref.update(**m)
        seen.add(tuple(e.contact))
        np.testing.assert_array_equal(e.contact, ref.contact)
        np.testing.assert_allclose(e.p_base_world, x_ref[0:3], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(e.v_base_world, x_ref[3:6], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(e.p_feet_world, x_ref[6:].reshape(4, 3), rtol=1e-12, atol=1e-15)
    assert len(seen) >= 5
    np.testing.assert_allclose(est.state.P, ref.kf.P, rtol=1e-10, atol=1e-18)


def test_swing_feet_reinitialised_from_base_rows():
    truth = synthetic_run(0.3, seed=11, force=lambda t: np.array([0.0, 60.0, 60.0, 0.0]))
    est, ests = run_filter(truth)
    s = est.state
    e, q = ests[-1], truth.meas[-1]["q"]
    r = EstimatorConfig().foot_meas_noise ** 2
    swing_rows = np.r_[6:9, 15:18]
    other = np.setdiff1d(np.arange(18), swing_rows)
    for i in (0, 3):
        rows = slice(6 + 3 * i, 9 + 3 * i)
        np.testing.assert_allclose(s.x[rows], s.x[0:3] + e.R_world_base @ q[3 * i : 3 * i + 3], atol=1e-15)
        np.testing.assert_array_equal(s.P[rows][:, other], s.P[0:3][:, other])
        np.testing.assert_array_equal(s.P[:, rows][other], s.P[:, 0:3][other])
        np.testing.assert_array_equal(s.P[rows, rows], s.P[0:3, 0:3] + r * np.eye(3))
    np.testing.assert_array_equal(s.P[6:9, 15:18], s.P[0:3, 0:3])


def test_reset_after_running_uses_its_own_kinematics():
    truth = synthetic_run(0.1, seed=12)
    est, _ = run_filter(truth)
    q2 = truth.meas[0]["q"] + 0.01
    quat2 = np.array([0.99, 0.05, -0.03, 0.1])
    p0 = np.array([0.5, -0.2, 0.3])
    est.reset(q2, quat2, p0)
    x = est.state.x
    np.testing.assert_allclose(x[6:].reshape(4, 3), p0 + q2.reshape(4, 3) @ quat_to_rotation(quat2).T,
                               atol=1e-15)
    assert not est.state.contact.any()


def test_estimates_are_independent_of_the_filter():
    truth = synthetic_run(0.05, seed=13)
    est = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    e1 = est.update(**truth.meas[0])
    kept = {f: np.array(getattr(e1, f)) for f in ("p_base_world", "v_base_world", "R_world_base",
                                                 "quat_wxyz", "w_base", "contact", "p_feet_world")}
    e2 = est.update(**truth.meas[1])
    for f, v in kept.items():
        np.testing.assert_array_equal(getattr(e1, f), v)  # later ticks leave earlier estimates alone
    before = est.state
    for f in kept:
        getattr(e2, f)[...] = 0  # writable, and writing them does not touch the filter
    after = est.state
    np.testing.assert_array_equal(before.x, after.x)
    np.testing.assert_array_equal(before.P, after.P)
    np.testing.assert_array_equal(before.contact, after.contact)


def test_inputs_of_other_types_and_bad_shapes():
    truth = synthetic_run(0.01, seed=14)
    m = truth.meas
    a = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    b = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    for k in (0, 1):
        ea = a.update(**m[k])
        eb = b.update(**{name: (v.tolist() if isinstance(v, np.ndarray) else v) for name, v in m[k].items()})
        np.testing.assert_array_equal(ea.p_base_world, eb.p_base_world)
        np.testing.assert_array_equal(ea.v_base_world, eb.v_base_world)
    good = {**m[2], "foot_force": np.array([60, 60, 60, 60])}  # ints are fine
    a.update(**good)
    shapes = {"q": 12, "dq": 12, "quat": 4, "gyro": 3, "acc": 3, "foot_force": 4}
    for name, n in shapes.items():
        with pytest.raises(EstimatorError, match=f"^{name}: shape \\({n + 1},\\) is not allowed"):
            a.update(**{**m[3], name: np.zeros(n + 1)})
    for name in shapes:
        bad = np.array(m[3][name], dtype=float)
        bad[-1] = np.inf
        with pytest.raises(EstimatorError, match="non-finite"):
            a.update(**{**m[3], name: bad})


def test_update_time():
    truth = synthetic_run(0.2, seed=9)
    est, _ = run_filter(truth)
    ms = truth.meas
    it = iter(range(10**9))

    def tick():
        k = next(it)
        m = ms[k % len(ms)]
        est.update(m["t"] + 0.2 * (k // len(ms) + 1), m["q"], m["dq"], m["quat"], m["gyro"], m["acc"],
                   m["foot_force"])

    times = np.array(timeit.repeat(tick, number=1, repeat=2000)) * 1e6
    print(f"update (4 stance feet, identity kinematics): median {np.median(times):.1f} µs, "
          f"p99 {np.percentile(times, 99):.1f} µs")
    assert np.median(times) < 1000.0  # lenient: a shared machine; the report gives the figure


# ---------------------------------------------------------------------------------------------
def test_standing_robot_in_mujoco():
    mujoco = pytest.importorskip("mujoco")
    model_mod = pytest.importorskip("go2.model")
    kin = pytest.importorskip("go2.kinematics")
    from go2.constants import HOME_Q, STEPS_PER_TICK

    model = model_mod.build_robot()
    idx = model_mod.indices(model)
    data = mujoco.MjData(model)
    data.qpos[:] = model_mod.home_qpos(model, base_height=0.30)
    mujoco.mj_forward(model, data)

    def sensor(name):
        sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, name)
        a, d = model.sensor_adr[sid], model.sensor_dim[sid]
        return data.sensordata[a : a + d].copy()

    kp, kd = 60.0, 2.0
    base_a, dof_a = idx.base_qpos_adr, idx.base_dof_adr
    est = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=kin)
    errs, verrs = [], []
    # Drop from 0.30 m onto the floor and settle (1 s), then estimate for 2 s.
    for k in range(1500):
        for _ in range(STEPS_PER_TICK):
            q, dq = data.qpos[idx.qpos_adr], data.qvel[idx.dof_adr]
            data.ctrl[idx.actuator] = kp * (HOME_Q - q) - kd * dq
            mujoco.mj_step(model, data)
        q, dq = data.qpos[idx.qpos_adr].copy(), data.qvel[idx.dof_adr].copy()
        meas = dict(t=k * DT, q=q, dq=dq, quat=sensor("imu_quat"), gyro=sensor("imu_gyro"),
                    acc=sensor("imu_acc"), foot_force=data.sensordata[idx.foot_force_sensor_adr].copy())
        if k == 500:
            est.reset(q, meas["quat"])  # height from kinematics, x, y = 0
            p0_xy = data.qpos[base_a : base_a + 2].copy()
        if k >= 500:
            e = est.update(**meas)
            p_true = data.qpos[base_a : base_a + 3] - np.array([*p0_xy, 0.0])
            v_true = data.qvel[dof_a : dof_a + 3]
            errs.append(np.linalg.norm(e.p_base_world - p_true))
            verrs.append(np.linalg.norm(e.v_base_world - v_true))
            np.testing.assert_allclose(e.quat_wxyz * np.sign(e.quat_wxyz[0]),
                                       data.qpos[base_a + 3 : base_a + 7] * np.sign(data.qpos[base_a + 3]),
                                       atol=1e-6)  # sensors lag qpos by one 0.2 ms step
    print(f"mujoco standing: max |p err| {max(errs) * 1e3:.2f} mm, max |v err| {max(verrs):.4f} m/s, "
          f"contact {e.contact}, base z {data.qpos[base_a + 2]:.4f} m")
    assert e.contact.all()
    assert max(errs) < 0.01
    assert max(verrs) < 0.05


def test_filterpy_imported_without_scipy_stats_and_likelihood_still_works():
    """The controller's import path loads neither filterpy (its filter is compiled, estimator.kf)
    nor scipy.stats (44 MB); the filterpy reference (estimator.kf_filterpy) loads filterpy's
    KalmanFilter without scipy.stats, the class is filterpy's own, and a log-likelihood, if read,
    equals plain filterpy's."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "import controller.core\n"
        "assert not any(m.startswith('filterpy') for m in sys.modules), 'filterpy loaded'\n"
        "import estimator.kf_filterpy as k\n"
        "assert 'scipy.stats' not in sys.modules and 'scipy.ndimage' not in sys.modules, 'scipy.stats loaded'\n"
        "f = k.KalmanFilter(dim_x=2, dim_z=1); f.H = np.array([[1.0, 0.0]]); f.update(np.array([1.0]))\n"
        "ll = f.log_likelihood\n"
        "import filterpy, filterpy.kalman\n"
        "assert filterpy.kalman.KalmanFilter is k.KalmanFilter\n"
        "g = filterpy.kalman.KalmanFilter(dim_x=2, dim_z=1); g.H = f.H; g.update(np.array([1.0]))\n"
        "print(ll, g.log_likelihood)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    ll, ref = (float(v) for v in out.stdout.split())
    assert math.isfinite(ll) and ll == ref


def test_prepared_next_update_is_the_plain_update_bit_for_bit():
    # prepare_next does the measurement-free half of the next update ahead; every estimate and
    # the filter's x and P stay bit-identical to updates without it, through contact changes
    # (where the prepared step is not used), an off-nominal period, and a state set in between.
    truth = synthetic_run(1.2, seed=14, force=_stepping_force)
    plain = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    fast = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=IdentityKinematics())
    assert not fast.prepare_next()  # nothing to prepare before the first update
    used = ignored = 0
    t_shift = 0.0
    for k, m in enumerate(truth.meas):
        if k == 300:
            t_shift = 0.5 * DT  # one longer step: the prepared nominal step must be ignored
        m = {**m, "t": m["t"] + t_shift}
        if k == 450:
            s = plain.state
            plain.state = s
            fast.state = s  # setting the state drops a prepared step
        prep_mask = fast._prep_mask
        e_p, e_f = plain.update(**m), fast.update(**m)
        if prep_mask >= 0:
            if prep_mask == fast._contact_mask and k != 300:
                used += 1
            else:
                ignored += 1  # a contact change or the longer step
        for f in ("p_base_world", "v_base_world", "p_feet_world", "contact"):
            np.testing.assert_array_equal(getattr(e_f, f), getattr(e_p, f))
        np.testing.assert_array_equal(fast.state.P, plain.state.P)
        assert fast.prepare_next()
    assert used > 400 and ignored >= 5
