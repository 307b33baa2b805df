"""Our own Unitree Go2 MuJoCo model, built in code with ``mujoco.MjSpec``.

Every figure comes from ``shared/reference/go2_facts.md`` (through ``go2.constants`` where it
is there). The body tree follows MuJoCo Menagerie's naming and order (FL, FR, RL, RR); the
low-level interface order (FR, FL, RR, RL) is mapped **by name** in :func:`indices`.

Modelling choices (documented here, tested in ``tests/test_model.py``):

* Explicit inertials on every body (``compiler.inertiafromgeom = false``): geoms carry no mass.
  Only the left-front leg's inertials are written down; the others are mirror images
  (right legs: y → −y; rear hips: x → −x), so the four legs are exactly symmetric.
* Collision: robot geoms have ``contype = 1, conaffinity = 0`` and terrain geoms
  ``contype = 0, conaffinity = 1``: the robot collides with the terrain, not with itself.
* Friction: terrain geoms carry a higher ``priority`` than the robot's, so the terrain's
  friction (and condim 6) governs every robot-terrain contact; a scene's slippery patch really
  is slippery (MuJoCo would otherwise take the larger of the two geoms' frictions).
* Foot force sensing: one ``touch`` sensor per foot (``FR_foot_force`` …) on a site sphere
  slightly larger than the foot sphere; it reads the summed normal contact force [N].
  IMU: ``imu_quat`` (framequat), ``imu_gyro`` [rad/s], ``imu_acc`` [m/s²] at site ``imu``.
* Actuators: ``motor`` (gear 1, ctrlrange ±tau_max): ``ctrl`` is the joint torque [N·m];
  the simulator computes each motor's PD law itself every physics step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco
import numpy as np

from go2.constants import (
    FOOT_OFFSET,
    FOOT_RADIUS,
    GRAVITY,
    HIP_OFFSET,
    HOME_Q,
    IMU_POS,
    JOINT_RANGE,
    LEG_JOINTS,
    LEGS,
    MOTORS,
    PHYSICS_DT,
    TAU_MAX,
    THIGH_LENGTH,
    THIGH_OFFSET_Y,
)
from go2.kinematics import feet_positions_base


class ModelError(ValueError):
    """Root exception of the model builder: one-line message naming field, value, allowed."""


# Module-level defaults (Menagerie's joint defaults and foot contact).
JOINT_DAMPING = 2.0  # [N·m·s/rad]
JOINT_ARMATURE = 0.01  # [kg·m²]
JOINT_FRICTIONLOSS = 0.2  # [N·m]
# sliding, torsional [m], rolling [m]. Menagerie uses rolling 0.01 m; for a 22 mm sphere that resists
# rolling like a 34 N horizontal force per 75 N of load: the point foot acts as a flat foot and two-leg
# holds rock in stick-slip at ~2 Hz. Rubber on hard ground rolls with ~0.001 m, and the seed paper's
# Gazebo/ODE has no rolling friction at all; we take 0.001 m (the one deviation from the facts file).
FOOT_FRICTION = (0.8, 0.02, 0.001)
FOOT_CONDIM = 6
IMPRATIO = 100.0

#: Collision bits: robot geoms collide with terrain geoms only (no self-collision).
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 1, 0
TERRAIN_CONTYPE, TERRAIN_CONAFFINITY = 0, 1
#: Terrain geoms win the contact-parameter choice over robot geoms (friction, condim).
TERRAIN_PRIORITY = 1
#: Touch-site radius around each foot sphere [m] (contains the contact points).
FOOT_TOUCH_RADIUS = FOOT_RADIUS + 0.004

#: Folded-leg pose for a lying start [rad] per leg (hip, thigh, calf): Unitree's lie-down
#: thigh/calf (1.36, -2.65) with the hips straight.
LYING_LEG_Q = (0.0, 1.36, -2.65)

# Inertials [kg, m, kg·m²], left-front leg and base (go2_facts.md; quats w x y z).
_BASE_INERTIAL = dict(
    mass=6.921,
    ipos=(0.021112, 0.0, -0.005366),
    iquat=(-0.000543471, 0.713435, -0.00173769, 0.700719),
    inertia=(0.107027, 0.0980771, 0.0244531),
)
_FL_HIP_INERTIAL = dict(
    mass=0.678,
    ipos=(-0.0054, 0.00194, -0.000105),
    iquat=(0.497014, 0.499245, 0.505462, 0.498237),
    inertia=(0.00088403, 0.000596003, 0.000479967),
)
_FL_THIGH_INERTIAL = dict(
    mass=1.152,
    ipos=(-0.00374, -0.0223, -0.0327),
    iquat=(0.829533, 0.0847635, -0.0200632, 0.551623),
    inertia=(0.00594973, 0.00584149, 0.000878787),
)
_FL_CALF_INERTIAL = dict(
    mass=0.241352,
    ipos=(0.00629595, -0.000622121, -0.141417),
    iquat=(0.710672, 0.00154099, -0.00450087, 0.703508),
    inertia=(0.0014901, 0.00146356, 5.31397e-05),
)

# Collision shapes (Menagerie's, go2_facts.md).
_BASE_BOX_HALF = (0.1881, 0.04675, 0.057)
_HEAD_CYL = dict(size=(0.05, 0.045, 0.0), pos=(0.285, 0.0, 0.01))
_THIGH_BOX = dict(size=(0.1065, 0.01225, 0.017), pos=(0.0, 0.0, -0.1065), quat=(0.707107, 0.0, 0.707107, 0.0))
_CALF_CYLS = (
    dict(size=(0.012, 0.06, 0.0), pos=(0.008, 0.0, -0.06), quat=(0.994493, 0.0, -0.104807, 0.0)),
    dict(size=(0.011, 0.0325, 0.0), pos=(0.02, 0.0, -0.148), quat=(0.999688, 0.0, 0.0249974, 0.0)),
)

#: Menagerie's body order (the interface order differs: never rely on position).
_BUILD_ORDER = ("FL", "FR", "RL", "RR")


@dataclass(frozen=True)
class RobotConfig:
    """Joint and foot parameters of the robot model.

    joint_damping: viscous joint damping [N·m·s/rad]; armature: reflected rotor inertia [kg·m²];
    frictionloss: joint dry friction [N·m]; foot_friction: (sliding, torsional, rolling).
    """

    joint_damping: float = JOINT_DAMPING
    armature: float = JOINT_ARMATURE
    frictionloss: float = JOINT_FRICTIONLOSS
    foot_friction: tuple[float, float, float] = FOOT_FRICTION

    def __post_init__(self) -> None:
        for name in ("joint_damping", "armature", "frictionloss"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ModelError(f"RobotConfig.{name}: {v!r} is not allowed (finite, >= 0)")
        ff = tuple(self.foot_friction)
        if len(ff) != 3 or not all(math.isfinite(v) and v >= 0.0 for v in ff):
            raise ModelError(
                f"RobotConfig.foot_friction: {self.foot_friction!r} is not allowed (3 finite >= 0)"
            )


def _mirror_quat(q: tuple[float, ...], axis: int) -> tuple[float, ...]:
    """Principal-axes quaternion (w x y z) of a body reflected through the plane normal to ``axis``.

    Reflection M = diag with −1 at ``axis``; M R M is a rotation whose quaternion keeps w and the
    ``axis`` component and negates the two others.
    """
    w, x, y, z = q
    v = [x, y, z]
    for k in range(3):
        if k != axis:
            v[k] = -v[k]
    return (w, v[0], v[1], v[2])


def _mirror_inertial(inertial: dict, flip_x: bool, flip_y: bool) -> dict:
    out = dict(inertial)
    pos = list(inertial["ipos"])
    quat = tuple(inertial["iquat"])
    if flip_x:
        pos[0] = -pos[0]
        quat = _mirror_quat(quat, 0)
    if flip_y:
        pos[1] = -pos[1]
        quat = _mirror_quat(quat, 1)
    out["ipos"] = tuple(pos)
    out["iquat"] = quat
    return out


def _set_inertial(body: mujoco.MjsBody, inertial: dict) -> None:
    body.explicitinertial = 1
    body.mass = inertial["mass"]
    body.ipos = inertial["ipos"]
    body.iquat = inertial["iquat"]
    body.inertia = inertial["inertia"]


def _robot_geom(body: mujoco.MjsBody, name: str, gtype: mujoco.mjtGeom, **kw) -> mujoco.MjsGeom:
    g = body.add_geom(name=name, type=gtype, **kw)
    g.contype = ROBOT_CONTYPE
    g.conaffinity = ROBOT_CONAFFINITY
    return g


def _add_hinge(
    body: mujoco.MjsBody, name: str, axis: tuple[float, float, float], rng: np.ndarray, cfg: RobotConfig
) -> mujoco.MjsJoint:
    j = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis)
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.range = (float(rng[0]), float(rng[1]))
    j.damping = (cfg.joint_damping, 0.0, 0.0)  # mujoco 4: [linear, higher-order terms]
    j.armature = cfg.armature
    j.frictionloss = cfg.frictionloss
    return j


def _add_leg(base: mujoco.MjsBody, leg: str, cfg: RobotConfig) -> None:
    left = leg[1] == "L"
    rear = leg[0] == "R"
    rng = {j: JOINT_RANGE[MOTORS.index(f"{leg}_{j}")] for j in LEG_JOINTS}
    hip = base.add_body(name=f"{leg}_hip", pos=HIP_OFFSET[leg])
    _set_inertial(hip, _mirror_inertial(_FL_HIP_INERTIAL, flip_x=rear, flip_y=not left))
    _add_hinge(hip, f"{leg}_hip_joint", (1.0, 0.0, 0.0), rng["hip"], cfg)

    y_thigh = THIGH_OFFSET_Y if left else -THIGH_OFFSET_Y
    thigh = hip.add_body(name=f"{leg}_thigh", pos=(0.0, y_thigh, 0.0))
    _set_inertial(thigh, _mirror_inertial(_FL_THIGH_INERTIAL, flip_x=False, flip_y=not left))
    _add_hinge(thigh, f"{leg}_thigh_joint", (0.0, 1.0, 0.0), rng["thigh"], cfg)
    _robot_geom(thigh, f"{leg}_thigh_box", mujoco.mjtGeom.mjGEOM_BOX, **_THIGH_BOX)

    calf = thigh.add_body(name=f"{leg}_calf", pos=(0.0, 0.0, -THIGH_LENGTH))
    _set_inertial(calf, _mirror_inertial(_FL_CALF_INERTIAL, flip_x=False, flip_y=not left))
    _add_hinge(calf, f"{leg}_calf_joint", (0.0, 1.0, 0.0), rng["calf"], cfg)
    for k, cyl in enumerate(_CALF_CYLS):
        _robot_geom(calf, f"{leg}_calf_cyl{k}", mujoco.mjtGeom.mjGEOM_CYLINDER, **cyl)
    foot = _robot_geom(
        calf,
        f"{leg}_foot",
        mujoco.mjtGeom.mjGEOM_SPHERE,
        size=(FOOT_RADIUS, 0.0, 0.0),
        pos=FOOT_OFFSET,
        friction=cfg.foot_friction,
    )
    foot.condim = FOOT_CONDIM
    foot.priority = 0
    calf.add_site(
        name=f"{leg}_foot_site",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=(FOOT_TOUCH_RADIUS, 0, 0),
        pos=FOOT_OFFSET,
    )


def robot_spec(cfg: RobotConfig | None = None) -> mujoco.MjSpec:
    """The Go2 alone (no floor) with its options: 0.2 ms step, elliptic cone, impratio 100."""
    cfg = cfg if cfg is not None else RobotConfig()
    spec = mujoco.MjSpec()
    spec.modelname = "go2_ultraslow"
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    spec.compiler.autolimits = True
    spec.compiler.degree = False  # joint ranges in radians
    spec.option.timestep = PHYSICS_DT
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = IMPRATIO
    spec.option.gravity = (0.0, 0.0, -GRAVITY)

    base = spec.worldbody.add_body(name="base", pos=(0.0, 0.0, 0.30))
    base.add_freejoint(name="base_free")
    _set_inertial(base, _BASE_INERTIAL)
    _robot_geom(base, "base_box", mujoco.mjtGeom.mjGEOM_BOX, size=_BASE_BOX_HALF)
    _robot_geom(base, "head", mujoco.mjtGeom.mjGEOM_CYLINDER, **_HEAD_CYL)
    base.add_site(name="imu", pos=IMU_POS)
    for leg in _BUILD_ORDER:
        _add_leg(base, leg, cfg)

    # Actuators in interface order (addressed by name anyway).
    for i, motor in enumerate(MOTORS):
        act = spec.add_actuator(name=motor, target=f"{motor}_joint", trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
        act.gear = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = (-float(TAU_MAX[i]), float(TAU_MAX[i]))

    site = mujoco.mjtObj.mjOBJ_SITE
    spec.add_sensor(name="imu_quat", type=mujoco.mjtSensor.mjSENS_FRAMEQUAT, objtype=site, objname="imu")
    spec.add_sensor(name="imu_gyro", type=mujoco.mjtSensor.mjSENS_GYRO, objtype=site, objname="imu")
    spec.add_sensor(name="imu_acc", type=mujoco.mjtSensor.mjSENS_ACCELEROMETER, objtype=site, objname="imu")
    for leg in LEGS:
        spec.add_sensor(
            name=f"{leg}_foot_force",
            type=mujoco.mjtSensor.mjSENS_TOUCH,
            objtype=site,
            objname=f"{leg}_foot_site",
        )
    return spec


def add_floor(spec: mujoco.MjSpec, z: float = 0.0, friction: float = FOOT_FRICTION[0]) -> mujoco.MjsGeom:
    """Add an infinite ground plane (top at ``z`` [m]) with sliding ``friction`` that governs contacts."""
    if not (math.isfinite(friction) and friction >= 0.0):
        raise ModelError(f"floor friction: {friction!r} is not allowed (finite, >= 0)")
    return add_terrain_geom(
        spec.worldbody,
        "floor",
        mujoco.mjtGeom.mjGEOM_PLANE,
        friction,
        size=(0.0, 0.0, 0.05),
        pos=(0.0, 0.0, z),
    )


def add_terrain_geom(
    body: mujoco.MjsBody,
    name: str,
    gtype: mujoco.mjtGeom,
    friction: float,
    priority: int = TERRAIN_PRIORITY,
    **kw,
) -> mujoco.MjsGeom:
    """A terrain geom whose friction (sliding ``friction``, foot torsional/rolling) governs its contacts."""
    g = body.add_geom(name=name, type=gtype, **kw)
    g.contype = TERRAIN_CONTYPE
    g.conaffinity = TERRAIN_CONAFFINITY
    g.condim = FOOT_CONDIM
    g.priority = priority
    g.friction = (float(friction), FOOT_FRICTION[1], FOOT_FRICTION[2])
    return g


def build_robot(cfg: RobotConfig | None = None) -> mujoco.MjModel:
    """The compiled robot on a flat floor at z = 0 (friction 0.8): the controller's own model."""
    spec = robot_spec(cfg)
    add_floor(spec)
    return spec.compile()


@dataclass(frozen=True)
class Indices:
    """Interface-order (FR, FL, RR, RL) addresses into a compiled model, found by name."""

    qpos_adr: np.ndarray  # (12,) qpos address of each motor's joint
    dof_adr: np.ndarray  # (12,) qvel address
    actuator: np.ndarray  # (12,) actuator id
    foot_geom: np.ndarray  # (4,) foot geom ids
    foot_body: np.ndarray  # (4,) calf body ids holding the feet
    base_body: int
    imu_site: int
    base_qpos_adr: int  # qpos address of the free joint (pos 3, quat 4)
    base_dof_adr: int  # qvel address of the free joint (lin 3, ang 3)
    foot_force_sensor_adr: np.ndarray  # (4,) sensordata address of each foot's touch sensor


def _id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise ModelError(f"model {obj.name} name: {name!r} not found")
    return int(i)


def indices(model: mujoco.MjModel) -> Indices:
    """Map the interface order onto ``model`` by name (never by position)."""
    jnt = [_id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{m}_joint") for m in MOTORS]
    free = _id(model, mujoco.mjtObj.mjOBJ_JOINT, "base_free")
    sens = [_id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{leg}_foot_force") for leg in LEGS]
    return Indices(
        qpos_adr=np.array([model.jnt_qposadr[j] for j in jnt], dtype=np.int64),
        dof_adr=np.array([model.jnt_dofadr[j] for j in jnt], dtype=np.int64),
        actuator=np.array([_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, m) for m in MOTORS], dtype=np.int64),
        foot_geom=np.array(
            [_id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{leg}_foot") for leg in LEGS], dtype=np.int64
        ),
        foot_body=np.array(
            [_id(model, mujoco.mjtObj.mjOBJ_BODY, f"{leg}_calf") for leg in LEGS], dtype=np.int64
        ),
        base_body=_id(model, mujoco.mjtObj.mjOBJ_BODY, "base"),
        imu_site=_id(model, mujoco.mjtObj.mjOBJ_SITE, "imu"),
        base_qpos_adr=int(model.jnt_qposadr[free]),
        base_dof_adr=int(model.jnt_dofadr[free]),
        foot_force_sensor_adr=np.array([model.sensor_adr[s] for s in sens], dtype=np.int64),
    )


def _pose_qpos(model: mujoco.MjModel, q_joint: np.ndarray, base_height: float) -> np.ndarray:
    idx = indices(model)
    qpos = np.array(model.qpos0, dtype=float)
    a = idx.base_qpos_adr
    qpos[a : a + 3] = (0.0, 0.0, base_height)
    qpos[a + 3 : a + 7] = (1.0, 0.0, 0.0, 0.0)
    qpos[idx.qpos_adr] = q_joint
    return qpos


def home_qpos(model: mujoco.MjModel, base_height: float = 0.30) -> np.ndarray:
    """Standing pose: home joints (hip 0, thigh 0.9, calf −1.8 [rad]), base level at ``base_height`` [m]."""
    if not (math.isfinite(base_height) and base_height > 0.0):
        raise ModelError(f"base_height: {base_height!r} is not allowed (finite, > 0 m)")
    return _pose_qpos(model, HOME_Q, base_height)


def lying_qpos(model: mujoco.MjModel) -> np.ndarray:
    """Folded legs (:data:`LYING_LEG_Q`), base level and low, feet 1 mm above the ground (z = 0).

    The base height follows from the legs' forward kinematics: the lowest foot sphere's bottom
    sits 1 mm above z = 0, so the robot settles onto its folded feet without a jolt.
    """
    q = np.array(LYING_LEG_Q * 4, dtype=float)
    z_foot_min = float(feet_positions_base(q)[:, 2].min())
    return _pose_qpos(model, q, -z_foot_min + FOOT_RADIUS + 0.001)


__all__ = [
    "FOOT_FRICTION",
    "JOINT_ARMATURE",
    "JOINT_DAMPING",
    "JOINT_FRICTIONLOSS",
    "LYING_LEG_Q",
    "Indices",
    "ModelError",
    "RobotConfig",
    "add_floor",
    "add_terrain_geom",
    "build_robot",
    "home_qpos",
    "indices",
    "lying_qpos",
    "robot_spec",
]
