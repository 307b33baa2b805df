"""Closed-form leg kinematics (go2/kinematics.py) against MuJoCo on our own model."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from go2.constants import HOME_Q, JOINT_RANGE
from go2.kinematics import (
    KinematicsError,
    _wrap_into_range,
    feet_jacobians_base,
    feet_kinematics_base,
    feet_positions_base,
    foot_jacobian_base,
    foot_position_base,
    leg_ik,
)
from go2.model import build_robot, home_qpos, indices

N_SAMPLES = 60


@pytest.fixture(scope="module")
def mj():
    model = build_robot()
    return model, mujoco.MjData(model), indices(model)


def _random_q(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(JOINT_RANGE[:, 0], JOINT_RANGE[:, 1])


def _mujoco_feet(model, data, idx, q, rng):
    """Foot centres and Jacobians in the base frame from MuJoCo, with a random base pose."""
    data.qpos[:] = home_qpos(model)
    data.qpos[idx.qpos_adr] = q
    data.qpos[idx.base_qpos_adr : idx.base_qpos_adr + 3] = rng.normal(size=3)
    quat = rng.normal(size=4)
    data.qpos[idx.base_qpos_adr + 3 : idx.base_qpos_adr + 7] = quat / np.linalg.norm(quat)
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)
    r_wb = data.xmat[idx.base_body].reshape(3, 3)
    p_wb = data.xpos[idx.base_body]
    p, jac = np.empty((4, 3)), np.empty((4, 3, 3))
    jacp = np.zeros((3, model.nv))
    for leg in range(4):
        x_foot = data.geom_xpos[idx.foot_geom[leg]]
        p[leg] = r_wb.T @ (x_foot - p_wb)
        mujoco.mj_jac(model, data, jacp, None, x_foot, idx.foot_body[leg])
        jac[leg] = r_wb.T @ jacp[:, idx.dof_adr[3 * leg : 3 * leg + 3]]
    return p, jac


def test_fk_and_jacobians_match_mujoco(mj):
    model, data, idx = mj
    rng = np.random.default_rng(1)
    err_p = err_j = 0.0
    for _ in range(N_SAMPLES):
        q = _random_q(rng)
        p_mj, j_mj = _mujoco_feet(model, data, idx, q, rng)
        p, jac = feet_positions_base(q), feet_jacobians_base(q)
        err_p = max(err_p, np.abs(p - p_mj).max())
        err_j = max(err_j, np.abs(jac - j_mj).max())
        for leg in range(4):
            np.testing.assert_array_equal(foot_position_base(leg, q[3 * leg : 3 * leg + 3]), p[leg])
            np.testing.assert_array_equal(foot_jacobian_base(leg, q[3 * leg : 3 * leg + 3]), jac[leg])
    print(
        f"max |FK - MuJoCo| {err_p:.2e} m, max |J - mj_jac| {err_j:.2e} m/rad over {N_SAMPLES} configurations"
    )
    assert err_p < 1e-6
    assert err_j < 1e-6


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(N_SAMPLES):
        q = _random_q(rng)
        for leg in range(4):
            ql = q[3 * leg : 3 * leg + 3]
            jac = foot_jacobian_base(leg, ql)
            for k in range(3):
                dq = np.zeros(3)
                dq[k] = h
                col = (foot_position_base(leg, ql + dq) - foot_position_base(leg, ql - dq)) / (2 * h)
                np.testing.assert_allclose(jac[:, k], col, atol=1e-8)


def test_home_pose_feet_are_symmetric():
    p = feet_positions_base(HOME_Q)
    np.testing.assert_allclose(p[0] * [1, -1, 1], p[1], atol=1e-15)  # FR mirrors FL
    np.testing.assert_allclose(p[2] * [1, -1, 1], p[3], atol=1e-15)
    np.testing.assert_allclose(p[:, 2], p[0, 2], atol=1e-15)
    assert -0.28 < p[0, 2] < -0.25  # base ≈ 0.27 m above the foot-sphere bottoms


def test_ik_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(N_SAMPLES):
        q = _random_q(rng)
        for leg in range(4):
            ql = q[3 * leg : 3 * leg + 3]
            target = foot_position_base(leg, ql)
            q_ik = leg_ik(leg, target, q_guess=ql)
            np.testing.assert_allclose(q_ik, ql, atol=1e-8)
            # Any returned solution, whatever the guess, is in range and reaches the target.
            q_any = leg_ik(leg, target)
            assert np.all(q_any >= JOINT_RANGE[3 * leg : 3 * leg + 3, 0] - 1e-9)
            assert np.all(q_any <= JOINT_RANGE[3 * leg : 3 * leg + 3, 1] + 1e-9)
            np.testing.assert_allclose(foot_position_base(leg, q_any), target, atol=1e-9)


def test_ik_default_guess_gives_home_pose():
    p = feet_positions_base(HOME_Q)
    for leg in range(4):
        np.testing.assert_allclose(leg_ik(leg, p[leg]), HOME_Q[3 * leg : 3 * leg + 3], atol=1e-10)


def test_ik_raises_when_unreachable():
    p_home = feet_positions_base(HOME_Q)
    with pytest.raises(KinematicsError, match="outside reach"):
        leg_ik(0, p_home[0] + [0.0, 0.0, -0.3])  # too far below
    with pytest.raises(KinematicsError, match="hip axis"):
        leg_ik(1, np.array([0.1934, 0.0465, 0.0]))  # at the hip itself
    with pytest.raises(KinematicsError, match="joint ranges"):
        leg_ik(0, np.array([0.1934, -0.4, 0.0]))  # reachable only with the hip beyond ±60°
    with pytest.raises(KinematicsError, match="leg"):
        foot_position_base(4, HOME_Q[:3])
    with pytest.raises(KinematicsError, match="finite"):
        leg_ik(2, np.array([np.nan, 0.0, -0.2]))


def test_feet_kinematics_is_positions_and_jacobians_bit_for_bit():
    rng = np.random.default_rng(4)
    for _ in range(N_SAMPLES):
        q = _random_q(rng)
        p, jac = feet_kinematics_base(q)
        np.testing.assert_array_equal(p, feet_positions_base(q))
        np.testing.assert_array_equal(jac, feet_jacobians_base(q))
        assert p.shape == (4, 3) and jac.shape == (4, 3, 3)
        assert not np.shares_memory(p, feet_kinematics_base(q)[0])
    np.testing.assert_array_equal(feet_positions_base(list(HOME_Q)), feet_positions_base(HOME_Q))


def test_feet_memo_hands_out_fresh_arrays_and_follows_q():
    # The last evaluation is memoised (one tick asks three times for the same q): a caller that
    # changes its result must not change the next caller's, and a new q must be evaluated anew.
    rng = np.random.default_rng(5)
    q1, q2 = _random_q(rng), _random_q(rng)
    ref1 = np.array([foot_position_base(leg, q1[3 * leg : 3 * leg + 3]) for leg in range(4)])
    p = feet_positions_base(q1)
    p += 1.0
    J = feet_jacobians_base(q1)
    J[:] = 0.0
    np.testing.assert_array_equal(feet_positions_base(q1), ref1)
    assert np.any(feet_kinematics_base(q1)[1] != 0.0)
    q_buf = q1.copy()
    feet_positions_base(q_buf)
    q_buf[:] = q2  # the same array, new values
    ref2 = np.array([foot_position_base(leg, q2[3 * leg : 3 * leg + 3]) for leg in range(4)])
    np.testing.assert_array_equal(feet_positions_base(q_buf), ref2)


def _wrap_reference(angle: float, lo: float, hi: float, guess: float) -> float | None:
    """The range wrap without its fast path: search the three candidates."""
    best = None
    k0 = math.floor((lo - angle) / (2.0 * math.pi))
    for k in range(k0, k0 + 3):
        a = angle + k * (2.0 * math.pi)
        if lo - 1e-9 <= a <= hi + 1e-9 and (best is None or abs(a - guess) < abs(best - guess)):
            best = a
    return best


def test_wrap_into_range_fast_path_matches_the_search():
    rng = np.random.default_rng(5)
    ranges = [tuple(r) for r in JOINT_RANGE[:6]] + [(-4.0, 4.0), (-0.5, 0.5)]  # narrow and wide
    for lo, hi in ranges:
        for angle in list(rng.uniform(-4 * math.pi, 4 * math.pi, 400)) + [lo, hi, lo - 1e-9, hi + 1e-9, -0.0]:
            guess = float(rng.uniform(lo, hi))
            got, ref = _wrap_into_range(float(angle), lo, hi, guess), _wrap_reference(float(angle), lo, hi, guess)
            assert (got is None and ref is None) or (got is not None and ref is not None and got == ref)
