"""The ultra-slow diagonal gait over footholds, as a pure state machine (paper Sec. III, V).

Forward motion from equilibrium poses only. Per step::

    SETTLE (FOUR_LEG, settle_s; at its end the step is planned, or the robot waits on four legs)
    → SHIFT (FOUR_LEG, shift_s: CoM smoothly forward onto the support diagonal)
    → UNLOAD (FOUR_LEG, unload_s: the lifting feet's forces ramp to zero)
    → LIFT (TWO_LEG_<pair>, lift_s: the lifted feet rise lift_height_m, straight up)
    → HOLD (TWO_LEG_<pair>, hold_s: the lifted feet travel to above their footholds in the first
      ``transfer_frac`` of it and wait there for the rest)
    → LOWER (TWO_LEG_<pair>: down onto the footholds, slowly at the end, until each foot's
      touchdown is seen in its measured force: above touchdown_force_n, or low-passed above
      touchdown_light_n, since a foot pressing on its foothold tilts a two-leg body about the
      support diagonal rather than loading itself)
    → SETTLE (the landed feet's forces ramp back over reload_s) → next step

after STAND_UP (STAND, stand_s) at the start, and FAULT (the fallback STAND) on a touchdown
timeout or when the caller reports one (:func:`fault`). The phases, modes and the plan are
those of :mod:`controller.schedule` (:class:`PhasePlan` is what the teacher consumes); only the
targets differ, and they come from where the robot and the footholds are, not from a
predefined periodic pattern.

Step planning (:func:`plan_step`, at the end of each settle, from the estimated base pose and
the leg kinematics):

* Support pair: the diagonal whose feet lead (the trailing diagonal, whose feet lie furthest
  behind their home positions relative to the body, is lifted); within ``tie_m`` of a tie the
  diagonals alternate (the first step stands on ``pairs[0]``).
* CoM target: on the support line (re-projected on the current feet every tick by the teacher)
  at the fraction closest to ``line_frac`` (the middle: equal loads) among the points that are
  at most ``max_com_advance_m`` from the current CoM, clamped to
  [``line_frac_min``, ``line_frac_max``].
* Nominal foot target of each lifted leg: its home position relative to the planned body
  (the current base moved by the CoM displacement) plus ``step_length_m`` forward, i.e. the
  foot's current position plus its step advance (one step length on the first step, two
  afterwards, since the body advances one step length per step).
* Foothold choice (:func:`choose_foothold`): of the footholds not under another foot, those
  within ``capture_m`` of the nominal target and reachable at the planned body pose
  (:func:`go2.kinematics.leg_ik` within the joint ranges, at the foothold and at lift height
  above it, hip-to-foot distance at most ``reach_frac`` of the full leg length) qualify; the
  closest to the nominal target is taken. If a lifted leg has none, the step is not taken:
  the robot stays balanced on four legs (SETTLE goes on, ``waiting`` says why) until the
  footholds message brings one (pegs appear shortly before they are needed).

Swing feet move in the world frame (the footholds are world points): straight up, a straight
transfer at lift height (``lift_height_m`` above the higher of the lift-off point and the
foothold), then the schedule's lowering profile onto the foothold's top (centre of the foot
sphere at peg top + foot radius): a cubic Hermite to ``touchdown_approach_m`` above it at
``touchdown_speed_m_s``, then on down at that speed (at most ``lower_extra_m`` below).

Events for the caller: :func:`touchdowns` lists the feet that landed this tick with their
target footholds (the ``/gait/touchdown`` log); :func:`height_correction` gives the base height
correction that the landed feet's known foothold heights imply (the estimator drifts a few mm;
the horizontal drift is not observable from a touchdown, since the foot lands where the
estimate put it).

Units: times [s], positions [m]; world frame x forward, y left, z up; base frame likewise.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace

import numpy as np

from controller import tick_kernels as tk
from controller.frozen import new_frozen
from controller.schedule import (
    TWO_LEG_MODE,
    Mode,
    Phase,
    PhasePlan,
    ScheduleConfig,
    ScheduleEvents,
    SwingTarget,
    smoothstep,
    smoothstep_rate,
    support_legs,
    support_mask,
)
from go2.constants import (
    CONTROL_DT,
    FOOT_OFFSET,
    FOOT_RADIUS,
    HIP_OFFSET,
    LEGS,
    N_LEGS,
    PAIRS,
    THIGH_LENGTH,
    THIGH_OFFSET_Y,
)
from go2.kinematics import KinematicsError, feet_jacobians_base, feet_positions_base, leg_ik
from go2.scenario import Scenario, nominal_foot_xy

_LEG_LENGTH_M = THIGH_LENGTH + math.hypot(FOOT_OFFSET[0], FOOT_OFFSET[2])  # thigh + calf to the foot centre [m]


#: Phase durations [s] of a step besides settle and hold: the shift (0.10 m in 1.25 s), the
#: unload ramp, the lift (0.08 m) and the lowering to 1 cm above the foothold (then 0.02 m/s).
STEP_TIMING: dict[str, float] = {"shift_s": 1.25, "unload_s": 0.5, "lift_s": 0.6, "lower_s": 0.8}


class GaitError(ValueError):
    """Bad gait configuration or footholds message (one line: field, value, allowed)."""


@dataclass(frozen=True)
class GaitConfig:
    """Durations and geometry of the gait (module docstring).

    schedule: phase durations, lift height and touchdown detection (``hold_s`` is the two-leg
    hold during which the feet travel; ``pairs[0]`` is the first support pair);
    step_length_m: forward advance of the body per step [m]; max_com_advance_m: largest CoM
    displacement of one shift [m]; line_frac, line_frac_min, line_frac_max: preferred and
    allowed fractions of the CoM target along the support line (from its first leg);
    capture_m: largest distance [m] of a foothold from a foot's nominal target; reach_frac:
    largest hip-to-foot distance as a fraction of the leg length; transfer_frac: part of
    hold_s the transfer takes; tie_m [m]: lag difference under which the diagonals simply
    alternate; max_steps: steps to take (None: as long as footholds come); foot_radius_m:
    foot sphere radius [m]; z_correction_max_m: largest base height correction [m] taken
    from one touchdown (0: no correction); z_start_correction_max_m: the same for the correction
    when the robot has stood up on its start footholds [m], taken only from
    ``z_start_correction_min_m`` [m] on (the estimator's own start on flat ground is within a
    few mm, left to the touchdown corrections); rolling_odometry: the estimator's leg odometry
    accounts for the feet's rolling (:class:`RollingFeet`); touchdown_light_n [N],
    touchdown_light_s [s]: a lowering foot whose measured force, low-passed with this time
    constant, exceeds this light force has touched down too (besides a measured force above
    ``schedule.touchdown_force_n``); abort_speed_m_s [m/s], abort_transfer_min_s [s],
    abort_rest_s [s]: a step given up on two legs (:func:`four_leg_fallback`) moves each lifted
    foot from where it is to above its touchdown point at this speed, in no less than the
    minimum time, rests there, then lowers as a step does.
    """

    schedule: ScheduleConfig = field(default_factory=lambda: ScheduleConfig(hold_s=6.0, **STEP_TIMING))
    step_length_m: float = 0.10
    max_com_advance_m: float = 0.10
    line_frac: float = 0.5
    line_frac_min: float = 0.3
    line_frac_max: float = 0.7
    # Footholds are jittered about the course (up to 0.05 m) and the planned body lags when the CoM
    # advance limit clips a skewed shift: 0.06 m left the next peg of a foot out of reach of the
    # search (pegs.jitter_m = 0.03: 0.095 m seen), and 0.10 m too on seed 2 (0.11 m: the front feet
    # 0.1 m apart in x after a skewed step), and the robot waited for ever. Any peg is a safe
    # contact and the closest to the target is taken, so a wider search changes nothing where a
    # peg lies within 0.10 m; reach is checked on its own (reach_frac, joint ranges).
    capture_m: float = 0.15
    reach_frac: float = 0.95
    transfer_frac: float = 0.8
    tie_m: float = 0.02
    max_steps: int | None = None
    foot_radius_m: float = FOOT_RADIUS
    z_correction_max_m: float = 0.02
    z_start_correction_max_m: float = 0.10
    z_start_correction_min_m: float = 0.005
    rolling_odometry: bool = True
    touchdown_light_n: float = 1.5
    touchdown_light_s: float = 0.02
    abort_speed_m_s: float = 0.10
    abort_transfer_min_s: float = 0.5
    abort_rest_s: float = 0.3

    def __post_init__(self) -> None:
        positive = ("step_length_m", "max_com_advance_m", "capture_m", "foot_radius_m", "abort_speed_m_s")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise GaitError(f"gait.{name}: {v!r} is not allowed (needs a finite value > 0 m)")
        for name in ("tie_m", "z_correction_max_m", "z_start_correction_max_m", "z_start_correction_min_m",
                     "touchdown_light_n", "touchdown_light_s", "abort_transfer_min_s", "abort_rest_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0.0):
                raise GaitError(f"gait.{name}: {v!r} is not allowed (needs a finite value >= 0)")
        if not 0.0 < self.line_frac_min <= self.line_frac <= self.line_frac_max < 1.0:
            raise GaitError(
                f"gait.line_frac: {self.line_frac_min!r} <= {self.line_frac!r} <= {self.line_frac_max!r} "
                "is not allowed (needs 0 < line_frac_min <= line_frac <= line_frac_max < 1)"
            )
        if not 0.0 < self.reach_frac <= 1.0:
            raise GaitError(f"gait.reach_frac: {self.reach_frac!r} is not allowed (needs 0 < x <= 1)")
        if not 0.0 < self.transfer_frac <= 1.0:
            raise GaitError(f"gait.transfer_frac: {self.transfer_frac!r} is not allowed (needs 0 < x <= 1)")
        if self.max_steps is not None and not (isinstance(self.max_steps, int) and self.max_steps >= 0):
            raise GaitError(f"gait.max_steps: {self.max_steps!r} is not allowed (needs None or an integer >= 0)")

    @staticmethod
    def for_scenario(sc: Scenario) -> GaitConfig:
        """The gait of a scenario: its ``gait`` section (settle, hold, lift height, first pair),
        the course's step length and :data:`STEP_TIMING`: with the course's hold_s = 6 s a step
        takes about settle_s + 9.7 s, a little less than the course's settle_s + 10 s, so the
        pegs' appearance (not the sequencer's own clock) paces the walk."""
        g = sc.gait
        return GaitConfig(
            schedule=ScheduleConfig(
                pairs=tuple(g.pairs),
                settle_s=float(g.settle_s),
                hold_s=float(g.hold_s),
                lift_height_m=float(g.lift_height_m),
                **STEP_TIMING,
            ),
            step_length_m=float(sc.pegs.step_length_m),
            max_com_advance_m=max(0.10, float(sc.pegs.step_length_m)),
        )


@dataclass(frozen=True)
class Peg:
    """A foothold: id, top centre x, y, z [m, world], radius [m]."""

    id: int
    x: float
    y: float
    z: float
    radius: float

    @property
    def top(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])


def parse_footholds(payload: bytes | str | dict | None) -> tuple[Peg, ...]:
    """Footholds from a ``go2/terrain/footholds`` message ``{"t", "footholds": [{id, x, y, z, radius}]}``.

    ``None`` gives no footholds. Raises :class:`GaitError` (one line) on a malformed message.
    """
    if payload is None:
        return ()
    obj = payload
    if isinstance(payload, bytes | bytearray | str):
        try:
            obj = json.loads(payload)
        except (ValueError, UnicodeDecodeError) as exc:
            raise GaitError(f"footholds: not valid JSON ({exc}); allowed: {{t, footholds: [...]}}") from None
    if not isinstance(obj, dict) or not isinstance(obj.get("footholds"), list):
        raise GaitError(f"footholds: {type(obj).__name__} without a footholds list; allowed: {{t, footholds: [...]}}")
    out = []
    for i, fh in enumerate(obj["footholds"]):
        try:
            peg = Peg(int(fh["id"]), float(fh["x"]), float(fh["y"]), float(fh["z"]), float(fh["radius"]))
        except (KeyError, TypeError, ValueError):
            raise GaitError(
                f"footholds[{i}]: {fh!r} is not allowed; allowed: {{id, x, y, z, radius}} numbers"
            ) from None
        if not all(math.isfinite(v) for v in (peg.x, peg.y, peg.z, peg.radius)) or peg.radius <= 0.0:
            raise GaitError(f"footholds[{i}]: {fh!r} is not allowed; allowed: finite x, y, z and radius > 0")
        out.append(peg)
    return tuple(out)


@dataclass(frozen=True)
class StepPlan:
    """One planned step.

    k: step number (1, 2, ...); pair: support pair; legs: lifted legs (interface indices);
    pegs: their chosen footholds; target_world: foot-sphere centres on those footholds
    (len(legs), 3) [m, world]; nominal_xy: the nominal targets (len(legs), 2) [m, world];
    com_target_xy (2,) [m] and line_frac: the CoM target on the support line; base_xy (2,)
    [m]: the planned base position.
    """

    k: int
    pair: str
    legs: tuple[int, ...]
    pegs: tuple[Peg, ...]
    target_world: np.ndarray
    nominal_xy: np.ndarray
    com_target_xy: np.ndarray
    line_frac: float
    base_xy: np.ndarray

    def target_of(self, leg: int) -> np.ndarray:
        return self.target_world[self.legs.index(leg)]

    def to_log(self, t: float) -> dict:
        return {
            "t": float(t),
            "step": self.k,
            "pair": self.pair,
            "lifted": [LEGS[i] for i in self.legs],
            "com_target": [round(float(v), 6) for v in self.com_target_xy],
            "line_frac": round(self.line_frac, 4),
            "targets": [
                {"leg": int(leg), "id": p.id, "x": p.x, "y": p.y, "z": p.z}
                for leg, p in zip(self.legs, self.pegs, strict=True)
            ],
            "nominal": [[round(float(v), 6) for v in n] for n in self.nominal_xy],
        }


@dataclass(frozen=True)
class GaitState:
    """The sequencer's memory (explicit, loggable).

    phase, t0: current phase and its start [s]; steps_done: completed steps; last_pair: support
    pair of the last step (None before the first); step: the step being taken (None between
    steps); com_anchor_xy: CoM xy at the last anchor [m]; on_peg: foothold id under each foot
    (−1: none known) (4,); lift_world: lift-off foot centres, world [m] (4, 3); landed: lowering
    feet seen touching down (4,); landed_world: their foot centres at touchdown, world [m]
    (4, 3); reload: feet whose forces ramp back in this settle (4,); force_filt: low-passed
    measured foot forces while lowering [N] (4,); waiting: why the next step
    is not taken yet ("" when it is not waiting); why: reason of the last transition; stop: why
    no further step is taken ("" while walking; set by :func:`four_leg_fallback`: the next
    settle ends in DONE); swing_from: where a given-up step's lifted feet were, world [m]
    (4, 3), and abort_transfer_s [s]: the time their move back over a foothold takes (None
    unless a step was given up in the air).
    """

    phase: Phase
    t0: float
    steps_done: int = 0
    last_pair: str | None = None
    step: StepPlan | None = None
    com_anchor_xy: np.ndarray | None = None
    on_peg: tuple[int, ...] = (-1, -1, -1, -1)
    lift_world: np.ndarray | None = None
    landed: np.ndarray | None = None
    landed_world: np.ndarray | None = None
    reload: np.ndarray | None = None
    force_filt: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    waiting: str = ""
    why: str = "start"
    stop: str = ""
    swing_from: np.ndarray | None = None
    abort_transfer_s: float | None = None


def initial_state(t: float) -> GaitState:
    """The sequencer at its first tick: standing up."""
    return GaitState(phase=Phase.STAND_UP, t0=float(t))


def fault(s: GaitState, t: float, why: str) -> GaitState:
    """Enter FAULT (the fallback STAND) for a reason the caller saw (QP failures, ...)."""
    if s.phase == Phase.FAULT:
        return s
    return replace(s, phase=Phase.FAULT, t0=float(t), why=why)


def four_leg_fallback(
    cfg: GaitConfig, s: GaitState, ev: ScheduleEvents, pegs: tuple[Peg, ...], why: str
) -> GaitState:
    """Give the walk up safely and end balanced on four feet, each on a foothold (a link fault
    rule or the selector asked for four legs). Pegs are the only safe contacts, so lifted feet
    are never simply dropped: in LIFT or HOLD each lifted foot goes from where it is to above the
    nearer (in xy) of the foothold it left and its step's target, at ``abort_speed_m_s``, rests
    ``abort_rest_s`` and lowers as in a step (touchdown by foot force, as always); a foot already
    lowering (LOWER) goes on to its target. On four feet (SHIFT, UNLOAD) the CoM is left where it
    is and any unloaded feet are loaded again (SETTLE). In every case the next settle ends in
    DONE (four-leg balance, no further step). STAND_UP, FAULT and DONE are left as they are,
    except that no step follows a stand-up. A step whose feet went back is not counted as taken."""
    if s.phase in (Phase.FAULT, Phase.DONE) or s.stop:
        return s
    t = float(ev.t)
    why = f"four legs asked: {why}"
    if s.phase in (Phase.STAND_UP, Phase.SETTLE, Phase.LOWER):
        return replace(s, stop=why)
    if s.phase in (Phase.SHIFT, Phase.UNLOAD):
        assert s.step is not None
        unloading = s.phase == Phase.UNLOAD and t > s.t0  # the lifted pair's load already ramps down
        reload = ~support_mask(s.step.pair) if unloading else None
        return replace(
            s, phase=Phase.SETTLE, t0=t, step=None, com_anchor_xy=np.array(ev.p_com_xy[:2]),
            reload=reload, stop=why, why=why,
        )
    assert s.phase in (Phase.LIFT, Phase.HOLD) and s.step is not None and s.lift_world is not None
    dt = t - s.t0
    by_id = {p.id: p for p in pegs}
    frm = s.lift_world.copy()
    targets, chosen, longest = [], [], 0.0
    for leg, peg in zip(s.step.legs, s.step.pegs, strict=True):
        p_now = swing_point(cfg, s, leg, dt)[0]
        frm[leg] = p_now
        home = s.lift_world[leg]
        tgt = s.step.target_of(leg)
        back = float(np.hypot(*(p_now[:2] - home[:2]))) <= float(np.hypot(*(p_now[:2] - tgt[:2])))
        if back:
            left = by_id.get(s.on_peg[leg])
            if left is None:  # not known as a peg: the point it stood on is still where it was safe
                left = Peg(s.on_peg[leg], float(home[0]), float(home[1]), float(home[2]) - cfg.foot_radius_m,
                           cfg.foot_radius_m)
            tgt, peg = home, left
        targets.append(np.array(tgt, dtype=float))
        chosen.append(peg)
        top = np.array([tgt[0], tgt[1], max(p_now[2], tgt[2] + cfg.schedule.lift_height_m)])
        longest = max(longest, float(np.linalg.norm(top - p_now)))
    step_ = replace(s.step, pegs=tuple(chosen), target_world=np.array(targets))
    transfer = max(cfg.abort_transfer_min_s, longest / cfg.abort_speed_m_s)
    return replace(
        s, phase=Phase.HOLD, t0=t, step=step_, swing_from=frm, abort_transfer_s=transfer, stop=why, why=why,
    )


# ---- planning ------------------------------------------------------------------------------


def _yaw_rot2(R: np.ndarray) -> np.ndarray:
    yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _foot_centres_world(ev: ScheduleEvents) -> np.ndarray:
    return np.array([ev.to_world(p) for p in ev.p_feet_base])


def foot_lead(ev: ScheduleEvents) -> np.ndarray:
    """How far each foot lies ahead of its home position relative to the body, along the heading [m] (4,)."""
    heading = _yaw_rot2(ev.R_world_base)[:, 0]
    out = np.empty(N_LEGS)
    for i, leg in enumerate(LEGS):
        home = np.asarray(nominal_foot_xy(leg))
        out[i] = float((ev.to_world(ev.p_feet_base[i])[:2] - ev.p_base_world[:2]) @ heading - home[0])
    return out


def choose_pair(cfg: GaitConfig, s: GaitState, ev: ScheduleEvents) -> str:
    """Support pair of the next step: the leading diagonal (module docstring)."""
    lead = foot_lead(ev)
    mean = {p: float(np.mean([lead[LEGS.index(leg)] for leg in legs])) for p, legs in PAIRS.items()}
    a, b = "lfrh", "rflh"
    if abs(mean[a] - mean[b]) > cfg.tie_m:
        return a if mean[a] > mean[b] else b
    if s.last_pair is None:
        return cfg.schedule.pairs[0]
    return b if s.last_pair == a else a


def com_target(
    cfg: GaitConfig, pair: str, p_contact_world: np.ndarray, p_com_xy: np.ndarray
) -> tuple[float, np.ndarray]:
    """(line fraction, CoM target xy [m]) on the support line of ``pair`` (module docstring)."""
    a, b = support_legs(pair)
    pa, pb = p_contact_world[a, :2], p_contact_world[b, :2]
    d = pb - pa
    dd = float(d @ d)
    if dd < 1e-12:
        raise GaitError("support line: the two support feet coincide (needs distinct feet)")
    c = np.asarray(p_com_xy, dtype=float)[:2]
    s_perp = float((c - pa) @ d) / dd
    dist_perp = float(np.linalg.norm(c - (pa + s_perp * d)))
    frac = cfg.line_frac
    if dist_perp < cfg.max_com_advance_m:
        half = math.sqrt(cfg.max_com_advance_m**2 - dist_perp**2) / math.sqrt(dd)
        frac = min(max(frac, s_perp - half), s_perp + half)
    else:
        frac = s_perp  # the nearest point of the line: the least displacement there is
    frac = min(max(frac, cfg.line_frac_min), cfg.line_frac_max)
    return frac, pa + frac * d


def _reachable(cfg: GaitConfig, leg: int, p_world: np.ndarray, p_base: np.ndarray, R: np.ndarray) -> str:
    """'' if the foot centre ``p_world`` is reachable from the base pose (p_base, R), else why not."""
    p_b = R.T @ (p_world - p_base)
    try:
        leg_ik(leg, p_b)
    except KinematicsError as exc:
        return str(exc)
    hip = np.asarray(HIP_OFFSET[LEGS[leg]], dtype=float)
    r = p_b - hip
    # Distance in the leg's sagittal plane, without the thigh joint's sideways offset.
    dist = math.sqrt(max(float(r @ r) - THIGH_OFFSET_Y**2, 0.0))
    if dist > cfg.reach_frac * _LEG_LENGTH_M:
        return f"hip-to-foot {dist:.3f} m beyond {cfg.reach_frac:g} of the leg length {_LEG_LENGTH_M:.3f} m"
    return ""


def choose_foothold(
    cfg: GaitConfig,
    leg: int,
    nominal_xy: np.ndarray,
    pegs: tuple[Peg, ...],
    p_base_plan: np.ndarray,
    R: np.ndarray,
    exclude: set[int],
) -> tuple[Peg | None, str]:
    """The reachable foothold closest to a lifted foot's nominal target, or (None, why) with a
    reason that stays the same while the situation does (it is logged when it changes).

    nominal_xy (2,) [m, world]; p_base_plan (3,) [m] and R (3, 3): the planned body pose;
    exclude: ids of footholds under other feet (or taken by the other lifted foot).
    """
    cands = []
    for p in pegs:
        if p.id in exclude:
            continue
        dist = math.hypot(p.x - float(nominal_xy[0]), p.y - float(nominal_xy[1]))
        if dist <= cfg.capture_m:
            cands.append((dist, p))
    if not cands:
        return None, f"{LEGS[leg]}: no foothold within {cfg.capture_m:g} m of its nominal target"
    cands.sort(key=lambda c: c[0])
    why = ""
    h = cfg.schedule.lift_height_m
    for _, p in cands:
        centre = p.top + np.array([0.0, 0.0, cfg.foot_radius_m])
        why = _reachable(cfg, leg, centre, p_base_plan, R) or _reachable(
            cfg, leg, centre + np.array([0.0, 0.0, h]), p_base_plan, R
        )
        if not why:
            return p, ""
    ids = ", ".join(str(p.id) for _, p in cands)
    kind = "beyond the leg length" if why.startswith("hip-to-foot") else "outside the joint ranges or reach"
    return None, f"{LEGS[leg]}: foothold {ids} not reachable at the planned body pose ({kind})"


def plan_step(cfg: GaitConfig, s: GaitState, ev: ScheduleEvents, pegs: tuple[Peg, ...]) -> StepPlan | str:
    """The next step from the robot's estimated pose and the footholds, or why it cannot be taken yet."""
    if cfg.max_steps is not None and s.steps_done >= cfg.max_steps:
        return f"all {cfg.max_steps} steps done"
    pair = choose_pair(cfg, s, ev)
    frac, com_xy = com_target(cfg, pair, ev.p_contact_world, ev.p_com_xy)
    base_xy = ev.p_base_world[:2] + (com_xy - ev.p_com_xy[:2])
    p_base_plan = np.array([base_xy[0], base_xy[1], ev.p_base_world[2]])
    Rz = _yaw_rot2(ev.R_world_base)
    legs = tuple(int(i) for i in np.flatnonzero(~support_mask(pair)))
    exclude = {i for i in s.on_peg if i >= 0}
    chosen: list[Peg] = []
    nominal = []
    for leg in legs:
        home = np.asarray(nominal_foot_xy(LEGS[leg])) + np.array([cfg.step_length_m, 0.0])
        nom = base_xy + Rz @ home
        # Sideways the foot keeps its own line: the planned body is offset sideways when the CoM
        # target stops short on a skewed support diagonal (jittered pegs), and a target that
        # followed it missed the next peg of that line (pegs.jitter_m = 0.03).
        side = Rz[:, 1]
        nom = nom + side * float(side @ (ev.p_contact_world[leg][:2] - nom))
        nominal.append(nom)
        peg, why = choose_foothold(cfg, leg, nom, pegs, p_base_plan, ev.R_world_base, exclude)
        if peg is None:
            return why
        chosen.append(peg)
        exclude.add(peg.id)
    target = np.array([p.top + np.array([0.0, 0.0, cfg.foot_radius_m]) for p in chosen])
    return StepPlan(
        k=s.steps_done + 1,
        pair=pair,
        legs=legs,
        pegs=tuple(chosen),
        target_world=target,
        nominal_xy=np.array(nominal),
        com_target_xy=np.asarray(com_xy, dtype=float),
        line_frac=frac,
        base_xy=np.asarray(base_xy, dtype=float),
    )


def feet_on_pegs(cfg: GaitConfig, ev: ScheduleEvents, pegs: tuple[Peg, ...]) -> tuple[int, ...]:
    """Foothold id under each foot (−1 where none lies within its radius plus the foot's)."""
    out = []
    for c in ev.p_contact_world:
        best, best_d = -1, math.inf
        for p in pegs:
            d = math.hypot(p.x - float(c[0]), p.y - float(c[1]))
            if d <= p.radius + cfg.foot_radius_m and d < best_d:
                best, best_d = p.id, d
        out.append(best)
    return tuple(out)


# ---- leg odometry with rolling feet ---------------------------------------------------------


class RollingFeet:
    """Leg kinematics for the estimator (``LegKinematics``) that account for the feet's rolling.

    A foot sphere (radius r) in stance cannot spin on its contact: when the calf turns, the sphere
    rolls and its centre moves by r·Δφ along the ground. Walking carries the body 0.2 m over each
    stance foot, turning its calf by ≈ 0.7 rad, so the centre rolls ≈ 16 mm, and an odometry that
    takes the centre as fixed under-reports the body's advance by ≈ 8 mm per step, cumulatively.
    Rolling without slip on a level contact (normal e_z, body level) gives ċ = ω_calf × r e_z with
    ω_calf = q̇0 e_x + (q̇1 + q̇2) Rx(q0) e_y in the base frame, i.e. ċ = r (cos q0 (q̇1 + q̇2), −q̇0, 0),
    so the point v(q) = c(q) − r ((q1 + q2) cos q0, −q0, 0) stays fixed in the world while the foot
    rolls (to first order in the hip angle and the body's tilt). This class returns v(q) and its
    Jacobian in place of the centre, so the filter's stance feet are fixed points again; the base
    estimate is unchanged in meaning (the controller's own model still uses the true centres).
    """

    def __init__(self, radius_m: float = FOOT_RADIUS) -> None:
        if not (math.isfinite(radius_m) and radius_m >= 0.0):
            raise GaitError(f"rolling feet radius_m: {radius_m!r} is not allowed (needs a finite value >= 0 m)")
        self.r = float(radius_m)

    def feet_positions_base(self, q: np.ndarray) -> np.ndarray:
        p = feet_positions_base(q)
        r = self.r
        for leg in range(N_LEGS):
            q0, q1, q2 = float(q[3 * leg]), float(q[3 * leg + 1]), float(q[3 * leg + 2])
            p[leg, 0] -= r * (q1 + q2) * math.cos(q0)
            p[leg, 1] += r * q0
        return p

    def feet_jacobians_base(self, q: np.ndarray) -> np.ndarray:
        J = feet_jacobians_base(q)
        r = self.r
        for leg in range(N_LEGS):
            q0, q1, q2 = float(q[3 * leg]), float(q[3 * leg + 1]), float(q[3 * leg + 2])
            c0, s0 = math.cos(q0), math.sin(q0)
            J[leg, 0, 0] += r * (q1 + q2) * s0
            J[leg, 0, 1] -= r * c0
            J[leg, 0, 2] -= r * c0
            J[leg, 1, 0] += r
        return J


# ---- the state machine ---------------------------------------------------------------------


def advance(cfg: GaitConfig, s: GaitState, ev: ScheduleEvents, pegs: tuple[Peg, ...]) -> GaitState:
    """At most one transition per tick, by time, events and the footholds."""
    sc = cfg.schedule
    t = float(ev.t)
    dt = t - s.t0
    ph = s.phase
    if ph == Phase.STAND_UP and dt >= sc.stand_s:
        return replace(
            s,
            phase=Phase.SETTLE,
            t0=t,
            com_anchor_xy=np.array(ev.p_com_xy[:2]),
            on_peg=feet_on_pegs(cfg, ev, pegs),
            why="stood up",
        )
    if ph == Phase.SETTLE and dt >= sc.settle_s and s.stop:
        return replace(s, phase=Phase.DONE, t0=t, why=s.stop)
    if ph == Phase.SETTLE and dt >= sc.settle_s:
        step = plan_step(cfg, s, ev, pegs)
        if isinstance(step, str):
            if step != s.waiting:
                return replace(s, waiting=step)
            return s
        return replace(
            s,
            phase=Phase.SHIFT,
            t0=t,
            step=step,
            com_anchor_xy=np.array(ev.p_com_xy[:2]),
            reload=None,
            landed=None,
            landed_world=None,
            waiting="",
            why=f"step {step.k}: shift onto {step.pair}",
        )
    if ph == Phase.SHIFT and dt >= sc.shift_s:
        assert s.step is not None
        return replace(s, phase=Phase.UNLOAD, t0=t, why=f"CoM on the {s.step.pair} diagonal")
    if ph == Phase.UNLOAD and dt >= sc.unload_s:
        assert s.step is not None
        return replace(
            s,
            phase=Phase.LIFT,
            t0=t,
            lift_world=_foot_centres_world(ev),
            force_filt=(0.0, 0.0, 0.0, 0.0),
            landed=np.zeros(N_LEGS, dtype=bool),
            landed_world=np.zeros((N_LEGS, 3)),
            why=f"unloaded; lift-off on {s.step.pair}",
        )
    if ph == Phase.LIFT and dt >= sc.lift_s:
        return replace(s, phase=Phase.HOLD, t0=t, why="lifted")
    hold_s = sc.hold_s if s.abort_transfer_s is None else s.abort_transfer_s + cfg.abort_rest_s
    if ph == Phase.HOLD and dt >= hold_s:
        return replace(s, phase=Phase.LOWER, t0=t, why="above the footholds")
    if ph == Phase.LOWER:
        assert s.step is not None and s.landed is not None and s.landed_world is not None
        swing = ~support_mask(s.step.pair)
        landed, landed_world = s.landed, s.landed_world
        force = np.asarray(ev.foot_force_n, dtype=float)
        # Two feet on a diagonal give no moment about it: a foot pressing on its foothold tilts the
        # body rather than loading itself, so a light contact (low-passed force) counts too.
        alpha = CONTROL_DT / (CONTROL_DT + cfg.touchdown_light_s)
        filt = tuple(float(f + alpha * (force[i] - f)) for i, f in enumerate(s.force_filt))
        if dt >= sc.touchdown_after * sc.lower_s:
            light = np.asarray(filt) > cfg.touchdown_light_n
            new = swing & ~landed & ((force > sc.touchdown_force_n) | light)
            if new.any():
                landed = landed | new
                landed_world = landed_world.copy()
                for i in np.flatnonzero(new):
                    landed_world[i] = ev.to_world(ev.p_feet_base[i])
        if np.all(landed[swing]):
            on_peg = list(s.on_peg)
            for leg, p in zip(s.step.legs, s.step.pegs, strict=True):
                on_peg[leg] = p.id
            # A given-up step whose feet went back onto the pegs they left is not a step taken.
            given_up = any(p.id == s.on_peg[leg] for leg, p in zip(s.step.legs, s.step.pegs, strict=True))
            return replace(
                s,
                phase=Phase.SETTLE,
                t0=t,
                steps_done=s.steps_done + (0 if given_up else 1),
                last_pair=s.last_pair if given_up else s.step.pair,
                com_anchor_xy=np.array(ev.p_com_xy[:2]),
                on_peg=tuple(on_peg),
                landed=landed,
                landed_world=landed_world,
                reload=swing,
                why=f"step {s.step.k}: touchdown" + (" (given up)" if given_up else ""),
            )
        if dt >= sc.lower_s + sc.touchdown_timeout_s:
            missing = ", ".join(LEGS[i] for i in np.flatnonzero(swing & ~landed))
            return replace(
                s,
                phase=Phase.FAULT,
                t0=t,
                landed=landed,
                landed_world=landed_world,
                why=f"step {s.step.k}: touchdown of {missing} not seen within "
                f"{sc.lower_s + sc.touchdown_timeout_s:g} s",
            )
        return replace(s, landed=landed, landed_world=landed_world, force_filt=filt)
    return s


def swing_point(cfg: GaitConfig, s: GaitState, leg: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """World position [m] and velocity [m/s] of a lifted foot centre at time dt into the phase.

    Per coordinate in Python floats (a tick's dozen numpy operations on 3-vectors cost more
    than the arithmetic; the same operations in the same order, so the same values)."""
    sc = cfg.schedule
    assert s.step is not None and s.lift_world is not None
    h = sc.lift_height_m
    p0x, p0y, p0z = s.lift_world[leg].tolist()
    tx, ty, tz = s.step.target_of(leg).tolist()
    t0z = p0z + h  # top0 = p0 + (0, 0, h)
    t1z = max(t0z, tz + h)  # top1 = (tx, ty, max(top0_z, tz + h))
    t_tr = cfg.transfer_frac * sc.hold_s
    if s.swing_from is not None and s.abort_transfer_s is not None:
        # A given-up step (four_leg_fallback): from where the foot was to above its touchdown point.
        p0x, p0y, t0z = s.swing_from[leg].tolist()
        t1z = max(t0z, tz + h)
        t_tr = s.abort_transfer_s
    if s.phase == Phase.LIFT:
        sig = dt / sc.lift_s
        a, r = smoothstep(sig), smoothstep_rate(sig) / sc.lift_s
        return np.array([p0x + a * 0.0, p0y + a * 0.0, p0z + a * h]), np.array([r * 0.0, r * 0.0, r * h])
    if s.phase == Phase.HOLD:
        sig = dt / t_tr
        a, r = smoothstep(sig), smoothstep_rate(sig) / t_tr
        dx, dy, dz = tx - p0x, ty - p0y, t1z - t0z
        return np.array([p0x + a * dx, p0y + a * dy, t0z + a * dz]), np.array([r * dx, r * dy, r * dz])
    # LOWER: cubic Hermite to the approach point, at rest at the top, arriving at the touchdown speed.
    bz = tz + sc.touchdown_approach_m  # b = target + (0, 0, approach)
    if dt < sc.lower_s:
        sig = dt / sc.lower_s
        m1z = -sc.touchdown_speed_m_s * sc.lower_s
        s2, s3 = sig * sig, sig * sig * sig
        hp, hm = 3.0 * s2 - 2.0 * s3, s3 - s2
        vp, vm = 6.0 * sig - 6.0 * s2, 3.0 * s2 - 2.0 * sig
        dx, dy, dz = (tx + 0.0) - tx, (ty + 0.0) - ty, bz - t1z  # b − top1 (top1's x, y are the target's)
        p = np.array([tx + hp * dx + hm * 0.0, ty + hp * dy + hm * 0.0, t1z + hp * dz + hm * m1z])
        v = np.array([(vp * dx + vm * 0.0) / sc.lower_s, (vp * dy + vm * 0.0) / sc.lower_s,
                      (vp * dz + vm * m1z) / sc.lower_s])
        return p, v
    depth_max = sc.touchdown_approach_m + sc.lower_extra_m
    depth = min(sc.touchdown_speed_m_s * (dt - sc.lower_s), depth_max)
    v = np.array([0.0, 0.0, 0.0 if depth >= depth_max else -sc.touchdown_speed_m_s])
    return np.array([tx - 0.0, ty - 0.0, bz - depth]), v


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


_ALL_FEET = _readonly(np.ones(N_LEGS, dtype=bool))
_FULL_LOAD = _readonly(np.ones(N_LEGS))

#: The last plan's state and its state-only parts ``[cfg, state, parts]`` (:func:`_plan_parts`).
_PARTS_MEMO: list = [None, None, None]


def _plan_parts(cfg: GaitConfig, s: GaitState) -> tuple:
    """What a plan takes from its gait state alone, built once per state (a state changes only
    at a transition, a landing or a filter update): (mode, plan_pair, support, load or None where
    it moves with time, anchor or None, line_legs, line_frac); the arrays shared read-only."""
    memo = _PARTS_MEMO
    if memo[1] is s and memo[0] is cfg:
        return memo[2]
    sc = cfg.schedule
    ph = s.phase
    pair = s.step.pair if s.step is not None else None
    line_frac = s.step.line_frac if s.step is not None else 0.5
    anchor = None if s.com_anchor_xy is None else _readonly(np.array(s.com_anchor_xy, dtype=float))
    support: np.ndarray = _ALL_FEET
    load: np.ndarray | None = _FULL_LOAD
    line_legs = None
    plan_pair = None
    if ph in (Phase.STAND_UP, Phase.FAULT):
        mode = Mode.STAND
    elif ph in (Phase.SETTLE, Phase.DONE):
        mode = Mode.FOUR_LEG
    elif ph in (Phase.SHIFT, Phase.UNLOAD):
        assert pair is not None
        mode = Mode.FOUR_LEG
        plan_pair = pair
        line_legs = support_legs(pair)
        if ph == Phase.UNLOAD:
            support, load = _readonly(support_mask(pair)), None
    else:
        assert ph in (Phase.LIFT, Phase.HOLD, Phase.LOWER) and s.step is not None and pair is not None
        mode = TWO_LEG_MODE[pair]
        plan_pair = pair
        support = _readonly(support_mask(pair))
        load = np.ones(N_LEGS)
        load[~support] = 0.0
        if ph == Phase.LOWER and s.landed is not None:
            load[s.landed & ~support] = sc.touchdown_load
        _readonly(load)
        line_legs = support_legs(pair)
    parts = (mode, plan_pair, support, load, anchor, line_legs, line_frac)
    memo[:] = [cfg, s, parts]
    return parts


def _swing_target(leg: int, p_w: np.ndarray, v_w: np.ndarray, ev: ScheduleEvents) -> SwingTarget:
    """A swing foot's world target as the plan's base-frame one (compiled ``ev.to_base``)."""
    p_b, v_b = np.empty(3), np.empty(3)
    try:
        done = tk.k_world_to_base(ev.R_world_base, ev.p_base_world, p_w, v_w, p_b, v_b)
    except TypeError:  # an input of another dtype than the kernel's
        done = False
    if not done:
        return SwingTarget(leg, ev.to_base(p_w), ev.R_world_base.T @ v_w)
    return new_frozen(SwingTarget, leg=leg, p_base=p_b, v_base=v_b)


def plan(cfg: GaitConfig, s: GaitState, ev: ScheduleEvents) -> PhasePlan:
    """This tick's plan (what the teacher consumes) from the (advanced) state and the events.

    The parts that depend on the state alone are built once per state (:func:`_plan_parts`) and
    shared read-only by its ticks' plans; each tick adds what moves with time."""
    sc = cfg.schedule
    t = float(ev.t)
    dt = t - s.t0
    ph = s.phase
    mode, plan_pair, support, load, anchor, line_legs, line_frac = _plan_parts(cfg, s)
    if anchor is None:
        anchor = np.array(ev.p_com_xy[:2], dtype=float)
    blend = blend_rate = 0.0
    swing: tuple[SwingTarget, ...] = ()
    payload_window = False
    if ph in (Phase.SETTLE, Phase.DONE):
        if s.reload is not None and dt < sc.reload_s:
            support = ~s.reload
            load = np.ones(N_LEGS)
            l0 = sc.touchdown_load
            load[s.reload] = l0 + (1.0 - l0) * smoothstep(dt / sc.reload_s)
        payload_window = dt >= max(sc.payload_wait_s, sc.reload_s if s.reload is not None else 0.0)
    elif ph == Phase.SHIFT:
        blend = smoothstep(dt / sc.shift_s)
        blend_rate = smoothstep_rate(dt / sc.shift_s) / sc.shift_s
    elif ph == Phase.UNLOAD:
        blend = 1.0
        load = np.ones(N_LEGS)
        load[~support] = 1.0 - smoothstep(dt / sc.unload_s)
    elif ph in (Phase.LIFT, Phase.HOLD, Phase.LOWER):
        assert s.step is not None
        blend = 1.0
        out = []
        for leg in s.step.legs:
            if ph == Phase.LOWER and s.landed is not None and s.landed[leg]:
                continue
            p_w, v_w = swing_point(cfg, s, leg, dt)
            out.append(_swing_target(leg, p_w, v_w, ev))
        swing = tuple(out)
    assert load is not None
    return new_frozen(
        PhasePlan,
        phase=ph,
        mode=mode,
        pair=plan_pair,
        t_phase=dt,
        support=support,
        load=load,
        com_anchor_xy=anchor,
        com_blend=blend,
        com_blend_rate=blend_rate,
        line_legs=line_legs,
        line_frac=line_frac,
        swing=swing,
        payload_window=payload_window,
    )


def step(cfg: GaitConfig, s: GaitState, ev: ScheduleEvents, pegs: tuple[Peg, ...]) -> tuple[GaitState, PhasePlan]:
    """Advance by one tick and return the new state and its plan."""
    s = advance(cfg, s, ev, pegs)
    return s, plan(cfg, s, ev)


# ---- events for the caller -----------------------------------------------------------------


def touchdowns(s_old: GaitState, s_new: GaitState) -> list[dict]:
    """Feet that landed between two states: ``[{"leg", "target": [x, y, z], "step", "foothold_id",
    "foot_est": [x, y, z]}]`` (target: the foothold's top centre; foot_est: the estimated foot
    centre at touchdown) — the ``/gait/touchdown`` records without their time."""
    step_ = s_new.step
    if step_ is None or s_new.landed is None or s_new.landed_world is None:
        return []
    before = s_old.landed if (s_old.landed is not None and s_old.step is step_) else np.zeros(N_LEGS, dtype=bool)
    out = []
    for leg in np.flatnonzero(s_new.landed & ~before):
        if int(leg) not in step_.legs:
            continue
        peg = step_.pegs[step_.legs.index(int(leg))]
        out.append(
            {
                "leg": int(leg),
                "target": [peg.x, peg.y, peg.z],
                "step": step_.k,
                "foothold_id": peg.id,
                "foot_est": [round(float(v), 6) for v in s_new.landed_world[leg]],
            }
        )
    return out


def height_correction(cfg: GaitConfig, s_old: GaitState, s_new: GaitState) -> float:
    """Base height correction [m] at the end of a step's touchdown (0 otherwise): the mean of
    (foothold top + foot radius − estimated foot centre height at touchdown) over the landed
    feet, clamped to ±``z_correction_max_m``."""
    if cfg.z_correction_max_m <= 0.0 or s_new.phase != Phase.SETTLE or s_old.phase != Phase.LOWER:
        return 0.0
    step_ = s_new.step
    if step_ is None or s_new.landed_world is None:
        return 0.0
    dz = [float(step_.target_of(leg)[2] - s_new.landed_world[leg][2]) for leg in step_.legs]
    return float(np.clip(np.mean(dz), -cfg.z_correction_max_m, cfg.z_correction_max_m))


def start_height_correction(
    cfg: GaitConfig, s_old: GaitState, s_new: GaitState, ev: ScheduleEvents, pegs: tuple[Peg, ...]
) -> float:
    """Base height correction [m] when the robot has stood up (STAND_UP → SETTLE; 0 otherwise):
    the mean of (foothold top − estimated contact height) over the feet standing on a known
    foothold, clamped to ±``z_start_correction_max_m``. The estimator starts from the ground
    at z = 0; on a course whose pegs stand 3 cm high the feet start 3 cm up, and without this the
    first step lowered its feet 3 cm above their pegs and never touched down."""
    if cfg.z_start_correction_max_m <= 0.0 or s_old.phase != Phase.STAND_UP or s_new.phase != Phase.SETTLE:
        return 0.0
    by_id = {p.id: p for p in pegs}
    dz = [by_id[i].z - float(ev.p_contact_world[leg][2]) for leg, i in enumerate(s_new.on_peg) if i in by_id]
    if not dz or abs(float(np.mean(dz))) < cfg.z_start_correction_min_m:
        return 0.0
    return float(np.clip(np.mean(dz), -cfg.z_start_correction_max_m, cfg.z_start_correction_max_m))


__all__ = [
    "STEP_TIMING",
    "GaitConfig",
    "GaitError",
    "GaitState",
    "Peg",
    "RollingFeet",
    "StepPlan",
    "advance",
    "choose_foothold",
    "choose_pair",
    "com_target",
    "fault",
    "feet_on_pegs",
    "foot_lead",
    "height_correction",
    "initial_state",
    "parse_footholds",
    "plan",
    "plan_step",
    "start_height_correction",
    "step",
    "swing_point",
    "touchdowns",
]
