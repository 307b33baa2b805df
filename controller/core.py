"""The controller's core: decoded state in, joint command out, no I/O.

Modes: STAND (joint PD, from standing or lying), FOUR_LEG, TWO_LEG_<pair>, DAMP (fault).
The policy chosen on the command line decides which modes are used:

* ``stand`` only holds the home pose (joint PD).
* ``vbl`` runs the scenario's balance schedule (:mod:`controller.schedule`) with the VBL-QP
  teacher (:mod:`controller.balance`) in FOUR_LEG and TWO_LEG modes: estimator
  (:mod:`estimator.kf`) → robot model (:mod:`controller.robot_model`) → payload correction
  (:mod:`controller.payload`) → schedule → teacher.
* ``nn`` is the same, with the two-leg δu of each pair from its network
  (:mod:`controller.nn_policy`); it needs one trained model per pair (``nn_models``).

Where the scenario's terrain is ``pegs`` (``ControllerConfig.gait`` set by ``for_scenario``), the
balance policies walk: the gait sequencer (:mod:`controller.gait`) takes the schedule's place,
fed each tick with the latest ``go2/terrain/footholds`` message (the ``footholds`` argument of
:meth:`Controller.step`); the estimator's leg odometry then accounts for the feet's rolling
(:class:`controller.gait.RollingFeet`), and after each step's touchdown the base height estimate
is corrected from the known foothold heights. Other scenarios keep the balance schedule.

Payload: each four-leg settle's measured foot forces give the mass and CoM offset
(:func:`controller.payload.estimate`, adopted when the settle ends, before the next shift is
anchored); during a two-leg hold :func:`controller.payload.adapt_on_line` refines the offset
normal to the support line.

Fallbacks: the teacher's repeated failures or a missed touchdown put the schedule in FAULT,
which runs STAND (joint PD to home from wherever the legs are); an estimated fall (tilt
beyond ``fall_tilt_rad`` or base below ``fall_height_m``) switches to DAMP and stays there.

Log topics of the balance policies (``info`` of :meth:`Controller.step`, JSON-ready):
``/estimate``, ``/com_model``, ``/reference``, ``/e``, ``/du`` (δf of all four feet, 12, zero for
swing feet), ``/u`` (f_world 4×3 flattened), ``/qp``, ``/mode``, and ``/payload`` when the
payload estimate changes; with the gait also ``/gait/step`` (each planned step), ``/gait/wait``
(why a step waits), ``/gait/touchdown`` (``{"t", "leg", "target": [x, y, z], "step",
"foothold_id", "foot_est"}`` per landed foot, the target the foothold's top centre) and
``/gait/correction`` (the base height correction); with ``nn`` also ``/selector`` (the selector's
decisions, :mod:`controller.selector`: each network's checks when loaded, with its certified region
(``region``: P, e_scale, σ; None if it has none) and the plant rule in force, the teacher taking over
from a network whose error left the Table I box or its certified region or whose V grew beyond its
certificate, four legs asked when the error left the box under the teacher).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from controller import gait as gaitseq
from controller import schedule as sched
from controller.balance import BalanceConfig, BalanceController, BalanceOutput, BodyEstimate, DuPolicy, yaw_of
from controller.collect import CollectConfig, Collector
from controller.payload import (
    PayloadAccumulator,
    PayloadConfig,
    PayloadEstimate,
    accumulate,
    adapt_on_line,
    estimate,
)
from controller.robot_model import ModelState, RobotModel
from controller.schedule import Mode, Phase, ScheduleConfig, ScheduleEvents, ScheduleState
from controller.selector import CertifiedFamily, CertifiedRegion, NominalPlant, SelectorError
from controller.so3 import rot_to_quat
from estimator.config import EstimatorConfig
from estimator.kf import Estimate, LegKalmanEstimator
from go2 import wire
from go2.constants import CONTROL_DT, N_MOTORS, PAIRS, TICK_UNIT_S
from go2.mcaplog import log_array as _arr
from go2.scenario import Scenario

from .stand import JointCommand, StandConfig, StandMemory, stand_command

POLICIES = ("stand", "vbl", "nn")

__all__ = [
    "POLICIES",
    "Controller",
    "ControllerConfig",
    "ControllerError",
    "ControllerMemory",
    "Mode",
]


class ControllerError(ValueError):
    """Bad controller configuration (one line: field, value, allowed)."""


def _default_estimator() -> EstimatorConfig:
    # A long gap between two states (link outage) is predicted through instead of refused.
    return EstimatorConfig(max_dt=1.0)


@dataclass(frozen=True)
class ControllerConfig:
    """policy: stand | vbl | nn; stand: STAND gains; damp_kd: DAMP gain [N·m·s/rad];
    schedule, balance, estimator, payload: the balance policies' parts; nn_models: (pair,
    model file) for ``nn``; fall_tilt_rad [rad], fall_height_m [m]: estimated fall → DAMP."""

    policy: str = "stand"
    stand: StandConfig = field(default_factory=StandConfig)
    damp_kd: float = 2.0  # [N·m·s/rad]
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    balance: BalanceConfig = field(default_factory=BalanceConfig)
    estimator: EstimatorConfig = field(default_factory=_default_estimator)
    payload: PayloadConfig = field(default_factory=PayloadConfig)
    nn_models: tuple[tuple[str, str], ...] = ()
    fall_tilt_rad: float = 0.8
    fall_height_m: float = 0.15
    collect: CollectConfig | None = None  # teacher data collection (controller.collect)
    gait: gaitseq.GaitConfig | None = None  # the diagonal gait over footholds (controller.gait)

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ControllerError(f"policy: {self.policy!r} is not allowed; allowed: {', '.join(POLICIES)}")
        if self.collect is not None and self.policy != "vbl":
            raise ControllerError(f"policy: {self.policy!r} is not allowed with collect; allowed: vbl (the teacher)")
        for item in self.nn_models:
            if len(item) != 2 or item[0] not in PAIRS:
                raise ControllerError(
                    f"nn_models: {item!r} is not allowed; allowed: (pair, path) with pair in {', '.join(PAIRS)}"
                )

    @staticmethod
    def for_scenario(sc: Scenario, policy: str, models_dir: str | Path | None = None) -> ControllerConfig:
        """The configuration for a scenario's gait; ``nn`` takes ``<models_dir>/<pair>.npz``."""
        models: tuple[tuple[str, str], ...] = ()
        if models_dir is not None:
            models = tuple((p, str(Path(models_dir) / f"{p}.npz")) for p in PAIRS)
        # The gait over footholds runs where the scenario's terrain is pegs; elsewhere the balance schedule.
        gait = gaitseq.GaitConfig.for_scenario(sc) if sc.terrain.kind == "pegs" else None
        return ControllerConfig(
            policy=policy, schedule=ScheduleConfig.from_gait(sc.gait), nn_models=models, gait=gait
        )

    @staticmethod
    def for_collect(sc: Scenario, collect: CollectConfig) -> ControllerConfig:
        """The teacher's configuration of a collect run: the collect pair only, HOLD as long as
        the collection (:mod:`controller.collect`)."""
        return ControllerConfig(
            policy="vbl", schedule=collect.schedule(ScheduleConfig.from_gait(sc.gait)), collect=collect
        )


@dataclass
class ControllerMemory:
    """Everything the controller remembers between ticks (explicit, loggable)."""

    t: float = 0.0
    mode: Mode = Mode.STAND
    stand: StandMemory | None = None
    mode_log: list[tuple[float, str, str]] = field(default_factory=list)  # (t, mode, why)
    phase_log: list[tuple[float, str, str]] = field(default_factory=list)  # (t, phase, why)
    schedule: ScheduleState | gaitseq.GaitState | None = None
    footholds: tuple[gaitseq.Peg, ...] = ()  # the latest footholds message, parsed (gait)
    footholds_raw: bytes | None = None
    footholds_errors: int = 0  # malformed footholds messages (the previous list is kept)
    touchdown_queue: list[dict] = field(default_factory=list)  # /gait/touchdown records not yet logged
    fallback: StandMemory | None = None
    estimate: Estimate | None = None
    payload: PayloadEstimate | None = None
    payload_acc: PayloadAccumulator = field(default_factory=PayloadAccumulator)
    payload_window: bool = False
    payload_log: list[dict] = field(default_factory=list)
    four_leg_request: str | None = None  # why a fault rule asked for four legs (honoured next tick)
    four_leg_only: bool = False  # asked once: no further two-leg phase


def _load_networks(
    cfg: ControllerConfig,
) -> tuple[dict[str, DuPolicy], dict[str, CertifiedRegion | None], dict[str, NominalPlant],
           dict[str, CertifiedFamily | None]]:
    """The network of each pair, its certified region (None: its certificate certifies nothing),
    its nominal plant and its certified family (None: none stored; the selector's domain checks)."""
    if not cfg.nn_models:
        raise ControllerError(
            "policy: 'nn' needs a trained network per pair (nn_models is empty; "
            f"pairs {', '.join(PAIRS)}); train them with `ultraslow train` or use --policy vbl"
        )
    from controller.nn_policy import ModelError, load_model  # noqa: PLC0415 (only for nn)

    nets: dict[str, DuPolicy] = {}
    regions: dict[str, CertifiedRegion | None] = {}
    plants: dict[str, NominalPlant] = {}
    families: dict[str, CertifiedFamily | None] = {}
    for pair, path in cfg.nn_models:
        try:
            policy, cert, meta = load_model(path)
        except ModelError as exc:
            raise ControllerError(f"nn_models[{pair}]: {exc}") from None
        if meta.get("pair") not in (None, pair):
            raise ControllerError(f"nn_models[{pair}]: {path} is a network for {meta.get('pair')!r}")
        nets[pair] = policy
        try:
            regions[pair] = CertifiedRegion.from_certificate(cert, policy.e_scale)
            families[pair] = CertifiedFamily.from_meta(meta)
        except SelectorError as exc:
            raise ControllerError(f"nn_models[{pair}]: {path}: {exc}") from None
        plants[pair] = NominalPlant.from_meta(meta)
    missing = [p for p in PAIRS if p not in nets]
    if missing:
        raise ControllerError(f"nn_models: no network for {', '.join(missing)}; allowed: one per pair")
    return nets, regions, plants, families


def _selector_checks(region: CertifiedRegion | None, plant: NominalPlant | None,
                     family: CertifiedFamily | None = None) -> str:
    """What the selector checks for a network, in words (its "loaded" log entry): which rule
    its plant check follows (the certified family, or the nominal tolerance)."""
    checks = ["the Table I box"]
    notes = []
    if region is not None:
        sigma = region.sigma_per_s
        checks.append("its certified region")
        checks.append("its Lyapunov decrease (V may not grow beyond its certificate"
                      + (f", σ = {sigma:g} 1/s)" if sigma is not None else "; no σ stored: V may not grow)"))
    else:
        notes.append("no certified region (its stored certificate certifies none): neither the region "
                     "nor the Lyapunov decrease is checked")
    have_line = plant is not None and plant.line is not None
    have_mass = plant is not None and plant.mass_kg is not None
    if family is not None:
        lo, hi = family.added_mass_kg
        rule = (f"plant rule: the certified family (support line within {family.support_line_offset_m * 1e3:.0f} mm "
                f"of nominal, mass nominal + {lo:g}..{hi:g} kg, payload CoM offset up to "
                f"{family.com_offset_m * 1e3:.0f} mm per axis, checked on the payload estimate's CoM offset)")
    else:
        rule = "plant rule: the nominal tolerance (no certified family stored)"
    for what, have in (("support line", have_line), ("mass", have_mass)):
        if have:
            checks.append(f"its nominal {what}")
        else:
            notes.append(f"no nominal {what} stored (not checked)")
    return "checks " + ", ".join(checks) + "; " + rule + ("; " + "; ".join(notes) if notes else "")


class Controller:
    def __init__(self, cfg: ControllerConfig) -> None:
        self.cfg = cfg
        self.mem = ControllerMemory()
        self._info: dict[str, dict] = {}  # the last step_command's log records (take_log)
        self.selector_log: list[dict] = []  # the selector's decisions (nn): networks loaded, take-overs
        self._selector_pending: list[dict] = []  # decisions not yet logged (one /selector per tick)
        self.robot: RobotModel | None = None
        self.estimator: LegKalmanEstimator | None = None
        self.teacher: BalanceController | None = None
        self.collector = Collector(cfg.collect, cfg.balance) if cfg.collect is not None else None
        if cfg.policy in ("vbl", "nn"):
            networks, regions, plants, families = (
                _load_networks(cfg) if cfg.policy == "nn" else (None, None, None, None)
            )
            # What the selector's safety rule checks for each network (logged on the first tick), with
            # its certified region (the report measures the network's ticks inside it from this record).
            self.selector_log = [
                {"t": 0.0, "pair": pair, "event": "loaded",
                 "why": _selector_checks(region, (plants or {}).get(pair), (families or {}).get(pair)),
                 "region": None if region is None else region.to_log()}
                for pair, region in (regions or {}).items()
            ]
            self._selector_pending = list(self.selector_log)
            self.robot = RobotModel()
            # Walking rolls the stance feet far enough to matter for odometry (controller.gait.RollingFeet).
            rolling = cfg.gait is not None and cfg.gait.rolling_odometry
            kin = gaitseq.RollingFeet(cfg.gait.foot_radius_m) if rolling else None  # type: ignore[union-attr]
            self.estimator = LegKalmanEstimator(cfg.estimator, kinematics=kin)
            self.teacher = BalanceController(cfg.balance, self.robot, networks, regions, plants, families)
            self.mem.payload = PayloadEstimate(mass_kg=self.robot.mass_kg)

    @property
    def t(self) -> float:
        return self.mem.t

    def _switch(self, mode: Mode, why: str) -> None:
        if mode != self.mem.mode or not self.mem.mode_log:
            self.mem.mode = mode
            self.mem.mode_log.append((self.mem.t, mode.value, why))

    def request_four_leg(self, why: str) -> None:
        """Ask the sequencer to go back to four legs at its next tick and stay there (a link
        fault rule, :mod:`controller.faults`): the balance schedule lowers lifted feet now
        (LIFT/HOLD → LOWER from the current swing targets), skips a pending lift (SHIFT/UNLOAD →
        SETTLE) and balances no further pair (SETTLE → DONE); the gait over footholds gives its
        step up and ends on four feet, every foot on a foothold (:func:`controller.gait.four_leg_fallback`).
        No effect in DAMP or with the stand policy."""
        self.mem.four_leg_request = why

    def request_damp(self, why: str) -> None:
        """Switch to DAMP now; it stays (a link fault rule: a very long loss)."""
        self._switch(Mode.DAMP, why)

    def _four_leg_fallback(self, s, ev: ScheduleEvents):  # type: ignore[no-untyped-def]
        """The sequencer state after a pending :meth:`request_four_leg` (else ``s``)."""
        mem = self.mem
        why = mem.four_leg_request
        mem.four_leg_request = None
        if why is None and not mem.four_leg_only:
            return s
        t = mem.t
        if self.cfg.gait is not None:
            mem.four_leg_only = True
            if why is None:
                return s
            new = gaitseq.four_leg_fallback(self.cfg.gait, s, ev, mem.footholds, why)
        else:
            from dataclasses import replace as _replace  # noqa: PLC0415

            scfg = self.cfg.schedule
            mem.four_leg_only = True
            new = s
            if why is not None and s.phase in (Phase.LIFT, Phase.HOLD) and s.lift_base is not None:
                assert s.up_base is not None and s.lift_world is not None
                lift = 1.0 if s.phase == Phase.HOLD else sched.smoothstep((t - s.t0) / scfg.lift_s)
                target_base = s.lift_base + lift * scfg.lift_height_m * s.up_base
                new = _replace(
                    s,
                    phase=Phase.LOWER,
                    t0=t,
                    lower_from_world=np.array([ev.to_world(p) for p in target_base]),
                    touchdown_world=s.lift_world.copy(),
                    why=f"four legs asked: {why}",
                )
            elif why is not None and s.phase in (Phase.SHIFT, Phase.UNLOAD):
                new = _replace(
                    s,
                    phase=Phase.SETTLE,
                    t0=t,
                    pair_index=len(scfg.pairs),
                    com_anchor_xy=np.array(ev.p_com_xy[:2]),
                    reload=None,
                    why=f"four legs asked: {why}",
                )
            elif s.phase == Phase.SETTLE and s.pair_index < len(scfg.pairs):
                new = _replace(s, pair_index=len(scfg.pairs))  # settle, then DONE: no further pair
        if new.phase != s.phase:
            mem.phase_log.append((t, new.phase.value, new.why))
        return new

    def riccati_stats(self) -> dict[str, int] | None:
        """How the teacher's support changes got their P: ``whole_solves`` in the tick (the first
        tick, hand-overs, an unplanned change) and ``ahead_used`` (solved ahead, off the path)."""
        if self.teacher is None:
            return None
        m = self.teacher.mem
        return {"whole_solves": m.whole_solves, "ahead_used": m.ahead_used}

    def mode_history(self) -> list[dict]:
        return [{"t": t, "mode": m, "why": w} for t, m, w in self.mem.mode_log]

    def phase_history(self) -> list[dict]:
        """Schedule phases entered: ``[{"t", "phase", "why"}]`` (balance policies)."""
        return [{"t": t, "phase": p, "why": w} for t, p, w in self.mem.phase_log]

    def payload_history(self) -> list[dict]:
        """Payload estimates adopted: ``[{"t", "mass_kg", "offset_yaw_m", "n_samples"}]``."""
        return list(self.mem.payload_log)

    def step(self, st: wire.State, footholds: bytes | None = None) -> tuple[JointCommand, dict[str, dict]]:
        """One control tick. Returns the command and log records ``{topic: message}``."""
        jc = self.step_command(st, footholds)
        self.after_command()
        return jc, self.take_log()

    def after_command(self) -> None:
        """The last tick's work that its command does not wait for: the teacher's periodic Riccati
        re-solve (:meth:`BalanceController.after_command`) and the estimator's covariance and gain
        for the next update (:meth:`LegKalmanEstimator.prepare_next`). A runner calls it once the
        command is out, before :meth:`take_log`; its results are used from the next tick on, and
        a tick without it computes the same commands."""
        if self.estimator is not None:
            self.estimator.prepare_next()  # nothing before the estimator's first update
        if self.teacher is None or not self.teacher.after_command():
            return
        qp = self._info.get("/qp")
        if qp is not None:  # the tick's record says P was replaced at it
            self._info["/qp"] = partial(_riccati_replaced, qp)

    def take_log(self) -> dict[str, dict]:
        """The log records of the last :meth:`step_command` ``{topic: message}``, built now (once).

        Records that are costly to build wait as a ``functools.partial`` over values of their tick
        (fresh objects of that tick, never changed after it)."""
        return _build_records(self.take_log_later())

    def take_log_later(self) -> dict[str, dict | Callable[[], dict]]:
        """:meth:`take_log` with the records that are costly to build left as functions that build
        them when called: at any later time, with the same result (they read that tick's values
        only), so a runner can leave the building to the time it waits for its next state."""
        info, self._info = self._info, {}
        return info

    def step_command(self, st: wire.State, footholds: bytes | None = None) -> JointCommand:
        """One control tick: the command only. Its log records are built by :meth:`take_log`,
        which a runner calls after it has sent the command (~60 µs off the state-to-command path);
        each record still holds this tick's values."""
        self.mem.t = st.tick * TICK_UNIT_S
        info: dict[str, dict] = {}
        self._info = info
        if self.mem.stand is None:
            self.mem.stand = StandMemory(t0=self.mem.t, q0=np.asarray(st.q, dtype=float).copy())
            self._switch(Mode.STAND, "start")
        if self.cfg.policy == "stand":
            jc = self._damp(st) if self.mem.mode == Mode.DAMP else stand_command(
                self.cfg.stand, self.mem.stand, self.mem.t
            )
        else:
            jc = self._step_balance(st, info, footholds)
        mode_info = {"mode": self.mem.mode.value, "policy": self.cfg.policy}
        if self.mem.schedule is not None:
            mode_info["phase"] = self.mem.schedule.phase.value
        info["/mode"] = mode_info
        return jc

    # ---- balance policies ----------------------------------------------------------------
    def _damp(self, st: wire.State) -> JointCommand:
        z = np.zeros(N_MOTORS)
        return JointCommand(p_des=st.q.copy(), v_des=z, kp=z, kd=np.full(N_MOTORS, self.cfg.damp_kd), t_ff=z)

    def _estimate(self, st: wire.State) -> Estimate:
        assert self.estimator is not None
        last = self.mem.estimate
        if last is not None and self.mem.t <= last.t:
            return last  # the same state again (a republished first message): nothing new
        est = self.estimator.update(self.mem.t, st.q, st.dq, st.quat, st.gyro, st.acc, st.foot_force)
        self.mem.estimate = est
        return est

    def _events(self, est: Estimate, ms: ModelState, p_com: np.ndarray, foot_force: np.ndarray) -> ScheduleEvents:
        return ScheduleEvents(
            t=self.mem.t,
            p_com_xy=p_com[:2].copy(),
            p_contact_world=ms.p_contact_world,
            p_feet_base=ms.p_feet_base,
            p_base_world=est.p_base_world,
            R_world_base=est.R_world_base,
            foot_force_n=foot_force,
        )

    # ---- sequencer: the balance schedule, or the gait over footholds (cfg.gait) -------------
    def _seq_initial(self, t: float) -> ScheduleState | gaitseq.GaitState:
        return gaitseq.initial_state(t) if self.cfg.gait is not None else sched.initial_state(t)

    def _seq_advance(self, s, ev: ScheduleEvents):  # type: ignore[no-untyped-def]
        if self.cfg.gait is not None:
            return gaitseq.advance(self.cfg.gait, s, ev, self.mem.footholds)
        return sched.advance(self.cfg.schedule, s, ev)

    def _seq_plan(self, s, ev: ScheduleEvents) -> sched.PhasePlan:  # type: ignore[no-untyped-def]
        if self.cfg.gait is not None:
            return gaitseq.plan(self.cfg.gait, s, ev)
        return sched.plan(self.cfg.schedule, s, ev)

    def _seq_fault(self, s, t: float, why: str):  # type: ignore[no-untyped-def]
        return gaitseq.fault(s, t, why) if self.cfg.gait is not None else sched.fault(s, t, why)

    def _update_footholds(self, footholds: bytes | None) -> None:
        """Parse a new footholds message (gait only); a malformed one is counted and the previous kept."""
        mem = self.mem
        if self.cfg.gait is None or footholds is None or footholds == mem.footholds_raw:
            return
        mem.footholds_raw = footholds
        try:
            mem.footholds = gaitseq.parse_footholds(footholds)
        except gaitseq.GaitError:
            mem.footholds_errors += 1

    def _gait_events(self, s_old, s_new, info: dict[str, dict], ev: ScheduleEvents) -> float:  # type: ignore[no-untyped-def]
        """Gait logs (``/gait/step``, ``/gait/wait``, ``/gait/touchdown``) and the base height
        corrections from the known foothold heights (``/gait/correction``): after a step's
        touchdown, and once the robot has stood up on its start footholds. Returns the start
        correction [m] (0 if none), which the caller also applies to the teacher's height
        reference: the body did not move, only its estimate."""
        gcfg = self.cfg.gait
        if gcfg is None:
            return 0.0
        t = self.mem.t
        if s_new.step is not None and s_new.step is not s_old.step:
            info["/gait/step"] = s_new.step.to_log(t)
        if s_new.waiting and s_new.waiting != s_old.waiting:
            info["/gait/wait"] = {"t": t, "step": s_new.steps_done + 1, "why": s_new.waiting}
        # One message per topic and tick: a second foot landing on the same tick is logged on the next.
        self.mem.touchdown_queue.extend(gaitseq.touchdowns(s_old, s_new))
        if self.mem.touchdown_queue:
            info["/gait/touchdown"] = {"t": t, **self.mem.touchdown_queue.pop(0)}
        dz_start = gaitseq.start_height_correction(gcfg, s_old, s_new, ev, self.mem.footholds)
        dz = gaitseq.height_correction(gcfg, s_old, s_new) + dz_start
        if dz != 0.0 and self.estimator is not None:
            from dataclasses import replace as _replace  # noqa: PLC0415

            es = self.estimator.state
            x = es.x.copy()
            x[[2, 8, 11, 14, 17]] += dz  # base z and the four feet's z (x = p, v, feet × 4)
            self.estimator.state = _replace(es, x=x)
            info["/gait/correction"] = {"t": t, "dz_m": round(dz, 6), "step": s_new.steps_done,
                                        "start": dz_start != 0.0}
        return dz_start

    def _selector(self, plan: sched.PhasePlan, out: BalanceOutput, info: dict[str, dict]) -> None:
        """Log the selector's decisions (``/selector``, one per tick) and act on its last rule: an
        error outside the Table I box under the teacher sends the sequencer back to four legs."""
        t = self.mem.t
        if out.selector:
            self._selector_note({"t": t, "pair": plan.pair, "event": "teacher", "why": out.selector})
        if out.leave_two_leg:
            why = f"selector: {out.leave_two_leg} under the teacher"
            self._selector_note({"t": t, "pair": plan.pair, "event": "four_leg", "why": why})
            self.request_four_leg(why)
        if self._selector_pending:
            info["/selector"] = {**self._selector_pending.pop(0), "t": t}

    def _selector_note(self, rec: dict) -> None:
        if len(self.selector_log) < 200:
            self.selector_log.append(rec)
        self._selector_pending.append(rec)

    def _finish_payload_window(self, ms: ModelState) -> None:
        mem = self.mem
        assert self.robot is not None
        new, why = estimate(self.cfg.payload, mem.payload_acc, self.robot.mass_kg)
        entry = {"t": mem.t, "ok": new is not None, "why": why, "n_samples": mem.payload_acc.n}
        if new is not None:
            mem.payload = new
            entry.update(mass_kg=new.mass_kg, offset_yaw_m=list(new.offset_yaw_m))
        mem.payload_log.append(entry)
        mem.payload_acc = PayloadAccumulator()
        mem.payload_window = False

    def _step_balance(self, st: wire.State, info: dict[str, dict], footholds: bytes | None = None) -> JointCommand:
        assert self.robot is not None and self.teacher is not None and self.mem.payload is not None
        cfg, mem = self.cfg, self.mem
        t = mem.t
        est = self._estimate(st)
        ms = self.robot.update(est.p_base_world, est.quat_wxyz, est.v_base_world, est.w_base, st.q, st.dq)
        yaw = yaw_of(est.R_world_base)
        p_com = mem.payload.com_world(ms.p_com_world, yaw)
        info["/estimate"] = partial(_estimate_record, est)
        if mem.mode == Mode.DAMP:
            return self._damp(st)
        tilt = math.acos(min(1.0, max(-1.0, float(est.R_world_base[2, 2]))))
        if tilt > cfg.fall_tilt_rad or est.p_base_world[2] < cfg.fall_height_m:
            self._switch(Mode.DAMP, f"fall: tilt {tilt:.2f} rad, base height {est.p_base_world[2]:.3f} m")
            return self._damp(st)

        # Schedule (pure): finish the payload window before a settle ends so that the next
        # phase starts from the corrected CoM.
        self._update_footholds(footholds)
        s_old = mem.schedule if mem.schedule is not None else self._seq_initial(t)
        if mem.schedule is None:
            mem.phase_log.append((t, s_old.phase.value, s_old.why))
        ev = self._events(est, ms, p_com, st.foot_force)
        s_prev = s_old  # before a four-leg fallback: a step it changes is logged again
        s_old = self._four_leg_fallback(s_old, ev)
        s_new = self._seq_advance(s_old, ev)
        if mem.payload_window and s_new.phase != s_old.phase:
            self._finish_payload_window(ms)
            p_com = mem.payload.com_world(ms.p_com_world, yaw)
            info["/payload"] = dict(mem.payload_log[-1])
            ev = self._events(est, ms, p_com, st.foot_force)
            s_new = self._seq_advance(s_old, ev)
        plan = self._seq_plan(s_new, ev)
        if s_new.phase != s_old.phase:
            mem.phase_log.append((t, s_new.phase.value, s_new.why))
        mem.schedule = s_new
        dz_start = self._gait_events(s_prev, s_new, info, ev)
        self._switch(plan.mode, s_new.why)
        if plan.payload_window:
            mem.payload_acc = accumulate(
                cfg.payload, mem.payload_acc, st.foot_force, ms.p_contact_world, ms.p_com_world, ms.v_com_world, yaw
            )
            mem.payload_window = True

        info["/com_model"] = partial(_com_model_record, p_com, ms, mem.payload)
        if plan.mode == Mode.STAND:
            if s_new.phase == Phase.FAULT:
                if mem.fallback is None:
                    mem.fallback = StandMemory(t0=t, q0=np.asarray(st.q, dtype=float).copy())
                return stand_command(cfg.stand, mem.fallback, t)
            assert mem.stand is not None
            return stand_command(cfg.stand, mem.stand, t)

        if (
            plan.mode in (Mode.TWO_LEG_LFRH, Mode.TWO_LEG_RFLH)
            and plan.phase == Phase.HOLD
            and plan.t_phase >= cfg.payload.hold_wait_s
            and plan.line_legs is not None
        ):
            a, b = plan.line_legs
            mem.payload = adapt_on_line(
                cfg.payload, mem.payload, p_com, ms.p_contact_world[a], ms.p_contact_world[b], yaw, CONTROL_DT
            )
        body = BodyEstimate(
            p_com_world=p_com,
            v_com_world=ms.v_com_world,
            mass_kg=mem.payload.mass_kg,
            I_com_world=ms.I_com_world,
            R_world_base=est.R_world_base,
            w_base=est.w_base,
            com_offset_yaw_m=mem.payload.offset_yaw_m,
        )
        held = None
        if self.collector is not None:  # collect mode: the segment's target and held model
            plan, held = self.collector.before_tick(plan, ms, body, self.teacher.mem, info)
        jc, out = self.teacher.tick(plan, ms, body, st.q, st.dq, held)
        if dz_start != 0.0:
            self.teacher.shift_height_reference(dz_start)
        _log_balance(info, plan, out)
        self._selector(plan, out, info)
        if self.collector is not None:
            self.collector.after_tick(plan, out, info)
        if out.failed:
            why = f"force control failed {self.cfg.balance.qp_fail_limit} ticks in a row (last: {out.failure})"
            mem.schedule = self._seq_fault(s_new, t, why)
            mem.phase_log.append((t, Phase.FAULT.value, why))
            self._switch(Mode.STAND, why)
        return jc


def _estimate_record(est: Estimate) -> dict:
    return {
        "p": _arr(est.p_base_world),
        "v": _arr(est.v_base_world),
        "quat": _arr(est.quat_wxyz),
        "w": _arr(est.w_base),
        "contact": np.array(est.contact, dtype=bool),
    }


def _com_model_record(p_com: np.ndarray, ms: ModelState, payload: PayloadEstimate) -> dict:
    return {
        "p_com": _arr(p_com),
        "p_com_model": _arr(ms.p_com_world),
        "v_com": _arr(ms.v_com_world),
        "mass_kg": payload.mass_kg,
        "offset_yaw_m": list(payload.offset_yaw_m),
    }


def _log_balance(info: dict[str, dict], plan: sched.PhasePlan, out: BalanceOutput) -> None:
    """/reference, /e, /du, /u and /qp of a force-controlled tick (built when taken)."""
    info["/reference"] = partial(_reference_record, plan, out)
    info["/e"] = partial(_e_record, out)
    info["/du"] = partial(_du_record, out)
    info["/u"] = partial(_u_record, out)
    info["/qp"] = partial(_qp_record, out)


def _e_record(out: BalanceOutput) -> dict:
    return {"e": _arr(out.e)}


def _du_record(out: BalanceOutput) -> dict:
    return {"du": _arr(out.delta_f), "source": out.source}


def _u_record(out: BalanceOutput) -> dict:
    return {"f_world": _arr(out.f_world)}


def _reference_record(plan: sched.PhasePlan, out: BalanceOutput) -> dict:
    ref = out.ref
    return {
        "p_com_d": _arr(ref.p_com_world),
        "v_com_d": _arr(ref.v_com_world),
        "quat_d": _arr(rot_to_quat(ref.R_world_base)),
        "pair": plan.pair or "",
        "phase": plan.phase.value,
        "support": [bool(x) for x in plan.support],
        "load": _arr(plan.load),
    }


def _build_records(info: dict) -> dict[str, dict]:
    return {k: (v() if isinstance(v, partial) else v) for k, v in info.items()}


def _riccati_replaced(record: partial) -> dict:
    return {**record(), "riccati": True}


def _qp_record(out: BalanceOutput) -> dict:
    qp = out.qp
    return {
        "status": qp.status if qp is not None else out.source,
        "ok": bool(qp.ok) if qp is not None else out.source == "nn",
        "iterations": int(qp.iterations) if qp is not None else 0,
        "solve_us": round(qp.solve_time_s * 1e6, 1) if qp is not None else 0.0,
        "riccati": out.riccati_solved,
        "failure": out.failure,
    }
