"""The controller's link-fault rules (controller.faults) and the core's four-leg hook."""

from __future__ import annotations

import random

import numpy as np
import pytest

from controller.faults import DAMPING_FLAG, FaultRules, FaultRulesConfig, FaultRulesError

TICK = 20  # one state every 2 ms, in header ticks of 100 µs
OK = [0] * 12
DAMPED = [DAMPING_FLAG] * 12


def _feed(rules: FaultRules, ticks, mode="TWO_LEG_rflh", flags=OK, drops=0):  # type: ignore[no-untyped-def]
    return [d for k in ticks if (d := rules.observe(k, flags, drops, mode)) is not None]


def test_steady_stream_decides_nothing() -> None:
    r = FaultRules()
    assert _feed(r, range(0, 1000 * TICK, TICK)) == []
    assert r.summary()["states_lost"] == 0


def test_short_gap_holds_long_gap_on_two_legs_asks_four_legs_once() -> None:
    r = FaultRules(FaultRulesConfig(long_gap_ms=100.0, damp_gap_ms=2000.0))
    ds = _feed(r, [0, TICK, 4 * TICK])  # 2 states lost (6 ms gap)
    assert [d.rule for d in ds] == ["hold"] and ds[0].lost == 2 and ds[0].gap_ms == pytest.approx(6.0)
    ds = _feed(r, [4 * TICK + 1020])  # 102 ms: long
    assert [d.rule for d in ds] == ["four_leg"] and "on two legs" in ds[0].why
    ds = _feed(r, [4 * TICK + 3000])  # another long gap: already asked, hold
    assert [d.rule for d in ds] == ["hold"]
    assert r.counts == {"hold": 2, "four_leg": 1, "damp": 0}


def test_long_gap_on_four_legs_holds_and_very_long_loss_damps() -> None:
    r = FaultRules()
    ds = _feed(r, [0, 3000], mode="FOUR_LEG")  # 300 ms on four legs
    assert [d.rule for d in ds] == ["hold"]
    ds = _feed(r, [3000 + 25000], mode="FOUR_LEG")  # 2.5 s
    assert [d.rule for d in ds] == ["damp"]
    assert _feed(r, [30000, 90000], mode="DAMP") == []  # DAMP stays, nothing more decided


def test_repeated_damping_on_two_legs_asks_four_legs() -> None:
    r = FaultRules(FaultRulesConfig(damping_states=5, damping_window_ms=100.0))
    ds = _feed(r, range(0, 4 * TICK, TICK), flags=DAMPED)
    assert [d.rule for d in ds] == ["hold"] * 3 and ds[0].damped == 12  # the first state: no decision
    ds = _feed(r, [4 * TICK], flags=DAMPED)
    assert [d.rule for d in ds] == ["four_leg"] and "damped" in ds[0].why


def test_sustained_loss_asks_four_legs_and_receiver_drops_are_reported() -> None:
    r = FaultRules(FaultRulesConfig(loss_fraction=0.5, loss_window_ms=100.0))
    ds = _feed(r, [0, TICK], drops=0)
    ds = _feed(r, [2 * TICK], drops=3)
    assert ds[0].rule == "hold" and ds[0].drops == 3 and "bad message" in ds[0].why
    ds = _feed(r, range(4 * TICK, 60 * TICK, 3 * TICK), drops=3)  # 2 of every 3 states lost
    assert "four_leg" in [d.rule for d in ds]


def test_restart_and_garbage_never_raise() -> None:
    rng = random.Random(3)
    r = FaultRules()
    modes = ["STAND", "FOUR_LEG", "TWO_LEG_rflh", "TWO_LEG_lfrh", "DAMP"]
    for _ in range(5000):
        tick = rng.choice([rng.randrange(0, 2**32), rng.randrange(0, 50_000)])
        flags = [rng.randrange(0, 256) for _ in range(12)]
        r.observe(tick, flags, rng.randrange(0, 100), rng.choice(modes))
    r.observe(10, None, 0, "STAND")  # type: ignore[arg-type]
    s = r.summary()
    assert set(s["decisions"]) == {"hold", "four_leg", "damp"}


@pytest.mark.parametrize(
    "kw",
    [{"long_gap_ms": 0.0}, {"damp_gap_ms": 50.0}, {"damping_states": 0}, {"loss_fraction": 1.5}],
)
def test_config_is_checked(kw: dict) -> None:
    with pytest.raises(FaultRulesError, match="faults."):
        FaultRulesConfig(**kw)


def test_request_four_leg_lowers_lifted_feet_and_stays_on_four_legs() -> None:
    """The core's hook: HOLD → LOWER now, and the next settle ends in DONE, not the next pair."""
    from controller import schedule as sched
    from controller.core import Controller, ControllerConfig
    from controller.schedule import Phase, ScheduleConfig, ScheduleEvents

    ctrl = Controller(ControllerConfig(policy="vbl", schedule=ScheduleConfig(pairs=("rflh", "lfrh"))))
    feet = np.array([[0.19, -0.14, -0.3], [0.19, 0.14, -0.3], [-0.19, -0.14, -0.3], [-0.19, 0.14, -0.3]])
    ev = ScheduleEvents(
        t=10.0,
        p_com_xy=np.zeros(2),
        p_contact_world=feet + [0, 0, 0.3],
        p_feet_base=feet,
        p_base_world=np.array([0.0, 0.0, 0.3]),
        R_world_base=np.eye(3),
        foot_force_n=np.full(4, 30.0),
    )
    hold = sched.ScheduleState(
        phase=Phase.HOLD,
        t0=8.0,
        lift_base=feet.copy(),
        up_base=np.array([0.0, 0.0, 1.0]),
        lift_world=feet + [0, 0, 0.3],
        landed=np.zeros(4, bool),
        landed_world=np.zeros((4, 3)),
    )
    ctrl.mem.t = 10.0
    assert ctrl._four_leg_fallback(hold, ev) is hold  # nothing asked
    ctrl.request_four_leg("test")
    low = ctrl._four_leg_fallback(hold, ev)
    assert low.phase == Phase.LOWER and low.t0 == 10.0 and "test" in low.why
    assert low.lower_from_world[1][2] == pytest.approx(0.08)  # from the held swing target (lift 8 cm)
    settle = sched.ScheduleState(phase=Phase.SETTLE, t0=11.0, pair_index=1, com_anchor_xy=np.zeros(2))
    after = ctrl._four_leg_fallback(settle, ev)
    assert after.pair_index == 2  # no further pair: the settle ends in DONE
    assert sched.advance(ctrl.cfg.schedule, after, ScheduleEvents(**{**ev.__dict__, "t": 20.0})).phase == Phase.DONE
