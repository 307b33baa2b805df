"""Our Go2 MjSpec model (go2/model.py) and the scenario world (sim_server/scene.py)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from go2.constants import (
    FOOT_RADIUS,
    HOME_Q,
    JOINT_RANGE,
    LEGS,
    MOTORS,
    PHYSICS_DT,
    TAU_MAX,
    TOTAL_MASS_FACTS,
)
from go2.kinematics import feet_positions_base
from go2.model import (
    FOOT_FRICTION,
    Indices,
    ModelError,
    RobotConfig,
    build_robot,
    home_qpos,
    indices,
    lying_qpos,
    robot_spec,
)
from sim_server.scene import (
    PatchSpec,
    PegSpec,
    SceneError,
    SceneSpec,
    build_scene,
    set_pegs_visible,
)


@pytest.fixture(scope="module")
def robot() -> tuple[mujoco.MjModel, Indices]:
    model = build_robot()
    return model, indices(model)


def _simulate(model, idx, qpos0, t_s, kp=60.0, kd=2.0, q_des=HOME_Q, f_base_world=None, data=None):
    """PD on q_des through the motor actuators (torque = ctrl), optional constant base force [N]."""
    if data is None:
        data = mujoco.MjData(model)
        data.qpos[:] = qpos0
    mujoco.mj_forward(model, data)
    for _ in range(int(round(t_s / model.opt.timestep))):
        q = data.qpos[idx.qpos_adr]
        dq = data.qvel[idx.dof_adr]
        data.ctrl[idx.actuator] = np.clip(kp * (q_des - q) - kd * dq, -TAU_MAX, TAU_MAX)
        if f_base_world is not None:
            data.xfrc_applied[idx.base_body, :3] = f_base_world
        mujoco.mj_step(model, data)
    return data


# --- robot model ---------------------------------------------------------------------------


def test_total_mass(robot):
    model, idx = robot
    assert model.body_subtreemass[idx.base_body] == pytest.approx(TOTAL_MASS_FACTS, abs=1e-3)
    assert model.body_mass.sum() == pytest.approx(TOTAL_MASS_FACTS, abs=1e-3)


def test_joint_ranges_and_torque_limits_by_name(robot):
    model, _ = robot
    for i, motor in enumerate(MOTORS):
        j = model.joint(f"{motor}_joint")
        assert j.limited[0] == 1
        np.testing.assert_allclose(j.range, JOINT_RANGE[i], atol=1e-12, err_msg=motor)
        a = model.actuator(motor)
        assert a.ctrllimited[0] == 1
        np.testing.assert_allclose(a.ctrlrange, [-TAU_MAX[i], TAU_MAX[i]], atol=1e-12, err_msg=motor)
        assert a.gear[0] == 1.0 and model.actuator_trnid[a.id, 0] == j.id
        assert a.gainprm[0] == 1.0 and model.actuator_biastype[a.id] == mujoco.mjtBias.mjBIAS_NONE


def test_interface_order_maps_by_name(robot):
    model, idx = robot
    qadr_to_joint = {int(model.jnt_qposadr[j]): model.joint(j).name for j in range(model.njnt)}
    dadr_to_joint = {int(model.jnt_dofadr[j]): model.joint(j).name for j in range(model.njnt)}
    for i, motor in enumerate(MOTORS):
        assert qadr_to_joint[int(idx.qpos_adr[i])] == f"{motor}_joint"
        assert dadr_to_joint[int(idx.dof_adr[i])] == f"{motor}_joint"
        assert model.actuator(int(idx.actuator[i])).name == motor
    for k, leg in enumerate(LEGS):
        assert model.geom(int(idx.foot_geom[k])).name == f"{leg}_foot"
        assert model.body(int(idx.foot_body[k])).name == f"{leg}_calf"
        assert model.geom_bodyid[idx.foot_geom[k]] == idx.foot_body[k]
    # Body order is Menagerie's (FL first): the mapping is not the identity.
    assert qadr_to_joint[7] == "FL_hip_joint" and idx.qpos_adr[0] != 7
    assert model.body(idx.base_body).name == "base" and model.site(idx.imu_site).name == "imu"


def test_compiled_options_and_joint_defaults(robot):
    model, idx = robot
    assert model.opt.timestep == PHYSICS_DT == 0.0002
    assert model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert model.opt.impratio == 100.0
    np.testing.assert_allclose(model.opt.gravity, [0, 0, -9.81])
    np.testing.assert_allclose(model.dof_damping[idx.dof_adr], 2.0)
    np.testing.assert_allclose(model.dof_armature[idx.dof_adr], 0.01)
    np.testing.assert_allclose(model.dof_frictionloss[idx.dof_adr], 0.2)
    for g in idx.foot_geom:
        assert model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
        assert model.geom_size[g, 0] == FOOT_RADIUS
        assert model.geom_condim[g] == 6
        np.testing.assert_allclose(model.geom_friction[g], FOOT_FRICTION)
    np.testing.assert_allclose(model.site_pos[idx.imu_site], [-0.02557, 0.0, 0.04232])


def test_robot_config_changes_joints_and_is_validated():
    model = build_robot(RobotConfig(joint_damping=0.1, frictionloss=0.0))
    idx = indices(model)
    np.testing.assert_allclose(model.dof_damping[idx.dof_adr], 0.1)
    np.testing.assert_allclose(model.dof_frictionloss[idx.dof_adr], 0.0)
    with pytest.raises(ModelError, match="joint_damping"):
        RobotConfig(joint_damping=-1.0)
    spec = robot_spec()
    assert not any(g.type == mujoco.mjtGeom.mjGEOM_PLANE for g in spec.geoms)  # no floor


def test_legs_are_mirror_images(robot):
    """Right legs mirror the left ones (y → −y), rear hips the front ones (x → −x)."""
    model, _ = robot

    def full_inertia(name):
        b = model.body(name)
        r = np.zeros(9)
        mujoco.mju_quat2Mat(r, b.iquat)
        r = r.reshape(3, 3)
        return b.mass[0], b.ipos.copy(), r @ np.diag(b.inertia) @ r.T

    for part in ("hip", "thigh", "calf"):
        for src, dst, flip in (("FL", "FR", 1), ("RL", "RR", 1), ("FL", "RL", 0 if part == "hip" else None)):
            if flip is None:
                continue
            m_a, p_a, i_a = full_inertia(f"{src}_{part}")
            m_b, p_b, i_b = full_inertia(f"{dst}_{part}")
            mirror = np.eye(3)
            mirror[flip, flip] = -1.0
            assert m_a == m_b
            np.testing.assert_allclose(mirror @ p_a, p_b, atol=1e-12)
            np.testing.assert_allclose(mirror @ i_a @ mirror, i_b, atol=1e-12)


def test_stands_with_pd_from_home(robot):
    model, idx = robot
    data = _simulate(model, idx, home_qpos(model), 1.0)
    z = data.qpos[2]
    print(f"standing base height with kp 60, kd 2: {z:.4f} m")
    assert 0.22 <= z <= 0.34
    # Upright, feet on the ground, touch sensors carry the weight.
    assert abs(data.qpos[3]) > 0.999
    f_feet = data.sensordata[idx.foot_force_sensor_adr]
    assert np.all(f_feet > 10.0)
    assert f_feet.sum() == pytest.approx(TOTAL_MASS_FACTS * 9.81, rel=0.03)
    a_gyro = model.sensor("imu_gyro").adr[0]
    assert np.abs(data.sensordata[a_gyro : a_gyro + 3]).max() < 0.05


def test_collapses_without_torque(robot):
    model, idx = robot
    data = _simulate(model, idx, home_qpos(model), 1.5, kp=0.0, kd=0.0)
    assert data.qpos[2] < 0.2


def test_lying_pose_is_low_and_stands_up(robot):
    model, idx = robot
    qpos = lying_qpos(model)
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    z_feet = data.geom_xpos[idx.foot_geom, 2] - FOOT_RADIUS
    assert np.all(z_feet > 0.0) and np.all(z_feet < 0.003)
    assert qpos[2] < 0.15
    data = _simulate(model, idx, qpos, 2.0)
    assert 0.22 <= data.qpos[2] <= 0.34


def test_pose_validation(robot):
    model, _ = robot
    with pytest.raises(ModelError, match="base_height"):
        home_qpos(model, base_height=-0.1)


# --- scene ------------------------------------------------------------------------------


def _peg_spec(t_appear: float) -> SceneSpec:
    """Four pegs (top z = 0) under the home-pose feet of a robot standing at x = y = 0."""
    feet = feet_positions_base(HOME_Q)
    pegs = tuple(PegSpec(k, float(feet[k, 0]), float(feet[k, 1]), 0.0, 0.04, t_appear) for k in range(4))
    return SceneSpec(terrain_kind="pegs", pegs=pegs)


def test_pegs_hidden_then_in_place():
    spec = _peg_spec(t_appear=1.0)
    model, handles = build_scene(spec)
    data = mujoco.MjData(model)
    assert set_pegs_visible(model, data, handles, spec, 0.5) == []
    mujoco.mj_forward(model, data)
    tops = data.xpos[handles.peg_body, 2] + model.geom_size[handles.peg_geom, 1]
    assert np.all(tops < -0.5 - 1.0)  # well below the ground
    assert set_pegs_visible(model, data, handles, spec, 1.0) == [0, 1, 2, 3]
    mujoco.mj_forward(model, data)
    tops = data.xpos[handles.peg_body, 2] + model.geom_size[handles.peg_geom, 1]
    bottoms = data.xpos[handles.peg_body, 2] - model.geom_size[handles.peg_geom, 1]
    np.testing.assert_allclose(tops, 0.0, atol=1e-12)
    np.testing.assert_allclose(bottoms, -0.5, atol=1e-12)


def test_robot_stands_on_pegs_only_when_they_are_there():
    spec = _peg_spec(t_appear=0.0)
    model, handles = build_scene(spec)
    idx = indices(model)
    data = mujoco.MjData(model)
    data.qpos[:] = home_qpos(model, 0.28)
    set_pegs_visible(model, data, handles, spec, 0.0)
    data = _simulate(model, idx, None, 1.0, data=data)
    assert 0.22 <= data.qpos[2] <= 0.34
    data = mujoco.MjData(model)
    data.qpos[:] = home_qpos(model, 0.28)
    set_pegs_visible(model, data, handles, spec, -1.0)  # none yet: nothing to stand on
    data = _simulate(model, idx, None, 0.5, data=data)
    assert data.qpos[2] < 0.0


def test_patch_friction_governs_its_contacts():
    patch = PatchSpec(x=(0.1, 0.3), y=(-0.3, -0.05), friction=0.2)  # under FR only
    spec = SceneSpec(friction=0.9, patches=(patch,))
    model, handles = build_scene(spec)
    idx = indices(model)
    data = _simulate(model, idx, home_qpos(model, 0.28), 0.5)
    mu_by_foot = {}
    for i in range(data.ncon):
        c = data.contact[i]
        for k, g in enumerate(idx.foot_geom):
            if g in c.geom:
                other = c.geom[1] if c.geom[0] == g else c.geom[0]
                mu_by_foot.setdefault(LEGS[k], []).append((float(c.friction[0]), int(other)))
    assert set(mu_by_foot) == set(LEGS)
    assert mu_by_foot["FR"] == [(0.2, int(handles.patch_geoms[0][0]))]  # only the patch, not the ground too
    for leg in ("FL", "RR", "RL"):
        assert [mu for mu, _ in mu_by_foot[leg]] == [0.9]
    assert 0.22 <= data.qpos[2] <= 0.34  # flush: the patch is no step


def test_patch_is_slippery():
    """A lateral push of 0.3 m g slides the feet on a μ = 0.1 patch, not on the μ = 0.9 ground."""
    patch = PatchSpec(x=(-2.0, 2.0), y=(-2.0, 2.0), friction=0.1)
    slides = {}
    for name, spec in (
        ("ground", SceneSpec(friction=0.9)),
        ("patch", SceneSpec(friction=0.9, patches=(patch,))),
    ):
        model, _ = build_scene(spec)
        idx = indices(model)
        data = _simulate(model, idx, home_qpos(model, 0.28), 0.5)
        y0_feet = data.geom_xpos[idx.foot_geom, 1].copy()
        f = np.array([0.0, 0.3 * TOTAL_MASS_FACTS * 9.81, 0.0])
        data = _simulate(model, idx, None, 0.5, f_base_world=f, data=data)
        slides[name] = float(np.min(data.geom_xpos[idx.foot_geom, 1] - y0_feet))
    print(f"feet slide under a 0.3 m g lateral push for 0.5 s: {slides}")
    assert abs(slides["ground"]) < 0.005  # rolling of the foot spheres, no slip
    assert slides["patch"] > 0.1


def test_payload_changes_mass_only_in_the_scene():
    model0, _ = build_scene(SceneSpec())
    model1, handles = build_scene(SceneSpec(payload_kg=1.5, payload_pos_m=(0.05, 0.0, 0.08)))
    base = model1.body("base").id
    assert handles.payload_body >= 0 and model1.body_parentid[handles.payload_body] == base
    assert model0.body_subtreemass[1] == pytest.approx(TOTAL_MASS_FACTS, abs=1e-3)
    assert model1.body_subtreemass[base] == pytest.approx(TOTAL_MASS_FACTS + 1.5, abs=1e-3)
    np.testing.assert_allclose(model1.body_pos[handles.payload_body], [0.05, 0.0, 0.08])
    # The payload's mass sits exactly at payload_pos_m in the base frame (not offset twice).
    data1 = mujoco.MjData(model1)
    mujoco.mj_forward(model1, data1)
    p_rel = data1.xmat[base].reshape(3, 3).T @ (data1.xipos[handles.payload_body] - data1.xpos[base])
    np.testing.assert_allclose(p_rel, [0.05, 0.0, 0.08], atol=1e-12)
    assert model1.nv == model0.nv  # welded: no extra degrees of freedom
    g = model1.geom("payload_vis").id
    assert model1.geom_contype[g] == 0 and model1.geom_conaffinity[g] == 0


def test_scene_spec_validation():
    with pytest.raises(SceneError, match="terrain_kind"):
        SceneSpec(terrain_kind="ice")
    with pytest.raises(SceneError, match="friction"):
        PatchSpec(x=(0.0, 1.0), y=(0.0, 1.0), friction=-0.1)
    with pytest.raises(SceneError, match="patch x"):
        PatchSpec(x=(1.0, 0.0), y=(0.0, 1.0), friction=0.3)
    with pytest.raises(SceneError, match="peg 3 z"):
        SceneSpec(terrain_kind="flat", pegs=(PegSpec(3, 0.0, 0.0, 0.0, 0.04, 0.0),))
    with pytest.raises(SceneError, match="unique"):
        p = PegSpec(1, 0.0, 0.0, 0.0, 0.04, 0.0)
        SceneSpec(terrain_kind="pegs", pegs=(p, p))
    with pytest.raises(SceneError, match="payload_kg"):
        SceneSpec(payload_kg=-1.0)
