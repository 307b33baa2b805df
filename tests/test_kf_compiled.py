"""The compiled Kalman filter (``estimator.kf``) against its filterpy reference (``estimator.kf_filterpy``).

The compiled kernels run filterpy's equations in their own summation order (and solve for the
gain by Cholesky where filterpy inverts S by LU), so the two agree to rounding, not bit for bit.
The bounds checked here, on every tick:

- x: max|x_compiled − x_filterpy| <= 1e-12 · max(1, max|x_filterpy|) (x in m and m/s);
- P: max|P_compiled − P_filterpy| <= 1e-10 · max|P_filterpy|;
- R_world_base, w_base and the contact flags: identical; the unit quaternion to 2 ulp.

Measured on this project's machine: x within 3e-15 (m, m/s) in the closed-loop run and over
8 000 random ticks with velocity measurements; without them (the base velocity, then observed
through positions only, drifts to m/s under these random inputs) within 1.5e-13 · max(1, max|x|)
over 40 runs of 600 ticks; P within 2e-14 · max|P|. Replaying the two 17 s lockstep balance logs
(vbl, nn) with both filters side by side: x within 1.2e-15 m, P within 1.6e-15 · max|P|.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import estimator.kf as kf
from estimator.config import EstimatorConfig, EstimatorError
from estimator.kf import LegKalmanEstimator
from estimator.kf_filterpy import FilterpyLegKalmanEstimator
from go2 import kinematics
from go2.constants import HOME_Q

DT = 0.002
X_TOL, P_TOL = 1e-12, 1e-10
KERNELS = (kf._k_finite, kf._k_begin, kf._k_prepare, kf._k_apply)


def _assert_agree(
    c: LegKalmanEstimator, f: FilterpyLegKalmanEstimator, ec=None, ef=None, where: str = ""
) -> tuple[float, float]:
    """Check the two filters' memories (and estimates) against the bounds; return (max|dx|, max|dP|/max|P|)."""
    sc, sf = c.state, f.state
    np.testing.assert_array_equal(sc.contact, sf.contact, err_msg=where)
    x_scale = max(1.0, float(np.abs(sf.x).max()))
    dx = float(np.abs(sc.x - sf.x).max())
    assert dx <= X_TOL * x_scale, (where, dx, x_scale)
    p_scale = float(np.abs(sf.P).max())
    dP = float(np.abs(sc.P - sf.P).max())
    assert dP <= P_TOL * p_scale, (where, dP, p_scale)
    np.testing.assert_array_equal(sc.P, sc.P.T)  # the compiled P is exactly symmetric
    if ec is not None:
        np.testing.assert_array_equal(ec.R_world_base, ef.R_world_base, err_msg=where)
        np.testing.assert_array_equal(ec.w_base, ef.w_base, err_msg=where)
        np.testing.assert_array_equal(ec.contact, ef.contact, err_msg=where)
        np.testing.assert_allclose(ec.quat_wxyz, ef.quat_wxyz, rtol=4.5e-16, atol=0.0, err_msg=where)
        for name in ("p_base_world", "v_base_world", "p_feet_world"):
            np.testing.assert_allclose(getattr(ec, name), getattr(ef, name), rtol=0.0, atol=X_TOL * x_scale,
                                       err_msg=where)
    return dx, dP / p_scale


def _random_ticks(rng: np.random.Generator, n: int, off_nominal: bool):
    """n ticks of plausible, randomly varying inputs: joint angles about the home pose, a tilted
    and not quite unit quaternion, gyro and accelerometer noise, foot forces that wander across
    the contact thresholds (every contact set occurs), and, if asked, some longer steps."""
    t = 0.0
    force = rng.uniform(0.0, 60.0, 4)
    for _ in range(n):
        t += DT if not (off_nominal and rng.random() < 0.05) else DT * rng.choice([1.5, 2.0, 3.0])
        force = np.clip(force + rng.normal(0.0, 12.0, 4), 0.0, 80.0)
        tilt = rng.normal(0.0, 0.1, 3)
        quat = np.array([1.0, *tilt]) * rng.uniform(0.9, 1.1)
        yield dict(
            t=t,
            q=HOME_Q + rng.normal(0.0, 0.1, 12),
            dq=rng.normal(0.0, 1.0, 12),
            quat=quat,
            gyro=rng.normal(0.0, 0.3, 3),
            acc=np.array([0.0, 0.0, 9.81]) + rng.normal(0.0, 0.5, 3),
            foot_force=force.copy(),
        )


@settings(max_examples=12, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    use_vel=st.booleans(),
    lpf=st.sampled_from([0.0, 30.0]),
    prepare=st.booleans(),
    off_nominal=st.booleans(),
)
def test_compiled_filter_agrees_with_filterpy_over_random_steps(seed, use_vel, lpf, prepare, off_nominal):
    cfg = EstimatorConfig(use_velocity_meas=use_vel, gyro_lpf_hz=lpf)
    c = LegKalmanEstimator(cfg, DT, kinematics=kinematics)
    f = FilterpyLegKalmanEstimator(cfg, DT, kinematics=kinematics)
    rng = np.random.default_rng(seed)
    masks = set()
    for k, m in enumerate(_random_ticks(rng, 600, off_nominal)):
        ec, ef = c.update(**m), f.update(**m)
        masks.add(c._contact_mask)
        _assert_agree(c, f, ec, ef, where=f"tick {k}")
        if prepare:
            assert c.prepare_next() and f.prepare_next()
    assert len(masks) >= 6  # the wandering forces visit many contact sets


def test_compiled_filter_agrees_with_filterpy_after_state_set_and_reset():
    rng = np.random.default_rng(7)
    cfg = EstimatorConfig()
    c = LegKalmanEstimator(cfg, DT, kinematics=kinematics)
    f = FilterpyLegKalmanEstimator(cfg, DT, kinematics=kinematics)
    ticks = list(_random_ticks(rng, 400, off_nominal=False))
    c.reset(ticks[0]["q"], ticks[0]["quat"])
    f.reset(ticks[0]["q"], ticks[0]["quat"])
    np.testing.assert_array_equal(c.state.x, f.state.x)  # reset is the same numpy code
    np.testing.assert_array_equal(c.state.P, f.state.P)
    for k, m in enumerate(ticks):
        if k == 200:  # the controller's gait height correction: state read, changed, set
            s = f.state
            s = replace(s, x=s.x + 0.01)
            c.state = s
            f.state = s
        c.update(**m), f.update(**m)
        c.prepare_next(), f.prepare_next()
        _assert_agree(c, f, where=f"tick {k}")


def test_compiled_filter_agrees_with_filterpy_in_a_closed_loop_run():
    """The controller on the simulator (in process, vbl policy, a short schedule into a two-leg
    phase); a twin controller with the filterpy estimator takes the same states. Their estimator
    memories agree to the bounds on every tick and their commands, as the wire carries them,
    are identical (what ``ultraslow replay`` checks against a log)."""
    pytest.importorskip("mujoco")
    from controller.core import Controller, ControllerConfig
    from go2 import wire
    from go2.scenario import load_scenario
    from sim_server.sim import Go2Sim

    sc = load_scenario("balance", ["gait.pairs=[lfrh]"])
    cfg = ControllerConfig.for_scenario(sc, "vbl")
    cfg = replace(
        cfg,
        stand=replace(cfg.stand, ramp_s=0.6),
        schedule=replace(cfg.schedule, stand_s=0.8, settle_s=0.3, shift_s=0.6, unload_s=0.3, lift_s=0.3,
                         hold_s=0.2, lower_s=0.3, reload_s=0.2),
    )
    sim = Go2Sim(sc)
    ctrl, twin = Controller(cfg), Controller(cfg)
    assert isinstance(ctrl.estimator, LegKalmanEstimator)
    twin.estimator = FilterpyLegKalmanEstimator(cfg.estimator)
    masks, modes = set(), set()
    for k in range(1400):
        st = wire.decode_state(wire.encode_state(sim.state()))
        jc, jt = ctrl.step_command(st), twin.step_command(st)
        ctrl.after_command(), twin.after_command()
        ctrl.take_log(), twin.take_log()
        _assert_agree(ctrl.estimator, twin.estimator, where=f"tick {k}")
        cmd = wire.Command(seq=k, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
        cmt = wire.Command(seq=k, ack=st.seq, p_des=jt.p_des, v_des=jt.v_des, kp=jt.kp, kd=jt.kd, t_ff=jt.t_ff)
        raw = wire.encode_command(cmd)
        assert raw == wire.encode_command(cmt), f"tick {k}: the commands differ"
        masks.add(ctrl.estimator._contact_mask)
        modes.add(ctrl.mem.mode.value)
        sim.apply_command(wire.decode_command(raw))
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()
    assert "TWO_LEG_lfrh" in modes and {15, 6} <= masks
    assert sim.truth()["base_pos"][2] > 0.2  # still standing


def test_prepared_steps_are_used_and_singular_s_is_reported():
    rng = np.random.default_rng(3)
    c = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=kinematics)
    ticks = list(_random_ticks(rng, 50, off_nominal=False))
    for m in ticks[:10]:
        c.update(**{**m, "foot_force": np.full(4, 60.0)})
        assert c.prepare_next() and c._prep_mask == 15
    # A covariance that makes S indefinite: prepare_next declines, update raises, x and P stay.
    s = c.state
    c.state = replace(s, P=-np.eye(18))
    assert not c.prepare_next()
    before = c.state
    with pytest.raises(EstimatorError, match="singular"):
        c.update(**{**ticks[10], "foot_force": np.full(4, 60.0)})
    np.testing.assert_array_equal(c.state.x, before.x)
    np.testing.assert_array_equal(c.state.P, before.P)


def test_kernels_are_compiled_at_import_and_never_in_a_tick():
    from numba.core import event

    for k in KERNELS:  # explicit signatures: one compiled version each, and no more can be made
        assert len(k.signatures) == 1, k
        assert not k._can_compile, k
    with pytest.raises(TypeError, match="No matching definition"):
        kf._k_finite(np.zeros(3, dtype=np.float32))  # another type is refused, not compiled
    rng = np.random.default_rng(5)
    with event.install_recorder("numba:compile") as rec:
        c = LegKalmanEstimator(EstimatorConfig(), DT, kinematics=kinematics)
        for m in _random_ticks(rng, 200, off_nominal=True):
            c.update(**m)
            c.prepare_next()
        c.update(**{**m, "t": m["t"] + DT, "q": m["q"].tolist(), "foot_force": m["foot_force"].astype(int)})
    assert rec.buffer == []
    for k in KERNELS:
        assert len(k.signatures) == 1, k


def test_import_path_is_light_and_compiled_before_use():
    """``import estimator.kf`` loads neither filterpy nor torch, and leaves the kernels compiled
    (loaded from numba's cache) before anything calls them."""
    code = (
        "import sys\n"
        "import estimator.kf as k\n"
        "assert not any(m.split('.')[0] in ('filterpy', 'torch') for m in sys.modules), 'heavy import'\n"
        "for f in (k._k_finite, k._k_begin, k._k_prepare, k._k_apply):\n"
        "    assert len(f.signatures) == 1 and f.overloads, f\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]
