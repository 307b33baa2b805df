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

import math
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
_U8_CLAMPED = np.uint8(wire.FLAG_TORQUE_CLAMPED)
_U8_AT_LIMIT = np.uint8(wire.FLAG_AT_LIMIT)
_U8_DAMPING = np.uint8(wire.FLAG_DAMPING)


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
    lockstep_timeouts: int = 0  # lockstep: ticks whose wait for the answer ran out its wall-time timeout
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
        self._timestep = float(self.model.opt.timestep)
        self._init_views()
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
        self._init_tables()
        # Sensor addresses (IMU at the imu site).
        site = self.idx.imu_site
        self._adr_gyro = _sensor_adr(self.model, mujoco.mjtSensor.mjSENS_GYRO, site)
        self._adr_acc = _sensor_adr(self.model, mujoco.mjtSensor.mjSENS_ACCELEROMETER, site)
        self._adr_quat = _sensor_adr(self.model, mujoco.mjtSensor.mjSENS_FRAMEQUAT, site)
        if self._adr_acc < 0:
            raise RuntimeError("robot model has no accelerometer at the imu site")
        # Pegs: the visible set only changes when t crosses a t_appear; [lo, hi) is the span of
        # simulated time over which the current set holds (empty until the first update).
        self._peg_t_appear = sorted({float(p.t_appear) for p in self.scene_spec.pegs})
        self._pegs_lo, self._pegs_hi = float("inf"), float("-inf")
        self._update_pegs()

    # ---- per-tick caches (set up once; the hot path reads them) ------------------------
    def _init_views(self) -> None:
        """Views into MuJoCo's model/data buffers (allocated once, never moved) and constants."""
        m, d, idx = self.model, self.data, self.idx
        b = idx.base_body
        self._gain0 = m.actuator_gainprm[:, 0]
        self._bias0 = m.actuator_biasprm[:, 0]
        self._bias1 = m.actuator_biasprm[:, 1]
        self._bias2 = m.actuator_biasprm[:, 2]
        self._ctrl = d.ctrl
        self._qpos, self._qvel, self._actuator_force = d.qpos, d.qvel, d.actuator_force
        self._sensordata = d.sensordata
        self._base_xfrc_f = d.xfrc_applied[b, :3]
        self._base_xpos, self._base_xquat = d.xpos[b], d.xquat[b]
        self._base_RT = d.xmat[b].reshape(3, 3).T
        self._base_com = d.subtree_com[b]
        self._geom_xpos = d.geom_xpos
        self._tau_clamp = TAU_MAX - 1e-6
        self._q_lo = JOINT_RANGE[:, 0] + 1e-3
        self._q_hi = JOINT_RANGE[:, 1] - 1e-3
        self._temperature = np.full(N_MOTORS, MOTOR_TEMPERATURE_C, dtype=np.uint8)
        self._zeros12 = np.zeros(N_MOTORS)
        self._watchdog_kd = np.full(N_MOTORS, WATCHDOG_KD)
        self._pushes = [
            (float(p.t_s), p.t_s + p.duration_s, np.asarray(p.force_n, dtype=float)) for p in self.scenario.pushes
        ]

    def _init_tables(self) -> None:
        """Per-geom lookups for the contact loops and the foot constants of truth()."""
        m = self.model
        self._vel6_w = self._vel6[:3]  # angular part of mj_objectVelocity's output
        self._geom_is_robot = [int(m.geom_bodyid[g]) in self._robot_bodies for g in range(m.ngeom)]
        self._geom_leg = [-1] * m.ngeom
        for leg, g in reversed(list(enumerate(self._foot_geom_list))):
            self._geom_leg[g] = leg  # first index wins, as list.index
        self._foot_geom_idx = np.asarray(self._foot_geom_list, dtype=np.int64)
        # Contact point of each foot sphere below its centre: (0, 0, -radius) [m, world].
        self._foot_minus_r = [-float(m.geom_size[g, 0]) for g in self._foot_geom_list]
        nz = self.noise
        # One draw of standard normals per state message, in the order the fields take them.
        sizes = (
            (nz.q_rad, N_MOTORS),
            (nz.dq_rad_s, N_MOTORS),
            (nz.tau_nm, N_MOTORS),
            (nz.quat, 3),
            (nz.gyro_rad_s, 3),
            (nz.acc_m_s2, 3),
            (nz.foot_force_n, 4),
        )
        scale: list[float] = []
        self._noise_slices: list[slice | None] = []
        for sigma, n in sizes:
            if sigma:
                self._noise_slices.append(slice(len(scale), len(scale) + n))
                scale += [float(sigma)] * n
            else:
                self._noise_slices.append(None)
        self._noise_scale = np.array(scale)
        self._noise_n = len(scale)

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
        act = self.idx.actuator
        self._gain0[act] = t_ff + kp * p_des + kd * v_des
        self._bias0[act] = 0.0
        self._bias1[act] = -kp
        self._bias2[act] = -kd
        self._ctrl[act] = 1.0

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
            z = self._zeros12
            self._set_motor_law(z, z, z, self._watchdog_kd, z)
        if self.damping:
            self.counters.watchdog_ticks += 1

    # ---- time --------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Simulated time [s]."""
        return self.tick * STEPS_PER_TICK * self._timestep

    def step_tick(self, answered_seq: int | None = None) -> None:
        """Advance one 2 ms control period (10 physics steps).

        answered_seq: seq of the last published state; a command with another ack counts as a
        deadline miss (only once a controller has spoken).
        """
        if answered_seq is not None:
            self.count_deadline(answered_seq)
        self._watchdog()
        self._apply_pushes()
        mujoco.mj_step(self.model, self.data, nstep=STEPS_PER_TICK)
        self.tick += 1
        self.counters.ticks += 1
        self._update_pegs()

    def count_deadline(self, answered_seq: int) -> None:
        """Count a deadline miss if the command in force does not answer state ``answered_seq``
        (only once a controller has spoken)."""
        if self.last_valid_cmd_t is not None and self.last_ack != answered_seq:
            self.counters.deadline_misses += 1

    def _apply_pushes(self) -> None:
        t = self.t
        f: np.ndarray | None = None
        for t0, t1, force in self._pushes:
            if t0 <= t < t1:
                if f is None:
                    f = np.zeros(3)
                f += force
        if f is None:
            self._base_xfrc_f.fill(0.0)
        else:
            self._base_xfrc_f[:] = f

    def _update_pegs(self) -> None:
        if not self._peg_t_appear:
            return
        t = self.t
        if self._pegs_lo <= t < self._pegs_hi:
            return  # no t_appear crossed: the pegs are where they were
        self.visible_pegs = set_pegs_visible(self.model, self.data, self.handles, self.scene_spec, t)
        self._pegs_lo = max((ta for ta in self._peg_t_appear if ta <= t), default=float("-inf"))
        self._pegs_hi = min((ta for ta in self._peg_t_appear if ta > t), default=float("inf"))

    # ---- sensors -----------------------------------------------------------------------
    def foot_normal_forces(self) -> np.ndarray:
        """Normal contact force on each foot [N], interface order FR, FL, RR, RL."""
        out = [0.0, 0.0, 0.0, 0.0]
        d = self.data
        if d.ncon:
            m, f6, geom_leg, contact_force = self.model, self._force6, self._geom_leg, mujoco.mj_contactForce
            con = d.contact
            for i, (g1, g2) in enumerate(zip(con.geom1.tolist(), con.geom2.tolist(), strict=True)):
                leg = geom_leg[g1]
                if leg < 0:
                    leg = geom_leg[g2]
                    if leg < 0:
                        continue
                contact_force(m, d, i, f6)
                out[leg] += abs(f6.item(0))
        return np.array(out)

    def state(self) -> wire.State:
        """The state message of now (before the codec's quantisation)."""
        idx = self.idx
        sl_q, sl_dq, sl_tau, sl_quat, sl_gyro, sl_acc, sl_ff = self._noise_slices
        # All of this message's noise in one draw (the same stream as one draw per field).
        z = self._noise_scale * self.rng.standard_normal(self._noise_n) if self._noise_n else None
        qt = self._qpos[idx.qpos_adr]
        q = qt + z[sl_q] if sl_q is not None else qt.copy()  # type: ignore[index]
        dq = self._qvel[idx.dof_adr] + (z[sl_dq] if sl_dq is not None else 0.0)  # type: ignore[index]
        tau_true = self._actuator_force[idx.actuator]
        tau = tau_true + (z[sl_tau] if sl_tau is not None else 0.0)  # type: ignore[index]
        flags = (np.abs(tau_true) >= self._tau_clamp).view(np.uint8) * _U8_CLAMPED
        at_limit = (qt <= self._q_lo) | (qt >= self._q_hi)
        flags |= at_limit.view(np.uint8) * _U8_AT_LIMIT
        if self.damping:
            flags |= _U8_DAMPING
        sd = self._sensordata
        a = self._adr_quat
        quat = sd[a : a + 4].copy() if a >= 0 else self.data.xquat[idx.base_body].copy()
        if sl_quat is not None:
            dtheta = z[sl_quat]  # type: ignore[index]
            angle = math.sqrt(dtheta.dot(dtheta))  # = np.linalg.norm(dtheta), bit for bit
            dq_ = np.empty(4)
            mujoco.mju_axisAngle2Quat(dq_, dtheta / (angle + 1e-12), angle)
            out = np.empty(4)
            mujoco.mju_mulQuat(out, quat, dq_)
            quat = out
        if quat[0] < 0:
            quat = -quat
        a = self._adr_gyro
        if a >= 0:
            gyro = sd[a : a + 3] + z[sl_gyro] if sl_gyro is not None else sd[a : a + 3].copy()  # type: ignore[index]
        else:
            mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, idx.imu_site, self._vel6, 1)
            gyro = self._vel6[:3] + z[sl_gyro] if sl_gyro is not None else self._vel6[:3].copy()  # type: ignore[index]
        a = self._adr_acc
        acc = sd[a : a + 3] + z[sl_acc] if sl_acc is not None else sd[a : a + 3].copy()  # type: ignore[index]
        ff = self.foot_normal_forces()
        if sl_ff is not None:
            ff += z[sl_ff]  # type: ignore[index]
            np.maximum(ff, 0.0, out=ff)
        return wire.State(
            seq=self.seq,
            tick=int(round(self.t / TICK_UNIT_S)),  # 100 µs units
            q=q,
            dq=dq,
            tau=tau,
            temperature=self._temperature.copy(),
            flags=flags,
            quat=quat,
            gyro=gyro,
            acc=acc,
            foot_force=ff,
        )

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
        d, m = self.data, self.model
        vel6 = self._vel6
        object_velocity, obj_geom = mujoco.mj_objectVelocity, mujoco.mjtObj.mjOBJ_GEOM
        object_velocity(m, d, mujoco.mjtObj.mjOBJ_BODY, self.idx.base_body, vel6, 0)
        linvel_world = vel6[3:].tolist()
        angvel_body = (self._base_RT @ self._vel6_w).tolist()
        feet_pos = self._geom_xpos[self._foot_geom_idx].tolist()
        # Velocity of each foot sphere's lowest material point (world): what slips on the ground.
        # The centre also moves when the sphere rolls; the contact point's material does not.
        # v + w x (0, 0, -r), written out as numpy.cross evaluates it.
        slip_vel = []
        for g, mr in zip(self._foot_geom_list, self._foot_minus_r, strict=True):
            object_velocity(m, d, obj_geom, g, vel6, 0)
            wx, wy, wz, vx, vy, vz = vel6.tolist()
            slip_vel.append([vx + (wy * mr - wz * 0.0), vy + (wz * 0.0 - wx * mr), vz + (wx * 0.0 - wy * 0.0)])
        contact = [False] * 4
        nonfoot = False
        if d.ncon:
            is_robot, geom_leg = self._geom_is_robot, self._geom_leg
            con = d.contact
            for g1, g2 in zip(con.geom1.tolist(), con.geom2.tolist(), strict=True):
                r1 = is_robot[g1]
                if r1 == is_robot[g2]:
                    continue  # self-contact or world-world
                leg = geom_leg[g1 if r1 else g2]
                if leg >= 0:
                    contact[leg] = True
                else:
                    nonfoot = True
        t = self.t
        return {
            "seq": self.seq,
            "t": t,
            "base_pos": self._base_xpos.tolist(),
            "base_quat": self._base_xquat.tolist(),
            "base_linvel": linvel_world,
            "base_angvel": angvel_body,
            "com_pos": self._base_com.tolist(),
            "feet_pos": feet_pos,
            "feet_slip_vel": slip_vel,
            "feet_contact": contact,
            "nonfoot_contact": nonfoot,
            "damping": self.damping,
            "cmd_age_s": None if self.last_valid_cmd_t is None else t - self.last_valid_cmd_t,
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
