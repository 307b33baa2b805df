"""The diagonal gait over footholds: pure sequencer parts, then the closed loop on a short peg course.

Pure parts drive :mod:`controller.gait` with an ideal robot (the CoM follows its reference, swing
feet follow their targets and stop on a peg top, where they measure a force). The closed loop
drives ``sim_server.sim.Go2Sim`` in process with what crosses the interface (state and command
through ``go2.wire``, the sim's footholds JSON every 0.1 s, sensor noise on); its figures are
measured on the simulator's ground truth.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

from controller import gait
from controller.balance import build_reference
from controller.core import Controller, ControllerConfig
from controller.gait import GaitConfig, GaitError, GaitState, Peg, RollingFeet
from controller.schedule import Phase, ScheduleConfig, ScheduleEvents, support_mask
from go2 import wire
from go2.constants import FOOT_RADIUS, HOME_Q, LEGS, N_LEGS
from go2.kinematics import feet_positions_base, foot_position_base
from go2.scenario import load_scenario, resolve_footholds
from sim_server.sim import Go2Sim

R_FOOT = FOOT_RADIUS
BASE_Z = 0.288  # base height in the home pose with the feet on z = 0 [m]


def _pegs(sc) -> list[tuple[Peg, float]]:
    return [(Peg(f.id, f.x, f.y, f.z, f.radius), f.t_appear) for f in resolve_footholds(sc)]


def _visible(pegs: list[tuple[Peg, float]], t: float) -> tuple[Peg, ...]:
    return tuple(p for p, ta in pegs if ta <= t)


class IdealRobot:
    """Feet, base and CoM of a robot that does exactly what the plan says (base = CoM, level)."""

    def __init__(self, pegs: list[tuple[Peg, float]]) -> None:
        home = feet_positions_base(HOME_Q)
        self.feet = home + np.array([0.0, 0.0, BASE_Z])  # foot centres, world [m]
        self.base = np.array([0.0, 0.0, BASE_Z])
        self.pegs = [p for p, _ in pegs]
        self.force = np.full(N_LEGS, 37.0)

    def events(self, t: float) -> ScheduleEvents:
        contact = self.feet - np.array([0.0, 0.0, R_FOOT])
        return ScheduleEvents(
            t=t,
            p_com_xy=self.base[:2].copy(),
            p_contact_world=contact,
            p_feet_base=self.feet - self.base,
            p_base_world=self.base.copy(),
            R_world_base=np.eye(3),
            foot_force_n=self.force.copy(),
        )

    def apply(self, plan, visible: tuple[Peg, ...]) -> None:
        contact = self.feet - np.array([0.0, 0.0, R_FOOT])
        if plan.mode.value != "STAND":
            ref = build_reference(plan, contact, BASE_Z, 0.0)
            self.base[:2] = ref.p_com_world[:2]
        force = np.where(plan.load > 0.0, 37.0, 0.0)
        for sw in plan.swing:
            p = self.base + sw.p_base
            for peg in visible:
                if math.hypot(p[0] - peg.x, p[1] - peg.y) <= peg.radius and p[2] <= peg.z + R_FOOT:
                    p[2] = peg.z + R_FOOT  # the peg top stops the foot
                    force[sw.leg] = 30.0
            self.feet[sw.leg] = p
        self.force = force


def _run_ideal(sc, cfg: GaitConfig, t_end: float):
    pegs = _pegs(sc)
    robot = IdealRobot(pegs)
    s = gait.initial_state(0.0)
    t = 0.0
    phases: list[tuple[float, Phase, str]] = [(0.0, s.phase, "")]
    steps: list[tuple[float, gait.StepPlan]] = []
    tds: list[dict] = []
    com_at_shift: list[np.ndarray] = []
    feet_at_td: list[np.ndarray] = []
    waits: list[tuple[float, str]] = []
    while t < t_end:
        ev = robot.events(t)
        vis = _visible(pegs, t)
        s_new, p = gait.step(cfg, s, ev, vis)
        if s_new.phase != s.phase:
            phases.append((t, s_new.phase, s_new.why))
            if s_new.phase == Phase.SHIFT:
                com_at_shift.append(ev.p_com_xy.copy())
        if s_new.step is not None and s_new.step is not s.step:
            steps.append((t, s_new.step))
        if s_new.waiting and s_new.waiting != s.waiting:
            waits.append((t, s_new.waiting))
        for td in gait.touchdowns(s, s_new):
            tds.append({"t": t, **td})
            feet_at_td.append(robot.feet[td["leg"]].copy())
        s = s_new
        robot.apply(p, vis)
        t = round(t + 0.002, 6)
    return s, robot, phases, steps, tds, com_at_shift, feet_at_td, waits


def _fast_cfg(**kw) -> GaitConfig:
    sched = ScheduleConfig(stand_s=0.5, settle_s=1.0, shift_s=0.5, unload_s=0.2, lift_s=0.3, hold_s=1.0, lower_s=0.5)
    return GaitConfig(schedule=sched, **kw)


# ---------------------------------------------------------------------------------------------
# Pure parts


def test_parse_footholds_and_one_line_errors() -> None:
    msg = {"t": 1.0, "footholds": [{"id": 3, "x": 0.1, "y": -0.2, "z": 0.0, "radius": 0.04}]}
    (p,) = gait.parse_footholds(json.dumps(msg).encode())
    assert p == Peg(3, 0.1, -0.2, 0.0, 0.04)
    assert gait.parse_footholds(None) == ()
    for bad, field in [
        (b"{", "footholds: not valid JSON"),
        (b"[]", "footholds: list without a footholds list"),
        (json.dumps({"footholds": [{"id": 1, "x": 0.0}]}).encode(), "footholds[0]"),
        (json.dumps({"footholds": [{"id": 1, "x": 0, "y": 0, "z": 0, "radius": -1}]}).encode(), "footholds[0]"),
    ]:
        with pytest.raises(GaitError, match=re.escape(field)) as exc:
            gait.parse_footholds(bad)
        assert "\n" not in str(exc.value) and "allowed" in str(exc.value)


def test_gait_config_refuses_bad_values() -> None:
    for kw, field in [
        ({"step_length_m": 0.0}, "gait.step_length_m"),
        ({"capture_m": float("nan")}, "gait.capture_m"),
        ({"line_frac": 0.9}, "gait.line_frac"),
        ({"reach_frac": 1.5}, "gait.reach_frac"),
        ({"transfer_frac": 0.0}, "gait.transfer_frac"),
        ({"max_steps": -1}, "gait.max_steps"),
        ({"touchdown_light_n": -1.0}, "gait.touchdown_light_n"),
    ]:
        with pytest.raises(GaitError, match=field) as exc:
            GaitConfig(**kw)
        assert "\n" not in str(exc.value)


def test_controller_runs_the_gait_on_pegs_terrain_only() -> None:
    pegs = ControllerConfig.for_scenario(load_scenario("pegs"), "vbl")
    assert pegs.gait is not None and pegs.gait.step_length_m == pytest.approx(0.10)
    assert pegs.gait.schedule.settle_s == 4.0 and pegs.gait.schedule.hold_s == 6.0
    assert ControllerConfig.for_scenario(load_scenario("balance"), "vbl").gait is None
    assert ControllerConfig.for_scenario(load_scenario("flat"), "vbl").gait is None


def test_choose_foothold_closest_reachable_excluded_and_unreachable() -> None:
    cfg = GaitConfig()
    base = np.array([0.0, 0.0, BASE_Z])
    leg = LEGS.index("FL")
    nominal = np.array([0.293, 0.142])
    near = Peg(10, 0.30, 0.145, 0.0, 0.04)
    nearer = Peg(11, 0.29, 0.140, 0.0, 0.04)
    own = Peg(1, 0.193, 0.142, 0.0, 0.04)  # the foot's own peg, a step behind the target
    p, why = gait.choose_foothold(cfg, leg, nominal, (near, own, nearer), base, np.eye(3), set())
    assert p == nearer and why == ""
    p, _ = gait.choose_foothold(cfg, leg, nominal, (near, own, nearer), base, np.eye(3), {11})
    assert p == near  # an excluded (occupied) foothold is skipped
    # The foot's own peg (a step behind) is excluded as occupied; nothing else within capture.
    p, why = gait.choose_foothold(cfg, leg, nominal, (own,), base, np.eye(3), {own.id})
    assert p is None and "no foothold within 0.15 m" in why
    far_behind = Peg(2, 0.293 - 0.16, 0.142, 0.0, 0.04)
    p, why = gait.choose_foothold(cfg, leg, nominal, (far_behind,), base, np.eye(3), set())
    assert p is None and "no foothold within 0.15 m" in why
    # In capture range but out of the leg's reach at the planned body pose.
    far_cfg = GaitConfig(capture_m=0.6)
    far = Peg(12, 0.75, 0.142, 0.0, 0.04)
    p, why = gait.choose_foothold(far_cfg, leg, nominal, (far,), base, np.eye(3), set())
    assert p is None and "not reachable" in why
    # Too low for the leg (a peg 0.3 m below the others).
    low = Peg(13, 0.293, 0.142, -0.3, 0.04)
    p, why = gait.choose_foothold(cfg, leg, nominal, (low,), base, np.eye(3), set())
    assert p is None and "not reachable" in why


def test_com_target_on_the_support_line_within_the_advance_limit() -> None:
    cfg = GaitConfig()
    feet = feet_positions_base(HOME_Q) + np.array([0.1, 0.0, 0.0])
    feet[[0, 3]] -= np.array([0.1, 0.0, 0.0])  # FR, RL a step behind (as before step 2)
    contact = feet - np.array([0.0, 0.0, R_FOOT])
    frac, xy = gait.com_target(cfg, "lfrh", contact, np.array([0.0, 0.0]))
    a, b = LEGS.index("FL"), LEGS.index("RR")
    on_line = contact[a, :2] + frac * (contact[b, :2] - contact[a, :2])
    np.testing.assert_allclose(xy, on_line, atol=1e-12)
    assert np.linalg.norm(xy) <= cfg.max_com_advance_m + 1e-12
    assert frac == pytest.approx(0.5, abs=0.02)  # the middle of the diagonal is within reach
    # A tighter limit takes the point of the line nearest the middle within it.
    tight = GaitConfig(max_com_advance_m=0.07)
    frac2, xy2 = gait.com_target(tight, "lfrh", contact, np.array([0.0, 0.0]))
    assert np.linalg.norm(xy2) == pytest.approx(0.07, abs=1e-9) and abs(frac2 - 0.5) > abs(frac - 0.5)


def test_sequencer_walks_alternating_diagonals_onto_the_planned_footholds() -> None:
    sc = load_scenario("pegs", ["pegs.steps=4", "pegs.appear=all"])
    cfg = _fast_cfg()
    s, robot, phases, steps, tds, com_at_shift, feet_at_td, _ = _run_ideal(sc, cfg, 20.0)
    assert s.steps_done == 4
    assert [st.pair for _, st in steps] == ["rflh", "lfrh", "rflh", "lfrh"]
    one = [Phase.SHIFT, Phase.UNLOAD, Phase.LIFT, Phase.HOLD, Phase.LOWER, Phase.SETTLE]
    names = [p for _, p, _ in phases]
    assert names[:2] == [Phase.STAND_UP, Phase.SETTLE] and names[2 : 2 + 4 * len(one)] == one * 4
    # The lifted legs are the other diagonal; each takes its own course peg (ids 4.. in course order).
    fh = resolve_footholds(sc)
    for k, (_, st) in enumerate(steps, start=1):
        assert st.k == k and set(st.legs) == set(np.flatnonzero(~support_mask(st.pair)))
        assert sorted(p.id for p in st.pegs) == [4 + 2 * (k - 1), 5 + 2 * (k - 1)]
        for nom, p in zip(st.nominal_xy, st.pegs, strict=True):
            assert np.hypot(p.x - nom[0], p.y - nom[1]) <= 0.03
            assert fh[p.id].x == pytest.approx(p.x)
    # CoM displacement per step <= 0.10 m, and the CoM target lies on the support diagonal.
    adv = [float(np.linalg.norm(st.com_target_xy - c)) for (_, st), c in zip(steps, com_at_shift, strict=True)]
    assert max(adv) <= 0.10 + 1e-9 and min(adv[1:]) >= 0.05
    assert robot.base[0] == pytest.approx(0.30, abs=0.03)  # three advances of one step length
    # Every touchdown is logged with its peg's position, and the feet stand on those pegs.
    assert len(tds) == 8 and [td["step"] for td in tds] == [1, 1, 2, 2, 3, 3, 4, 4]
    for td, foot in zip(tds, feet_at_td, strict=True):
        peg = fh[td["foothold_id"]]
        assert td["target"] == [peg.x, peg.y, peg.z]
        assert np.hypot(foot[0] - peg.x, foot[1] - peg.y) < 1e-6
    assert sorted(s.on_peg) == sorted([fh[i].id for i in s.on_peg])


@pytest.mark.parametrize(
    ("phase", "frac", "lands_on"),
    [
        (Phase.LIFT, 0.5, "home"),  # the feet have not moved in xy: back onto the pegs they left
        (Phase.HOLD, 0.2, "home"),
        (Phase.HOLD, 0.9, "target"),  # most of the way over: on to the step's footholds
        (Phase.LOWER, 0.3, "target"),
        (Phase.SHIFT, 0.5, None),
        (Phase.UNLOAD, 0.5, None),
    ],
)
def test_four_leg_fallback_ends_on_four_feet_each_on_a_peg(phase: Phase, frac: float, lands_on: str | None) -> None:
    """Asked for four legs at any moment of a step, the gait never drops a foot between pegs
    (the fallback STAND did): the lifted feet move on smoothly to a peg, then it stays on four legs."""
    sc = load_scenario("pegs", ["pegs.steps=4", "pegs.appear=all"])
    pegs = _pegs(sc)
    cfg = _fast_cfg()
    sc_ = cfg.schedule
    dur = {Phase.LIFT: sc_.lift_s, Phase.HOLD: sc_.hold_s, Phase.LOWER: sc_.lower_s, Phase.SHIFT: sc_.shift_s,
           Phase.UNLOAD: sc_.unload_s}[phase]
    robot = IdealRobot(pegs)
    s = gait.initial_state(0.0)
    t, asked, before, phases, tds, jump = 0.0, None, None, [], [], 0.0
    while t < 20.0:
        ev = robot.events(t)
        vis = _visible(pegs, t)
        if asked is None and s.steps_done == 1 and s.phase == phase and t - s.t0 >= frac * dur:
            asked, before = t, s
            s = gait.four_leg_fallback(cfg, s, ev, vis, "test")
            assert s.stop == "four legs asked: test"
        s_new, p = gait.step(cfg, s, ev, vis)
        if s_new.phase != s.phase:
            phases.append((t, s_new.phase))
        tds += gait.touchdowns(s, s_new)
        s = s_new
        feet = robot.feet.copy()
        robot.apply(p, vis)
        jump = max(jump, float(np.max(np.linalg.norm(robot.feet - feet, axis=1))))
        t = round(t + 0.002, 6)
    assert asked is not None and before is not None
    assert s.phase == Phase.DONE and s.why == "four legs asked: test"
    assert all(ph != Phase.SHIFT for ta, ph in phases if ta > asked)  # no further step
    assert jump < 0.005  # the swing references move on from where the feet are: no jump [m / tick]
    by_id = {p.id: p for p, _ in pegs}
    for leg, peg_id in enumerate(s.on_peg):  # four feet down, each on the peg it is known to be on
        peg = by_id[peg_id]
        assert np.hypot(*(robot.feet[leg, :2] - [peg.x, peg.y])) <= peg.radius, (leg, peg_id)
        assert robot.feet[leg, 2] == pytest.approx(peg.z + R_FOOT, abs=1e-3)  # the start pose: within 0.4 mm
    if lands_on is None:
        assert s.steps_done == 1 and not [td for td in tds if td["step"] == 2]
        return
    lifted = before.step.legs
    got = {td["leg"]: td["foothold_id"] for td in tds if td["step"] == 2}
    assert set(got) == set(lifted)
    if lands_on == "home":
        assert got == {leg: before.on_peg[leg] for leg in lifted} and s.steps_done == 1  # given up, not done
    else:
        assert got == {leg: p.id for leg, p in zip(lifted, before.step.pegs, strict=True)} and s.steps_done == 2


def test_sequencer_waits_on_four_legs_until_the_footholds_appear() -> None:
    sc = load_scenario("pegs", ["pegs.steps=2", "pegs.appear=sequential", "pegs.appear_delay_s=[0.5, 0.5]"])
    fh = resolve_footholds(sc)
    # The fast schedule reaches step 1's planning at 1.5 s; its pegs come at step_need_time - 0.5 s.
    t_first = min(f.t_appear for f in fh if f.id in (4, 5))
    assert t_first > 3.0
    cfg = _fast_cfg()
    t_last = max(f.t_appear for f in fh)
    s, robot, phases, steps, tds, *_, waits = _run_ideal(sc, cfg, t_last + 5.0)
    assert waits and "no foothold" in waits[0][1] and waits[0][0] < t_first
    t_shift = [t for t, p, _ in phases if p == Phase.SHIFT]
    assert t_shift[0] >= t_first - 1e-9  # no step before its footholds exist
    # Waiting is four-leg balance: the plan keeps all feet in support.
    e = robot.events(waits[0][0])
    st0 = GaitState(phase=Phase.SETTLE, t0=0.0, waiting=waits[0][1])
    p = gait.plan(cfg, st0, e)
    assert p.mode.value == "FOUR_LEG" and p.support.all() and not p.swing
    assert s.steps_done == 2 and len(tds) == 4
    # Before each step, and after the last (the course ends: it stays on four legs).
    assert len(waits) == 3 and t_shift[1] >= min(f.t_appear for f in fh if f.id in (6, 7)) - 1e-9


def test_pair_choice_follows_the_lagging_diagonal() -> None:
    cfg = GaitConfig()
    robot = IdealRobot([])
    ev = robot.events(0.0)
    s = gait.initial_state(0.0)
    assert gait.choose_pair(cfg, s, ev) == "rflh"  # a tie: the first pair
    robot.feet[[LEGS.index("FL"), LEGS.index("RR")]] += np.array([0.1, 0.0, 0.0])
    assert gait.choose_pair(cfg, s, robot.events(0.0)) == "lfrh"  # FR, RL lag: they are lifted
    robot.feet[[LEGS.index("FR"), LEGS.index("RL")]] += np.array([0.1, 0.0, 0.0])
    # Level again: the diagonals alternate.
    assert gait.choose_pair(cfg, replace(s, last_pair="rflh"), robot.events(0.0)) == "lfrh"
    assert gait.choose_pair(cfg, replace(s, last_pair="lfrh"), robot.events(0.0)) == "rflh"


def test_missing_touchdown_is_a_fault_and_light_contact_counts() -> None:
    sc = load_scenario("pegs", ["pegs.steps=1", "pegs.appear=all"])
    pegs = tuple(p for p, _ in _pegs(sc))
    cfg = _fast_cfg()
    robot = IdealRobot([])
    s = gait.initial_state(0.0)
    t = 0.0
    while s.phase != Phase.LOWER:
        s, p = gait.step(cfg, s, robot.events(t), pegs)
        robot.apply(p, ())  # no pegs under the swing feet: nothing stops them
        t = round(t + 0.002, 6)
    while s.phase == Phase.LOWER:
        ev = robot.events(t)
        s, p = gait.step(cfg, s, ev, pegs)
        t = round(t + 0.002, 6)
    assert s.phase == Phase.FAULT and "touchdown of FL, RR not seen" in s.why
    # A light (3 N, below touchdown_force_n) but lasting contact is a touchdown.
    step_plan = gait.plan_step(cfg, _standing(), IdealRobot([]).events(0.0), pegs)
    assert isinstance(step_plan, gait.StepPlan)
    st = GaitState(
        phase=Phase.LOWER, t0=0.0, step=step_plan, landed=np.zeros(4, dtype=bool), landed_world=np.zeros((4, 3))
    )
    base = IdealRobot([]).events(0.0)
    light = np.array([37.0, 3.0, 3.0, 37.0])
    for k in range(40):
        st = gait.advance(cfg, st, replace(base, t=0.3 + 0.002 * k, foot_force_n=light), pegs)
        if st.phase == Phase.SETTLE:
            break
    assert st.phase == Phase.SETTLE and st.steps_done == 1 and 5 <= k <= 20


def _standing() -> GaitState:
    return GaitState(phase=Phase.SETTLE, t0=0.0, on_peg=(0, 1, 2, 3))


def test_height_correction_from_a_touchdown_on_known_pegs() -> None:
    sc = load_scenario("pegs", ["pegs.steps=1", "pegs.appear=all"])
    pegs = tuple(p for p, _ in _pegs(sc))
    cfg = GaitConfig()
    step_plan = gait.plan_step(cfg, _standing(), IdealRobot([]).events(0.0), pegs)
    assert isinstance(step_plan, gait.StepPlan)
    landed_world = np.zeros((4, 3))
    for leg in step_plan.legs:
        landed_world[leg] = step_plan.target_of(leg) + np.array([0.0, 0.0, 0.004])  # estimate 4 mm high
    old = GaitState(phase=Phase.LOWER, t0=0.0, step=step_plan)
    new = GaitState(
        phase=Phase.SETTLE, t0=1.0, step=step_plan, landed_world=landed_world, landed=~support_mask(step_plan.pair)
    )
    assert gait.height_correction(cfg, old, new) == pytest.approx(-0.004)
    assert gait.height_correction(GaitConfig(z_correction_max_m=0.001), old, new) == pytest.approx(-0.001)
    assert gait.height_correction(cfg, new, new) == 0.0


def test_rolling_feet_jacobian_and_fixed_point_under_rolling() -> None:
    kin = RollingFeet(R_FOOT)
    rng = np.random.default_rng(0)
    q = HOME_Q + rng.uniform(-0.3, 0.3, 12)
    J = kin.feet_jacobians_base(q)
    h = 1e-6
    for j in range(12):
        dq = np.zeros(12)
        dq[j] = h
        d = (kin.feet_positions_base(q + dq) - kin.feet_positions_base(q - dq)) / (2 * h)
        leg = j // 3
        np.testing.assert_allclose(d[leg], J[leg][:, j % 3], atol=1e-7)
    # A foot that rolls without slip while the body moves forward over it: its centre moves by
    # r·Δ(q1 + q2); the plain kinematics see the base move less than it did, the rolling model not.
    leg = LEGS.index("FL")
    from go2.kinematics import leg_ik

    p0 = foot_position_base(leg, HOME_Q[3:6])
    q_a = leg_ik(leg, p0 + np.array([0.1, 0.0, 0.0]))
    # Body moves +0.2 m; the sphere rolls forward by r·Δφ, so relative to the body the centre moves −0.2 + r·Δφ.
    q_b = q_a.copy()
    for _ in range(30):  # fixed point: the centre's base-frame position depends on the roll it causes
        roll = R_FOOT * ((q_b[1] + q_b[2]) - (q_a[1] + q_a[2]))
        q_b = leg_ik(leg, p0 + np.array([0.1 - 0.2 + roll, 0.0, 0.0]))
    qa, qb = HOME_Q.copy(), HOME_Q.copy()
    qa[3:6], qb[3:6] = q_a, q_b
    plain = feet_positions_base(qb)[leg, 0] - feet_positions_base(qa)[leg, 0]
    rolled = kin.feet_positions_base(qb)[leg, 0] - kin.feet_positions_base(qa)[leg, 0]
    assert abs(plain + 0.2) > 0.01  # plain kinematics: the body seems to have moved 16 mm less
    assert rolled == pytest.approx(-0.2, abs=1e-3)
    with pytest.raises(GaitError, match="radius_m"):
        RollingFeet(-1.0)


# ---------------------------------------------------------------------------------------------
# Closed loop in process on a short peg course


def _rot_log(R: np.ndarray) -> np.ndarray:
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    th = math.acos(c)
    if th < 1e-9:
        return np.zeros(3)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * math.sin(th))
    return th * w


def walk(
    overrides: list[str], seconds: float, policy: str = "vbl", ask_four_legs: tuple[Phase, float] | None = None
) -> dict:
    """Go2Sim + controller in process on a peg course; ground-truth figures of the walk.
    ask_four_legs (phase, s): ask the controller for four legs (as a fault rule does) once the
    first step has been that long in that phase."""
    sc = load_scenario("pegs", overrides)
    sim = Go2Sim(sc)
    ctrl = Controller(ControllerConfig.for_scenario(sc, policy))
    fg = [int(g) for g in sim.idx.foot_geom]
    seq, fh_t, fh_n, fh = 0, -1.0, -1, b""
    com_err, est_err, tds, support, feet, rot, times, two_leg = [], [], [], [], [], [], [], []
    fell = False
    for _ in range(int(round(seconds / 0.002))):
        if sim.t - fh_t >= 0.1 - 1e-9 or len(sim.visible_pegs) != fh_n:
            fh, fh_n, fh_t = json.dumps(sim.footholds()).encode(), len(sim.visible_pegs), sim.t
        st = wire.decode_state(wire.encode_state(sim.state()))
        sched = ctrl.mem.schedule
        if ask_four_legs is not None and sched is not None and sched.phase == ask_four_legs[0] and not sched.stop:
            if sim.t - sched.t0 >= ask_four_legs[1]:
                ctrl.request_four_leg("test")
        jc, info = ctrl.step(st, fh)
        seq += 1
        cmd = wire.Command(seq=seq, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
        sim.apply_command(wire.decode_command(wire.encode_command(cmd)))
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()
        tr = sim.truth()
        times.append(tr["t"])
        feet.append(np.array(tr["feet_pos"]))
        rot.append(np.array([sim.data.geom_xmat[g].reshape(3, 3) for g in fg]))
        if "/reference" in info:
            com_err.append(float(np.linalg.norm(np.array(tr["com_pos"]) - info["/reference"]["p_com_d"])))
            support.append(info["/reference"]["support"])
        else:
            support.append([False] * 4)
        est_err.append(np.array(info["/estimate"]["p"]) - tr["base_pos"])
        two_leg.append(info["/mode"]["mode"].startswith("TWO_LEG"))
        if "/gait/touchdown" in info:
            td = info["/gait/touchdown"]
            p = np.array(tr["feet_pos"][td["leg"]])
            tds.append({**td, "error_true_m": float(np.hypot(*(p[:2] - np.array(td["target"][:2]))))})
        roll, pitch = _roll_pitch(np.array(tr["base_quat"]))
        if tr["base_pos"][2] < 0.15 or abs(roll) > 0.8 or abs(pitch) > 0.8 or tr["nonfoot_contact"]:
            fell = True
            break
    feet_a, rot_a, sup = np.array(feet), np.array(rot), np.array(support, dtype=bool)
    # Support-foot drift: of the centre (what report.json's support_slip_max_m measures, rolling
    # included) and of the contact (the centre's motion less the rolling r·(Δθ × e_z): real slip).
    centre_drift, contact_slip = 0.0, 0.0
    for leg in range(N_LEGS):
        s = sup[:, leg].astype(np.int8)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], s, [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            if b - a < 100:
                continue
            for i in range(a, b, 25):
                d = feet_a[i, leg] - feet_a[a, leg]
                dth = _rot_log(rot_a[i, leg] @ rot_a[a, leg].T)
                centre_drift = max(centre_drift, float(np.linalg.norm(d)))
                contact_slip = max(contact_slip, float(np.linalg.norm(d - R_FOOT * np.cross(dth, [0.0, 0.0, 1.0]))))
    err = np.array(com_err)
    est = np.array(est_err)
    return {
        "fell": fell,
        "t_end": times[-1],
        "steps": ctrl.mem.schedule.steps_done,
        "two_leg_s": float(np.sum(two_leg) * 0.002),
        "com_rmse_m": float(np.sqrt(np.mean(err**2))),
        "com_max_m": float(err.max()),
        "placement": [td["error_true_m"] for td in tds],
        "touchdowns": tds,
        "centre_drift_max_m": centre_drift,
        "contact_slip_max_m": contact_slip,
        "estimator_err_max_m": float(np.linalg.norm(est[500:], axis=1).max()),
        "estimator_err_end_m": est[-1].tolist(),
        "phases": ctrl.phase_history(),
    }


def _roll_pitch(q: np.ndarray) -> tuple[float, float]:
    w, x, y, z = q
    return (
        math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
        math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))),
    )


def _check_walk(res: dict, steps: int) -> None:
    assert not res["fell"], res
    assert res["steps"] == steps, res["phases"]
    assert len(res["placement"]) == 2 * steps
    assert float(np.mean(res["placement"])) <= 0.01 and max(res["placement"]) <= 0.02, res["placement"]
    assert res["com_rmse_m"] <= 0.01 and res["com_max_m"] <= 0.03, res
    assert res["contact_slip_max_m"] <= 0.005, res
    assert res["estimator_err_max_m"] <= 0.01, res


def test_closed_loop_walks_two_steps_over_appearing_pegs() -> None:
    # Short settles and holds: stand 2 s, settle 2 s, per step about 6.3 s; the course's peg timing
    # follows the settle (step 2's pegs rise 0.5-3 s before 2 + 12 + 2 = 16 s, so the robot may wait).
    res = walk(["pegs.steps=2", "gait.settle_s=2.0", "gait.hold_s=3.0"], 26.0)
    print("two steps:", {k: v for k, v in res.items() if k not in ("touchdowns", "phases")})
    _check_walk(res, 2)
    pairs = [p["why"] for p in res["phases"] if p["phase"] == "shift"]
    assert pairs == ["step 1: shift onto rflh", "step 2: shift onto lfrh"]


@pytest.mark.parametrize(
    ("when", "back"),
    [
        pytest.param((Phase.HOLD, 0.3), True, id="early-hold"),
        pytest.param((Phase.HOLD, 2.8), False, id="late-hold", marks=pytest.mark.slow),
    ],
)
def test_closed_loop_four_legs_asked_mid_step_puts_the_feet_on_pegs(when: tuple[Phase, float], back: bool) -> None:
    """Asked for four legs on two legs, the robot on the simulator sets its lifted feet on pegs
    (the ones they left early in the hold, the targets late in it) and stays balanced on four."""
    res = walk(["pegs.steps=2", "gait.settle_s=2.0", "gait.hold_s=3.0"], 18.0, ask_four_legs=when)
    print("four legs asked:", {k: v for k, v in res.items() if k not in ("touchdowns", "phases")})
    assert not res["fell"], res["phases"]
    names = [p["phase"] for p in res["phases"]]
    assert names[-2:] == ["settle", "done"] and names.count("shift") == 1, res["phases"]
    assert res["steps"] == (0 if back else 1)
    tds = res["touchdowns"]
    assert len(tds) == 2 and max(res["placement"]) <= 0.02, tds  # on the peg it went to, measured on truth
    start_pegs = {0, 1, 2, 3}  # the course's start footholds, one under each foot
    assert ({td["foothold_id"] for td in tds} <= start_pegs) == back, tds
    assert res["contact_slip_max_m"] <= 0.005 and res["com_max_m"] <= 0.03, res


@pytest.mark.slow
def test_closed_loop_full_peg_course() -> None:
    sc = load_scenario("pegs")
    res = walk([], sc.duration_s)
    print("course:", {k: v for k, v in res.items() if k not in ("touchdowns", "phases")})
    _check_walk(res, sc.pegs.steps)


def _swing_point_reference(cfg: GaitConfig, s, leg: int, dt: float):  # type: ignore[no-untyped-def]
    """gait.swing_point's trajectory written with numpy 3-vectors (its earlier form)."""
    sc = cfg.schedule
    up = np.array([0.0, 0.0, sc.lift_height_m])
    p0 = s.lift_world[leg]
    tgt = s.step.target_of(leg)
    top0 = p0 + up
    top1 = np.array([tgt[0], tgt[1], max(float(top0[2]), float(tgt[2]) + sc.lift_height_m)])
    if s.phase == Phase.LIFT:
        sig = dt / sc.lift_s
        return p0 + gait.smoothstep(sig) * up, gait.smoothstep_rate(sig) / sc.lift_s * up
    if s.phase == Phase.HOLD:
        t_tr = cfg.transfer_frac * sc.hold_s
        sig = dt / t_tr
        return top0 + gait.smoothstep(sig) * (top1 - top0), gait.smoothstep_rate(sig) / t_tr * (top1 - top0)
    b = tgt + np.array([0.0, 0.0, sc.touchdown_approach_m])
    if dt < sc.lower_s:
        sig = dt / sc.lower_s
        m1 = np.array([0.0, 0.0, -sc.touchdown_speed_m_s * sc.lower_s])
        s2, s3 = sig * sig, sig * sig * sig
        p = top1 + (3.0 * s2 - 2.0 * s3) * (b - top1) + (s3 - s2) * m1
        v = ((6.0 * sig - 6.0 * s2) * (b - top1) + (3.0 * s2 - 2.0 * sig) * m1) / sc.lower_s
        return p, v
    depth_max = sc.touchdown_approach_m + sc.lower_extra_m
    depth = min(sc.touchdown_speed_m_s * (dt - sc.lower_s), depth_max)
    v = np.array([0.0, 0.0, 0.0 if depth >= depth_max else -sc.touchdown_speed_m_s])
    return b - np.array([0.0, 0.0, depth]), v


def test_swing_point_in_floats_is_the_vector_formula_bit_for_bit() -> None:
    rng = np.random.default_rng(4)
    cfg = GaitConfig()
    for phase in (Phase.LIFT, Phase.HOLD, Phase.LOWER):
        for k in range(400):
            legs = (1, 2) if k % 2 else (0, 3)
            step = gait.StepPlan.__new__(gait.StepPlan)
            object.__setattr__(step, "legs", legs)
            object.__setattr__(step, "target_world", rng.uniform(-0.5, 0.5, (2, 3)))
            s = replace(gait.initial_state(0.0), phase=phase, step=step, lift_world=rng.uniform(-0.5, 0.5, (4, 3)))
            dt = float(rng.uniform(0.0, 12.0))
            for leg in legs:
                p, v = gait.swing_point(cfg, s, leg, dt)
                p_ref, v_ref = _swing_point_reference(cfg, s, leg, dt)
                np.testing.assert_array_equal(p, p_ref)
                np.testing.assert_array_equal(v, v_ref)
