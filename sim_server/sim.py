"""The simulated Go2's low-level side, as a pure core: no sockets, no clocks.

:class:`Go2Sim` owns the MuJoCo model and data of a scenario. Per 2 ms tick it applies the
latest valid motor command through the motor model
``tau = clamp(t_ff + kp (p_des - q) + kd (v_des - dq), ±tau_max)`` evaluated by MuJoCo at
every 0.2 ms physics step (affine actuators: gain = t_ff + kp p_des + kd v_des, bias
= -kp q - kd dq, force range ±tau_max), runs the watchdog, applies pushes and raises pegs;
then it reads the sensors (encoders, IMU, foot force) with the scenario's noise. The
process runner (``sim_server.main``) moves the messages and keeps the clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from go2 import wire
from go2.constants import JOINT_RANGE, N_MOTORS, STEPS_PER_TICK, TAU_MAX, TICK_UNIT_S
from go2.model import RobotConfig, home_qpos, indices, lying_qpos
from go2.scenario import Scenario, resolve_footholds
from sim_server.scene import PatchSpec, PegSpec, SceneSpec, build_scene, set_pegs_visible

#: Watchdog: no valid command for this long [s of sim time] switches motors to damping.
WATCHDOG_S = 0.020
#: Damping gain used by the watchdog [N·m·s/rad].
WATCHDOG_KD = 2.0
#: Motor temperature reported [°C] (no thermal model).
MOTOR_TEMPERATURE_C = 35


@dataclass(frozen=True)
class SensorNoise:
    """Standard deviations of the sensor noise (Gaussian, white)."""

    q_rad: float = 2e-4
    dq_rad_s: float = 5e-3
    tau_nm: float = 0.05
    quat: float = 5e-4  # small-angle orientation noise [rad]
    gyro_rad_s: float = 2e-3
    acc_m_s2: float = 2e-2
    foot_force_n: float = 1.0

    @staticmethod
    def for_setting(setting: str) -> SensorNoise:
        if setting == "none":
            return SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        return SensorNoise()


@dataclass
class SimCounters:
    """What happened to commands, for the report (frames dropped by kind and more)."""

    commands_applied: int = 0
    watchdog_ticks: int = 0
    watchdog_events: int = 0
    deadline_misses: int = 0
    overruns: int = 0  # realtime: periods the simulator itself was more than one period late
    ticks: int = 0
    drops: dict[str, int] = field(default_factory=dict)


def _scene_spec(sc: Scenario) -> SceneSpec:
    pegs = tuple(
        PegSpec(id=f.id, x=f.x, y=f.y, z=f.z, radius=f.radius, t_appear=f.t_appear)
        for f in resolve_footholds(sc)
    )
    patches = tuple(PatchSpec(x=tuple(p.x), y=tuple(p.y), friction=p.friction) for p in sc.terrain.patches)
    return SceneSpec(
        terrain_kind=sc.terrain.kind,
        friction=sc.terrain.friction,
        patches=patches,
        pegs=pegs,
        payload_kg=sc.payload_kg,
        payload_pos_m=tuple(sc.payload_pos_m),
        robot=RobotConfig(),
    )


def _sensor_adr(model: mujoco.MjModel, sensor_type: int, site: int) -> int:
    for i in range(model.nsensor):
        if model.sensor_type[i] == sensor_type and model.sensor_objid[i] == site:
            return int(model.sensor_adr[i])
    return -1


class Go2Sim:
    """One simulated Go2 in its scenario. Deterministic for a scenario seed."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.scene_spec = _scene_spec(scenario)
        self.model, self.handles = build_scene(self.scene_spec)
        self.data = mujoco.MjData(self.model)
        self.idx = indices(self.model)
        self.noise = SensorNoise.for_setting(scenario.sensor_noise)
        self.rng = np.random.default_rng(scenario.seed)
        self._init_actuators()
        q0 = home_qpos(self.model) if scenario.start == "stand" else lying_qpos(self.model)
        self.data.qpos[: len(q0)] = q0
        mujoco.mj_forward(self.model, self.data)
        self.tick = 0  # ticks of 2 ms done
        self.seq = 0  # state messages produced
        self.counters = SimCounters()
        self.last_valid_cmd_t: float | None = None
        self.damping = False
        self.last_ack = -1
        self.visible_pegs: list[int] = []
        self._push_active = False
        self._foot_geoms = set(int(g) for g in self.idx.foot_geom)
        self._foot_geom_list = [int(g) for g in self.idx.foot_geom]
        self._robot_bodies = self._robot_body_set()
        self._force6 = np.zeros(6)
        self._vel6 = np.zeros(6)
        # Sensor addresses (IMU at the imu site).
        site = self.idx.imu_site
        self._adr_gyro = _sensor_adr(self.model, mujoco.mjtSensor.mjSENS_GYRO, site)
        self._adr_acc = _sensor_adr(self.model, mujoco.mjtSensor.mjSENS_ACCELEROMETER, site)
        self._adr_quat = _sensor_adr(self.model, mujoco.mjtSensor.mjSENS_FRAMEQUAT, site)
        if self._adr_acc < 0:
            raise RuntimeError("robot model has no accelerometer at the imu site")
        self._update_pegs()

    # ---- motor model -------------------------------------------------------------------
    def _init_actuators(self) -> None:
        m = self.model
        act = self.idx.actuator
        m.actuator_gaintype[act] = mujoco.mjtGain.mjGAIN_FIXED
        m.actuator_biastype[act] = mujoco.mjtBias.mjBIAS_AFFINE
        m.actuator_ctrllimited[act] = 0
        m.actuator_forcelimited[act] = 1
        m.actuator_forcerange[act, 0] = -TAU_MAX
        m.actuator_forcerange[act, 1] = TAU_MAX
        m.actuator_gear[act, 0] = 1.0
        self.data.ctrl[:] = 0.0
        self._set_motor_law(
            np.zeros(N_MOTORS), np.zeros(N_MOTORS), np.zeros(N_MOTORS), np.zeros(N_MOTORS), np.zeros(N_MOTORS)
        )

    def _set_motor_law(
        self, p_des: np.ndarray, v_des: np.ndarray, kp: np.ndarray, kd: np.ndarray, t_ff: np.ndarray
    ) -> None:
        """tau = t_ff + kp (p_des - q) + kd (v_des - dq) as an affine actuator, clamped by forcerange."""
        m = self.model
        act = self.idx.actuator
        m.actuator_gainprm[act, 0] = t_ff + kp * p_des + kd * v_des
        m.actuator_biasprm[act, 0] = 0.0
        m.actuator_biasprm[act, 1] = -kp
        m.actuator_biasprm[act, 2] = -kd
        self.data.ctrl[act] = 1.0

    def apply_command(self, cmd: wire.Command) -> None:
        """Adopt a valid, decoded command as the motors' latest setpoint."""
        self._set_motor_law(cmd.p_des, cmd.v_des, cmd.kp, cmd.kd, cmd.t_ff)
        self.last_valid_cmd_t = self.t
        self.last_ack = cmd.ack
        self.counters.commands_applied += 1
        if self.damping:
            self.damping = False

    def _watchdog(self) -> None:
        stale = self.last_valid_cmd_t is None or (self.t - self.last_valid_cmd_t) >= WATCHDOG_S - 1e-9
        if stale and self.last_valid_cmd_t is not None:
            if not self.damping:
                self.damping = True
                self.counters.watchdog_events += 1
            z = np.zeros(N_MOTORS)
            self._set_motor_law(z, z, z, np.full(N_MOTORS, WATCHDOG_KD), z)
        if self.damping:
            self.counters.watchdog_ticks += 1

    # ---- time --------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.tick * STEPS_PER_TICK * float(self.model.opt.timestep)

    def step_tick(self, answered_seq: int | None = None) -> None:
        """Advance one 2 ms control period (10 physics steps).

        answered_seq: seq of the last published state; a command with another ack counts as a
        deadline miss (only once a controller has spoken).
        """
        if answered_seq is not None and self.last_valid_cmd_t is not None and self.last_ack != answered_seq:
            self.counters.deadline_misses += 1
        self._watchdog()
        self._apply_pushes()
        mujoco.mj_step(self.model, self.data, nstep=STEPS_PER_TICK)
        self.tick += 1
        self.counters.ticks += 1
        self._update_pegs()

    def _apply_pushes(self) -> None:
        t = self.t
        f = np.zeros(3)
        for p in self.scenario.pushes:
            if p.t_s <= t < p.t_s + p.duration_s:
                f += np.asarray(p.force_n, dtype=float)
        self.data.xfrc_applied[self.idx.base_body, :3] = f

    def _update_pegs(self) -> None:
        if len(self.scene_spec.pegs):
            self.visible_pegs = set_pegs_visible(self.model, self.data, self.handles, self.scene_spec, self.t)

    # ---- sensors -----------------------------------------------------------------------
    def foot_normal_forces(self) -> np.ndarray:
        """Normal contact force on each foot [N], interface order FR, FL, RR, RL."""
        out = np.zeros(4)
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in self._foot_geoms or g2 in self._foot_geoms:
                mujoco.mj_contactForce(self.model, d, i, self._force6)
                leg = self._foot_geom_list.index(g1 if g1 in self._foot_geoms else g2)
                out[leg] += abs(self._force6[0])
        return out

    def state(self) -> wire.State:
        """The state message of now (before the codec's quantisation)."""
        d, idx, nz, rng = self.data, self.idx, self.noise, self.rng
        q = (
            d.qpos[idx.qpos_adr] + rng.normal(0.0, nz.q_rad, N_MOTORS)
            if nz.q_rad
            else d.qpos[idx.qpos_adr].copy()
        )
        dq = d.qvel[idx.dof_adr] + (rng.normal(0.0, nz.dq_rad_s, N_MOTORS) if nz.dq_rad_s else 0.0)
        tau_true = d.actuator_force[idx.actuator]
        tau = tau_true + (rng.normal(0.0, nz.tau_nm, N_MOTORS) if nz.tau_nm else 0.0)
        flags = np.zeros(N_MOTORS, dtype=np.uint8)
        clamped = np.abs(tau_true) >= TAU_MAX - 1e-6
        flags[clamped] |= wire.FLAG_TORQUE_CLAMPED
        qt = d.qpos[idx.qpos_adr]
        at_limit = (qt <= JOINT_RANGE[:, 0] + 1e-3) | (qt >= JOINT_RANGE[:, 1] - 1e-3)
        flags[at_limit] |= wire.FLAG_AT_LIMIT
        if self.damping:
            flags |= wire.FLAG_DAMPING
        quat = (
            d.sensordata[self._adr_quat : self._adr_quat + 4].copy()
            if self._adr_quat >= 0
            else d.xquat[idx.base_body].copy()
        )
        if nz.quat:
            dtheta = rng.normal(0.0, nz.quat, 3)
            dq_ = np.empty(4)
            mujoco.mju_axisAngle2Quat(
                dq_, dtheta / (np.linalg.norm(dtheta) + 1e-12), float(np.linalg.norm(dtheta))
            )
            out = np.empty(4)
            mujoco.mju_mulQuat(out, quat, dq_)
            quat = out
        if quat[0] < 0:
            quat = -quat
        if self._adr_gyro >= 0:
            gyro = d.sensordata[self._adr_gyro : self._adr_gyro + 3].copy()
        else:
            mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, idx.imu_site, self._vel6, 1)
            gyro = self._vel6[:3].copy()
        acc = d.sensordata[self._adr_acc : self._adr_acc + 3].copy()
        if nz.gyro_rad_s:
            gyro += rng.normal(0.0, nz.gyro_rad_s, 3)
        if nz.acc_m_s2:
            acc += rng.normal(0.0, nz.acc_m_s2, 3)
        ff = self.foot_normal_forces()
        if nz.foot_force_n:
            ff = np.maximum(ff + rng.normal(0.0, nz.foot_force_n, 4), 0.0)
        st = wire.State(
            seq=self.seq,
            tick=int(round(self.t / TICK_UNIT_S)),  # 100 µs units
            q=q,
            dq=dq,
            tau=tau,
            temperature=np.full(N_MOTORS, MOTOR_TEMPERATURE_C, dtype=np.uint8),
            flags=flags,
            quat=quat,
            gyro=gyro,
            acc=acc,
            foot_force=ff,
        )
        return st

    def next_state_seq(self) -> int:
        self.seq += 1
        return self.seq

    # ---- ground truth (evaluation only) ------------------------------------------------
    def _robot_body_set(self) -> set[int]:
        base = self.idx.base_body
        out = set()
        for b in range(self.model.nbody):
            r = b
            while r != 0 and r != base:
                r = int(self.model.body_parentid[r])
            if r == base:
                out.add(b)
        return out

    def truth(self) -> dict:
        """Ground truth as WIRE.md's ``go2/sim/truth`` (plus ``nonfoot_contact``)."""
        d, idx, m = self.data, self.idx, self.model
        b = idx.base_body
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, b, self._vel6, 0)
        linvel_world = self._vel6[3:].copy()
        R = d.xmat[b].reshape(3, 3)
        angvel_body = R.T @ self._vel6[:3]
        feet_pos = [d.geom_xpos[g].tolist() for g in idx.foot_geom]
        # Velocity of each foot sphere's lowest material point (world): what slips on the ground.
        # The centre also moves when the sphere rolls; the contact point's material does not.
        slip_vel = []
        for g in idx.foot_geom:
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_GEOM, int(g), self._vel6, 0)
            w, v = self._vel6[:3], self._vel6[3:]
            slip_vel.append((v + np.cross(w, (0.0, 0.0, -float(m.geom_size[g, 0])))).tolist())
        contact = [False] * 4
        nonfoot = False
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            b1, b2 = int(m.geom_bodyid[g1]), int(m.geom_bodyid[g2])
            r1, r2 = b1 in self._robot_bodies, b2 in self._robot_bodies
            if r1 == r2:
                continue  # self-contact or world-world
            g_robot = g1 if r1 else g2
            if g_robot in self._foot_geoms:
                contact[self._foot_geom_list.index(g_robot)] = True
            else:
                nonfoot = True
        return {
            "seq": self.seq,
            "t": self.t,
            "base_pos": d.xpos[b].tolist(),
            "base_quat": d.xquat[b].tolist(),
            "base_linvel": linvel_world.tolist(),
            "base_angvel": angvel_body.tolist(),
            "com_pos": d.subtree_com[b].tolist(),
            "feet_pos": feet_pos,
            "feet_slip_vel": slip_vel,
            "feet_contact": contact,
            "nonfoot_contact": nonfoot,
            "damping": self.damping,
            "cmd_age_s": None if self.last_valid_cmd_t is None else self.t - self.last_valid_cmd_t,
        }

    def footholds(self) -> dict:
        """``go2/terrain/footholds``: the footholds that exist so far."""
        vis = set(self.visible_pegs)
        return {
            "t": self.t,
            "footholds": [
                {"id": p.id, "x": p.x, "y": p.y, "z": p.z, "radius": p.radius}
                for p in self.scene_spec.pegs
                if p.id in vis
            ],
        }
