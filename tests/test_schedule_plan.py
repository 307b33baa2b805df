"""The balance schedule's plan, built per phase and shared between ticks (controller.schedule.plan),
equals the plan built afresh every tick by the code it replaced (kept here as the reference)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from controller import schedule as sched
from controller.schedule import (
    _FOUR_LEG_PHASES,
    _TWO_LEG_PHASES,
    TWO_LEG_MODE,
    Mode,
    Phase,
    PhasePlan,
    ScheduleConfig,
    ScheduleEvents,
    SwingTarget,
    _current_pair,
    _swing_targets,
    advance,
    initial_state,
    smoothstep,
    smoothstep_rate,
    support_legs,
    support_mask,
)
from go2.constants import N_LEGS

FEET = np.array([[0.19, -0.14, 0.0], [0.19, 0.14, 0.0], [-0.19, -0.14, 0.0], [-0.19, 0.14, 0.0]])
FEET_BASE = FEET - np.array([0.0, 0.0, 0.27])


def _plan_reference(cfg: ScheduleConfig, s, ev: ScheduleEvents) -> PhasePlan:  # type: ignore[no-untyped-def]
    """``schedule.plan`` as it was: everything built every tick."""
    t = float(ev.t)
    dt = t - s.t0
    ph = s.phase
    pair = _current_pair(cfg, s)
    support = np.ones(N_LEGS, dtype=bool)
    load = np.ones(N_LEGS)
    anchor = s.com_anchor_xy if s.com_anchor_xy is not None else np.array(ev.p_com_xy[:2])
    blend = 0.0
    blend_rate = 0.0
    line_legs = None
    swing: tuple[SwingTarget, ...] = ()
    payload_window = False
    if ph == Phase.STAND_UP or ph == Phase.FAULT:
        mode = Mode.STAND
        plan_pair = None
    elif ph in _FOUR_LEG_PHASES:
        mode = Mode.FOUR_LEG
        plan_pair = pair if ph in (Phase.SHIFT, Phase.UNLOAD) else None
        if ph in (Phase.SETTLE, Phase.DONE):
            if s.reload is not None and dt < cfg.reload_s:
                support = ~s.reload
                l0 = cfg.touchdown_load
                load[s.reload] = l0 + (1.0 - l0) * smoothstep(dt / cfg.reload_s)
            if ph == Phase.SETTLE:
                payload_window = dt >= max(cfg.payload_wait_s, cfg.reload_s if s.reload is not None else 0.0)
        else:
            assert pair is not None
            line_legs = support_legs(pair)
            if ph == Phase.SHIFT:
                blend = smoothstep(dt / cfg.shift_s)
                blend_rate = smoothstep_rate(dt / cfg.shift_s) / cfg.shift_s
            else:
                blend = 1.0
                support = support_mask(pair)
                load[~support] = 1.0 - smoothstep(dt / cfg.unload_s)
    else:
        assert ph in _TWO_LEG_PHASES and pair is not None
        mode = TWO_LEG_MODE[pair]
        plan_pair = pair
        support = support_mask(pair)
        load[~support] = 0.0
        if ph == Phase.LOWER and s.landed is not None:
            load[s.landed & ~support] = cfg.touchdown_load
        line_legs = support_legs(pair)
        blend = 1.0
        swing = _swing_targets(cfg, s, pair, dt, ev)
    return PhasePlan(
        phase=ph, mode=mode, pair=plan_pair, t_phase=dt, support=support, load=load,
        com_anchor_xy=np.asarray(anchor, dtype=float), com_blend=blend, com_blend_rate=blend_rate,
        line_legs=line_legs, line_frac=s.line_frac, swing=swing, payload_window=payload_window,
    )


def _same_plan(a: PhasePlan, b: PhasePlan) -> bool:
    for f in dataclasses.fields(PhasePlan):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "swing":
            if len(x) != len(y) or any(
                u.leg != v.leg or u.p_base.tobytes() != v.p_base.tobytes() or u.v_base.tobytes() != v.v_base.tobytes()
                for u, v in zip(x, y, strict=True)
            ):
                return False
        elif isinstance(y, np.ndarray):
            if np.asarray(x).dtype != y.dtype or np.asarray(x).tobytes() != y.tobytes():
                return False
        elif x != y:
            return False
    return set(vars(a)) == {f.name for f in dataclasses.fields(PhasePlan)}


def test_plan_equals_the_per_tick_plan_through_every_phase() -> None:
    cfg = ScheduleConfig(pairs=("rflh", "lfrh"), settle_s=1.0, hold_s=0.5)
    rng = np.random.default_rng(0)
    s = initial_state(0.0)
    t = 0.0
    force = np.full(4, 37.0)
    seen = set()
    while t < 16.0:
        R = np.eye(3) + 0.01 * rng.normal(size=(3, 3))
        ev = ScheduleEvents(t=t, p_com_xy=rng.normal(0.0, 0.01, 2),
                            p_contact_world=FEET + rng.normal(0.0, 1e-3, (4, 3)),
                            p_feet_base=FEET_BASE + np.array([0.0, 0.0, 0.022]),
                            p_base_world=np.array([0.0, 0.0, 0.27]), R_world_base=R, foot_force_n=force)
        s = advance(cfg, s, ev)
        got = sched.plan(cfg, s, ev)
        again = sched.plan(cfg, s, ev)  # the shared parts, a second time
        assert _same_plan(got, _plan_reference(cfg, s, ev)) and _same_plan(again, got), (t, s.phase)
        seen.add(s.phase)
        force = np.full(4, 37.0)
        for sw in got.swing:
            force[sw.leg] = 30.0 if sw.p_base[2] <= FEET_BASE[sw.leg, 2] + 0.03 else 0.0
        t = round(t + 0.002, 6)
    assert seen >= {Phase.STAND_UP, Phase.SETTLE, Phase.SHIFT, Phase.UNLOAD, Phase.LIFT, Phase.HOLD, Phase.LOWER}


def test_shared_plan_arrays_are_read_only() -> None:
    cfg = ScheduleConfig(pairs=("lfrh",), settle_s=1.0, hold_s=0.5)
    s = dataclasses.replace(initial_state(0.0), phase=Phase.SETTLE, com_anchor_xy=np.zeros(2))
    ev = ScheduleEvents(t=0.1, p_com_xy=np.zeros(2), p_contact_world=FEET, p_feet_base=FEET_BASE,
                        p_base_world=np.array([0.0, 0.0, 0.27]), R_world_base=np.eye(3), foot_force_n=np.zeros(4))
    p = sched.plan(cfg, s, ev)
    for a in (p.support, p.load, p.com_anchor_xy):
        with pytest.raises(ValueError):
            a[0] = a[0]
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.t_phase = 1.0  # type: ignore[misc]


# ---- the gait over footholds -------------------------------------------------------------------


def _gait_plan_reference(cfg, s, ev: ScheduleEvents) -> PhasePlan:  # type: ignore[no-untyped-def]
    """``gait.plan`` as it was: everything built every tick."""
    from controller.gait import swing_point

    sc = cfg.schedule
    t = float(ev.t)
    dt = t - s.t0
    ph = s.phase
    support = np.ones(N_LEGS, dtype=bool)
    load = np.ones(N_LEGS)
    anchor = s.com_anchor_xy if s.com_anchor_xy is not None else np.array(ev.p_com_xy[:2])
    blend = blend_rate = 0.0
    line_legs = None
    line_frac = 0.5
    swing: tuple[SwingTarget, ...] = ()
    payload_window = False
    pair = s.step.pair if s.step is not None else None
    plan_pair = None
    if s.step is not None:
        line_frac = s.step.line_frac
    if ph in (Phase.STAND_UP, Phase.FAULT):
        mode = Mode.STAND
    elif ph in (Phase.SETTLE, Phase.DONE):
        mode = Mode.FOUR_LEG
        if s.reload is not None and dt < sc.reload_s:
            support = ~s.reload
            l0 = sc.touchdown_load
            load[s.reload] = l0 + (1.0 - l0) * smoothstep(dt / sc.reload_s)
        payload_window = dt >= max(sc.payload_wait_s, sc.reload_s if s.reload is not None else 0.0)
    elif ph in (Phase.SHIFT, Phase.UNLOAD):
        mode = Mode.FOUR_LEG
        plan_pair = pair
        line_legs = support_legs(pair)
        if ph == Phase.SHIFT:
            blend = smoothstep(dt / sc.shift_s)
            blend_rate = smoothstep_rate(dt / sc.shift_s) / sc.shift_s
        else:
            blend = 1.0
            support = support_mask(pair)
            load[~support] = 1.0 - smoothstep(dt / sc.unload_s)
    else:
        mode = TWO_LEG_MODE[pair]
        plan_pair = pair
        support = support_mask(pair)
        load[~support] = 0.0
        if ph == Phase.LOWER and s.landed is not None:
            load[s.landed & ~support] = sc.touchdown_load
        line_legs = support_legs(pair)
        blend = 1.0
        out = []
        for leg in s.step.legs:
            if ph == Phase.LOWER and s.landed is not None and s.landed[leg]:
                continue
            p_w, v_w = swing_point(cfg, s, leg, dt)
            out.append(SwingTarget(leg, ev.to_base(p_w), ev.R_world_base.T @ v_w))
        swing = tuple(out)
    return PhasePlan(
        phase=ph, mode=mode, pair=plan_pair, t_phase=dt, support=support, load=load,
        com_anchor_xy=np.asarray(anchor, dtype=float), com_blend=blend, com_blend_rate=blend_rate,
        line_legs=line_legs, line_frac=line_frac, swing=swing, payload_window=payload_window,
    )


def test_gait_plan_equals_the_per_tick_plan_over_a_walk() -> None:
    """Steps over pegs with an ideal robot (tests/test_gait.py's), its base pose perturbed each
    tick: the plan built from shared parts equals the former one bit for bit."""
    from test_gait import IdealRobot, _fast_cfg, _pegs, _visible

    from controller import gait
    from go2.scenario import load_scenario

    sc = load_scenario("pegs")
    cfg = _fast_cfg()
    pegs = _pegs(sc)
    robot = IdealRobot(pegs)
    rng = np.random.default_rng(1)
    s = gait.initial_state(0.0)
    t = 0.0
    seen = set()
    while t < 9.0:
        ev = robot.events(t)
        ev = dataclasses.replace(ev, R_world_base=np.eye(3) + 0.01 * rng.normal(size=(3, 3)),
                                 p_base_world=ev.p_base_world + rng.normal(0.0, 1e-3, 3))
        s = gait.advance(cfg, s, ev, _visible(pegs, t))
        got = gait.plan(cfg, s, ev)
        assert _same_plan(got, _gait_plan_reference(cfg, s, ev)), (t, s.phase)
        assert _same_plan(gait.plan(cfg, s, ev), got), (t, s.phase)
        seen.add(s.phase)
        robot.apply(dataclasses.replace(got, swing=tuple(
            SwingTarget(sw.leg, ev.R_world_base @ sw.p_base + ev.p_base_world - robot.base, sw.v_base)
            for sw in got.swing)), _visible(pegs, t))
        t = round(t + 0.002, 6)
    assert seen >= {Phase.SETTLE, Phase.SHIFT, Phase.UNLOAD, Phase.LIFT, Phase.HOLD, Phase.LOWER}, seen
