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
        ev = ScheduleEvents(t=t, p_com_xy=rng.normal(0.0, 0.01, 2), p_contact_world=FEET + rng.normal(0.0, 1e-3, (4, 3)),
                            p_feet_base=FEET_BASE + np.array([0.0, 0.0, 0.022]), p_base_world=np.array([0.0, 0.0, 0.27]),
                            R_world_base=R, foot_force_n=force)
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
