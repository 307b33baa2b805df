"""The VBL-QP teacher tick: estimate + model + plan → ground reaction forces → joint command.

Per tick (DESIGN.md "The mathematics" and the feasibility findings):

1. Reference (:func:`build_reference`): CoM xy from the plan (anchor, blend towards the support
   line, the line point **re-projected onto the current support feet every tick**), CoM height
   and yaw held from the first force-controlled tick, R_d yaw-only (level), ω_d = 0, v_d = 0
   except while a shift moves the reference (its rate is fed forward; zero in two-leg mode).
2. e (12) = error_state of the whole-robot rigid body (payload-corrected CoM, its velocity,
   base orientation, body rate) against the reference.
3. f_ref from ``reference_forces`` on the loaded feet. The QP chooses the forces of the plan's
   support feet; a foot being unloaded before a lift or reloaded after a touchdown is outside
   the support and gets an imposed vertical force, its load factor λ times its all-feet share,
   while the support feet carry λ·(all-feet split) + (1 − λ)·(support-only split). So the
   two-leg controller is already in charge while the lifting feet's forces ramp to zero, and
   nothing jumps at lift-off. On four support feet an integral term on the CoM error is added
   (rolling friction of the feet and joint stiction act like a dead band of several N there);
   it decays on two feet.
4. A, B from ``vbl_matrices`` with r_i = contact point − CoM and the composite inertia about the
   CoM (A with every loaded foot's force, B with the support feet's columns); P from
   the Riccati equation, solved at once on the first tick and on a support change, and
   otherwise re-solved every ``riccati_every`` ticks one piece per tick (the model, a
   sign-iteration step, P, its check: :class:`controller.vbl.SignRiccati`; no tick carries a
   whole solve), on the teacher's ticks
   only: a network's tick does not use P, and when the teacher takes over from a network P is
   solved at once from that tick's model. The periodic re-solve is not on the state-to-command
   path: the tick notes its model, and :meth:`BalanceController.after_command` (called once the
   command is out) starts or steps the solve, so a converged P is used from the next tick on
   (it was ~90 µs a step and ~330 µs on a solve's first tick, right before the QP; ~0.1 ms a
   piece now). Between solves B is
   rebuilt each tick from J⁻¹R_dᵀ cached at the solve's start (:func:`input_matrix`). Four feet
   use ``q_diag_four`` (stiffer CoM position), two feet ``q_diag`` (the findings' weights).
5. δf from ``ForceQP.solve`` (or, in two-leg mode with a network for the pair, δu from the
   network and a runtime guard onto the friction pyramid and force bounds).
6. Stance legs: τ = −J_footᵀR_bᵀf + the legs' bias torques (gravity, velocity terms) + the
   model's joint damping b·q̇ and dry friction F_c·tanh(q̇/v_s) fed forward, sent as ``t_ff``
   with kp = 0 and a small kd. Swing legs: joint PD on the IK of the plan's foot target, the
   IK of its velocity as v_des, the legs' bias torques as ``t_ff``.

Held model (data collection, :mod:`controller.collect`): ``tick(..., held=LtiModel)`` skips
steps 3-4 and uses the caller's two-foot model instead: u_d, B and P held constant over a
segment (the paper's LTI assumption), the CoM height reference from the model; the xy
reference still comes from the plan (re-projected onto the current feet), no integral term.

Failures are explicit. A QP that does not say "solved", or a reference-force or model error,
keeps the previous tick's forces (restricted to the current support) for that tick and counts
one failure; ``qp_fail_limit`` consecutive failures are reported in :class:`BalanceOutput`
(``failed``), and the caller (``controller.core``) then leaves the schedule for its fallback,
STAND (joint PD to the home pose: with all feet brought down that is the safest posture; DAMP
is kept for a fall). A Riccati failure keeps the previous P (and counts as a failure when
there is none).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from controller import tick_kernels as tk
from controller.force_qp import ForceQP, ForceQPConfig, QPResult
from controller.frozen import new_frozen
from controller.robot_model import ModelState, RobotModel, stance_torques
from controller.schedule import PhasePlan, support_mask
from controller.selector import (
    CertifiedFamily,
    CertifiedRegion,
    LyapunovWatch,
    NominalPlant,
    WatchConfig,
    network_may_act,
    outside_box,
    plant_mismatch,
)
from controller.so3 import hat, yaw_rot
from controller.stand import JointCommand
from controller.vbl import (
    Q_DIAG_DEFAULT,
    Reference,
    RigidBodyState,
    SignRiccati,
    VblError,
    error_state,
    lqr_weights,
    reference_forces,
    vbl_matrices,
)
from go2 import gesv
from go2.constants import CONTROL_DT, E_P, E_V, E_W, F_MAX, F_MIN, GRAVITY, N_E, N_LEGS, N_MOTORS
from go2.kinematics import KinematicsError, k_swing_ik, leg_ik

#: A two-leg δu source: e (12,) → δu (6,) [N] of the two stance feet, interface order.
DuPolicy = Callable[[np.ndarray], np.ndarray]


class BalanceError(ValueError):
    """Bad balance configuration (one line: field, value, what is allowed)."""


@dataclass(frozen=True)
class BalanceConfig:
    """Weights, limits and leg gains of the VBL-QP teacher.

    q_diag: LQR state weights for [p, v, e_R, ω body] (12,) on two feet (the findings');
    q_diag_four: the same on three or four feet (CoM position 10× stiffer: with four feet the
    CoM must reach the support diagonal within a millimetre before a lift); r_weight: R = r·I
    per force component; smoothing: weight on δu − δu_prev; mu: friction coefficient assumed
    by the QP (below the ground's 0.8: margin); f_min, f_max: normal force bounds [N];
    riccati_every: ticks between Riccati solves; stance_kd: joint damping gain on stance legs
    [N·m·s/rad]; swing_kp [N·m/rad], swing_kd [N·m·s/rad]: swing-leg joint PD; damping_comp,
    friction_comp: fractions of the model's joint damping and dry friction fed forward on
    stance legs; friction_vel_rad_s: velocity scale of the smooth sign tanh(q̇/v_s) [rad/s];
    qp_fail_limit: consecutive failed ticks that end force control; ki_com: integral gain on
    the CoM position error on four feet [N/(m·s)] per axis; f_int_max_n: its bound [N];
    int_decay_s: its decay time constant on two feet [s]; max_stance_change_m [m],
    max_mass_change [fraction]: a network acts in a two-leg phase only if the support line is
    within this of its nominal one and the estimated mass within this of its nominal mass
    (:func:`controller.selector.plant_mismatch`; 5 cm, ~10 % of the Go2's 0.48 m diagonal; 3 %,
    0.46 kg of the Go2's 15.2 kg).
    """

    q_diag: tuple[float, ...] = tuple(float(v) for v in Q_DIAG_DEFAULT)
    q_diag_four: tuple[float, ...] = (2e5, 2e5, 5e4, 2e3, 2e3, 2e3, 3e4, 3e4, 3e4, 3e3, 3e3, 3e3)
    r_weight: float = 1.0
    smoothing: float = 1e-3
    mu: float = 0.6
    f_min: float = F_MIN
    f_max: float = F_MAX
    riccati_every: int = 25
    #: ticks between solves ahead of a support change (the model of the next support moves slowly)
    ahead_every: int = 100
    stance_kd: float = 0.5
    swing_kp: float = 60.0
    swing_kd: float = 2.0
    damping_comp: float = 1.0
    friction_comp: float = 1.0
    friction_vel_rad_s: float = 0.02
    qp_fail_limit: int = 5
    ki_com: tuple[float, float, float] = (3000.0, 3000.0, 1000.0)
    f_int_max_n: float = 15.0
    int_decay_s: float = 0.3
    max_stance_change_m: float = 0.05
    max_mass_change: float = 0.03

    def __post_init__(self) -> None:
        for name in ("q_diag", "q_diag_four"):
            qd = getattr(self, name)
            if len(qd) != N_E or any(not (math.isfinite(v) and v >= 0.0) for v in qd):
                raise BalanceError(f"balance.{name}: {qd!r} is not allowed (needs {N_E} finite values >= 0)")
        positive = ("r_weight", "mu", "f_max", "friction_vel_rad_s", "int_decay_s", "max_stance_change_m",
                    "max_mass_change")
        for name in positive:
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise BalanceError(f"balance.{name}: {v!r} is not allowed (needs a finite value > 0)")
        nonneg = ("smoothing", "f_min", "stance_kd", "swing_kp", "swing_kd", "damping_comp", "friction_comp",
                  "f_int_max_n")
        for name in nonneg:
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise BalanceError(f"balance.{name}: {v!r} is not allowed (needs a finite value >= 0)")
        if len(self.ki_com) != 3 or any(not (math.isfinite(v) and v >= 0.0) for v in self.ki_com):
            raise BalanceError(f"balance.ki_com: {self.ki_com!r} is not allowed (needs 3 finite values >= 0)")
        if not self.f_min < self.f_max:
            raise BalanceError(f"balance.f_min: {self.f_min!r} is not allowed (needs < f_max = {self.f_max})")
        if self.riccati_every < 1 or self.qp_fail_limit < 1:
            raise BalanceError(
                f"balance.riccati_every, qp_fail_limit: {self.riccati_every}, {self.qp_fail_limit} "
                "are not allowed (need >= 1)"
            )
        if self.stance_kd > 10.0 or self.swing_kd > 10.0 or self.swing_kp > 500.0:
            raise BalanceError(
                f"balance gains kp {self.swing_kp}, kd {self.stance_kd}/{self.swing_kd} are not allowed "
                "(the wire carries kp <= 500, kd <= 10)"
            )

    def qp_config(self) -> ForceQPConfig:
        return ForceQPConfig(
            mu=self.mu, f_min=self.f_min, f_max=self.f_max, r_weight=self.r_weight, smoothing=self.smoothing
        )


@dataclass
class BalanceMemory:
    """What the teacher remembers between ticks (explicit, loggable).

    P: Riccati solution (None before the first); P_support: the support set it was solved
    for; ticks_since_riccati; f_prev, delta_f_prev: last applied forces and increments (4, 3)
    [N]; fail_count: consecutive failed ticks; f_int: the four-foot integral term, total
    force [N, world] (3,); z_d, yaw_d: CoM height [m] and yaw [rad] held as reference (None
    until the first tick).
    """

    P: np.ndarray | None = None
    P_support: tuple[bool, ...] | None = None
    ticks_since_riccati: int = 0
    P_behind: bool = False  # a network has acted since P was last solved (P is not refreshed then)
    f_prev: np.ndarray = field(default_factory=lambda: np.zeros((N_LEGS, 3)))
    delta_f_prev: np.ndarray = field(default_factory=lambda: np.zeros((N_LEGS, 3)))
    fail_count: int = 0
    f_int: np.ndarray = field(default_factory=lambda: np.zeros(3))
    z_d: float | None = None
    yaw_d: float | None = None
    riccati_job: SignRiccati | None = None  # the periodic re-solve in progress
    riccati_job_JiRt: np.ndarray = field(default_factory=lambda: np.eye(3))  # J⁻¹R_dᵀ at its start
    # The teacher tick's model for the periodic re-solve, taken by ``after_command`` (None: none asked).
    refresh_model: tuple | None = None
    # The solve ahead: P for the support set the plan goes to next, solved off the command's path
    # while the current phase runs, so that the tick of the support change needs no whole solve.
    ahead_model: tuple | None = None  # this tick's model for it, taken by ``after_command``
    ahead_job: SignRiccati | None = None  # in progress
    ahead_key: tuple[bool, ...] | None = None  # the support set of ahead_job / ahead_P
    ahead_P: np.ndarray | None = None  # ready, for ahead_key
    ahead_job_JiRt: np.ndarray = field(default_factory=lambda: np.eye(3))  # J⁻¹R_dᵀ of ahead_job's model
    ahead_JiRt: np.ndarray = field(default_factory=lambda: np.eye(3))  # J⁻¹R_dᵀ of ahead_P's model
    ticks_since_ahead: int = 0
    whole_solves: int = 0  # support changes (and the first tick, hand-overs) solved whole in the tick
    ahead_used: int = 0  # support changes that took the P solved ahead
    selector_pair: str | None = None  # the two-leg phase the selector's latch belongs to
    selector_why: str = ""  # why the teacher took over from the network in it ("" : it did not)
    selector_left: bool = False  # the error left the box under the teacher in it (four legs asked)
    selector_watch: LyapunovWatch | None = None  # the phase's Lyapunov watch (a certified region only)


@dataclass(frozen=True)
class BodyEstimate:
    """The whole-robot rigid body as the controller sees it: payload-corrected CoM [m, world],
    its velocity [m/s, world], mass [kg], composite inertia about the CoM [kg·m², world],
    base orientation and body rate [rad/s]."""

    p_com_world: np.ndarray
    v_com_world: np.ndarray
    mass_kg: float
    I_com_world: np.ndarray
    R_world_base: np.ndarray
    w_base: np.ndarray
    com_offset_yaw_m: tuple[float, float] | None = None  # the payload estimate's CoM offset [m, yaw frame]


@dataclass(frozen=True)
class BalanceOutput:
    """One teacher tick's results, for the log and the caller.

    ref: the reference; e (12,); delta_f, f_world (4, 3) [N] (zero rows for swing feet);
    qp: the QP result (None when a network gave δu or the tick failed before the QP);
    source: "qp" | "nn" | "previous" (forces kept after a failure); riccati_solved: P was
    solved whole this tick, before its QP (a periodic re-solve that converges after the command
    is :meth:`BalanceController.after_command`'s answer); failure: text of this tick's failure ("" if none); failed: the
    consecutive-failure limit was reached; support: the feet whose forces were chosen (4,).
    """

    ref: Reference
    e: np.ndarray
    delta_f: np.ndarray
    f_world: np.ndarray
    qp: QPResult | None
    source: str
    riccati_solved: bool
    failure: str
    failed: bool
    support: np.ndarray
    selector: str = ""  # the selector's decision of this tick, if it made one ("" : none)
    leave_two_leg: str = ""  # why the error left the Table I box under the teacher ("" : it did not)


@dataclass(frozen=True)
class LtiModel:
    """A two-foot VBL model held constant by the caller (data collection, module docstring).

    support: the two support feet (4,) bool; z_d: CoM reference height [m]; u_d: reference
    forces of the support feet (2, 3) [N, world], interface order; B (12, 6) and P (12, 12):
    the model's input matrix and Riccati solution.
    """

    support: np.ndarray
    z_d: float
    u_d: np.ndarray
    B: np.ndarray
    P: np.ndarray


#: The kernels' stand-in for an absent swing target.
_NO_TARGET = np.zeros(3)
_NO_TARGET.flags.writeable = False

#: Leg of each motor row (interface order): ``mask[_LEG_OF_ROW]`` is ``np.repeat(mask, 3)``.
_LEG_OF_ROW = np.repeat(np.arange(N_LEGS), 3)


def yaw_of(R: np.ndarray) -> float:
    """Yaw [rad] of a rotation (heading of the body x axis in the world xy plane)."""
    return math.atan2(float(R[1, 0]), float(R[0, 0]))


def build_reference(
    plan: PhasePlan, p_contact_world: np.ndarray, z_d: float, yaw_d: float
) -> Reference:
    """The rigid-body reference of this tick (module docstring, step 1).

    p_contact_world (4, 3) [m]: current foot contact points (the support line is re-projected
    onto them); z_d [m], yaw_d [rad]: held CoM height and heading.
    """
    p = np.empty(3)
    v = np.zeros(3)
    p[:2] = plan.com_anchor_xy
    if plan.line_legs is not None and plan.com_blend > 0.0:
        a, b = plan.line_legs
        pa, pb = p_contact_world[a, :2], p_contact_world[b, :2]
        line_pt = pa + plan.line_frac * (pb - pa)
        p[:2] = plan.com_anchor_xy + plan.com_blend * (line_pt - plan.com_anchor_xy)
        v[:2] = plan.com_blend_rate * (line_pt - plan.com_anchor_xy)
    p[2] = z_d
    return Reference(p_com_world=p, v_com_world=v, R_world_base=yaw_rot(yaw_d), w_world=np.zeros(3))


def inertia_map(I_com_world: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """J⁻¹R_dᵀ (3, 3) with J = R_dᵀ I R_d the body-frame composite inertia [1/(kg·m²)]."""
    J_body = R_d.T @ I_com_world @ R_d
    return gesv.solve(J_body, R_d.T)


def input_matrix(mass_kg: float, JiRt: np.ndarray, r_feet_world: np.ndarray) -> np.ndarray:
    """B (12, 3n) of the VBL model (``vbl_matrices``'s B): B[v, i] = I/m, B[ω, i] = J⁻¹R_dᵀ[r_i]^.

    mass_kg [kg]; JiRt from :func:`inertia_map`; r_feet_world (n, 3) [m] foot − CoM.
    """
    n = r_feet_world.shape[0]
    B = np.zeros((N_E, 3 * n))
    B[E_V] = np.tile(np.eye(3) / mass_kg, n)
    for i in range(n):
        c = 3 * i
        B[E_W, c : c + 3] = JiRt @ hat(r_feet_world[i])
    return B


def guard_forces(f_world: np.ndarray, support: np.ndarray, mu: float, f_lo: np.ndarray, f_hi: np.ndarray) -> np.ndarray:
    """Clip forces (4, 3) [N] onto the inscribed friction pyramid and per-foot normal bounds;
    rows of non-support feet become zero (the runtime guard of a network's δu)."""
    out = np.zeros((N_LEGS, 3))
    c = mu / math.sqrt(2.0)
    for leg in np.flatnonzero(support):
        fz = min(max(float(f_world[leg, 2]), float(f_lo[leg])), float(f_hi[leg]))
        lim = c * fz
        out[leg] = (min(max(float(f_world[leg, 0]), -lim), lim), min(max(float(f_world[leg, 1]), -lim), lim), fz)
    return out


class BalanceController:
    """The VBL-QP teacher (module docstring). Holds the OSQP workspace; state is in ``mem``.

    cfg: weights, limits, gains; robot: the controller's model (its joint damping and dry
    friction are fed forward); networks: optional per-pair δu sources for two-leg mode
    (``{"lfrh": policy, "rflh": policy}``), the hook for the neural controllers.
    """

    def __init__(
        self,
        cfg: BalanceConfig,
        robot: RobotModel,
        networks: dict[str, DuPolicy] | None = None,
        regions: dict[str, CertifiedRegion | None] | None = None,
        plants: dict[str, NominalPlant] | None = None,
        families: dict[str, CertifiedFamily | None] | None = None,
        watch: WatchConfig | None = None,
    ) -> None:
        self.cfg = cfg
        # Per-tick constants of the stance-leg command: the model's joint damping and dry friction
        # times their feed-forward fractions (the products as the formula groups them).
        self._damping_ff = cfg.damping_comp * robot.joint_damping
        self._friction_ff = cfg.friction_comp * robot.joint_frictionloss
        self._kd_stance = np.full(N_MOTORS, cfg.stance_kd)
        self._f_lo, self._f_hi = np.full(N_LEGS, cfg.f_min), np.full(N_LEGS, cfg.f_max)  # a network's guard
        self.qp = ForceQP(cfg.qp_config())
        self.networks = dict(networks or {})
        self.regions = dict(regions or {})  # per pair: the network's certified region (None: box only)
        self.plants = dict(plants or {})  # per pair: the network's nominal plant (absent: not checked)
        self.families = dict(families or {})  # per pair: its certified family (absent: the nominal tolerance)
        self.watch_cfg = watch or WatchConfig()  # the Lyapunov watch of a network with a certified region
        self.mem = BalanceMemory()
        self._JiRt = np.eye(3)
        self._Q_R = {
            n: lqr_weights(n, np.array(cfg.q_diag if n == 2 else cfg.q_diag_four), cfg.r_weight) for n in (2, 3, 4)
        }
        # Per-tick constants and buffers of the compiled path (controller.tick_kernels).
        self._ki_com = np.array(cfg.ki_com, dtype=float)
        self._int_decay = math.exp(-CONTROL_DT / cfg.int_decay_s)
        self._B_buf = {n: np.zeros((N_E, 3 * n)) for n in (2, 3, 4)}  # this tick's B (the QP only reads it)
        self._ramp_buf = np.zeros(N_LEGS, dtype=bool)

    # ---- forces ---------------------------------------------------------------------------
    def _reference_forces(
        self, plan: PhasePlan, body: BodyEstimate, p_contact: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Reference forces (4, 3) [N] of every loaded foot, and the mask of ramping feet (step 3).

        Support feet (the QP's) and ramping feet (not in the QP: their force is imposed) share
        m g by λ·f_ref(all loaded feet) + (1 − λ)·f_ref(support feet only) with λ the ramping
        feet's load; a ramping foot gets λ times its all-feet share. Compiled
        (:func:`controller.tick_kernels.k_reference_forces`); where it declines (no reference
        forces, a non-finite input) :meth:`_reference_forces_numpy` decides (and raises).
        """
        f = np.empty((N_LEGS, 3))
        ramp = np.empty(N_LEGS, dtype=bool)
        try:
            code = tk.k_reference_forces(float(body.mass_kg), GRAVITY, body.p_com_world, p_contact,
                                         np.asarray(plan.support, dtype=bool), plan.load, f, ramp)
        except TypeError:  # an input of another dtype or shape than the kernel's
            code = tk.USE_NUMPY
        if code != tk.OK:
            return self._reference_forces_numpy(plan, body, p_contact)
        return f, ramp

    def _reference_forces_numpy(
        self, plan: PhasePlan, body: BodyEstimate, p_contact: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_reference_forces` in numpy (the kernel's reference)."""
        support = plan.support
        ramp = ~support & (plan.load > 0.0)
        f = np.zeros((N_LEGS, 3))
        if not ramp.any():
            f[support] = reference_forces(body.mass_kg, body.p_com_world, p_contact[support])
            return f, ramp
        loaded = support | ramp
        lam = float(plan.load[ramp].max())
        f[support] = reference_forces(body.mass_kg, body.p_com_world, p_contact[support])
        f_all = np.zeros((N_LEGS, 3))
        try:
            f_all[loaded] = reference_forces(body.mass_kg, body.p_com_world, p_contact[loaded])
        except VblError:
            # CoM just outside the loaded feet's polygon (a landed foot beside the diagonal):
            # equal shares for the ramping feet, the rest on the support by the lever rule.
            share = body.mass_kg * GRAVITY / int(loaded.sum())
            f_all[ramp, 2] = share
            f_all[support] = f[support] * (1.0 - share * int(ramp.sum()) / (body.mass_kg * GRAVITY))
        f = lam * f_all + (1.0 - lam) * f
        f[ramp] = f_all[ramp] * plan.load[ramp, None]
        return f, ramp

    def _solve_riccati(self, A: np.ndarray, B: np.ndarray, support: np.ndarray) -> str:
        """Re-solve P now (first tick, support change); on failure keep the previous P and
        return the error text."""
        mem = self.mem
        Q, R = self._Q_R[int(support.sum())]
        mem.ticks_since_riccati = 0
        mem.riccati_job = None
        try:
            mem.P = SignRiccati(A, B, Q, R).solve()
        except VblError as exc:
            return str(exc)
        mem.P_support = tuple(bool(x) for x in support)
        mem.P_behind = False
        return ""

    def after_command(self) -> bool:
        """The tick's work that its command does not wait for; call it once the command is out.

        The periodic Riccati re-solve, one piece per teacher tick (:class:`SignRiccati`: a
        sign-iteration step, or P and its checks), on the model the tick noted: every
        ``riccati_every`` ticks a call builds that tick's A, B and the solve, the next ones step
        it; when it is done (~11 ticks later) its P and the J⁻¹R_dᵀ of its start replace the held
        ones, for the next tick's QP. A call takes ~0.08-0.12 ms median, ~0.2 ms p99 (replayed on
        this project's machine; a solve's start and finish took ~0.33 ms each in one piece), so this
        work, off the command's path, seldom still runs when the next state comes. A failed
        re-solve keeps the previous P. Returns whether P was replaced. A tick without a call leaves its model noted
        until the next tick replaces it (nothing else waits for it)."""
        ahead, self.mem.ahead_model = self.mem.ahead_model, None
        if ahead is not None:
            self._step_ahead(*ahead)
        model, self.mem.refresh_model = self.mem.refresh_model, None
        if model is None:
            return False
        return self._refresh_riccati(*model)

    def _step_ahead(self, mass_kg: float, I_com_world: np.ndarray, R_d: np.ndarray, p_contact: np.ndarray,
                    p_com: np.ndarray, f_ref4: np.ndarray, loaded: np.ndarray, nxt: np.ndarray) -> None:
        """One piece of the solve ahead (:class:`SignRiccati`, as the periodic re-solve): P for the
        support set ``nxt`` on this tick's model, A from the feet loaded now (those of the support
        change's tick: the next support and the feet ramping), B from ``nxt``'s feet. Started
        again every ``ahead_every`` ticks while the phase lasts, so P is at most that old."""
        mem = self.mem
        key = tuple(bool(x) for x in nxt)
        job = mem.ahead_job
        if job is not None and mem.ahead_key != key:
            job = mem.ahead_job = None  # the plan now goes elsewhere
        if job is None:
            fresh = mem.ahead_P is not None and mem.ahead_key == key and mem.ticks_since_ahead < self.cfg.ahead_every
            if fresh or not np.all(loaded[nxt]):
                return  # a next support foot not loaded yet (not on the ground): wait for it
            A, B_all = vbl_matrices(mass_kg, I_com_world, R_d, p_contact[loaded] - p_com, f_ref4[loaded])
            Q, R = self._Q_R[int(nxt.sum())]
            if mem.ahead_key != key:
                mem.ahead_P = None  # solved for another support set: never taken for this one
            mem.ahead_job = SignRiccati(A, B_all[:, np.repeat(nxt[loaded], 3)], Q, R)
            mem.ahead_key = key
            mem.ahead_job_JiRt = inertia_map(I_com_world, R_d)
            mem.ticks_since_ahead = 0
            return
        try:
            if not job.step():
                return
        except VblError:
            mem.ahead_job = None  # the support change solves whole, as without it
            return
        mem.ahead_job = None
        mem.ahead_P, mem.ahead_JiRt = job.P, mem.ahead_job_JiRt

    @staticmethod
    def _next_support(plan: PhasePlan, support: np.ndarray, n_support: int, any_ramp: bool) -> np.ndarray | None:
        """The support set the plan goes to next, where it is known: the shift's pair from four
        feet, four feet again once the landed foot is loaded back (a ramp on two-foot support)."""
        if n_support == N_LEGS and plan.pair is not None:
            return support_mask(plan.pair)
        if n_support == 2 and any_ramp and plan.pair is None:
            return np.ones(N_LEGS, dtype=bool)
        return None

    def _refresh_riccati(self, mass_kg: float, I_com_world: np.ndarray, R_d: np.ndarray, p_contact: np.ndarray,
                         p_com: np.ndarray, f_ref4: np.ndarray, support: np.ndarray, ramp: np.ndarray) -> bool:
        mem = self.mem
        job = mem.riccati_job
        if job is None:
            if mem.ticks_since_riccati < self.cfg.riccati_every:
                return False
            loaded = support | ramp
            A, B_all = vbl_matrices(mass_kg, I_com_world, R_d, p_contact[loaded] - p_com, f_ref4[loaded])
            Q, R = self._Q_R[int(support.sum())]
            job = SignRiccati(A, B_all[:, np.repeat(support[loaded], 3)], Q, R)
            mem.riccati_job = job
            mem.riccati_job_JiRt = inertia_map(I_com_world, R_d)
            mem.ticks_since_riccati = 0
            return False  # the model is this call's work; the sign iteration starts at the next
        try:
            if not job.step():
                return False
        except VblError:
            mem.riccati_job = None
            return False
        mem.riccati_job = None
        mem.P = job.P
        self._JiRt = mem.riccati_job_JiRt
        return True

    def tick(
        self,
        plan: PhasePlan,
        ms: ModelState,
        body: BodyEstimate,
        q: np.ndarray,
        dq: np.ndarray,
        held: LtiModel | None = None,
    ) -> tuple[JointCommand, BalanceOutput]:
        """One force-controlled tick (FOUR_LEG or TWO_LEG plan). q, dq (12,) measured [rad, rad/s];
        held: a two-foot model to use instead of this tick's (module docstring).

        The maths of each step runs in compiled kernels (:mod:`controller.tick_kernels`, the
        numpy functions of this module as their reference, value for value); this method is the
        glue, and the rare paths (a whole Riccati solve, a held model, a failure) stay in numpy."""
        cfg, mem = self.cfg, self.mem
        mem.refresh_model = None  # a model noted by an earlier tick whose after_command never came
        if mem.z_d is None or mem.yaw_d is None:
            mem.z_d = float(body.p_com_world[2])
            mem.yaw_d = yaw_of(body.R_world_base)
        support = np.asarray(plan.support, dtype=bool)
        p_contact = ms.p_contact_world
        ref, e = self._reference_error(plan, p_contact, mem.z_d if held is None else held.z_d, mem.yaw_d, body)

        failure = ""
        selector = leave = ""
        n_support = int(np.count_nonzero(support))
        if n_support != 2:
            self._reset_selector(None)
        riccati_solved = False
        qp_res: QPResult | None = None
        source = "qp"
        f_world: np.ndarray | None = None
        delta_f: np.ndarray | None = None
        try:
            if held is not None:
                f_world, delta_f, qp_res, failure = self._held_forces(e, support, held)
            else:
                f_ref4, ramp = self._reference_forces(plan, body, p_contact)
                any_ramp = np.count_nonzero(ramp) > 0
                key = tuple(support.tolist())
                net = None
                if plan.pair is not None and n_support == 2 and not any_ramp:
                    net = self.networks.get(plan.pair)  # else four feet, a ramp, or no network: the teacher
                    if net is not None:
                        selector = self._select(plan.pair, e, p_contact[support], ref.R_world_base, body.mass_kg,
                                                body.com_offset_yaw_m)
                        if mem.selector_why:
                            net = None  # the teacher, for the rest of this two-leg phase
                # B is built below if the QP runs (a network's tick does not need it), with the
                # J⁻¹R_dᵀ held before this tick's refresh.
                B, JiRt = None, self._JiRt
                nxt = self._next_support(plan, support, n_support, any_ramp)
                if nxt is not None:
                    mem.ticks_since_ahead += 1
                    mem.ahead_model = (body.mass_kg, body.I_com_world, ref.R_world_base, p_contact,
                                       body.p_com_world, f_ref4, support | ramp, nxt)
                ahead = (mem.P is not None and key != mem.P_support and mem.ahead_P is not None
                         and mem.ahead_key == key and net is None)
                if ahead:
                    # The support changed as planned: take the P solved ahead for it and re-solve
                    # on this tick's model at once (after the command, piece by piece).
                    mem.P, mem.P_support, mem.P_behind = mem.ahead_P, key, False
                    self._JiRt = JiRt = mem.ahead_JiRt
                    mem.ahead_P = mem.ahead_job = mem.ahead_key = None
                    mem.riccati_job = None  # a re-solve of the former support
                    mem.ticks_since_riccati = cfg.riccati_every
                    mem.ahead_used += 1
                    mem.refresh_model = (body.mass_kg, body.I_com_world, ref.R_world_base, p_contact,
                                         body.p_com_world, f_ref4, support, ramp)
                elif mem.P is None or key != mem.P_support or (net is None and mem.P_behind):
                    # A whole solve now: the first tick, a support change, or the teacher taking
                    # over from a network (P was not refreshed while the network acted).
                    # A from every loaded foot's force (the imposed ramp forces move with the CoM
                    # error too); B only for the support feet, the QP's variables.
                    loaded = support | ramp
                    r = p_contact[loaded] - body.p_com_world
                    A, B_all = vbl_matrices(body.mass_kg, body.I_com_world, ref.R_world_base, r, f_ref4[loaded])
                    B = B_all[:, np.repeat(support[loaded], 3)]
                    ric_fail = self._solve_riccati(A, B, support)
                    mem.whole_solves += 1
                    riccati_solved = not ric_fail
                    if ric_fail and mem.P is None:
                        failure = ric_fail
                    self._JiRt = inertia_map(body.I_com_world, ref.R_world_base)
                elif net is None:
                    # The periodic re-solve runs after the command (after_command), on this tick's
                    # model (these arrays are this tick's and not changed after it).
                    mem.refresh_model = (body.mass_kg, body.I_com_world, ref.R_world_base, p_contact,
                                         body.p_com_world, f_ref4, support, ramp)
                else:
                    mem.P_behind = True  # only the teacher's ticks refresh P: a network's do not use it
                mem.ticks_since_riccati += 1
                f_ref = self._support_forces(support, n_support, e, f_ref4)
                if mem.P is not None:
                    if net is not None:
                        du = np.asarray(net(e), dtype=float).reshape(2, 3)
                        f_world, delta_f = np.empty((N_LEGS, 3)), np.empty((N_LEGS, 3))
                        if not tk.k_network_forces(f_ref, du, support, cfg.mu, self._f_lo, self._f_hi, f_world,
                                                   delta_f):
                            f_world, delta_f = self._network_forces_numpy(f_ref, du, support)
                        source = "nn"
                    else:
                        if B is None:
                            B = self._B_buf[n_support]
                            if not tk.k_input_matrix(float(body.mass_kg), JiRt, p_contact, support,
                                                     body.p_com_world, B):
                                B = input_matrix(body.mass_kg, JiRt, p_contact[support] - body.p_com_world)
                        qp_res = self.qp.solve(e, mem.P, B, f_ref, support, mem.delta_f_prev)
                        if qp_res.ok:
                            f_world, delta_f = qp_res.f_world, qp_res.delta_f
                        else:
                            failure = f"force QP: {qp_res.status}"
                    if f_world is not None and any_ramp:
                        f_world = f_world.copy()
                        f_world[ramp] = f_ref4[ramp]
        except VblError as exc:
            failure = str(exc)
        if f_world is None or delta_f is None:
            source = "previous"
            f_world = np.where((support | (plan.load > 0.0))[:, None], mem.f_prev, 0.0)
            delta_f = np.zeros((N_LEGS, 3))
            mem.fail_count += 1
        else:
            mem.fail_count = 0
            mem.f_prev = f_world.copy()
            mem.delta_f_prev = delta_f.copy()
        failed = mem.fail_count >= cfg.qp_fail_limit
        if n_support == 2 and source != "nn" and not mem.selector_left:
            leave = outside_box(e)
            mem.selector_left = bool(leave)
        jc = self._joint_command(plan, ms, f_world, q, dq)
        out = new_frozen(
            BalanceOutput,
            ref=ref,
            e=e,
            delta_f=delta_f,
            f_world=f_world,
            qp=qp_res,
            source=source,
            riccati_solved=riccati_solved,
            failure=failure,
            failed=failed,
            support=support,
            selector=selector,
            leave_two_leg=leave,
        )
        return jc, out

    def _reference_error(
        self, plan: PhasePlan, p_contact: np.ndarray, z_d: float, yaw_d: float, body: BodyEstimate
    ) -> tuple[Reference, np.ndarray]:
        """This tick's reference (:func:`build_reference`) and error state e (12,)
        (``error_state``), compiled (:func:`controller.tick_kernels.k_reference_error`)."""
        p, v, R_d, e = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty(N_E)
        a, b = plan.line_legs if plan.line_legs is not None else (-1, -1)
        try:
            done = tk.k_reference_error(plan.com_anchor_xy, float(plan.com_blend), float(plan.com_blend_rate), a, b,
                                        float(plan.line_frac), p_contact, float(z_d), float(yaw_d), body.p_com_world,
                                        body.v_com_world, body.R_world_base, body.w_base, p, v, R_d, e)
        except TypeError:  # an input of another dtype than the kernel's
            done = False
        if not done:  # the numpy code
            ref = build_reference(plan, p_contact, z_d, yaw_d)
            x = RigidBodyState(body.p_com_world, body.v_com_world, body.R_world_base, body.w_base)
            return ref, error_state(x, ref)
        return new_frozen(Reference, p_com_world=p, v_com_world=v, R_world_base=R_d, w_world=np.zeros(3)), e

    def _support_forces(self, support: np.ndarray, n_support: int, e: np.ndarray, f_ref4: np.ndarray) -> np.ndarray:
        """The QP's reference forces (n, 3) [N] of the support feet: f_ref4's rows plus the
        integral term's share (:meth:`_integral_bias`, which it updates), compiled
        (:func:`controller.tick_kernels.k_support_forces`)."""
        cfg, mem = self.cfg, self.mem
        f_ref = np.empty((n_support, 3))
        f_int = np.empty(3)
        try:
            done = tk.k_support_forces(f_ref4, support, e, mem.f_int, f_int, self._ki_com, CONTROL_DT,
                                       cfg.f_int_max_n, self._int_decay, f_ref)
        except TypeError:  # an input of another dtype than the kernel's
            done = False
        if not done:
            return f_ref4[support] + self._integral_bias(support, e, f_ref4[support])
        mem.f_int = f_int
        return f_ref

    def _network_forces_numpy(self, f_ref: np.ndarray, du: np.ndarray, support: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray]:
        """A network tick's f_world and delta_f (4, 3) [N] in numpy
        (:func:`controller.tick_kernels.k_network_forces`'s reference)."""
        f_try = np.zeros((N_LEGS, 3))
        f_try[support] = f_ref + du
        f_world = guard_forces(f_try, support, self.cfg.mu, self._f_lo, self._f_hi)
        f_base = np.zeros((N_LEGS, 3))
        f_base[support] = f_ref
        return f_world, f_world - f_base

    def _select(self, pair: str, e: np.ndarray, p_support: np.ndarray, R_heading: np.ndarray,
                mass_kg: float, com_offset: tuple[float, float] | None = None) -> str:
        """The selector's safety rule (:mod:`controller.selector`) for a network tick: latches the
        teacher for the rest of this two-leg phase when e leaves the box or the certified region,
        or V grows beyond its certificate (the phase's Lyapunov watch), or, at the phase's first
        tick, when its plant is not the network's (support feet p_support (2, 3) world, R_heading
        world ← heading, mass_kg the estimated mass, com_offset its CoM offset [m, yaw frame]).
        Returns the decision made now ("" if none)."""
        mem = self.mem
        if mem.selector_pair != pair:
            self._reset_selector(pair)
            why = plant_mismatch(self.plants.get(pair), p_support, R_heading, mass_kg,
                                 self.cfg.max_stance_change_m, self.cfg.max_mass_change,
                                 self.families.get(pair), None if com_offset is None else np.asarray(com_offset))
            if why:
                mem.selector_why = why
                return f"teacher for this two-leg phase: {why}"
        if mem.selector_why:
            return ""
        why = network_may_act(e, self.regions.get(pair), watch=mem.selector_watch)
        mem.selector_why = why
        return f"teacher for the rest of this two-leg phase: {why}" if why else ""

    def _reset_selector(self, pair: str | None) -> None:
        """A new two-leg phase on ``pair`` (None: not on two legs): the network may act again."""
        mem = self.mem
        mem.selector_pair, mem.selector_why, mem.selector_left = pair, "", False
        region = self.regions.get(pair) if pair is not None else None
        mem.selector_watch = LyapunovWatch(region, self.watch_cfg) if region is not None else None

    def shift_height_reference(self, dz: float) -> None:
        """Move the held CoM height reference by dz [m]: the estimate was corrected by dz (the
        body itself did not move), so the reference moves with it."""
        if self.mem.z_d is not None:
            self.mem.z_d += float(dz)

    def _held_forces(
        self, e: np.ndarray, support: np.ndarray, held: LtiModel
    ) -> tuple[np.ndarray | None, np.ndarray, QPResult | None, str]:
        """Forces of a held-model tick: (f_world or None, delta_f, QP result, failure text)."""
        cfg, mem = self.cfg, self.mem
        if not np.array_equal(np.asarray(held.support, dtype=bool), support):
            got = [bool(x) for x in held.support]
            raise VblError(f"held.support: {got} is not allowed (needs the plan's {[bool(x) for x in support]})")
        mem.f_int = mem.f_int * math.exp(-CONTROL_DT / cfg.int_decay_s)
        mem.ticks_since_riccati = cfg.riccati_every  # the next own-model tick starts a re-solve
        qp_res = self.qp.solve(e, held.P, held.B, held.u_d, support, mem.delta_f_prev)
        if not qp_res.ok:
            return None, np.zeros((N_LEGS, 3)), qp_res, f"force QP: {qp_res.status}"
        return qp_res.f_world, qp_res.delta_f, qp_res, ""

    def _integral_bias(self, support: np.ndarray, e: np.ndarray, f_ref: np.ndarray) -> np.ndarray:
        """Integral action on the CoM position error on four feet (n, 3) [N], shared like f_ref.

        The feet's rolling friction (and the joints' stiction) resist CoM motion on four feet like
        a dead band of several N: without it the CoM stops 4-6 mm short of the support line and
        the lift-off starts with that error. On two feet the bias decays (``int_decay_s``).
        """
        cfg, mem = self.cfg, self.mem
        if np.count_nonzero(support) == N_LEGS:
            mem.f_int = np.clip(
                mem.f_int - np.asarray(cfg.ki_com) * e[E_P] * CONTROL_DT, -cfg.f_int_max_n, cfg.f_int_max_n
            )
        else:
            mem.f_int = mem.f_int * math.exp(-CONTROL_DT / cfg.int_decay_s)
        fz = f_ref[:, 2]
        return (fz / max(float(fz.sum()), 1e-9))[:, None] * mem.f_int  # the outer product

    # ---- legs -----------------------------------------------------------------------------
    def _joint_command(
        self, plan: PhasePlan, ms: ModelState, f_world: np.ndarray, q: np.ndarray, dq: np.ndarray
    ) -> JointCommand:
        """Stance legs: τ = −J_footᵀR_bᵀf + bias + friction feed-forward, kd only; swing legs:
        joint PD on the IK of their targets (module docstring, step 6). Compiled: each swing leg's IK
        (:func:`go2.kinematics.k_swing_ik`), then the stance legs and up to two swing legs in one
        call (:func:`controller.tick_kernels.k_joint_command`); an input the kernels do not take
        goes to :meth:`_joint_command_numpy`."""
        cfg = self.cfg
        p_des, v_des, kp, kd, t_ff = (
            np.empty(N_MOTORS), np.empty(N_MOTORS), np.empty(N_MOTORS), np.empty(N_MOTORS), np.empty(N_MOTORS)
        )
        swing = plan.swing
        try:
            friction = self._friction_ff * np.tanh(dq / cfg.friction_vel_rad_s)  # numpy's tanh, as the reference
            if len(swing) <= 2:
                a = swing[0] if swing else None
                b = swing[1] if len(swing) == 2 else None
                q_a, q_b = np.empty(3), np.empty(3)
                ik_a = -1 if a is None else k_swing_ik(a.leg, a.p_base, q, q_a)
                ik_b = -1 if b is None else k_swing_ik(b.leg, b.p_base, q, q_b)
                done = tk.k_joint_command(
                    f_world, ms.R_world_base, ms.J_feet_base, ms.tau_bias, q, dq, self._damping_ff, friction,
                    plan.support, plan.load, cfg.stance_kd, cfg.swing_kp, cfg.swing_kd,
                    -1 if a is None else a.leg, ik_a, q_a, _NO_TARGET if a is None else a.v_base,
                    -1 if b is None else b.leg, ik_b, q_b, _NO_TARGET if b is None else b.v_base,
                    p_des, v_des, kp, kd, t_ff,
                )
            else:
                done = tk.k_stance_command(f_world, ms.R_world_base, ms.J_feet_base, ms.tau_bias, q, dq,
                                           self._damping_ff, friction, plan.support, plan.load, cfg.stance_kd,
                                           p_des, v_des, kp, kd, t_ff)
                for sw in swing:
                    q_t = np.empty(3)
                    code = k_swing_ik(sw.leg, sw.p_base, q, q_t)
                    done = done and tk.k_swing_leg(sw.leg, code, q_t, sw.v_base, q, ms.J_feet_base, ms.tau_bias,
                                                   cfg.swing_kp, cfg.swing_kd, p_des, v_des, kp, kd, t_ff)
            if not done:
                return self._joint_command_numpy(plan, ms, f_world, q, dq)
        except TypeError:  # an input of another dtype or shape than the kernels'
            return self._joint_command_numpy(plan, ms, f_world, q, dq)
        return new_frozen(JointCommand, p_des=p_des, v_des=v_des, kp=kp, kd=kd, t_ff=t_ff)

    def _joint_command_numpy(
        self, plan: PhasePlan, ms: ModelState, f_world: np.ndarray, q: np.ndarray, dq: np.ndarray
    ) -> JointCommand:
        """:meth:`_joint_command` in numpy (the kernels' reference)."""
        cfg = self.cfg
        tau = stance_torques(ms, f_world) + ms.tau_bias
        p_des = np.array(q, dtype=float)
        v_des = np.zeros(N_MOTORS)
        kp = np.zeros(N_MOTORS)
        kd = self._kd_stance.copy()
        # Feed-forward of the model's own joint friction (stance legs; swing legs are tracked by PD).
        ff = self._damping_ff * dq + self._friction_ff * np.tanh(dq / cfg.friction_vel_rad_s)
        loaded = plan.support | (plan.load > 0.0)
        tau = tau + np.where(loaded[_LEG_OF_ROW], ff, 0.0)
        for sw in plan.swing:
            rows = slice(3 * sw.leg, 3 * sw.leg + 3)
            q_leg = q[rows]
            try:
                q_t = leg_ik(sw.leg, sw.p_base, q_guess=q_leg)
                J = ms.J_feet_base[sw.leg]
                v_t = gesv.solve(J, sw.v_base)
            except (KinematicsError, np.linalg.LinAlgError):
                q_t, v_t = q_leg.copy(), np.zeros(3)
            p_des[rows] = q_t
            v_des[rows] = v_t
            kp[rows] = cfg.swing_kp
            kd[rows] = cfg.swing_kd
            tau[rows] = ms.tau_bias[rows]
        return JointCommand(p_des=p_des, v_des=v_des, kp=kp, kd=kd, t_ff=tau)



__all__ = [
    "BalanceConfig",
    "BalanceController",
    "BalanceError",
    "BalanceMemory",
    "BalanceOutput",
    "BodyEstimate",
    "DuPolicy",
    "LtiModel",
    "build_reference",
    "guard_forces",
    "inertia_map",
    "input_matrix",
    "yaw_of",
]
