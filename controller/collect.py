"""Teacher data collection (``ultraslow collect``): the imitation dataset of one support pair.

The paper's Section IV-B: the VBL-QP teacher balances on one diagonal pair while the CoM target
is displaced at random, and every 2 ms tick's (e, δu) is recorded. Phase sequence (the balance
schedule of :mod:`controller.schedule` with ``pairs = (pair,)`` and a HOLD as long as the
collection)::

    STAND_UP → SETTLE → SHIFT onto the pair's diagonal → UNLOAD → LIFT the other pair
    → HOLD: segment 0, 1, …, n−1 (logged), then a return segment (not logged)
    → LOWER → SETTLE → DONE

**Segments.** Each lasts ``segment_s`` (the last one what is left of ``duration_s``). At its
first tick the CoM target p_d is set (a step: see below) and the teacher's model is **held** for
the whole segment (the paper's LTI assumption): r_i = support foot − p_d, u_d = the lever-rule
vertical forces at p_d (:func:`controller.vbl.reference_forces`), A, B from
:func:`controller.vbl.vbl_matrices` with the payload-corrected mass, the composite inertia at
that tick and R_d = the held heading, and P from the Riccati equation with the teacher's two-foot
weights. The teacher then solves its QP with that u_d, B and P every tick
(:class:`controller.balance.LtiModel`), so within a segment δu is a function of e alone (and of
the negligible smoothing term). Logged: ``/dataset/model`` once at the segment's first tick and
``/dataset/sample`` each tick (the contract of :mod:`trainer.dataset`), with two extra model
fields, ``yaw_d`` [rad] and ``R_d`` (9, row-major), so that A and B can be recomputed from the
message alone (their angular rows are in the R_d frame).

**Which displacements.** Two point feet give no moment about the support line, so the CoM can
only be held *on* that line: a target beside it is an equilibrium the robot cannot reach (the
teacher would tilt the body until it falls over the line), so none is commanded. Segment 0 keeps
the lift-off target (offset 0: the trainer's nominal model). Every other segment draws (seeded
by ``seed`` and the pair):

* an offset d along the support line, uniform on the part of [−displacement_m, displacement_m]
  that keeps the target at least ``foot_margin_m`` from each support foot and within
  ``max_step_m`` of the previous segment's d. The Go2's diagonal is ≈ 0.48 m and the lift-off
  CoM sits ≈ 0.26 m from the front foot, so the defaults allow d ∈ ≈ [−0.18, 0.14] m; nearer a
  foot the light foot's force nears f_min and its friction cone, hence its share of the control,
  vanishes (6 cm held in a trial, but converged slowly);
* a height change dz, uniform on [−h, h] with h = min(height_m, √(displacement_m² − d²)) (the
  offset's norm stays within ``displacement_m``). The xy target is re-projected onto the current
  feet every tick as in the balance schedule (a foot sphere rolls by a millimetre or two).

**Step or ramp.** ``ramp_s = 0`` makes each new target a step: a large initial error which
saturates the QP's friction cones for a few hundred ms; that is the data the Table I box
(|e_p| ≤ 0.3 m) asks for. In trials steps of up to 0.24 m along the line were survived and one
of 0.29 m was not (the robot toppled 0.7 s after it, the QP saturated throughout), hence
``max_step_m = 0.20``. ``ramp_s > 0`` instead moves the xy target to the new one over ``ramp_s``
(smoothstep, its rate fed forward as v_d, exactly like SHIFT) and the height likewise; the held
model is still the one about the segment's final target.

After the last logged segment the target returns to the lift-off one for ``return_s`` (held
model, not logged) before the schedule lowers the lifted pair.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from controller.balance import BalanceConfig, BalanceMemory, BalanceOutput, BodyEstimate, LtiModel
from controller.robot_model import ModelState
from controller.schedule import Phase, PhasePlan, ScheduleConfig, smoothstep, smoothstep_rate, support_legs
from controller.so3 import yaw_rot
from controller.vbl import VblError, lqr_weights, reference_forces, riccati, vbl_matrices
from go2.constants import CONTROL_DT, PAIRS

MODEL_TOPIC = "/dataset/model"
SAMPLE_TOPIC = "/dataset/sample"

#: Time after DONE that a collect run keeps going (settled on four feet) [s].
_END_MARGIN_S = 0.5
#: Touchdown after lower_s: the last centimetre at the schedule's touchdown speed, and margin [s].
_TOUCHDOWN_SLACK_S = 1.0


class CollectError(ValueError):
    """Bad collect configuration, or a segment whose model cannot be built (one line)."""


@dataclass(frozen=True)
class CollectConfig:
    """pair: the support diagonal (lfrh | rflh); duration_s: two-leg samples to record [s]
    (``n_samples`` = duration_s / 2 ms); segment_s: one held target [s]; displacement_m: largest
    CoM target offset [m]; foot_margin_m: least distance of a target from each support foot along
    the line [m]; height_m: largest height change [m]; max_step_m: largest change of the
    along-line offset from one segment to the next [m]; ramp_s: 0 = step to each target, else
    the ramp time [s]; return_s: unlogged hold back at the lift-off target before lowering [s];
    seed: the targets' random seed."""

    pair: str
    duration_s: float = 180.0
    segment_s: float = 3.0
    displacement_m: float = 0.20
    foot_margin_m: float = 0.08
    height_m: float = 0.03
    max_step_m: float = 0.20
    ramp_s: float = 0.0
    return_s: float = 2.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.pair not in PAIRS:
            raise CollectError(f"collect.pair: {self.pair!r} is not allowed; allowed: {', '.join(PAIRS)}")
        checks = (
            ("duration_s", self.duration_s, 2 * CONTROL_DT, 3600.0),
            ("segment_s", self.segment_s, 2 * CONTROL_DT, 600.0),
            ("displacement_m", self.displacement_m, 0.0, 0.3),
            ("foot_margin_m", self.foot_margin_m, 0.03, 0.2),
            ("height_m", self.height_m, 0.0, 0.06),
            ("max_step_m", self.max_step_m, 0.0, 0.3),
            ("ramp_s", self.ramp_s, 0.0, 600.0),
            ("return_s", self.return_s, 0.0, 60.0),
        )
        for name, v, lo, hi in checks:
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and lo <= v <= hi):
                raise CollectError(f"collect.{name}: {v!r} is not allowed; allowed: a number in [{lo:g}, {hi:g}]")
        if self.ramp_s >= self.segment_s:
            raise CollectError(
                f"collect.ramp_s: {self.ramp_s!r} is not allowed; allowed: < segment_s = {self.segment_s:g} s"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise CollectError(f"collect.seed: {self.seed!r} is not allowed; allowed: an integer >= 0")

    @property
    def n_samples(self) -> int:
        """Logged two-leg ticks (90,000 for 180 s)."""
        return int(round(self.duration_s / CONTROL_DT))

    @property
    def ticks_per_segment(self) -> int:
        return int(round(self.segment_s / CONTROL_DT))

    @property
    def n_segments(self) -> int:
        return -(-self.n_samples // self.ticks_per_segment)

    @property
    def n_return(self) -> int:
        return int(round(self.return_s / CONTROL_DT))

    @property
    def hold_s(self) -> float:
        """The schedule's HOLD [s]: exactly n_samples + n_return ticks (half a tick of margin)."""
        return (self.n_samples + self.n_return) * CONTROL_DT - 0.5 * CONTROL_DT

    def schedule(self, base: ScheduleConfig) -> ScheduleConfig:
        """``base`` with this pair only and a HOLD as long as the collection."""
        return replace(base, pairs=(self.pair,), hold_s=self.hold_s)

    def run_duration_s(self, base: ScheduleConfig) -> float:
        """Simulated time [s] of the whole collect run: stand, settle, shift, unload, lift, hold,
        lower (and touchdown), the final settle, and a margin."""
        s = self.schedule(base)
        t = s.stand_s + s.settle_s + s.shift_s + s.unload_s + s.lift_s + s.hold_s + s.lower_s
        return round(t + _TOUCHDOWN_SLACK_S + s.settle_s + _END_MARGIN_S, 3)

    def to_dict(self) -> dict:
        return {
            "pair": self.pair,
            "duration_s": self.duration_s,
            "segment_s": self.segment_s,
            "displacement_m": self.displacement_m,
            "foot_margin_m": self.foot_margin_m,
            "height_m": self.height_m,
            "max_step_m": self.max_step_m,
            "ramp_s": self.ramp_s,
            "return_s": self.return_s,
            "seed": self.seed,
            "n_samples": self.n_samples,
            "n_segments": self.n_segments,
        }


@dataclass(frozen=True)
class SegmentTarget:
    """One segment's target: fraction along the support line (from the first support foot, in
    interface order), along-line offset d [m], height change dz [m], world offset (3,) [m]."""

    line_frac: float
    d_m: float
    dz_m: float
    offset_world: np.ndarray


def draw_target(
    cfg: CollectConfig,
    w: float,
    v: float,
    frac0: float,
    pa_xy: np.ndarray,
    pb_xy: np.ndarray,
    d_prev: float = 0.0,
) -> SegmentTarget:
    """The target of uniform draws w ∈ [0, 1] (along the line) and v ∈ [−1, 1] (height), about
    the lift-off target at fraction ``frac0`` of the support line pa → pb, at most
    ``max_step_m`` along the line from the previous segment's offset ``d_prev`` [m] (module
    docstring)."""
    d_vec = np.asarray(pb_xy, dtype=float) - pa_xy
    length = float(np.linalg.norm(d_vec))
    if length < 2.0 * cfg.foot_margin_m:
        raise CollectError(
            f"support line: {length:.3f} m long is not allowed (needs > 2 x foot_margin_m = {2 * cfg.foot_margin_m} m)"
        )
    lo = max(-cfg.displacement_m, cfg.foot_margin_m - frac0 * length)
    hi = min(cfg.displacement_m, (1.0 - frac0) * length - cfg.foot_margin_m)
    if lo > hi:
        lo = hi = 0.0
    d_prev = min(max(float(d_prev), lo), hi)
    lo, hi = max(lo, d_prev - cfg.max_step_m), min(hi, d_prev + cfg.max_step_m)
    d = lo + float(w) * (hi - lo)
    h = min(cfg.height_m, math.sqrt(max(cfg.displacement_m**2 - d * d, 0.0)))
    dz = float(v) * h
    u = d_vec / length
    return SegmentTarget(
        line_frac=frac0 + d / length, d_m=d, dz_m=dz, offset_world=np.array([d * u[0], d * u[1], dz])
    )


@dataclass
class SegmentRecord:
    """What the summary keeps of one segment (logged ones: index >= 0; the return: -1)."""

    index: int
    t_start: float
    target: SegmentTarget
    samples: int = 0
    saturated: int = 0  # ticks with a friction-cone or force bound active
    qp_failed: int = 0
    e_p_max_m: float = 0.0

    def to_dict(self) -> dict:
        return {
            "segment": self.index,
            "t_start_s": round(self.t_start, 4),
            "samples": self.samples,
            "target_offset_m": [round(float(x), 5) for x in self.target.offset_world],
            "along_line_m": round(self.target.d_m, 5),
            "dz_m": round(self.target.dz_m, 5),
            "saturated_ticks": self.saturated,
            "qp_failed_ticks": self.qp_failed,
            "e_p_max_m": round(self.e_p_max_m, 5),
        }


@dataclass
class CollectState:
    """The collector's memory: hold ticks seen, the current segment, its held model and target
    xy (for a ramp), and the segment records."""

    ticks: int = 0
    segment: int | None = None  # current segment index; -1 = the return
    held: LtiModel | None = None
    frac0: float | None = None
    z0: float | None = None
    prev_frac: float | None = None
    prev_dz: float = 0.0
    seg_t0: float = 0.0
    records: list[SegmentRecord] = field(default_factory=list)
    done: bool = False


def _floats(a: np.ndarray) -> list[float]:
    return [float(x) for x in np.ravel(a)]


class Collector:
    """The collect mode of the controller (module docstring): per HOLD tick of the collect pair,
    :meth:`before_tick` changes the plan's target and gives the held model, :meth:`after_tick`
    logs the sample. ``balance`` gives the two-foot LQR weights, μ and the force bounds."""

    def __init__(self, cfg: CollectConfig, balance: BalanceConfig) -> None:
        self.cfg = cfg
        self.balance = balance
        self.Q, self.R = lqr_weights(2, np.asarray(balance.q_diag, dtype=float), balance.r_weight)
        rng = np.random.default_rng([cfg.seed, list(PAIRS).index(cfg.pair)])  # independent per pair
        self.draws = np.column_stack(
            [rng.uniform(0.0, 1.0, cfg.n_segments), rng.uniform(-1.0, 1.0, cfg.n_segments)]
        )
        self.legs = support_legs(cfg.pair)
        self.state = CollectState()

    # ---- per tick ---------------------------------------------------------------------------
    def active(self, plan: PhasePlan) -> bool:
        return plan.phase == Phase.HOLD and plan.pair == self.cfg.pair and not self.state.done

    def before_tick(
        self, plan: PhasePlan, ms: ModelState, body: BodyEstimate, teacher: BalanceMemory, info: dict[str, dict]
    ) -> tuple[PhasePlan, LtiModel | None]:
        """This tick's plan (the segment's target) and held model; writes ``/dataset/model`` at a
        segment's first tick. Outside the collect pair's HOLD: the plan unchanged, no model."""
        st, cfg = self.state, self.cfg
        if not self.active(plan):
            if st.segment is not None:
                st.done = True  # HOLD is over: the schedule lowers at the lift-off target
            return plan, None
        if teacher.z_d is None or teacher.yaw_d is None:
            raise CollectError("collect: the teacher has no reference height/heading yet (needs a force tick first)")
        if st.frac0 is None:
            st.frac0, st.z0 = float(plan.line_frac), float(teacher.z_d)
            st.prev_frac = st.frac0
        seg = st.ticks // cfg.ticks_per_segment if st.ticks < cfg.n_samples else -1
        if seg != st.segment:
            self._start_segment(seg, plan, ms, body, float(teacher.yaw_d), info)
        assert st.held is not None and st.records and st.prev_frac is not None
        rec = st.records[-1]
        new = replace(plan, line_frac=rec.target.line_frac)
        if cfg.ramp_s > 0.0:
            sig = (plan.t_phase - st.seg_t0) / cfg.ramp_s
            if sig < 1.0:
                a, b = self.legs
                pa, pb = ms.p_contact_world[a, :2], ms.p_contact_world[b, :2]
                anchor = pa + st.prev_frac * (pb - pa)
                new = replace(
                    new,
                    com_anchor_xy=anchor,
                    com_blend=smoothstep(sig),
                    com_blend_rate=smoothstep_rate(sig) / cfg.ramp_s,
                )
                assert st.z0 is not None
                z = st.z0 + st.prev_dz + smoothstep(sig) * (rec.target.dz_m - st.prev_dz)
                return new, replace(st.held, z_d=z)
        return new, st.held

    def _start_segment(
        self, seg: int, plan: PhasePlan, ms: ModelState, body: BodyEstimate, yaw_d: float, info: dict[str, dict]
    ) -> None:
        st, cfg = self.state, self.cfg
        assert st.frac0 is not None and st.z0 is not None
        if st.records:
            st.prev_frac = st.records[-1].target.line_frac
            st.prev_dz = st.records[-1].target.dz_m
        a, b = self.legs
        feet = ms.p_contact_world[[a, b]]
        if seg <= 0:  # segment 0 and the return: the lift-off target
            tgt = SegmentTarget(line_frac=st.frac0, d_m=0.0, dz_m=0.0, offset_world=np.zeros(3))
        else:
            w, v = self.draws[seg]
            d_prev = st.records[-1].target.d_m if st.records else 0.0
            tgt = draw_target(cfg, float(w), float(v), st.frac0, feet[0, :2], feet[1, :2], d_prev)
        p_d = np.empty(3)
        p_d[:2] = feet[0, :2] + tgt.line_frac * (feet[1, :2] - feet[0, :2])
        p_d[2] = st.z0 + tgt.dz_m
        R_d = yaw_rot(yaw_d)
        mass = float(body.mass_kg)
        inertia = np.array(body.I_com_world, dtype=float)
        r = feet - p_d
        try:
            u_d = reference_forces(mass, p_d, feet)
            A, B = vbl_matrices(mass, inertia, R_d, r, u_d)
            P = riccati(A, B, self.Q, self.R)
        except VblError as exc:
            raise CollectError(f"collect segment {seg}: {exc}") from None
        support = np.zeros(4, dtype=bool)
        support[[a, b]] = True
        st.held = LtiModel(support=support, z_d=float(p_d[2]), u_d=u_d, B=B, P=P)
        st.segment = seg
        st.seg_t0 = float(plan.t_phase)
        st.records.append(SegmentRecord(index=seg, t_start=plan.t_phase, target=tgt))
        if seg >= 0:
            info[MODEL_TOPIC] = {
                "pair": cfg.pair,
                "segment": seg,
                "A": _floats(A),
                "B": _floats(B),
                "r": _floats(r),
                "u_d": _floats(u_d),
                "mass": mass,
                "inertia": _floats(inertia),
                "target_offset_m": _floats(tgt.offset_world),
                "p_com_d": _floats(p_d),
                "yaw_d": yaw_d,
                "R_d": _floats(R_d),
                "line_frac": float(tgt.line_frac),
            }

    def after_tick(self, plan: PhasePlan, out: BalanceOutput, info: dict[str, dict]) -> None:
        """Log this tick's (e, δu) of the support feet (``/dataset/sample``) while collecting.
        A tick whose QP failed (the teacher kept its previous forces) is counted, not logged."""
        st, cfg = self.state, self.cfg
        if not self.active(plan) or st.segment is None:
            return
        st.ticks += 1
        rec = st.records[-1]
        if st.segment < 0:
            return
        if out.source != "qp":
            rec.qp_failed += 1
            return
        a, b = self.legs
        e = np.asarray(out.e, dtype=float)
        du = np.asarray(out.delta_f, dtype=float)[[a, b]].ravel()
        f = np.asarray(out.f_world, dtype=float)[[a, b]]
        c = self.balance.mu / math.sqrt(2.0)
        tol = 1e-3
        sat = bool(
            np.any(np.abs(f[:, :2]) >= c * f[:, 2:3] - tol)
            or np.any(f[:, 2] <= self.balance.f_min + tol)
            or np.any(f[:, 2] >= self.balance.f_max - tol)
        )
        rec.samples += 1
        rec.saturated += int(sat)
        rec.e_p_max_m = max(rec.e_p_max_m, float(np.linalg.norm(e[:3])))
        info[SAMPLE_TOPIC] = {"pair": cfg.pair, "segment": st.segment, "e": _floats(e), "du": _floats(du)}

    # ---- results ------------------------------------------------------------------------------
    def summary(self) -> dict:
        """JSON-ready: the configuration, samples in all, per logged segment, and the visited range."""
        logged = [r for r in self.state.records if r.index >= 0]
        d = [r.target.d_m for r in logged]
        dz = [r.target.dz_m for r in logged]
        return {
            "config": self.cfg.to_dict(),
            "samples": sum(r.samples for r in logged),
            "segments": len(logged),
            "complete": sum(r.samples for r in logged) == self.cfg.n_samples,
            "qp_failed_ticks": sum(r.qp_failed for r in logged),
            "saturated_ticks": sum(r.saturated for r in logged),
            "along_line_m": [round(min(d), 5), round(max(d), 5)] if d else None,
            "dz_m": [round(min(dz), 5), round(max(dz), 5)] if dz else None,
            "per_segment": [r.to_dict() for r in logged],
        }


__all__ = [
    "MODEL_TOPIC",
    "SAMPLE_TOPIC",
    "CollectConfig",
    "CollectError",
    "CollectState",
    "Collector",
    "SegmentTarget",
    "draw_target",
]
