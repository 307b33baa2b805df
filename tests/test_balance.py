"""VBL-QP teacher, balance schedule and payload estimate: pure parts, then the closed loop.

The closed loops drive ``sim_server.sim.Go2Sim`` in process with exactly what crosses the
interface: every tick the state is encoded and decoded by ``go2.wire``, the controller steps
on it, and its command is encoded and decoded before the simulator adopts it (sensor noise
on). Bounds are checked against the simulator's ground truth.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import orjson
import pytest

from controller.balance import (
    BalanceConfig,
    BalanceController,
    BalanceError,
    BodyEstimate,
    build_reference,
    guard_forces,
    inertia_map,
    input_matrix,
)
from controller.core import Controller, ControllerConfig, ControllerError, Mode
from controller.force_qp import QPResult
from controller.payload import (
    PayloadAccumulator,
    PayloadConfig,
    PayloadEstimate,
    accumulate,
    adapt_on_line,
    estimate,
)
from controller.robot_model import RobotModel
from controller.schedule import (
    Phase,
    ScheduleConfig,
    ScheduleError,
    ScheduleEvents,
    advance,
    initial_state,
    line_fraction,
    plan,
    step,
    support_mask,
)
from controller.stand import StandMemory, stand_command
from controller.vbl import reference_forces, vbl_matrices
from go2 import wire
from go2.constants import GRAVITY, HOME_Q, LEGS, N_MOTORS, PAIRS
from go2.scenario import load_scenario
from sim_server.sim import Go2Sim

# ---------------------------------------------------------------------------------------------
# Pure parts

FEET = np.array([[0.19, -0.14, 0.0], [0.19, 0.14, 0.0], [-0.19, -0.14, 0.0], [-0.19, 0.14, 0.0]])
FEET_BASE = FEET - np.array([0.0, 0.0, 0.27])


def _events(t: float, com_xy=(0.0, 0.0), force=None, feet=FEET) -> ScheduleEvents:
    return ScheduleEvents(
        t=t,
        p_com_xy=np.asarray(com_xy, dtype=float),
        p_contact_world=feet,
        p_feet_base=FEET_BASE + np.array([0.0, 0.0, 0.022]),
        p_base_world=np.array([0.0, 0.0, 0.27]),
        R_world_base=np.eye(3),
        foot_force_n=np.full(4, 37.0) if force is None else np.asarray(force, dtype=float),
    )


def _run_schedule(cfg: ScheduleConfig, t_end: float, touch: bool = True):
    """Step the schedule at 500 Hz; swing feet report force once their target is at the ground."""
    s = initial_state(0.0)
    phases, plans = [], []
    t = 0.0
    force = np.full(4, 37.0)
    while t < t_end:
        s, p = step(cfg, s, _events(t, force=force))
        if not phases or phases[-1][1] != s.phase:
            phases.append((t, s.phase))
        plans.append((t, p))
        force = np.full(4, 37.0)
        for sw in p.swing:
            down = sw.p_base[2] <= FEET_BASE[sw.leg, 2] + 0.022 + 1e-9
            force[sw.leg] = 30.0 if (touch and down) else 0.0
        t = round(t + 0.002, 6)
    return s, phases, plans


def test_schedule_runs_every_phase_in_order() -> None:
    cfg = ScheduleConfig(pairs=("rflh", "lfrh"), settle_s=1.0, hold_s=1.0)
    s, phases, plans = _run_schedule(cfg, 20.0)
    names = [p for _, p in phases]
    one_pair = [Phase.SHIFT, Phase.UNLOAD, Phase.LIFT, Phase.HOLD, Phase.LOWER, Phase.SETTLE]
    assert names == [Phase.STAND_UP, Phase.SETTLE, *one_pair, *one_pair, Phase.DONE]
    times = dict((p, t) for t, p in phases[:6])
    assert times[Phase.SETTLE] == pytest.approx(cfg.stand_s)
    assert times[Phase.SHIFT] - times[Phase.SETTLE] == pytest.approx(cfg.settle_s)
    assert times[Phase.HOLD] - times[Phase.LIFT] == pytest.approx(cfg.lift_s)
    # Modes and support masks per phase.
    for _, p in plans:
        if p.phase in (Phase.LIFT, Phase.HOLD, Phase.LOWER):
            assert p.mode.value == f"TWO_LEG_{p.pair}"
            np.testing.assert_array_equal(p.support, support_mask(p.pair))
            assert np.all(p.load[~p.support] == 0.0) and len(p.swing) == 2
        elif p.phase == Phase.UNLOAD:
            assert p.mode == Mode.FOUR_LEG and p.com_blend == 1.0
            lifting = ~support_mask(p.pair)
            assert np.all(p.load[lifting] <= 1.0) and np.all(p.load[~lifting] == 1.0)
        elif p.phase == Phase.STAND_UP:
            assert p.mode == Mode.STAND


def test_schedule_ramps_are_continuous_and_end_at_zero() -> None:
    cfg = ScheduleConfig(pairs=("lfrh",), settle_s=1.0, hold_s=0.5)
    _, _, plans = _run_schedule(cfg, 12.0)
    lifting = ~support_mask("lfrh")
    unload = [p.load[lifting][0] for _, p in plans if p.phase == Phase.UNLOAD]
    assert unload[0] == pytest.approx(1.0) and unload[-1] < 1e-4
    assert np.max(np.abs(np.diff(unload))) < 0.02  # smooth over 0.5 s at 500 Hz
    reload = [p.load[lifting][0] for _, p in plans if p.phase == Phase.SETTLE and p.t_phase < cfg.reload_s]
    reload = reload[len(reload) // 2 :]  # the second settle (after the touchdown)
    assert reload[-1] > 0.99 and np.all(np.diff(reload) >= -1e-12)
    blend = [p.com_blend for _, p in plans if p.phase == Phase.SHIFT]
    assert blend[0] < 1e-4 and blend[-1] > 0.999


def test_swing_targets_lift_hold_and_lower_onto_the_ground() -> None:
    cfg = ScheduleConfig(pairs=("rflh",), settle_s=1.0, hold_s=0.5, lift_height_m=0.08)
    _, _, plans = _run_schedule(cfg, 12.0)
    legs = [LEGS.index("FL"), LEGS.index("RR")]  # rflh lifts FL and RR
    lift = [p for _, p in plans if p.phase == Phase.LIFT]
    hold = [p for _, p in plans if p.phase == Phase.HOLD]
    lower = [p for _, p in plans if p.phase == Phase.LOWER]
    z0 = FEET_BASE[legs[0], 2] + 0.022
    assert [sw.leg for sw in lift[0].swing] == legs
    assert lift[0].swing[0].p_base[2] == pytest.approx(z0, abs=1e-6)
    assert hold[0].swing[0].p_base[2] == pytest.approx(z0 + 0.08, abs=1e-9)
    # Lowering reaches the ground, and the touchdown that follows ends the two-leg phase.
    assert min(p.swing[0].p_base[2] for p in lower) <= z0 + 1e-9
    assert len(lower) * 0.002 <= cfg.lower_s + (cfg.touchdown_approach_m + 1e-3) / cfg.touchdown_speed_m_s
    # The last centimetre is slow: the foot meets the ground at touchdown_speed_m_s.
    assert abs(lower[-1].swing[0].v_base[2]) == pytest.approx(cfg.touchdown_speed_m_s)
    vz = np.array([p.swing[0].v_base[2] for p in lower])
    assert np.all(np.abs(np.diff(vz)) < 0.01)  # no jump in the commanded speed
    last = max(i for i, (_, p) in enumerate(plans) if p.phase == Phase.LOWER)
    assert plans[last + 1][1].phase == Phase.SETTLE and plans[last + 1][1].mode == Mode.FOUR_LEG


def test_missing_touchdown_is_a_fault() -> None:
    cfg = ScheduleConfig(pairs=("rflh",), settle_s=1.0, hold_s=0.2, touchdown_timeout_s=0.5)
    s, phases, _ = _run_schedule(cfg, 12.0, touch=False)
    assert s.phase == Phase.FAULT and "touchdown of FL, RR" in s.why
    assert plan(cfg, s, _events(12.0)).mode == Mode.STAND


def test_schedule_config_refuses_bad_values() -> None:
    with pytest.raises(ScheduleError, match="schedule.pairs"):
        ScheduleConfig(pairs=("lf",))
    with pytest.raises(ScheduleError, match="schedule.shift_s"):
        ScheduleConfig(shift_s=0.0)
    with pytest.raises(ScheduleError, match="reload_s"):
        ScheduleConfig(settle_s=0.4, reload_s=0.5)
    sc = load_scenario("balance", ["gait.hold_s=7", "gait.pairs=[lfrh]"])
    cfg = ScheduleConfig.from_gait(sc.gait)
    assert cfg.hold_s == 7.0 and cfg.pairs == ("lfrh",)


def test_reference_is_reprojected_onto_the_current_support_line() -> None:
    cfg = ScheduleConfig(pairs=("rflh",), settle_s=1.0)
    s = initial_state(0.0)
    s = advance(cfg, s, _events(2.0))  # settle
    s = advance(cfg, s, _events(3.0, com_xy=(0.01, 0.02)))  # shift, anchored at the CoM
    s = replace(s, phase=Phase.HOLD, t0=4.0, lift_base=FEET_BASE.copy(), up_base=np.array([0.0, 0.0, 1.0]))
    a, b = LEGS.index("FR"), LEGS.index("RL")
    for shift in (np.zeros(3), np.array([0.003, -0.002, 0.0])):
        feet = FEET.copy()
        feet[a] += shift
        p = plan(cfg, s, _events(4.1, feet=feet))
        ref = build_reference(p, feet, z_d=0.25, yaw_d=0.0)
        frac = line_fraction(ref.p_com_world[:2], feet[a, :2], feet[b, :2])
        on_line = feet[a, :2] + frac * (feet[b, :2] - feet[a, :2])
        np.testing.assert_allclose(ref.p_com_world[:2], on_line, atol=1e-12)
        assert frac == pytest.approx(s.line_frac)
        np.testing.assert_array_equal(ref.v_com_world, 0.0)
        np.testing.assert_array_equal(ref.w_world, 0.0)
        assert ref.p_com_world[2] == 0.25


def test_input_matrix_is_vbl_b() -> None:
    rm = RobotModel()
    ms = rm.update(np.array([0.0, 0.0, 0.27]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3),
                   HOME_Q, np.zeros(N_MOTORS))
    R_d = np.eye(3)
    r = ms.p_contact_world[[0, 3]] - ms.p_com_world
    f = reference_forces(ms.mass_kg, ms.p_com_world, ms.p_contact_world[[0, 3]])
    _, B = vbl_matrices(ms.mass_kg, ms.I_com_world, R_d, r, f)
    np.testing.assert_allclose(input_matrix(ms.mass_kg, inertia_map(ms.I_com_world, R_d), r), B, atol=1e-12)


def test_guard_forces_clips_onto_pyramid_and_bounds() -> None:
    f = np.array([[30.0, -40.0, 50.0], [1.0, 1.0, 400.0], [0.0, 0.0, -3.0], [5.0, 5.0, 5.0]])
    support = np.array([True, True, True, False])
    g = guard_forces(f, support, 0.6, np.full(4, 5.0), np.full(4, 300.0))
    c = 0.6 / np.sqrt(2.0)
    assert np.all(np.abs(g[:3, :2]) <= c * g[:3, 2:3] + 1e-12)
    assert g[1, 2] == 300.0 and g[2, 2] == 5.0
    np.testing.assert_array_equal(g[3], 0.0)


# --- payload -----------------------------------------------------------------------------------


def _static_forces(mass: float, com_xy: np.ndarray, feet: np.ndarray) -> np.ndarray:
    return reference_forces(mass, np.array([*com_xy, 0.25]), feet)[:, 2]


def test_payload_estimate_recovers_mass_and_offset() -> None:
    cfg = PayloadConfig(min_samples=50)
    rng = np.random.default_rng(1)
    model_com = np.array([0.002, -0.001, 0.25])
    true_com = np.array([0.006, 0.003])
    yaw = 0.3
    acc = PayloadAccumulator()
    for _ in range(2000):
        f = _static_forces(16.2, true_com, FEET) + rng.normal(0.0, 1.0, 4)
        acc = accumulate(cfg, acc, f, FEET, model_com, np.zeros(3), yaw)
    est, why = estimate(cfg, acc, model_mass_kg=15.2)
    assert why == "ok" and est is not None
    assert est.mass_kg == pytest.approx(16.2, abs=0.02)
    np.testing.assert_allclose(est.com_world(model_com, yaw)[:2], true_com, atol=2e-4)
    # Moving samples are not used; too few samples or an incredible mass give no estimate.
    moving = accumulate(cfg, PayloadAccumulator(), np.full(4, 40.0), FEET, model_com, np.array([0.1, 0, 0]), 0.0)
    assert moving.n == 0
    assert estimate(cfg, PayloadAccumulator(), 15.2)[0] is None
    heavy = PayloadAccumulator(n=100, sum_fz_n=100 * 40.0 * GRAVITY)
    assert "not credible" in estimate(cfg, heavy, 15.2)[1]


def test_adapt_on_line_pulls_the_estimate_onto_the_support_line() -> None:
    cfg = PayloadConfig(hold_gain_per_s=1.0)
    a, b = FEET[0], FEET[3]
    model_com = np.array([0.004, 0.004, 0.25])  # 5.7 mm off the FR-RL line
    est = PayloadEstimate(mass_kg=15.2)
    for _ in range(5000):
        est = adapt_on_line(cfg, est, est.com_world(model_com, 0.0), a, b, 0.0, 0.002)
    com = est.com_world(model_com, 0.0)
    u = (b - a)[:2] / np.linalg.norm((b - a)[:2])
    rel = com[:2] - a[:2]
    assert abs(rel[0] * u[1] - rel[1] * u[0]) < 1e-5
    assert abs(np.hypot(*est.offset_yaw_m) - np.hypot(*(model_com[:2] - 0.0))) < 0.006


# --- teacher -----------------------------------------------------------------------------------


def _home_state():
    rm = RobotModel()
    ms = rm.update(np.array([0.0, 0.0, 0.27]), np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), np.zeros(3),
                   HOME_Q, np.zeros(N_MOTORS))
    body = BodyEstimate(ms.p_com_world, np.zeros(3), ms.mass_kg, ms.I_com_world, np.eye(3), np.zeros(3))
    return rm, ms, body


def _four_leg_plan(ms):
    cfg = ScheduleConfig()
    s = advance(cfg, initial_state(0.0), _events(2.0, com_xy=ms.p_com_world[:2]))
    return plan(cfg, s, _events(2.002, com_xy=ms.p_com_world[:2], feet=ms.p_contact_world))


def test_teacher_four_leg_forces_carry_the_weight() -> None:
    rm, ms, body = _home_state()
    teacher = BalanceController(BalanceConfig(), rm)
    p = _four_leg_plan(ms)
    jc, out = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
    assert out.source == "qp" and out.qp is not None and out.qp.ok and out.riccati_solved
    assert out.f_world[:, 2].sum() == pytest.approx(ms.mass_kg * GRAVITY, rel=1e-3)
    np.testing.assert_array_equal(jc.kp, 0.0)
    assert np.all(np.abs(jc.t_ff) < 10.0)


def test_teacher_keeps_previous_forces_on_qp_failure_then_reports_failed() -> None:
    rm, ms, body = _home_state()
    cfg = BalanceConfig(qp_fail_limit=3)
    teacher = BalanceController(cfg, rm)
    p = _four_leg_plan(ms)
    _, good = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))

    def failing(*args, **kw):
        z = np.zeros((4, 3))
        return QPResult(z, z, "primal infeasible", False, 10, 1e-5)

    teacher.qp.solve = failing  # type: ignore[method-assign]
    for k in range(3):
        _, out = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
        assert out.source == "previous" and "primal infeasible" in out.failure
        np.testing.assert_array_equal(out.f_world, good.f_world)
        assert out.failed == (k == 2)


def _lfrh_hold_plan(ms):  # type: ignore[no-untyped-def]
    """The plan of an lfrh two-leg hold 0.5 s in, from the model state ``ms``."""
    cfg = ScheduleConfig(pairs=("lfrh",))
    s = replace(initial_state(0.0), phase=Phase.HOLD, t0=0.0, pair_index=0,
                com_anchor_xy=ms.p_com_world[:2].copy(), lift_base=ms.p_feet_base.copy(),
                up_base=np.array([0.0, 0.0, 1.0]))
    ev = replace(_events(0.5, com_xy=ms.p_com_world[:2], feet=ms.p_contact_world), p_feet_base=ms.p_feet_base)
    return plan(cfg, s, ev)


def test_network_hook_gives_two_leg_forces_through_the_guard() -> None:
    rm, ms, body = _home_state()
    calls = []

    def net(e: np.ndarray) -> np.ndarray:
        calls.append(e.copy())
        return np.array([0.0, 0.0, 500.0, 50.0, 0.0, 0.0])  # beyond f_max and the pyramid

    teacher = BalanceController(BalanceConfig(), rm, networks={"lfrh": net})
    p = _lfrh_hold_plan(ms)
    _, out = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
    assert out.source == "nn" and len(calls) == 1 and calls[0].shape == (12,)
    sup = support_mask("lfrh")
    assert np.all(out.f_world[sup, 2] <= 300.0) and np.all(out.f_world[~sup] == 0.0)
    assert abs(out.f_world[sup][1, 0]) <= 0.6 / np.sqrt(2) * out.f_world[sup][1, 2] + 1e-9


def test_teacher_taking_over_from_a_network_solves_P_at_once() -> None:
    # A network's ticks do not refresh P; the teacher's first tick after them solves it whole.
    rm, ms, body = _home_state()
    teacher = BalanceController(BalanceConfig(), rm, networks={"lfrh": lambda e: np.zeros(6)})
    p = _lfrh_hold_plan(ms)
    for _ in range(BalanceConfig().riccati_every + 5):
        _, out = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
        assert out.source == "nn"
    assert teacher.mem.P_behind and teacher.mem.riccati_job is None
    teacher.mem.selector_why = "test: the teacher for the rest of the phase"
    _, out = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
    assert out.source == "qp" and out.riccati_solved and not teacher.mem.P_behind


def test_periodic_riccati_re_solve_runs_after_the_command_and_serves_the_next_tick() -> None:
    # The teacher's tick only notes its model; after_command starts and steps the re-solve, and
    # the P it converges to is the one the next tick's QP uses. Without after_command nothing moves.
    rm, ms, body = _home_state()
    teacher = BalanceController(BalanceConfig(), rm)
    p = _lfrh_hold_plan(ms)
    _, out = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
    assert out.riccati_solved  # the first tick solves whole, before its QP
    P0 = teacher.mem.P
    every = BalanceConfig().riccati_every
    for _ in range(every + 3):
        teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
        assert teacher.mem.riccati_job is None and teacher.mem.P is P0
    replaced_at = None
    for k in range(every + 40):
        _, out = teacher.tick(p, ms, body, HOME_Q, np.zeros(N_MOTORS))
        assert not out.riccati_solved and out.source == "qp"
        P_used = teacher.mem.P
        if teacher.after_command():
            replaced_at = k
            assert teacher.mem.P is not P_used  # replaced after this tick's command
            break
        assert teacher.mem.P is P_used
    assert replaced_at is not None and replaced_at >= 1  # a sign-iteration step per call
    np.testing.assert_allclose(teacher.mem.P, P0, rtol=1e-6, atol=1e-9)  # the same model: the same P
    assert not teacher.after_command()  # nothing noted since the last tick


def test_balance_config_refuses_bad_values() -> None:
    with pytest.raises(BalanceError, match="q_diag"):
        BalanceConfig(q_diag=(1.0,) * 11)
    with pytest.raises(BalanceError, match="r_weight"):
        BalanceConfig(r_weight=0.0)
    with pytest.raises(BalanceError, match="kd"):
        BalanceConfig(stance_kd=20.0)


def test_policies_stand_unchanged_and_nn_needs_networks() -> None:
    sc = load_scenario("balance")
    with pytest.raises(ControllerError, match="nn_models is empty"):
        Controller(ControllerConfig.for_scenario(sc, "nn"))
    ctrl = Controller(ControllerConfig.for_scenario(sc, "stand"))
    sim = Go2Sim(sc)
    st = wire.decode_state(wire.encode_state(sim.state()))
    jc, info = ctrl.step(st)
    ref = stand_command(ctrl.cfg.stand, StandMemory(t0=0.0, q0=st.q.copy()), 0.0)
    np.testing.assert_array_equal(jc.p_des, ref.p_des)
    assert info["/mode"] == {"mode": "STAND", "policy": "stand"}


def test_log_records_built_a_tick_later_equal_those_built_at_once() -> None:
    # The controller process builds a tick's records while it waits for the next state, i.e. after
    # the next step_command may have run: they must not depend on when they are built.
    sc = load_scenario("balance", ["gait.settle_s=0.6", "gait.hold_s=0.2", "gait.pairs=[lfrh]"])
    sim = Go2Sim(sc)
    ctrl = Controller(ControllerConfig.for_scenario(sc, "vbl"))
    twin = Controller(ControllerConfig.for_scenario(sc, "vbl"))
    later = None
    prev: dict[str, dict] = {}
    topics: set[str] = set()
    for k in range(2400):
        st = wire.decode_state(wire.encode_state(sim.state()))
        jc = ctrl.step_command(st)
        ctrl.after_command()
        now = ctrl.take_log()
        jt = twin.step_command(st)
        np.testing.assert_array_equal(jt.t_ff, jc.t_ff)
        if later is not None:
            built = {k: (v() if callable(v) else v) for k, v in later.items()}  # after this step_command
            assert built.keys() == prev.keys()
            for topic, rec in prev.items():
                a, b = dict(built[topic]), dict(rec)
                if topic == "/qp":  # the solve's wall time: a measurement, not a value of the tick
                    a.pop("solve_us"), b.pop("solve_us")
                opt = orjson.OPT_SERIALIZE_NUMPY
                assert orjson.dumps(a, option=opt) == orjson.dumps(b, option=opt), (k, topic)
        twin.after_command()
        later, prev = twin.take_log_later(), now
        topics.update(now)
        cmd = wire.Command(seq=k, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
        sim.apply_command(wire.decode_command(wire.encode_command(cmd)))
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()
    assert {"/estimate", "/reference", "/e", "/du", "/u", "/qp", "/mode", "/com_model"} <= topics
    assert ctrl.mem.mode.value.startswith("TWO_LEG")  # the run got to a two-leg phase


# ---------------------------------------------------------------------------------------------
# Closed loop in process (what crosses the interface, sensor noise on)


@dataclass
class LoopLog:
    t: list[float] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    phase: list[str] = field(default_factory=list)
    com_true: list[list[float]] = field(default_factory=list)
    com_ref: list[list[float]] = field(default_factory=list)
    feet_true: list[list[list[float]]] = field(default_factory=list)
    base_true: list[list[float]] = field(default_factory=list)
    quat_true: list[list[float]] = field(default_factory=list)
    vel_true: list[list[float]] = field(default_factory=list)
    est_p: list[list[float]] = field(default_factory=list)
    est_v: list[list[float]] = field(default_factory=list)
    est_quat: list[list[float]] = field(default_factory=list)
    nonfoot: list[bool] = field(default_factory=list)
    tau_applied: list[np.ndarray] = field(default_factory=list)
    tick_us: list[float] = field(default_factory=list)
    topics: set[str] = field(default_factory=set)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v) for k, v in self.__dict__.items() if k != "topics"}


def closed_loop(overrides: list[str], seconds: float, policy: str = "vbl") -> tuple[LoopLog, Controller]:
    """Run Go2Sim and the controller in process for ``seconds`` of simulated time."""
    sc = load_scenario("balance", overrides)
    sim = Go2Sim(sc)
    ctrl = Controller(ControllerConfig.for_scenario(sc, policy))
    log = LoopLog()
    seq = 0
    nan3 = [float("nan")] * 3
    for _ in range(int(round(seconds / 0.002))):
        st = wire.decode_state(wire.encode_state(sim.state()))
        t0 = time.perf_counter()
        jc, info = ctrl.step(st)
        log.tick_us.append((time.perf_counter() - t0) * 1e6)
        seq += 1
        cmd = wire.Command(seq=seq, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
        sim.apply_command(wire.decode_command(wire.encode_command(cmd)))
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()
        tr = sim.truth()
        log.topics.update(info)
        log.t.append(tr["t"])
        log.mode.append(info["/mode"]["mode"])
        log.phase.append(info["/mode"].get("phase", ""))
        log.com_true.append(tr["com_pos"])
        log.com_ref.append(info["/reference"]["p_com_d"] if "/reference" in info else nan3)
        log.feet_true.append(tr["feet_pos"])
        log.base_true.append(tr["base_pos"])
        log.quat_true.append(tr["base_quat"])
        log.vel_true.append(tr["base_linvel"])
        est = info.get("/estimate")
        log.est_p.append(est["p"] if est else nan3)
        log.est_v.append(est["v"] if est else nan3)
        log.est_quat.append(est["quat"] if est else [float("nan")] * 4)
        log.nonfoot.append(bool(tr["nonfoot_contact"]))
        log.tau_applied.append(np.array(sim.data.actuator_force[sim.idx.actuator]))
        if tr["base_pos"][2] < 0.12:
            break
    return log, ctrl


def _intervals(mode: np.ndarray, name: str) -> list[tuple[int, int]]:
    inside = np.concatenate(([False], mode == name, [False]))
    edges = np.flatnonzero(np.diff(inside.astype(int)))
    return list(zip(edges[::2], edges[1::2], strict=True))


def _roll_pitch(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, x, y, z = q.T
    return np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)), np.arcsin(np.clip(2 * (w * y - z * x), -1, 1))


def evaluate(log: LoopLog) -> dict:
    """Ground-truth figures of a run: per pair hold, support slip, CoM errors; estimator; timing."""
    a = log.arrays()
    roll, pitch = _roll_pitch(a["quat_true"])
    out: dict = {
        "fell": bool(a["base_true"][:, 2].min() < 0.15 or np.abs(roll).max() > 0.8 or np.abs(pitch).max() > 0.8
                     or a["nonfoot"].any()),
        "pairs": {},
    }
    for pair, legs in PAIRS.items():
        for i0, i1 in _intervals(a["mode"], f"TWO_LEG_{pair}"):
            sup = [LEGS.index(leg) for leg in legs]
            feet = a["feet_true"][i0:i1][:, sup, :]
            err = a["com_true"][i0:i1] - a["com_ref"][i0:i1]
            hold = a["phase"][i0:i1] == "hold"
            out["pairs"][pair] = {
                "two_leg_s": float(a["t"][i1 - 1] - a["t"][i0]),
                "hold_s": float(hold.sum() * 0.002),
                "support_slip_max_m": float(np.linalg.norm(feet - feet[0], axis=2).max()),
                "com_err_max_m": float(np.linalg.norm(err, axis=1).max()),
                "com_rmse_hold_m": float(np.sqrt((err[hold] ** 2).sum(axis=1).mean())) if hold.any() else None,
                "roll_pitch_max_rad": float(max(np.abs(roll[i0:i1]).max(), np.abs(pitch[i0:i1]).max())),
            }
    valid = ~np.isnan(a["est_p"][:, 0])
    dp = a["est_p"][valid] - a["base_true"][valid]
    dv = a["est_v"][valid] - a["vel_true"][valid]
    dot = np.clip(np.abs((a["est_quat"][valid] * a["quat_true"][valid]).sum(axis=1)), 0.0, 1.0)
    out["estimator"] = {
        "drift_end_m": dp[-1].tolist(),
        "pos_err_max_m": float(np.linalg.norm(dp, axis=1).max()),
        "vel_rmse_m_s": float(np.sqrt((dv**2).sum(axis=1).mean())),
        "orientation_err_max_rad": float((2.0 * np.arccos(dot)).max()),
    }
    out["tick_us"] = {"median": float(np.median(a["tick_us"])), "p99": float(np.percentile(a["tick_us"], 99))}
    return out


BALANCE_TOPICS = {"/estimate", "/reference", "/e", "/du", "/u", "/qp", "/mode", "/com_model"}


def _check_holds(res: dict, pairs: tuple[str, ...], hold_s: float, com_err_max_m: float = 0.02) -> None:
    """Issue 3's bounds: holds complete, support slip <= 5 mm, CoM RMSE during holds <= 2 cm (truth); and
    the largest CoM error over the whole two-leg phase within ``com_err_max_m``."""
    assert not res["fell"], res
    for pair in pairs:
        r = res["pairs"][pair]
        assert r["hold_s"] >= hold_s - 0.01, r
        assert r["support_slip_max_m"] <= 0.005, r
        assert r["com_rmse_hold_m"] <= 0.02, r
        assert r["com_err_max_m"] <= com_err_max_m, r


def test_closed_loop_holds_one_diagonal() -> None:
    log, ctrl = closed_loop(["gait.settle_s=2.0", "gait.hold_s=3.0", "gait.pairs=[rflh]"], 10.6)
    res = evaluate(log)
    _check_holds(res, ("rflh",), 3.0)
    assert BALANCE_TOPICS <= log.topics
    modes = [m["mode"] for m in ctrl.mode_history()]
    assert modes[:3] == ["STAND", "FOUR_LEG", "TWO_LEG_rflh"]
    assert [p["phase"] for p in ctrl.phase_history()][-1] == "lower"
    assert ctrl.payload_history() and ctrl.payload_history()[0]["ok"]
    print("one diagonal:", res)


@pytest.mark.slow
def test_closed_loop_full_balance_schedule() -> None:
    sc = load_scenario("balance")
    log, ctrl = closed_loop([], sc.duration_s)
    res = evaluate(log)
    _check_holds(res, ("rflh", "lfrh"), sc.gait.hold_s)
    print("balance:", res, ctrl.payload_history())


@pytest.mark.slow
def test_closed_loop_full_balance_with_unknown_payload() -> None:
    sc = load_scenario("balance")
    log, ctrl = closed_loop(["payload_kg=1.0", "payload_pos_m=[0.05, 0.05, 0.08]"], sc.duration_s)
    res = evaluate(log)
    print("balance + payload:", res, ctrl.payload_history())
    # The unknown payload tilts the body while the estimate settles: the largest CoM error is held to
    # the success radius (5 cm) rather than 2 cm; RMSE during holds and slip keep issue 3's bounds.
    _check_holds(res, ("rflh", "lfrh"), sc.gait.hold_s, com_err_max_m=0.05)
    est = ctrl.payload_history()[0]
    assert est["ok"] and est["mass_kg"] == pytest.approx(16.2, abs=0.1)


def test_support_changes_take_the_riccati_solved_ahead() -> None:
    """Issue 19 item 3: P for the next support set is solved while the current phase runs, so the
    ticks of the planned support changes (four feet -> the pair at unload, the pair -> four feet
    after the landed foot is loaded back) do no whole Riccati solve; only the first force tick does.
    The P they take is the solve ahead's, replaced by a re-solve on the tick's own model within a
    few ticks; the robot goes through both changes standing."""
    from controller.vbl import SignRiccati

    sc = load_scenario("balance", ["gait.settle_s=0.6", "gait.hold_s=0.2", "gait.pairs=[lfrh]", "pushes=[]"])
    sim = Go2Sim(sc)
    ctrl = Controller(ControllerConfig.for_scenario(sc, "vbl"))
    teacher = None
    supports: list[tuple[bool, ...]] = []
    replaced_after: list[int] = []
    since_change: int | None = None
    done_at: int | None = None
    for k in range(6000):
        if done_at is not None and k > done_at + 100:
            break
        st = wire.decode_state(wire.encode_state(sim.state()))
        jc = ctrl.step_command(st)
        teacher = ctrl.teacher
        assert teacher is not None
        mem = teacher.mem
        if mem.P_support is not None and (not supports or supports[-1] != mem.P_support):
            supports.append(mem.P_support)
            if len(supports) == 3:
                done_at = k
            since_change = 0
            P_taken = mem.P
        elif since_change is not None:
            since_change += 1
            if mem.P is not P_taken:  # the re-solve on the tick's own model replaced it
                replaced_after.append(since_change)
                since_change = None
        ctrl.after_command()
        ctrl.take_log()
        cmd = wire.Command(seq=0, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
        sim.apply_command(wire.decode_command(wire.encode_command(cmd)))
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()
    assert teacher is not None
    lfrh = tuple(leg in PAIRS["lfrh"] for leg in LEGS)
    assert supports[:3] == [(True,) * 4, lfrh, (True,) * 4], supports
    assert teacher.mem.whole_solves == 1 and teacher.mem.ahead_used == 2
    # each change's P was replaced by the re-solve on its own model soon after (~11 sign-iteration pieces)
    assert len(replaced_after) >= 3 and all(n <= 30 for n in replaced_after[1:3]), replaced_after
    tr = sim.truth()
    assert not tr.get("nonfoot_contact") and ctrl.mem.mode != Mode.DAMP
    assert isinstance(teacher.mem.ahead_job, SignRiccati | None)


def test_a_solve_ahead_for_another_support_set_is_never_taken() -> None:
    """When the plan's next support set changes, the P solved ahead for the former one is dropped
    before the new solve starts, so a support change during that solve solves whole instead."""
    teacher = BalanceController(BalanceConfig(), RobotModel())
    mem = teacher.mem
    four = np.ones(4, dtype=bool)
    lfrh = np.array([leg in PAIRS["lfrh"] for leg in LEGS])
    mem.ahead_P, mem.ahead_key = np.eye(12), tuple(bool(x) for x in four)
    p_contact = np.array([[0.19, -0.12, 0.0], [0.19, 0.12, 0.0], [-0.19, -0.12, 0.0], [-0.19, 0.12, 0.0]])
    f_ref4 = np.tile([0.0, 0.0, 15.0 * GRAVITY / 4], (4, 1))
    args = (15.0, np.diag([0.1, 0.25, 0.3]), np.eye(3), p_contact, np.array([0.0, 0.0, 0.3]), f_ref4, four)
    teacher._step_ahead(*args, lfrh)
    assert mem.ahead_P is None and mem.ahead_key == tuple(bool(x) for x in lfrh) and mem.ahead_job is not None
    while mem.ahead_job is not None:
        teacher._step_ahead(*args, lfrh)
    assert mem.ahead_P is not None and mem.ahead_P.shape == (12, 12)
    np.testing.assert_array_equal(mem.ahead_JiRt, inertia_map(np.diag([0.1, 0.25, 0.3]), np.eye(3)))
