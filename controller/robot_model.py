"""The controller's own model of the robot: whole-robot CoM, composite inertia, feet, bias torques.

Built from ``go2.model.build_robot()`` (our MjSpec Go2 on a flat floor), never from the
simulator's scene and never from mass or inertia literals: an unknown payload is what the
payload estimator (:mod:`controller.payload`) is for.

Per tick, from the estimated base pose and velocity and the measured joint angles and rates,
:meth:`RobotModel.update` writes qpos/qvel into its own ``MjData`` and runs
``mj_kinematics`` → ``mj_comPos`` → ``mj_comVel`` → ``mj_rne`` (no acceleration) →
``mj_subtreeVel`` (≈ 4 µs of MuJoCo); the writes before and the reads after those passes are
two compiled kernels (:mod:`controller.tick_kernels`, the numpy code kept as their reference in
``_update_numpy``, the same values bit for bit). It returns a :class:`ModelState`:

* ``p_com_world``, ``v_com_world``: whole-robot CoM [m] and its velocity [m/s] (subtree of the base).
* ``I_com_world``: composite rotational inertia about that CoM, world axes [kg·m²], the sum of
  MuJoCo's ``cinert`` rows of the robot's bodies (each already about the tree's CoM, parallel
  axis included).
* ``p_feet_world``: foot-sphere centres [m]; ``p_contact_world``: the sphere's lowest point
  (centre − r e_z), where a flat-ground force acts.
* ``J_feet_base``: d p_foot_base / d q_leg [m/rad] (closed form, with ``p_feet_base`` from one
  ``go2.kinematics.feet_kinematics_base`` call).
* ``tau_bias``: joint-space bias C(q, q̇) + g(q) on the 12 leg dofs [N·m], interface order:
  the torques that hold the legs' own weight (and velocity terms) at zero joint acceleration.
* On the model: ``joint_damping``, ``joint_frictionloss``: viscous [N·m·s/rad] and dry [N·m]
  joint friction, for the stance feed-forward.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from controller import tick_kernels as tk
from controller.frozen import new_frozen
from go2.constants import N_LEGS, N_MOTORS
from go2.kinematics import feet_kinematics_base
from go2.model import RobotConfig, build_robot, indices

# cinert [xx, yy, zz, xy, xz, yz, ...] → symmetric 3×3 (fancy indexing: a fresh array).
_CINERT_INDEX = np.array([[0, 3, 4], [3, 1, 5], [4, 5, 2]])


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
        m, d, idx = self.model, self.data, self.idx
        base = idx.base_body
        self._robot_bodies = np.array(
            [b for b in range(m.nbody) if _is_below(m, b, base)], dtype=np.int64
        )
        self.mass_kg = float(m.body_subtreemass[base])
        self.foot_radius_m = np.array([float(m.geom_size[g, 0]) for g in idx.foot_geom])
        self.joint_damping = np.array(m.dof_damping[idx.dof_adr], dtype=float)
        self.joint_frictionloss = np.array(m.dof_frictionloss[idx.dof_adr], dtype=float)
        self.joint_armature = np.array(m.dof_armature[idx.dof_adr], dtype=float)
        self._bias = np.zeros(m.nv)
        # Per-tick fast path: views into ``self.data`` (valid as long as it lives) and index
        # objects built once, so that update() neither re-fetches MjData attributes nor builds
        # index arrays. Every array update() returns is still a fresh one.
        qa, va = idx.base_qpos_adr, idx.base_dof_adr
        self._qpos_base_pos = d.qpos[qa : qa + 3]
        self._qpos_base_quat = d.qpos[qa + 3 : qa + 7]
        self._qvel_base_lin = d.qvel[va : va + 3]  # free joint: linear velocity, world frame
        self._qvel_base_ang = d.qvel[va + 3 : va + 6]  # angular velocity, body frame
        self._qpos, self._qvel = d.qpos, d.qvel
        self._qpos_adr, self._dof_adr = idx.qpos_adr, idx.dof_adr
        self._cinert, self._robot_rows = d.cinert, _rows(self._robot_bodies)
        self._xpos_base, self._xmat_base = d.xpos[base], d.xmat[base]
        self._subtree_com_base, self._subtree_linvel_base = d.subtree_com[base], d.subtree_linvel[base]
        # Sphere centre → lowest point (centre − r e_z, r = foot_radius_m at construction);
        # subtracting 0 from x and y leaves them exactly as they are.
        self._contact_offset = np.zeros((N_LEGS, 3))
        self._contact_offset[:, 2] = self.foot_radius_m
        # The compiled path (controller.tick_kernels.k_model_state_in/out): index arrays, the base's
        # rows of MjData as flat views, the robot bodies as one range of cinert rows.
        self._qpos_adr_k = np.ascontiguousarray(idx.qpos_adr, dtype=np.int64)
        self._dof_adr_k = np.ascontiguousarray(idx.dof_adr, dtype=np.int64)
        self._qa, self._va = int(qa), int(va)
        rows = self._robot_rows
        self._body_range = (rows.start, rows.stop) if isinstance(rows, slice) else None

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
        if self._body_range is None:
            return self._update_numpy(p_base_world, quat_wxyz, v_base_world, w_base, q, dq)
        try:
            done = tk.k_model_state_in(self._qpos, self._qvel, self._qa, self._va, self._qpos_adr_k,
                                       self._dof_adr_k, p_base_world, quat_wxyz, v_base_world, w_base, q, dq)
        except TypeError:  # an input of another dtype than the kernel's
            done = False
        if not done:
            return self._update_numpy(p_base_world, quat_wxyz, v_base_world, w_base, q, dq)
        self._passes()
        p_feet_base, J_feet_base = feet_kinematics_base(q)
        I_com, R = np.empty((3, 3)), np.empty((3, 3))
        p_base, p_com, v_com = np.empty(3), np.empty(3), np.empty(3)
        p_feet_world, p_contact = np.empty((N_LEGS, 3)), np.empty((N_LEGS, 3))
        tau_bias = np.empty(N_MOTORS)
        b0, b1 = self._body_range
        tk.k_model_state_out(self._cinert, b0, b1, self._xmat_base, self._xpos_base, p_feet_base,
                             self._contact_offset, self._bias, self._dof_adr_k, self._subtree_com_base,
                             self._subtree_linvel_base, I_com, R, p_base, p_feet_world, p_contact, tau_bias, p_com,
                             v_com)
        return new_frozen(
            ModelState,
            mass_kg=self.mass_kg,
            p_com_world=p_com,
            v_com_world=v_com,
            I_com_world=I_com,
            p_base_world=p_base,
            R_world_base=R,
            p_feet_base=p_feet_base,
            p_feet_world=p_feet_world,
            p_contact_world=p_contact,
            J_feet_base=J_feet_base,
            tau_bias=tau_bias,
        )

    def _passes(self) -> None:
        """MuJoCo's passes over the configuration just written: kinematics, CoM positions and
        velocities, the bias torques (RNE without acceleration) into ``_bias``, subtree velocities."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)
        mujoco.mj_subtreeVel(m, d)

    def _update_numpy(
        self,
        p_base_world: np.ndarray,
        quat_wxyz: np.ndarray,
        v_base_world: np.ndarray,
        w_base: np.ndarray,
        q: np.ndarray,
        dq: np.ndarray,
    ) -> ModelState:
        """:meth:`update` in numpy (the compiled path's reference; q, dq checked (12,) floats)."""
        self._qpos_base_pos[:] = p_base_world
        self._qpos_base_quat[:] = quat_wxyz
        self._qpos[self._qpos_adr] = q
        self._qvel_base_lin[:] = v_base_world
        self._qvel_base_ang[:] = w_base
        self._qvel[self._dof_adr] = dq
        self._passes()
        ci = np.add.reduce(self._cinert[self._robot_rows], axis=0)
        R = self._xmat_base.reshape(3, 3).copy()
        p_base = self._xpos_base.copy()
        p_feet_base, J_feet_base = feet_kinematics_base(q)
        p_feet_world = p_base + p_feet_base @ R.T
        return ModelState(
            mass_kg=self.mass_kg,
            p_com_world=self._subtree_com_base.copy(),
            v_com_world=self._subtree_linvel_base.copy(),
            I_com_world=ci[_CINERT_INDEX],
            p_base_world=p_base,
            R_world_base=R,
            p_feet_base=p_feet_base,
            p_feet_world=p_feet_world,
            p_contact_world=p_feet_world - self._contact_offset,
            J_feet_base=J_feet_base,
            tau_bias=self._bias[self._dof_adr],  # fancy indexing: a copy
        )


def _rows(bodies: np.ndarray) -> slice | np.ndarray:
    """An index for ``bodies``' rows: a slice where they are consecutive (a view, no gather)."""
    if len(bodies) and np.array_equal(bodies, np.arange(bodies[0], bodies[0] + len(bodies))):
        return slice(int(bodies[0]), int(bodies[0]) + len(bodies))
    return bodies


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
    tau = np.matmul(f_base[:, None, :], ms.J_feet_base)  # (4, 1, 3): row k is (J_kᵀ f_k)ᵀ
    return -tau.reshape(N_MOTORS)


__all__ = ["ModelState", "RobotModel", "RobotModelError", "stance_torques"]
