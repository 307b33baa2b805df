"""The force-controlled tick's compiled kernels (controller/tick_kernels.py) against the numpy code
they replace (controller.balance's functions and ``*_numpy`` methods, controller.vbl).

On random inputs each kernel must give the numpy code's values to 1e-12 of their scale (on
this project's machines they are the same bit for bit; the replay tests check whole logs), the
same errors where the numpy code raises, and whole ticks must agree likewise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pytest

from controller import tick_kernels as tk
from controller.balance import (
    BalanceConfig,
    BalanceController,
    BodyEstimate,
    build_reference,
    guard_forces,
    input_matrix,
)
from controller.robot_model import RobotModel
from controller.schedule import Mode, Phase, PhasePlan, SwingTarget, support_legs, support_mask
from controller.so3 import exp_so3
from controller.vbl import RigidBodyState, VblError, error_state
from go2.constants import CONTROL_DT, GRAVITY, HOME_Q, N_MOTORS, PAIRS

RTOL = 1e-12


def _close(a: np.ndarray, b: np.ndarray, scale: float = 1.0) -> bool:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    tol = RTOL * max(scale, float(np.max(np.abs(b), initial=0.0)))
    return a.shape == b.shape and bool(np.all(np.abs(a - b) <= tol))


@pytest.fixture(scope="module")
def rm() -> RobotModel:
    return RobotModel()


def _random_model(rm: RobotModel, rng: np.random.Generator):
    """A ModelState and BodyEstimate at a random pose near standing."""
    quat = np.concatenate([[1.0], rng.normal(0.0, 0.05, 3)])
    q = HOME_Q + rng.normal(0.0, 0.1, N_MOTORS)
    dq = rng.normal(0.0, 0.5, N_MOTORS)
    ms = rm.update(np.array([0.0, 0.0, 0.27]) + rng.normal(0.0, 0.01, 3), quat / np.linalg.norm(quat),
                   rng.normal(0.0, 0.1, 3), rng.normal(0.0, 0.3, 3), q, dq)
    R = exp_so3(rng.normal(0.0, 0.05, 3))
    body = BodyEstimate(ms.p_com_world + rng.normal(0.0, 0.01, 3), rng.normal(0.0, 0.05, 3),
                        float(ms.mass_kg * rng.uniform(0.9, 1.2)), ms.I_com_world, R, rng.normal(0.0, 0.2, 3))
    return ms, body, q, dq


def _random_plan(rng: np.random.Generator, ms) -> PhasePlan:
    """A force-controlled plan: four feet, a shift or unload onto a pair, or two legs (with swing
    targets near the feet), with random blends and loads."""
    pair = list(PAIRS)[int(rng.integers(2))]
    kind = int(rng.integers(5))
    support = np.ones(4, dtype=bool)
    load = np.ones(4)
    line_legs = None
    blend = rate = 0.0
    swing: tuple[SwingTarget, ...] = ()
    if kind == 1:  # shift
        line_legs, blend, rate = support_legs(pair), float(rng.uniform(0.0, 1.0)), float(rng.uniform(0.0, 1.0))
    elif kind == 2:  # unload: the lifting feet ramp down
        support = support_mask(pair)
        load[~support] = rng.uniform(0.0, 1.0, 2)
        line_legs, blend = support_legs(pair), 1.0
    elif kind == 3:  # reload after a touchdown: two or one ramping feet
        ramp = ~support_mask(pair)
        if rng.random() < 0.5:
            ramp[np.flatnonzero(ramp)[0]] = False
        support = ~ramp
        load[ramp] = rng.uniform(0.05, 1.0, int(ramp.sum()))
    elif kind == 4:  # two legs
        support = support_mask(pair)
        load[~support] = 0.0
        line_legs, blend = support_legs(pair), 1.0
        swing = tuple(
            SwingTarget(int(leg), ms.p_feet_base[leg] + rng.normal(0.0, 0.03, 3), rng.normal(0.0, 0.2, 3))
            for leg in np.flatnonzero(~support)
        )
    return PhasePlan(
        phase=Phase.HOLD if kind == 4 else Phase.SETTLE, mode=Mode.FOUR_LEG, pair=pair if kind else None,
        t_phase=0.1, support=support, load=load, com_anchor_xy=ms.p_com_world[:2] + rng.normal(0.0, 0.02, 2),
        com_blend=blend, com_blend_rate=rate, line_legs=line_legs, line_frac=float(rng.uniform(0.25, 0.75)),
        swing=swing, payload_window=False,
    )


def test_reference_and_error_state(rm: RobotModel) -> None:
    rng = np.random.default_rng(0)
    for k in range(500):
        ms, body, _, _ = _random_model(rm, rng)
        plan = _random_plan(rng, ms)
        z_d, yaw_d = 0.27 + rng.normal(0.0, 0.01), float(rng.uniform(-3.2, 3.2))
        p, v, R_d, e = np.empty(3), np.empty(3), np.empty((3, 3)), np.empty(12)
        a, b = plan.line_legs if plan.line_legs is not None else (-1, -1)
        tk.k_reference_error(plan.com_anchor_xy, plan.com_blend, plan.com_blend_rate, a, b, plan.line_frac,
                             ms.p_contact_world, z_d, yaw_d, body.p_com_world, body.v_com_world, body.R_world_base,
                             body.w_base, p, v, R_d, e)
        ref = build_reference(plan, ms.p_contact_world, z_d, yaw_d)
        e_ref = error_state(RigidBodyState(body.p_com_world, body.v_com_world, body.R_world_base, body.w_base), ref)
        assert _close(p, ref.p_com_world) and _close(v, ref.v_com_world) and _close(R_d, ref.R_world_base), k
        assert _close(e, e_ref), k


def _kernel_reference_forces(mass, p_com, p_contact, support, load):
    f, ramp = np.empty((4, 3)), np.empty(4, dtype=bool)
    code = tk.k_reference_forces(mass, GRAVITY, p_com, p_contact, support, load, f, ramp)
    return code, f, ramp


def test_reference_forces(rm: RobotModel) -> None:
    rng = np.random.default_rng(1)
    teacher = BalanceController(BalanceConfig(), rm)
    n_ok = n_none = 0
    for k in range(1500):
        ms, body, _, _ = _random_model(rm, rng)
        plan = _random_plan(rng, ms)
        # The CoM far from the centre now and then: outside the support (no reference forces),
        # or outside the loaded feet only (the lever-rule fallback of a ramp).
        p_com = body.p_com_world + np.concatenate([rng.normal(0.0, 0.02 if k % 3 else 0.15, 2), [0.0]])
        body = replace(body, p_com_world=p_com)
        code, f, ramp = _kernel_reference_forces(body.mass_kg, p_com, ms.p_contact_world, plan.support, plan.load)
        try:
            f_ref, ramp_ref = teacher._reference_forces_numpy(plan, body, ms.p_contact_world)
        except VblError:
            assert code == tk.NO_REFERENCE, k
            n_none += 1
            continue
        assert code == tk.OK and np.array_equal(ramp, ramp_ref) and _close(f, f_ref, body.mass_kg * GRAVITY), k
        n_ok += 1
        got, got_ramp = teacher._reference_forces(plan, body, ms.p_contact_world)
        assert _close(got, f_ref, body.mass_kg * GRAVITY) and np.array_equal(got_ramp, ramp_ref), k
    assert n_ok > 800 and n_none > 50


def test_reference_forces_leave_odd_inputs_to_numpy(rm: RobotModel) -> None:
    rng = np.random.default_rng(2)
    ms, body, _, _ = _random_model(rm, rng)
    plan = _random_plan(rng, ms)
    for mass, p_com in ((0.0, body.p_com_world), (15.0, np.array([np.nan, 0.0, 0.3]))):
        assert _kernel_reference_forces(mass, p_com, ms.p_contact_world, plan.support, plan.load)[0] == tk.USE_NUMPY
    teacher = BalanceController(BalanceConfig(), rm)
    with pytest.raises(VblError, match="mass"):
        teacher._reference_forces(plan, replace(body, mass_kg=0.0), ms.p_contact_world)


def test_support_forces_and_integral_term(rm: RobotModel) -> None:
    rng = np.random.default_rng(3)
    cfg = BalanceConfig()
    a, b = BalanceController(cfg, rm), BalanceController(cfg, rm)
    for k in range(1000):
        support = rng.random(4) < 0.7 if k % 2 else np.ones(4, dtype=bool)
        n = int(support.sum())
        if n == 0:
            continue
        f_ref4 = np.zeros((4, 3))
        f_ref4[support] = rng.normal(0.0, 5.0, (n, 3))
        f_ref4[support, 2] = rng.uniform(0.0, 120.0, n) if k % 50 else 0.0  # Σf_z = 0 now and then
        e = rng.normal(0.0, 0.01 if k % 7 else 0.5, 12)
        a.mem.f_int = b.mem.f_int = rng.normal(0.0, 10.0, 3)
        got = a._support_forces(support, n, e, f_ref4)
        want = f_ref4[support] + b._integral_bias(support, e, f_ref4[support])
        assert _close(got, want, 100.0) and _close(a.mem.f_int, b.mem.f_int, 10.0), k


def test_input_matrix(rm: RobotModel) -> None:
    rng = np.random.default_rng(4)
    for k in range(1000):
        support = rng.random(4) < 0.7
        n = int(support.sum())
        if n == 0:
            continue
        mass = float(rng.uniform(10.0, 20.0))
        JiRt = rng.normal(0.0, 3.0, (3, 3))
        p_contact, p_com = rng.normal(0.0, 0.3, (4, 3)), rng.normal(0.0, 0.3, 3)
        B = np.full((12, 3 * n), np.nan)
        tk.k_input_matrix(mass, JiRt, p_contact, support, p_com, B)
        assert _close(B, input_matrix(mass, JiRt, p_contact[support] - p_com)), k


def test_network_forces() -> None:
    rng = np.random.default_rng(5)
    f_lo, f_hi = np.full(4, 10.0), np.full(4, 250.0)
    for k in range(1000):
        support = support_mask(list(PAIRS)[k % 2])
        f_ref = rng.normal(0.0, 40.0, (2, 3))
        f_ref[:, 2] = rng.uniform(0.0, 300.0, 2)
        du = rng.normal(0.0, 60.0, (2, 3))
        f_world, delta_f = np.empty((4, 3)), np.empty((4, 3))
        tk.k_network_forces(f_ref, du, support, 0.6, f_lo, f_hi, f_world, delta_f)
        f_try = np.zeros((4, 3))
        f_try[support] = f_ref + du
        want = guard_forces(f_try, support, 0.6, f_lo, f_hi)
        f_base = np.zeros((4, 3))
        f_base[support] = f_ref
        assert _close(f_world, want, 300.0) and _close(delta_f, want - f_base, 300.0), k


def test_joint_command(rm: RobotModel) -> None:
    rng = np.random.default_rng(6)
    teacher = BalanceController(BalanceConfig(), rm)
    n_swing = 0
    for k in range(800):
        ms, _, q, dq = _random_model(rm, rng)
        plan = _random_plan(rng, ms)
        if k % 40 == 0 and plan.swing:  # a target out of reach: the measured angles, zero velocity
            sw = plan.swing[0]
            plan = replace(plan, swing=(SwingTarget(sw.leg, sw.p_base * 5.0, sw.v_base), *plan.swing[1:]))
        f_world = np.where((plan.support | (plan.load > 0.0))[:, None], rng.normal(0.0, 40.0, (4, 3)), 0.0)
        got = teacher._joint_command(plan, ms, f_world, q, dq)
        want = teacher._joint_command_numpy(plan, ms, f_world, q, dq)
        for name in ("p_des", "v_des", "kp", "kd", "t_ff"):
            assert _close(getattr(got, name), getattr(want, name), 10.0), (k, name)
        n_swing += len(plan.swing)
    assert n_swing > 200


def test_swing_leg_with_a_singular_jacobian_or_nan(rm: RobotModel) -> None:
    rng = np.random.default_rng(7)
    teacher = BalanceController(BalanceConfig(), rm)
    ms, _, q, dq = _random_model(rm, rng)
    support = support_mask("lfrh")
    plan = replace(_random_plan(np.random.default_rng(11), ms), support=support, load=support.astype(float))
    legs = np.flatnonzero(~support)
    plan = replace(plan, swing=tuple(SwingTarget(int(leg), ms.p_feet_base[leg], np.ones(3)) for leg in legs))
    J = ms.J_feet_base.copy()
    J[legs[0]] = 0.0  # singular: that leg holds its measured angles
    for variant in (replace(ms, J_feet_base=J), ms):
        p = plan if variant is not ms else replace(plan, swing=(SwingTarget(int(legs[0]), np.full(3, np.nan),
                                                                             np.zeros(3)), plan.swing[1]))
        got = teacher._joint_command(p, variant, np.zeros((4, 3)), q, dq)
        want = teacher._joint_command_numpy(p, variant, np.zeros((4, 3)), q, dq)
        for name in ("p_des", "v_des", "kp", "kd", "t_ff"):
            np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got.p_des[3 * legs[0] : 3 * legs[0] + 3], q[3 * legs[0] : 3 * legs[0] + 3])


def test_whole_ticks_equal_the_numpy_code(rm: RobotModel, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run of teacher ticks through the compiled path and through the numpy code (every kernel
    call replaced by its numpy reference) gives the same commands and forces."""
    rng = np.random.default_rng(8)
    fast, slow = BalanceController(BalanceConfig(), rm), BalanceController(BalanceConfig(), rm)
    slow._reference_forces = slow._reference_forces_numpy  # type: ignore[method-assign]
    slow._joint_command = slow._joint_command_numpy  # type: ignore[method-assign]

    def numpy_reference_error(plan, p_contact, z_d, yaw_d, body):  # type: ignore[no-untyped-def]
        ref = build_reference(plan, p_contact, z_d, yaw_d)
        return ref, error_state(RigidBodyState(body.p_com_world, body.v_com_world, body.R_world_base, body.w_base), ref)

    def numpy_support_forces(support, n, e, f_ref4):  # type: ignore[no-untyped-def]
        return f_ref4[support] + slow._integral_bias(support, e, f_ref4[support])

    slow._reference_error = numpy_reference_error  # type: ignore[method-assign]
    slow._support_forces = numpy_support_forces  # type: ignore[method-assign]
    ms0, body0, q0, dq0 = _random_model(rm, rng)
    plan = _random_plan(np.random.default_rng(0), ms0)
    plan = replace(plan, support=np.ones(4, dtype=bool), load=np.ones(4), swing=(), line_legs=None, com_blend=0.0)
    for k in range(300):
        ms, body, q, dq = _random_model(rm, rng)
        if k % 60 == 0:
            plan = _random_plan(rng, ms0)
        a = fast.tick(plan, ms, body, q, dq)
        b = slow.tick(plan, ms, body, q, dq)
        fast.after_command()
        slow.after_command()
        for name in ("p_des", "v_des", "kp", "kd", "t_ff"):
            assert _close(getattr(a[0], name), getattr(b[0], name), 10.0), (k, name)
        assert _close(a[1].f_world, b[1].f_world, 300.0) and _close(a[1].e, b[1].e), k
        assert a[1].source == b[1].source and a[1].failure == b[1].failure, k
        for obj in (a[0], a[1], a[1].ref, a[1].qp, ms):  # built by controller.frozen.new_frozen: every field
            if obj is not None:
                assert set(vars(obj)) == {f.name for f in dataclasses.fields(obj)}, type(obj)
    assert fast.mem.P is not None and _close(fast.mem.P, slow.mem.P, float(np.max(np.abs(slow.mem.P))))
    assert _close(fast.mem.f_int, slow.mem.f_int, 10.0) and CONTROL_DT > 0


def test_robot_model_update_equals_the_numpy_code(rm: RobotModel) -> None:
    rng = np.random.default_rng(9)
    other = RobotModel()
    for k in range(300):
        quat = rng.normal(0.0, 1.0, 4)
        args = (rng.normal(0.0, 0.3, 3), quat / np.linalg.norm(quat), rng.normal(0.0, 0.5, 3), rng.normal(0.0, 1.0, 3),
                HOME_Q + rng.normal(0.0, 0.3, N_MOTORS), rng.normal(0.0, 2.0, N_MOTORS))
        got = rm.update(*args)
        want = other._update_numpy(*args)
        for name in ("p_com_world", "v_com_world", "I_com_world", "p_base_world", "R_world_base", "p_feet_base",
                     "p_feet_world", "p_contact_world", "J_feet_base", "tau_bias"):
            assert _close(getattr(got, name), getattr(want, name)), (k, name)
        assert got.mass_kg == want.mass_kg


def test_inside_box_equals_numpy() -> None:
    from controller.selector import _k_inside_box, outside_box
    from go2.constants import SAFETY_BOX

    rng = np.random.default_rng(10)
    n_out = 0
    for k in range(5000):
        e = rng.normal(0.0, 0.2, 12) * (rng.random(12) < 0.5)
        if k % 97 == 0:
            e[k % 12] = np.nan
        want = bool((np.abs(e) <= SAFETY_BOX).all())
        assert _k_inside_box(e, SAFETY_BOX) == want and (outside_box(e) == "") == want, k
        n_out += not want
    assert 500 < n_out < 4500


def test_kernels_refuse_other_shapes() -> None:
    """numba does not check indices: each kernel checks its arrays' shapes and declines, so the
    numpy code decides (and raises where it would)."""
    z = np.zeros
    assert not tk.k_reference_error(z(2), 0.0, 0.0, -1, -1, 0.5, z((3, 3)), 0.3, 0.0, z(3), z(3), np.eye(3), z(3),
                                    z(3), z(3), z((3, 3)), z(12))
    assert not tk.k_reference_error(z(2), 0.0, 0.0, 5, 1, 0.5, z((4, 3)), 0.3, 0.0, z(3), z(3), np.eye(3), z(3),
                                    z(3), z(3), z((3, 3)), z(12))
    ones = np.ones(4, dtype=bool)
    assert tk.k_reference_forces(15.0, GRAVITY, z(3), z((3, 3)), ones, np.ones(4), z((4, 3)),
                                 np.zeros(4, dtype=bool)) == tk.USE_NUMPY
    assert not tk.k_support_forces(z((4, 3)), ones, z(12), z(3), z(3), z(3), 0.002, 15.0, 0.99, z((3, 3)))
    assert not tk.k_input_matrix(15.0, np.eye(3), z((4, 3)), ones, z(3), z((12, 6)))
    assert not tk.k_network_forces(z((3, 3)), z((2, 3)), support_mask("lfrh"), 0.6, z(4), z(4), z((4, 3)), z((4, 3)))
    out12 = [z(12) for _ in range(5)]
    assert not tk.k_stance_command(z((4, 3)), np.eye(3), z((4, 3, 3)), z(12), z(11), z(12), z(12), z(12), ones,
                                   np.ones(4), 0.5, *out12)
    assert not tk.k_swing_leg(4, 0, z(3), z(3), z(12), z((4, 3, 3)), z(12), 60.0, 2.0, *out12)


def test_tick_with_inputs_the_kernels_do_not_take(rm: RobotModel) -> None:
    """A plan with float32 arrays (no kernel takes them) ticks through the numpy code, to the
    same command up to float32's rounding of its inputs."""
    rng = np.random.default_rng(12)
    ms, body, q, dq = _random_model(rm, rng)
    plan = _random_plan(np.random.default_rng(3), ms)
    a, b = BalanceController(BalanceConfig(), rm), BalanceController(BalanceConfig(), rm)
    jc_a, out_a = a.tick(plan, ms, body, q, dq)
    odd = replace(plan, com_anchor_xy=plan.com_anchor_xy.astype(np.float32), load=plan.load.astype(np.float32))
    jc_b, out_b = b.tick(odd, ms, body, q, dq)
    assert out_a.source == out_b.source == "qp"
    for name in ("p_des", "v_des", "kp", "kd", "t_ff"):
        assert np.allclose(getattr(jc_a, name), getattr(jc_b, name), rtol=0, atol=1e-3), name


def _dispatchers() -> dict[str, object]:
    from numba.core.registry import CPUDispatcher

    import controller.force_qp
    import controller.selector
    import go2.kinematics

    out = {}
    for mod in (tk, controller.force_qp, controller.selector, go2.kinematics):
        for name, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher):
                out[f"{mod.__name__}.{name}"] = obj
    return out


def test_kernels_compile_at_import_never_in_a_tick(rm: RobotModel) -> None:
    """The kernels the tick calls from Python carry explicit signatures (compiled, or loaded from
    numba's disk cache, at import); a run of ticks compiles nothing."""
    ds = _dispatchers()
    called = [d for name, d in ds.items() if name.split(".")[-1].startswith(("k_", "_k_"))]
    assert len(called) >= 15 and all(d.signatures for d in called)
    before = {name: len(d.signatures) for name, d in ds.items()}
    rng = np.random.default_rng(13)
    teacher = BalanceController(BalanceConfig(), rm)
    for _k in range(40):
        ms, body, q, dq = _random_model(rm, rng)
        teacher.tick(_random_plan(rng, ms), ms, body, q, dq)
        teacher.after_command()
    assert {name: len(d.signatures) for name, d in ds.items()} == before
