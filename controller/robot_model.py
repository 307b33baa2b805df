"""The controller's own model of the robot: whole-robot CoM, composite inertia, feet, bias torques.

Built from ``go2.model.build_robot()`` (our MjSpec Go2 on a flat floor), never from the
simulator's scene and never from mass or inertia literals: an unknown payload is what the
payload estimator (:mod:`controller.payload`) is for.

Per tick, from the estimated base pose and velocity and the measured joint angles and rates,
:meth:`RobotModel.update` writes qpos/qvel into its own ``MjData`` and runs
``mj_kinematics`` → ``mj_comPos`` → ``mj_comVel`` → ``mj_rne`` (no acceleration) →
``mj_subtreeVel`` (≈ 4 µs of MuJoCo). It returns a :class:`ModelState`:

* ``p_com_world``, ``v_com_world``: whole-robot CoM [m] and its velocity [m/s] (subtree of the base).
* ``I_com_world``: composite rotational inertia about that CoM, world axes [kg·m²], the sum of
  MuJoCo's ``cinert`` rows of the robot's bodies (each already about the tree's CoM, parallel
  axis included).
* ``p_feet_world``: foot-sphere centres [m]; ``p_contact_world``: the sphere's lowest point
  (centre − r e_z), where a flat-ground force acts.
* ``J_feet_base``: d p_foot_base / d q_leg [m/rad] (closed form, ``go2.kinematics``).
* ``tau_bias``: joint-space bias C(q, q̇) + g(q) on the 12 leg dofs [N·m], interface order:
  the torques that hold the legs' own weight (and velocity terms) at zero joint acceleration.
* On the model: ``joint_damping``, ``joint_frictionloss``: viscous [N·m·s/rad] and dry [N·m]
  joint friction, for the stance feed-forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from go2.constants import N_LEGS, N_MOTORS
from go2.kinematics import feet_jacobians_base, feet_positions_base
from go2.model import RobotConfig, build_robot, indices

_CINERT_INDEX = ((0, 3, 4), (3, 1, 5), (4, 5, 2))  # cinert [xx, yy, zz, xy, xz, yz] → 3×3


class RobotModelError(ValueError):
    """Bad input to the robot model (one line: field, value, what is allowed)."""


@dataclass(frozen=True)
class ModelState:
    """The model evaluated at one estimated configuration (see the module docstring)."""

    mass_kg: float
    p_com_world: np.ndarray  # (3,) [m]
    v_com_world: np.ndarray  # (3,) [m/s]
    I_com_world: np.ndarray  # (3, 3) [kg·m²]
    p_base_world: np.ndarray  # (3,) [m]
    R_world_base: np.ndarray  # (3, 3)
    p_feet_base: np.ndarray  # (4, 3) [m] sphere centres, base frame
    p_feet_world: np.ndarray  # (4, 3) [m] sphere centres
    p_contact_world: np.ndarray  # (4, 3) [m] lowest point of each foot sphere
    J_feet_base: np.ndarray  # (4, 3, 3) [m/rad]
    tau_bias: np.ndarray  # (12,) [N·m] interface order


class RobotModel:
    """The controller's Go2 model; one ``MjData`` reused every tick.

    cfg: joint friction and foot parameters (the defaults are the robot's).
    """

    def __init__(self, cfg: RobotConfig | None = None) -> None:
        self.model = build_robot(cfg)
        self.data = mujoco.MjData(self.model)
        self.idx = indices(self.model)
        m, idx = self.model, self.idx
        base = idx.base_body
        self._robot_bodies = np.array(
            [b for b in range(m.nbody) if _is_below(m, b, base)], dtype=np.int64
        )
        self.mass_kg = float(m.body_subtreemass[base])
        self.foot_radius_m = np.array([float(m.geom_size[g, 0]) for g in idx.foot_geom])
        self.joint_damping = np.array(m.dof_damping[idx.dof_adr], dtype=float)
        self.joint_frictionloss = np.array(m.dof_frictionloss[idx.dof_adr], dtype=float)
        self.joint_armature = np.array(m.dof_armature[idx.dof_adr], dtype=float)
        self._qa = idx.base_qpos_adr
        self._va = idx.base_dof_adr
        self._bias = np.zeros(m.nv)

    def update(
        self,
        p_base_world: np.ndarray,
        quat_wxyz: np.ndarray,
        v_base_world: np.ndarray,
        w_base: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
    ) -> ModelState:
        """Evaluate the model at one configuration.

        p_base_world (3,) [m]; quat_wxyz (4,) base orientation (world ← base);
        v_base_world (3,) [m/s, world]; w_base (3,) [rad/s, body]; q, dq (12,) [rad, rad/s]
        interface order.
        """
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        if q.shape != (N_MOTORS,) or dq.shape != (N_MOTORS,):
            raise RobotModelError(f"q, dq: shapes {q.shape}, {dq.shape} are not allowed (need ({N_MOTORS},))")
        m, d, idx = self.model, self.data, self.idx
        qa, va = self._qa, self._va
        d.qpos[qa : qa + 3] = p_base_world
        d.qpos[qa + 3 : qa + 7] = quat_wxyz
        d.qpos[idx.qpos_adr] = q
        d.qvel[va : va + 3] = v_base_world  # free joint: linear velocity in the world frame
        d.qvel[va + 3 : va + 6] = w_base  # angular velocity in the body frame
        d.qvel[idx.dof_adr] = dq
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)
        mujoco.mj_subtreeVel(m, d)
        base = idx.base_body
        ci = d.cinert[self._robot_bodies].sum(axis=0)
        I_com = np.array([[ci[k] for k in row] for row in _CINERT_INDEX])
        R = d.xmat[base].reshape(3, 3).copy()
        p_base = d.xpos[base].copy()
        p_feet_base = feet_positions_base(q)
        p_feet_world = p_base + p_feet_base @ R.T
        p_contact = p_feet_world.copy()
        p_contact[:, 2] -= self.foot_radius_m
        return ModelState(
            mass_kg=self.mass_kg,
            p_com_world=d.subtree_com[base].copy(),
            v_com_world=d.subtree_linvel[base].copy(),
            I_com_world=I_com,
            p_base_world=p_base,
            R_world_base=R,
            p_feet_base=p_feet_base,
            p_feet_world=p_feet_world,
            p_contact_world=p_contact,
            J_feet_base=feet_jacobians_base(q),
            tau_bias=self._bias[idx.dof_adr].copy(),
        )


def _is_below(m: mujoco.MjModel, body: int, root: int) -> bool:
    """Whether ``body`` is ``root`` or one of its descendants."""
    b = body
    while b not in (0, root):
        b = int(m.body_parentid[b])
    return b == root


def stance_torques(ms: ModelState, f_world: np.ndarray) -> np.ndarray:
    """Joint torques (12,) [N·m] that make each foot push the ground reaction ``f_world`` (4, 3) [N].

    The ground pushes the foot with f (world frame); the leg must apply −f, so
    τ_leg = −J_footᵀ R_bᵀ f with the base-frame foot Jacobian (DESIGN.md, "The mathematics").
    A zero row gives zero torque.
    """
    f = np.asarray(f_world, dtype=float)
    if f.shape != (N_LEGS, 3):
        raise RobotModelError(f"f_world: shape {f.shape} is not allowed (needs ({N_LEGS}, 3))")
    f_base = f @ ms.R_world_base  # rows: R_bᵀ f_i
    tau = np.einsum("kij,ki->kj", ms.J_feet_base, f_base)
    return -tau.reshape(N_MOTORS)


__all__ = ["ModelState", "RobotModel", "RobotModelError", "stance_torques"]
