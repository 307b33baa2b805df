"""The simulator core: motor law, watchdog, sensors, pushes, determinism (in process, no I/O)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from go2 import wire
from go2.constants import HOME_Q, N_MOTORS, TAU_MAX
from go2.scenario import load_scenario
from sim_server.sim import WATCHDOG_KD, Go2Sim


def _cmd(seq: int, ack: int, kp: float = 60.0, kd: float = 2.0, t_ff: np.ndarray | None = None) -> wire.Command:
    z = np.zeros(N_MOTORS)
    return wire.Command(
        seq=seq,
        ack=ack,
        p_des=HOME_Q.copy(),
        v_des=z,
        kp=np.full(N_MOTORS, kp),
        kd=np.full(N_MOTORS, kd),
        t_ff=z if t_ff is None else t_ff,
    )


def _stand(sim: Go2Sim, seconds: float, **kw) -> None:
    for _ in range(int(round(seconds / 0.002))):
        st = sim.state()
        sim.apply_command(_cmd(sim.seq + 1, st.seq, **kw))
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()


def test_motor_law_is_clamped_pd_plus_feedforward() -> None:
    sim = Go2Sim(load_scenario("flat", ["sensor_noise=none"]))
    t_ff = np.linspace(-3.0, 3.0, N_MOTORS)
    cmd = _cmd(1, 0, kp=40.0, kd=1.5, t_ff=t_ff)
    sim.apply_command(cmd)
    import mujoco

    mujoco.mj_forward(sim.model, sim.data)
    q = sim.data.qpos[sim.idx.qpos_adr]
    dq = sim.data.qvel[sim.idx.dof_adr]
    expected = np.clip(t_ff + 40.0 * (HOME_Q - q) + 1.5 * (0.0 - dq), -TAU_MAX, TAU_MAX)
    np.testing.assert_allclose(sim.data.actuator_force[sim.idx.actuator], expected, atol=1e-9)
    # A huge gain saturates at the torque limit.
    sim.apply_command(_cmd(2, 0, kp=500.0, kd=0.0, t_ff=np.full(N_MOTORS, 50.0)))
    mujoco.mj_forward(sim.model, sim.data)
    np.testing.assert_allclose(np.abs(sim.data.actuator_force[sim.idx.actuator]), TAU_MAX, atol=1e-9)


def test_pd_stands_and_watchdog_damps_within_20ms() -> None:
    sim = Go2Sim(load_scenario("flat"))
    _stand(sim, 1.0)
    assert 0.22 <= sim.truth()["base_pos"][2] <= 0.34
    assert not sim.damping
    # Commands stop: the watchdog must switch to damping within 20 ms of simulated time.
    t_last = sim.t
    while not sim.damping:
        sim.step_tick()
        assert sim.t - t_last <= 0.020 + 1e-9
    st = sim.state()
    assert np.all(st.flags & wire.FLAG_DAMPING)
    np.testing.assert_allclose(sim.model.actuator_biasprm[sim.idx.actuator, 2], -WATCHDOG_KD)
    # Valid commands return: damping ends.
    _stand(sim, 0.01)
    assert not sim.damping


def test_sensor_readings_match_truth_without_noise() -> None:
    sim = Go2Sim(load_scenario("flat", ["sensor_noise=none"]))
    _stand(sim, 1.0)
    st = sim.state()
    enc = wire.decode_state(wire.encode_state(st))
    tr = sim.truth()
    np.testing.assert_allclose(enc.quat, tr["base_quat"], atol=2e-4)
    # Standing still: the accelerometer reads +g along body z, the feet carry the weight.
    np.testing.assert_allclose(enc.acc[2], 9.81, atol=0.1)
    mass = float(np.sum(sim.model.body_mass))
    assert abs(enc.foot_force.sum() - mass * 9.81) < 0.05 * mass * 9.81
    assert all(tr["feet_contact"])
    assert not tr["nonfoot_contact"]


def test_contact_point_slip_velocity_is_zero_standing_and_not_when_pushed_to_slide() -> None:
    sim = Go2Sim(load_scenario("flat", ["sensor_noise=none"]))
    _stand(sim, 1.0)
    assert max(np.linalg.norm(v) for v in sim.truth()["feet_slip_vel"]) < 2e-3  # [m/s]
    sim.data.xfrc_applied[sim.idx.base_body, :3] = (0.0, 0.9 * 15.2 * 9.81, 0.0)  # beyond friction
    z = np.zeros(N_MOTORS)
    for _ in range(50):
        st = sim.state()
        sim.apply_command(
            wire.Command(sim.seq + 1, st.seq, HOME_Q.copy(), z, np.full(N_MOTORS, 60.0), np.full(N_MOTORS, 2.0), z)
        )
        mujoco.mj_step(sim.model, sim.data, nstep=10)
        sim.tick += 1
    assert max(abs(v[1]) for v in sim.truth()["feet_slip_vel"]) > 0.05


def test_push_moves_the_base() -> None:
    sc = load_scenario("flat", ["sensor_noise=none", "pushes=[{t_s: 0.5, force_n: [0, 60, 0], duration_s: 0.1}]"])
    sim = Go2Sim(sc)
    _stand(sim, 0.5)
    y0 = sim.truth()["base_pos"][1]
    _stand(sim, 0.2)
    assert sim.truth()["base_pos"][1] - y0 > 0.005


@pytest.mark.parametrize("noise", ["none", "default"])
def test_core_is_deterministic(noise: str) -> None:
    runs = []
    for _ in range(2):
        sim = Go2Sim(load_scenario("flat", [f"sensor_noise={noise}"], seed=3))
        _stand(sim, 0.3)
        runs.append((wire.encode_state(sim.state()), sim.truth()))
    assert runs[0][0] == runs[1][0]
    assert runs[0][1] == runs[1][1]


class _InstantController:
    """A fake link for ``_realtime_loop``: each drain returns a command answering the state that
    was published ``lag`` publications ago (lag 1: the controller answered in time)."""

    def __init__(self, lag: int) -> None:
        self.lag = lag
        self.published: list[tuple[float, wire.State]] = []  # (perf_counter at publish, state)

    def publish(self, state: wire.State, payload: bytes | None = None) -> None:
        import time

        if payload is not None:
            assert wire.decode_state(payload).seq == state.seq
        self.published.append((time.perf_counter(), state))

    def wait(self, timeout_s: float) -> None:
        import time

        time.sleep(timeout_s)

    def drain_commands(self) -> list[bytes]:
        if len(self.published) < self.lag:
            return []
        answered = self.published[-self.lag][1]
        return [wire.encode_command(_cmd(len(self.published), answered.seq))]


@pytest.mark.parametrize(("lag", "misses_per_tick"), [(1, 0.0), (2, 1.0)])
def test_realtime_clock_publishes_states_on_time_and_counts_late_answers(lag: int, misses_per_tick: float) -> None:
    """The realtime loop is timed as the robot is: state k goes out at its own wall time (never
    early), the command that answers it is applied at the next tick, and a tick whose command
    answers an older state is a deadline miss."""
    import time
    from types import SimpleNamespace

    from go2.constants import CONTROL_DT, TICK_UNIT_S
    from sim_server.main import _realtime_loop

    sim = Go2Sim(load_scenario("flat", ["sensor_noise=none"]))
    fake = _InstantController(lag)
    state = sim.state()
    fake.publish(state)
    sim.apply_command(_cmd(0, state.seq))  # the first command, as run_sim waits for it
    n = 40
    t0 = time.perf_counter()
    physics_us: list[float] = []
    last = _realtime_loop(sim, fake, wire.Receiver("command"), fake.publish, state, n * CONTROL_DT,
                          SimpleNamespace(flag=False), physics_us=physics_us)
    assert sim.counters.ticks == n and last.seq == fake.published[-1][1].seq
    # Each tick's physics is timed: 10 steps of 0.2 ms take some µs, and less than the tick's whole
    # period on average (the loop kept its 2 ms ticks).
    assert len(physics_us) == n and min(physics_us) > 0.0 and sum(physics_us) / n < CONTROL_DT * 1e6
    for k, (t_pub, st) in enumerate(fake.published[1:], start=1):
        assert st.tick * TICK_UNIT_S == pytest.approx(k * CONTROL_DT)  # one state per 2 ms tick
        assert t_pub >= t0 + k * CONTROL_DT - 1e-4  # never before its own time (loop start ~ t0)
    assert sim.counters.deadline_misses == pytest.approx(misses_per_tick * n, abs=1)
