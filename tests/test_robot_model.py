"""The controller's robot model against MuJoCo's own quantities on random configurations."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from controller.robot_model import RobotModel, RobotModelError, stance_torques
from go2.constants import HOME_Q, TOTAL_MASS_FACTS
from go2.model import build_robot, indices

RNG = np.random.default_rng(7)


def _random_config(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "p": rng.normal(0.0, 0.2, 3) + np.array([0.0, 0.0, 0.3]),
        "quat": Rotation.from_rotvec(rng.normal(0.0, 0.3, 3)).as_quat(scalar_first=True),
        "v": rng.normal(0.0, 0.3, 3),
        "w": rng.normal(0.0, 0.5, 3),
        "q": HOME_Q + rng.normal(0.0, 0.25, 12),
        "dq": rng.normal(0.0, 1.0, 12),
    }


def _reference_data(c: dict[str, np.ndarray]) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """An independent model and data at the same configuration, through mj_forward."""
    m = build_robot()
    d = mujoco.MjData(m)
    idx = indices(m)
    a, va = idx.base_qpos_adr, idx.base_dof_adr
    d.qpos[a : a + 3] = c["p"]
    d.qpos[a + 3 : a + 7] = c["quat"]
    d.qpos[idx.qpos_adr] = c["q"]
    d.qvel[va : va + 3] = c["v"]
    d.qvel[va + 3 : va + 6] = c["w"]
    d.qvel[idx.dof_adr] = c["dq"]
    mujoco.mj_forward(m, d)
    return m, d


@pytest.fixture(scope="module")
def robot() -> RobotModel:
    return RobotModel()


@pytest.mark.parametrize("seed", range(5))
def test_com_mass_feet_bias_match_mujoco(robot: RobotModel, seed: int) -> None:
    c = _random_config(np.random.default_rng(seed))
    ms = robot.update(c["p"], c["quat"], c["v"], c["w"], c["q"], c["dq"])
    m, d = _reference_data(c)
    idx = indices(m)
    assert ms.mass_kg == pytest.approx(TOTAL_MASS_FACTS, abs=1e-3)
    np.testing.assert_allclose(ms.p_com_world, d.subtree_com[idx.base_body], atol=1e-12)
    np.testing.assert_allclose(ms.p_feet_world, d.geom_xpos[idx.foot_geom], atol=1e-12)
    radius = m.geom_size[idx.foot_geom, 0]
    np.testing.assert_allclose(ms.p_contact_world[:, 2], ms.p_feet_world[:, 2] - radius, atol=1e-15)
    np.testing.assert_allclose(ms.tau_bias, d.qfrc_bias[idx.dof_adr], atol=1e-10)
    np.testing.assert_allclose(ms.R_world_base, d.xmat[idx.base_body].reshape(3, 3), atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_composite_inertia_about_com(robot: RobotModel, seed: int) -> None:
    """Two independent checks: the sum of body inertias with the parallel-axis theorem, and the
    free joint's rotational block of the mass matrix (inertia about the base origin, body axes)."""
    c = _random_config(np.random.default_rng(100 + seed))
    ms = robot.update(c["p"], c["quat"], c["v"], c["w"], c["q"], c["dq"])
    m, d = _reference_data(c)
    com = ms.p_com_world
    I_sum = np.zeros((3, 3))
    for b in range(1, m.nbody):
        R = d.ximat[b].reshape(3, 3)
        r = d.xipos[b] - com
        I_sum += R @ np.diag(m.body_inertia[b]) @ R.T + m.body_mass[b] * (r @ r * np.eye(3) - np.outer(r, r))
    np.testing.assert_allclose(ms.I_com_world, I_sum, atol=1e-12)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    va = indices(m).base_dof_adr
    R = ms.R_world_base
    dd = com - ms.p_base_world
    I_origin = ms.I_com_world + ms.mass_kg * (dd @ dd * np.eye(3) - np.outer(dd, dd))
    np.testing.assert_allclose(R @ M[va + 3 : va + 6, va + 3 : va + 6] @ R.T, I_origin, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(ms.I_com_world) > 0.0)


def test_com_velocity_is_the_derivative_of_the_com(robot: RobotModel) -> None:
    c = _random_config(RNG)
    h = 1e-6
    ms = robot.update(c["p"], c["quat"], c["v"], c["w"], c["q"], c["dq"])
    # Advance the configuration by h along its velocity (world linear, body angular, joints).
    quat_next = (
        Rotation.from_quat(c["quat"], scalar_first=True) * Rotation.from_rotvec(c["w"] * h)
    ).as_quat(scalar_first=True)
    ms2 = robot.update(c["p"] + c["v"] * h, quat_next, c["v"], c["w"], c["q"] + c["dq"] * h, c["dq"])
    np.testing.assert_allclose((ms2.p_com_world - ms.p_com_world) / h, ms.v_com_world, atol=1e-5)


@pytest.mark.parametrize("seed", range(4))
def test_stance_torques_are_minus_jacobian_transpose_of_the_force(robot: RobotModel, seed: int) -> None:
    """τ = −J_footᵀR_bᵀf (base-frame Jacobian) equals −J_worldᵀf from MuJoCo's mj_jac at the foot."""
    rng = np.random.default_rng(200 + seed)
    c = _random_config(rng)
    ms = robot.update(c["p"], c["quat"], c["v"], c["w"], c["q"], c["dq"])
    m, d = _reference_data(c)
    idx = indices(m)
    f = rng.normal(0.0, 30.0, (4, 3))
    tau = stance_torques(ms, f)
    jacp = np.zeros((3, m.nv))
    for leg in range(4):
        mujoco.mj_jac(m, d, jacp, None, d.geom_xpos[idx.foot_geom[leg]], int(idx.foot_body[leg]))
        dofs = idx.dof_adr[3 * leg : 3 * leg + 3]
        np.testing.assert_allclose(tau[3 * leg : 3 * leg + 3], -jacp[:, dofs].T @ f[leg], atol=1e-10)
        # The leg's own Jacobian does not reach the other legs' joints.
        others = np.setdiff1d(idx.dof_adr, dofs)
        np.testing.assert_array_equal(jacp[:, others], 0.0)


def test_joint_friction_comes_from_the_model(robot: RobotModel) -> None:
    m = build_robot()
    idx = indices(m)
    np.testing.assert_array_equal(robot.joint_damping, m.dof_damping[idx.dof_adr])
    np.testing.assert_array_equal(robot.joint_frictionloss, m.dof_frictionloss[idx.dof_adr])
    assert np.all(robot.joint_damping > 0.0) and np.all(robot.joint_frictionloss > 0.0)


def test_bad_shapes_are_refused(robot: RobotModel) -> None:
    c = _random_config(RNG)
    with pytest.raises(RobotModelError, match="q, dq"):
        robot.update(c["p"], c["quat"], c["v"], c["w"], c["q"][:6], c["dq"])
    ms = robot.update(c["p"], c["quat"], c["v"], c["w"], c["q"], c["dq"])
    with pytest.raises(RobotModelError, match="f_world"):
        stance_torques(ms, np.zeros((2, 3)))


def test_update_returns_fresh_arrays(robot: RobotModel) -> None:
    """update() reuses one MjData and cached views into it; what it returns must not alias them
    (callers keep ModelStates across ticks), and the inertia is exactly the sum of the bodies' cinert."""
    c1, c2 = _random_config(np.random.default_rng(300)), _random_config(np.random.default_rng(301))
    ms1 = robot.update(c1["p"], c1["quat"], c1["v"], c1["w"], c1["q"], c1["dq"])
    kept = {k: np.array(v, copy=True) for k, v in vars(ms1).items() if isinstance(v, np.ndarray)}
    ms2 = robot.update(c2["p"], c2["quat"], c2["v"], c2["w"], c2["q"], c2["dq"])
    for k, v in kept.items():
        np.testing.assert_array_equal(getattr(ms1, k), v, err_msg=k)
        assert not np.shares_memory(getattr(ms1, k), getattr(ms2, k)), k
    m, d = _reference_data(c2)
    ci = d.cinert[1 : m.nbody].sum(axis=0)
    I_ref = np.array([[ci[0], ci[3], ci[4]], [ci[3], ci[1], ci[5]], [ci[4], ci[5], ci[2]]])
    np.testing.assert_array_equal(ms2.I_com_world, I_ref)
    np.testing.assert_array_equal(ms2.p_contact_world[:, :2], ms2.p_feet_world[:, :2])
