"""The ``balance`` schedule as a pure state machine over time and events.

Phases, each with its controller mode::

    STAND_UP (STAND, stand_s) → SETTLE (FOUR_LEG, settle_s)
    → for each pair in gait.pairs:
        SHIFT (FOUR_LEG, shift_s: CoM smoothly onto the support diagonal)
        → UNLOAD (FOUR_LEG, unload_s: the lifting feet's forces ramp to zero)
        → LIFT (TWO_LEG_<pair>, lift_s: the other pair rises lift_height_m)
        → HOLD (TWO_LEG_<pair>, hold_s)
        → LOWER (TWO_LEG_<pair>: down to just above the lift-off point in lower_s, then on
          slowly until each foot's touchdown is seen in its measured force)
        → SETTLE (FOUR_LEG, settle_s; the landed feet's forces ramp back over reload_s)
    → DONE (FOUR_LEG, stays)

and FAULT (the fallback STAND, stays) on a touchdown timeout or when the caller reports a
fault (:func:`fault`). The schedule does not compute forces or joint angles: each tick it turns
(state, events) into a :class:`PhasePlan` that says which feet carry the body, how loaded each
foot may be, where the CoM reference comes from, and where each swing foot should be.

Reuse by a gait sequencer: the phases and the plan are those of one diagonal step. A
sequencer keeps SHIFT → UNLOAD → LIFT → HOLD → LOWER → SETTLE and changes only the targets:
``SwingTarget`` is a from → to segment in the base frame (lift-in-place here lowers onto the
lift-off point; a step lowers onto a planned foothold), and the CoM anchor and support line
come from the events (its footholds) rather than from standing in place.

Units: times [s], positions [m]; base frame x forward, y left, z up; world likewise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from controller.frozen import new_frozen
from go2.constants import LEGS, N_LEGS, PAIRS
from go2.scenario import Gait


class ScheduleError(ValueError):
    """Bad schedule configuration or events (one line: field, value, allowed)."""


class Mode(StrEnum):
    """Controller modes (the values are what ``/mode`` logs and the report reads)."""

    STAND = "STAND"
    FOUR_LEG = "FOUR_LEG"
    TWO_LEG_LFRH = "TWO_LEG_lfrh"
    TWO_LEG_RFLH = "TWO_LEG_rflh"
    DAMP = "DAMP"


TWO_LEG_MODE = {"lfrh": Mode.TWO_LEG_LFRH, "rflh": Mode.TWO_LEG_RFLH}


class Phase(StrEnum):
    STAND_UP = "stand_up"
    SETTLE = "settle"
    SHIFT = "shift"
    UNLOAD = "unload"
    LIFT = "lift"
    HOLD = "hold"
    LOWER = "lower"
    DONE = "done"
    FAULT = "fault"


_FOUR_LEG_PHASES = (Phase.SETTLE, Phase.SHIFT, Phase.UNLOAD, Phase.DONE)
_TWO_LEG_PHASES = (Phase.LIFT, Phase.HOLD, Phase.LOWER)


def smoothstep(s: float) -> float:
    """3s² − 2s³ on [0, 1], clamped outside."""
    s = min(max(s, 0.0), 1.0)
    return s * s * (3.0 - 2.0 * s)


def smoothstep_rate(s: float) -> float:
    """d smoothstep / ds (zero outside [0, 1])."""
    return 6.0 * s * (1.0 - s) if 0.0 < s < 1.0 else 0.0


def _pair_error(pair: str) -> ScheduleError:
    return ScheduleError(f"pair: {pair!r} is not allowed; allowed: {', '.join(PAIRS)}")


_SUPPORT_MASK = {pair: np.array([leg in legs for leg in LEGS]) for pair, legs in PAIRS.items()}
_SUPPORT_LEGS = {pair: (int(np.flatnonzero(m)[0]), int(np.flatnonzero(m)[1])) for pair, m in _SUPPORT_MASK.items()}


def support_mask(pair: str) -> np.ndarray:
    """(4,) bool of a pair's supporting legs, interface order FR, FL, RR, RL (a fresh array)."""
    m = _SUPPORT_MASK.get(pair)
    if m is None:
        raise _pair_error(pair)
    return m.copy()


def support_legs(pair: str) -> tuple[int, int]:
    """Interface indices (a, b) of a pair's supporting legs, in interface order."""
    ab = _SUPPORT_LEGS.get(pair)
    if ab is None:
        raise _pair_error(pair)
    return ab


@dataclass(frozen=True)
class ScheduleConfig:
    """Durations [s] and swing geometry [m] of the balance schedule (module docstring).

    lower_extra_m: the lowering target goes at most this far below the lift-off point (so the
    foot really meets the ground); touchdown_approach_m, touchdown_speed_m_s: the lowering
    reaches this height above the lift-off point at lower_s, arriving at this speed, and goes
    on down at it until touchdown (a gentle landing); touchdown_force_n: measured foot force
    [N] that counts as a touchdown; touchdown_load: load factor of a foot that has landed
    while its partner is still lowering (its force is imposed, not held by a position loop,
    so it never carries the body before the two-leg phase ends), where the reload ramp
    starts; touchdown_after: fraction of lower_s before which a force on a lowering foot is
    not taken as touchdown; touchdown_timeout_s: time after lower_s without touchdown that
    makes a FAULT; payload_wait_s: part of each settle skipped before the foot forces are
    sampled for the payload estimate.
    """

    pairs: tuple[str, ...] = ("rflh", "lfrh")
    stand_s: float = 2.0
    settle_s: float = 4.0
    shift_s: float = 1.5
    unload_s: float = 0.5
    lift_s: float = 1.0
    hold_s: float = 20.0
    lower_s: float = 1.0
    reload_s: float = 0.5
    lift_height_m: float = 0.08
    lower_extra_m: float = 0.02
    touchdown_approach_m: float = 0.01
    touchdown_speed_m_s: float = 0.02
    touchdown_force_n: float = 5.0
    touchdown_load: float = 0.05
    touchdown_after: float = 0.5
    touchdown_timeout_s: float = 2.0
    payload_wait_s: float = 1.0

    def __post_init__(self) -> None:
        for p in self.pairs:
            if p not in PAIRS:
                raise ScheduleError(f"schedule.pairs: {p!r} is not allowed; allowed: {', '.join(PAIRS)}")
        for name in ("stand_s", "settle_s", "shift_s", "unload_s", "lift_s", "lower_s", "reload_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ScheduleError(f"schedule.{name}: {v!r} is not allowed (needs a finite value > 0 s)")
        for name in ("hold_s", "touchdown_timeout_s", "payload_wait_s", "lower_extra_m", "touchdown_force_n",
                     "touchdown_approach_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ScheduleError(f"schedule.{name}: {v!r} is not allowed (needs a finite value >= 0)")
        if not (math.isfinite(self.touchdown_speed_m_s) and self.touchdown_speed_m_s > 0.0):
            raise ScheduleError(
                f"schedule.touchdown_speed_m_s: {self.touchdown_speed_m_s!r} is not allowed (needs > 0 m/s)"
            )
        if not 0.0 < self.lift_height_m <= 0.2:
            raise ScheduleError(f"schedule.lift_height_m: {self.lift_height_m!r} is not allowed (0 < h <= 0.2 m)")
        if not 0.0 <= self.touchdown_load < 1.0:
            raise ScheduleError(f"schedule.touchdown_load: {self.touchdown_load!r} is not allowed (0 <= x < 1)")
        if not 0.0 <= self.touchdown_after < 1.0:
            raise ScheduleError(f"schedule.touchdown_after: {self.touchdown_after!r} is not allowed (0 <= x < 1)")
        if self.reload_s > self.settle_s:
            raise ScheduleError(
                f"schedule.reload_s: {self.reload_s!r} is not allowed (<= settle_s = {self.settle_s} s)"
            )

    @staticmethod
    def from_gait(gait: Gait, **overrides: float) -> ScheduleConfig:
        """The schedule of a scenario's ``gait`` section (settle, hold, lift height, pairs)."""
        return ScheduleConfig(
            pairs=tuple(gait.pairs),
            settle_s=float(gait.settle_s),
            hold_s=float(gait.hold_s),
            lift_height_m=float(gait.lift_height_m),
            **overrides,
        )


@dataclass(frozen=True)
class ScheduleEvents:
    """What the schedule observes at one tick.

    t: time [s]; p_com_xy: the controller's CoM estimate (payload-corrected) [m, world] (2,);
    p_contact_world: foot contact points [m] (4, 3); p_feet_base: foot centres in the base
    frame [m] (4, 3); p_base_world [m] (3,) and R_world_base (3, 3): the estimated base pose;
    foot_force_n: measured foot normal forces [N] (4,).
    """

    t: float
    p_com_xy: np.ndarray
    p_contact_world: np.ndarray
    p_feet_base: np.ndarray
    p_base_world: np.ndarray
    R_world_base: np.ndarray
    foot_force_n: np.ndarray

    def to_world(self, p_base: np.ndarray) -> np.ndarray:
        """A base-frame point [m] in the world [m]."""
        return self.p_base_world + self.R_world_base @ p_base

    def to_base(self, p_world: np.ndarray) -> np.ndarray:
        """A world point [m] in the base frame [m]."""
        return self.R_world_base.T @ (p_world - self.p_base_world)


@dataclass(frozen=True)
class SwingTarget:
    """One swing foot this tick: target p_base [m] and velocity v_base [m/s], base frame;
    (a landed foot is no longer a swing foot: see ``PhasePlan.load``)."""

    leg: int
    p_base: np.ndarray
    v_base: np.ndarray


@dataclass(frozen=True)
class PhasePlan:
    """What the controller does this tick.

    support: feet whose forces the controller chooses (4,) bool; load: per-foot load factor
    in [0, 1]: 1 for support feet, 0 for swing feet, in between for a foot outside the
    support whose force ramps down before a lift (UNLOAD) or back up after a touchdown
    (the start of SETTLE): its force is imposed, a share ``load`` of its all-feet reference;
    com_anchor_xy (2,) [m] and
    com_blend in [0, 1]: CoM reference xy = anchor + blend·(line point − anchor) (its rate
    com_blend_rate [1/s] gives the reference velocity of a shift), the line
    point at fraction ``line_frac`` from foot ``line_legs[0]`` to ``line_legs[1]`` (re-projected
    every tick onto the current feet); swing: the swing feet's targets; payload_window: the
    foot forces of this tick may be sampled for the payload estimate.
    """

    phase: Phase
    mode: Mode
    pair: str | None
    t_phase: float
    support: np.ndarray
    load: np.ndarray
    com_anchor_xy: np.ndarray
    com_blend: float
    com_blend_rate: float
    line_legs: tuple[int, int] | None
    line_frac: float
    swing: tuple[SwingTarget, ...]
    payload_window: bool


@dataclass(frozen=True)
class ScheduleState:
    """The schedule's memory (explicit, loggable).

    phase, t0: current phase and its start [s]; pair_index: index into cfg.pairs of the pair
    being (or next to be) balanced; com_anchor_xy: CoM xy at the last anchor [m]; line_frac:
    fraction along the support line of the CoM target; lift_base: lift-off foot centres, base
    frame [m] (4, 3) (rows of swing feet); up_base: lift direction in the base frame (3,);
    lower_from_world, touchdown_world: where each lowering foot starts and where it left the
    ground, world [m] (4, 3); landed: lowering feet seen touching down (4,); landed_world: their touchdown
    points, world [m] (4, 3);
    reload: feet whose forces ramp back in this settle (4,); why: reason of the last transition.
    """

    phase: Phase
    t0: float
    pair_index: int = 0
    com_anchor_xy: np.ndarray | None = None
    line_frac: float = 0.5
    lift_base: np.ndarray | None = None
    up_base: np.ndarray | None = None
    lift_world: np.ndarray | None = None
    lower_from_world: np.ndarray | None = None
    touchdown_world: np.ndarray | None = None
    landed: np.ndarray | None = None
    landed_world: np.ndarray | None = None
    reload: np.ndarray | None = None
    why: str = "start"


def initial_state(t: float) -> ScheduleState:
    """The schedule at its first tick: standing up."""
    return ScheduleState(phase=Phase.STAND_UP, t0=float(t))


def fault(s: ScheduleState, t: float, why: str) -> ScheduleState:
    """Enter FAULT (the fallback STAND) for a reason the caller saw (QP failures, ...)."""
    if s.phase == Phase.FAULT:
        return s
    return replace(s, phase=Phase.FAULT, t0=float(t), why=why)


def line_fraction(p_xy: np.ndarray, a_xy: np.ndarray, b_xy: np.ndarray) -> float:
    """Fraction s of the projection of p onto the line a → b (0 at a, 1 at b), unclamped."""
    d = np.asarray(b_xy, dtype=float) - a_xy
    dd = float(d @ d)
    if dd < 1e-12:
        raise ScheduleError("support line: the two support feet coincide (needs distinct feet)")
    return float((np.asarray(p_xy, dtype=float) - a_xy) @ d) / dd


def _current_pair(cfg: ScheduleConfig, s: ScheduleState) -> str | None:
    return cfg.pairs[s.pair_index] if s.pair_index < len(cfg.pairs) else None


def advance(cfg: ScheduleConfig, s: ScheduleState, ev: ScheduleEvents) -> ScheduleState:
    """At most one transition per tick, by time and events."""
    t = float(ev.t)
    dt = t - s.t0
    ph = s.phase
    pair = _current_pair(cfg, s)
    if ph == Phase.STAND_UP and dt >= cfg.stand_s:
        return replace(s, phase=Phase.SETTLE, t0=t, com_anchor_xy=np.array(ev.p_com_xy[:2]), why="stood up")
    if ph == Phase.SETTLE and dt >= cfg.settle_s:
        if pair is None:
            return replace(s, phase=Phase.DONE, t0=t, reload=None, why="all pairs done")
        a, b = support_legs(pair)
        frac = line_fraction(ev.p_com_xy[:2], ev.p_contact_world[a, :2], ev.p_contact_world[b, :2])
        return replace(
            s,
            phase=Phase.SHIFT,
            t0=t,
            com_anchor_xy=np.array(ev.p_com_xy[:2]),
            line_frac=min(max(frac, 0.25), 0.75),
            reload=None,
            why=f"settled; shift onto {pair}",
        )
    if ph == Phase.SHIFT and dt >= cfg.shift_s:
        return replace(s, phase=Phase.UNLOAD, t0=t, why=f"CoM on the {pair} diagonal")
    if ph == Phase.UNLOAD and dt >= cfg.unload_s:
        assert pair is not None
        lift_base = np.array(ev.p_feet_base, dtype=float)
        return replace(
            s,
            phase=Phase.LIFT,
            t0=t,
            lift_base=lift_base,
            up_base=ev.R_world_base[2, :].copy(),  # world up in the base frame
            lift_world=np.array([ev.to_world(p) for p in lift_base]),
            landed=np.zeros(N_LEGS, dtype=bool),
            landed_world=np.zeros((N_LEGS, 3)),
            why=f"unloaded; lift-off on {pair}",
        )
    if ph == Phase.LIFT and dt >= cfg.lift_s:
        return replace(s, phase=Phase.HOLD, t0=t, why="lifted")
    if ph == Phase.HOLD and dt >= cfg.hold_s:
        assert s.lift_base is not None and s.up_base is not None and s.lift_world is not None
        hold_base = s.lift_base + cfg.lift_height_m * s.up_base
        touchdown = s.lift_world.copy()  # the lift-off points: the ground under each swing foot
        return replace(
            s,
            phase=Phase.LOWER,
            t0=t,
            lower_from_world=np.array([ev.to_world(p) for p in hold_base]),
            touchdown_world=touchdown,
            why=f"held {cfg.hold_s:g} s",
        )
    if ph == Phase.LOWER:
        assert pair is not None and s.landed is not None and s.landed_world is not None
        swing = ~support_mask(pair)
        landed = s.landed
        landed_world = s.landed_world
        if dt >= cfg.touchdown_after * cfg.lower_s:
            new = swing & ~landed & (np.asarray(ev.foot_force_n, dtype=float) > cfg.touchdown_force_n)
            if new.any():
                landed = landed | new
                landed_world = landed_world.copy()
                for i in np.flatnonzero(new):
                    landed_world[i] = ev.to_world(ev.p_feet_base[i])
        if np.all(landed[swing]):
            return replace(
                s,
                phase=Phase.SETTLE,
                t0=t,
                pair_index=s.pair_index + 1,
                com_anchor_xy=np.array(ev.p_com_xy[:2]),
                landed=landed,
                landed_world=landed_world,
                reload=swing,
                why="touchdown",
            )
        if dt >= cfg.lower_s + cfg.touchdown_timeout_s:
            missing = ", ".join(LEGS[i] for i in np.flatnonzero(swing & ~landed))
            return replace(
                s,
                phase=Phase.FAULT,
                t0=t,
                landed=landed,
                landed_world=landed_world,
                why=f"touchdown of {missing} not seen within {cfg.lower_s + cfg.touchdown_timeout_s:g} s",
            )
        if landed is not s.landed:
            return replace(s, landed=landed, landed_world=landed_world)
    return s


def _swing_targets(
    cfg: ScheduleConfig, s: ScheduleState, pair: str, dt: float, ev: ScheduleEvents
) -> tuple[SwingTarget, ...]:
    """Swing feet targets, base frame. LIFT and HOLD move with the base (the lifted legs stay
    part of the rigid body); LOWER goes in a straight world line from where the hold left the
    foot to ``touchdown_approach_m`` above its lift-off point, arriving there at
    ``touchdown_speed_m_s``, then on down at that speed (at most
    ``lower_extra_m`` below it), so a tilted body still lowers every foot gently onto the
    ground. A landed foot is not a swing foot any more (the plan gives it a small load)."""
    assert s.lift_base is not None and s.up_base is not None
    up = s.up_base
    h = cfg.lift_height_m
    out = []
    for leg in np.flatnonzero(~support_mask(pair)):
        p0 = s.lift_base[leg]
        if s.phase == Phase.LIFT:
            sig = dt / cfg.lift_s
            p = p0 + smoothstep(sig) * h * up
            v = smoothstep_rate(sig) / cfg.lift_s * h * up
        elif s.phase == Phase.HOLD:
            p, v = p0 + h * up, np.zeros(3)
        else:  # LOWER
            assert s.lower_from_world is not None and s.touchdown_world is not None
            if s.landed is not None and s.landed[leg]:
                continue
            a = s.lower_from_world[leg]
            b = s.touchdown_world[leg] + np.array([0.0, 0.0, cfg.touchdown_approach_m])
            if dt < cfg.lower_s:
                # Cubic Hermite: at rest at a, at b with the touchdown speed (no jump after).
                sig = dt / cfg.lower_s
                m1 = np.array([0.0, 0.0, -cfg.touchdown_speed_m_s * cfg.lower_s])
                s2, s3 = sig * sig, sig * sig * sig
                p_w = a + (3.0 * s2 - 2.0 * s3) * (b - a) + (s3 - s2) * m1
                v_w = ((6.0 * sig - 6.0 * s2) * (b - a) + (3.0 * s2 - 2.0 * sig) * m1) / cfg.lower_s
            else:
                depth_max = cfg.touchdown_approach_m + cfg.lower_extra_m
                depth = min(cfg.touchdown_speed_m_s * (dt - cfg.lower_s), depth_max)
                p_w = b - np.array([0.0, 0.0, depth])
                v_w = np.array([0.0, 0.0, 0.0 if depth >= depth_max else -cfg.touchdown_speed_m_s])
            p = ev.to_base(p_w)
            v = ev.R_world_base.T @ v_w
        out.append(SwingTarget(int(leg), p, v))
    return tuple(out)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


_ALL_FEET = _readonly(np.ones(N_LEGS, dtype=bool))
_FULL_LOAD = _readonly(np.ones(N_LEGS))
_SUPPORT_MASK_RO = {pair: _readonly(m.copy()) for pair, m in _SUPPORT_MASK.items()}


@dataclass(frozen=True)
class _PhaseParts:
    """What a plan takes from its schedule state alone (the same every tick of that state):
    mode, pair, support and load (read-only arrays; load None where it changes with time), the
    CoM anchor (read-only; None before the first anchor), line_legs, and the swing targets of a
    HOLD (None elsewhere)."""

    mode: Mode
    pair: str | None
    support: np.ndarray
    load: np.ndarray | None
    anchor: np.ndarray | None
    line_legs: tuple[int, int] | None
    swing: tuple[SwingTarget, ...] | None


#: The last plan's state and its parts ``[cfg, state, parts]``: a schedule state changes only at a
#: transition (or a landing), so the parts are built once per phase, not every tick.
_PARTS_MEMO: list = [None, None, None]


def _phase_parts(cfg: ScheduleConfig, s: ScheduleState, ev: ScheduleEvents) -> _PhaseParts:
    memo = _PARTS_MEMO
    if memo[1] is s and memo[0] is cfg:
        return memo[2]
    ph = s.phase
    pair = _current_pair(cfg, s)
    anchor = None if s.com_anchor_xy is None else _readonly(np.array(s.com_anchor_xy, dtype=float))
    load: np.ndarray | None = _FULL_LOAD
    line_legs = None
    swing = None
    if ph == Phase.STAND_UP or ph == Phase.FAULT:
        mode, plan_pair, support = Mode.STAND, None, _ALL_FEET
    elif ph in _FOUR_LEG_PHASES:
        mode = Mode.FOUR_LEG
        plan_pair = pair if ph in (Phase.SHIFT, Phase.UNLOAD) else None
        support = _ALL_FEET
        if ph in (Phase.SHIFT, Phase.UNLOAD):
            assert pair is not None
            line_legs = support_legs(pair)
            if ph == Phase.UNLOAD:
                support, load = _SUPPORT_MASK_RO[pair], None
    else:
        assert ph in _TWO_LEG_PHASES and pair is not None
        mode = TWO_LEG_MODE[pair]
        plan_pair = pair
        support = _SUPPORT_MASK_RO[pair]
        load = np.ones(N_LEGS)
        load[~support] = 0.0
        if ph == Phase.LOWER and s.landed is not None:
            load[s.landed & ~support] = cfg.touchdown_load
        _readonly(load)
        line_legs = support_legs(pair)
        if ph == Phase.HOLD:
            swing = tuple(
                SwingTarget(sw.leg, _readonly(sw.p_base), _readonly(sw.v_base))
                for sw in _swing_targets(cfg, s, pair, 0.0, ev)
            )
    parts = _PhaseParts(mode, plan_pair, support, load, anchor, line_legs, swing)
    memo[:] = [cfg, s, parts]
    return parts


def plan(cfg: ScheduleConfig, s: ScheduleState, ev: ScheduleEvents) -> PhasePlan:
    """This tick's plan from the (advanced) state and the events.

    What depends on the state alone (mode, support, the anchor, a HOLD's swing targets) is built
    once per state (:func:`_phase_parts`) and shared, read-only, by its ticks' plans; each tick
    adds what moves with time (blend, ramping loads, moving swing targets)."""
    t = float(ev.t)
    dt = t - s.t0
    ph = s.phase
    parts = _phase_parts(cfg, s, ev)
    support = parts.support
    load = parts.load
    anchor = parts.anchor if parts.anchor is not None else np.array(ev.p_com_xy[:2], dtype=float)
    blend = 0.0
    blend_rate = 0.0
    swing: tuple[SwingTarget, ...] = ()
    payload_window = False
    if ph in (Phase.SETTLE, Phase.DONE):
        if s.reload is not None and dt < cfg.reload_s:
            support = ~s.reload
            load = np.ones(N_LEGS)
            l0 = cfg.touchdown_load
            load[s.reload] = l0 + (1.0 - l0) * smoothstep(dt / cfg.reload_s)
        if ph == Phase.SETTLE:
            payload_window = dt >= max(cfg.payload_wait_s, cfg.reload_s if s.reload is not None else 0.0)
    elif ph == Phase.SHIFT:
        blend = smoothstep(dt / cfg.shift_s)
        blend_rate = smoothstep_rate(dt / cfg.shift_s) / cfg.shift_s
    elif ph == Phase.UNLOAD:
        blend = 1.0
        load = np.ones(N_LEGS)
        load[~support] = 1.0 - smoothstep(dt / cfg.unload_s)
    elif ph in _TWO_LEG_PHASES:
        blend = 1.0
        assert parts.pair is not None
        swing = parts.swing if parts.swing is not None else _swing_targets(cfg, s, parts.pair, dt, ev)
    assert load is not None
    return new_frozen(
        PhasePlan,
        phase=ph,
        mode=parts.mode,
        pair=parts.pair,
        t_phase=dt,
        support=support,
        load=load,
        com_anchor_xy=anchor,
        com_blend=blend,
        com_blend_rate=blend_rate,
        line_legs=parts.line_legs,
        line_frac=s.line_frac,
        swing=swing,
        payload_window=payload_window,
    )


def step(cfg: ScheduleConfig, s: ScheduleState, ev: ScheduleEvents) -> tuple[ScheduleState, PhasePlan]:
    """Advance by one tick and return the new state and its plan."""
    s = advance(cfg, s, ev)
    return s, plan(cfg, s, ev)


__all__ = [
    "Mode",
    "Phase",
    "PhasePlan",
    "ScheduleConfig",
    "ScheduleError",
    "ScheduleEvents",
    "ScheduleState",
    "SwingTarget",
    "TWO_LEG_MODE",
    "advance",
    "fault",
    "initial_state",
    "line_fraction",
    "plan",
    "smoothstep",
    "smoothstep_rate",
    "step",
    "support_legs",
    "support_mask",
]
