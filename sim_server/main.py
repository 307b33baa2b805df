"""The simulator process: clock, transport and logs around :class:`sim_server.sim.Go2Sim`.

``lockstep``: after publishing state k, wait until the command that answers it (ack = k)
reaches the link, apply the commands due by now, then advance 2 ms; until the first command
arrives, republish the first state every 100 ms of wall time. Injected faults act in simulated
time: a command the fault injector drops or corrupts ends the wait at once (the motors keep the
previous setpoint), a delayed one is applied at the tick its delay ends, so a faulty run costs
the robot what the faults cost and no wall time. A command that does not come within
``lockstep_timeout_s`` (wall) lets the simulator go on; after 20 ms of simulated time without a
valid command the watchdog damps the motors.
``realtime``: advance at real-time factor 1 with the newest valid command, whatever its ack
(the simulator waits for the first command before it starts, as in lockstep). Timed as the
robot is: each state goes out at its own wall time and the command that answers it is applied
at the next tick (see :func:`_realtime_loop`).

Lockstep: when nothing at all has come from the controller for ``controller_lost_s`` of wall
time, or at once on SIGUSR1 (``ultraslow run`` sends it when the controller process ends before
the simulator), the controller is lost: the simulator runs a last ``LOST_TAIL_S`` of simulated time
without waiting (the watchdog damps the motors, as on the robot), stops with the stop reason
``controller_lost`` and records when (``controller_lost_at_s``: simulated time of the last valid
command). Realtime runs on with the motors damped, as the robot does, so a restarted
controller can take over (:class:`go2.wire.Receiver` says when it may).
"""

from __future__ import annotations

import json
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import orjson

from go2 import wire
from go2.constants import CONTROL_DT
from go2.logwriter import LogWriter, records_frame
from go2.procinfo import (
    StopOnSignals,
    peak_rss_mb,
    precise_timers,
    prompt_threads,
    quiet_gc,
    report_io_threads,
)
from go2.scenario import Scenario, scenario_to_dict
from go2.transport import FaultConfig, FaultInjector, FaultyLink, LinkConfig, SimLink, fault_config_for
from sim_server.sim import WATCHDOG_S, Go2Sim

FIRST_STATE_REPEAT_S = 0.1
FOOTHOLDS_PERIOD_S = 0.1
#: [s] realtime: the simulator sleeps this long after sending a state before it starts the next
#: physics step, so the controller's receive thread and main thread wake on a free core (on two
#: cores the physics otherwise competed with that wake-up: deadline misses 0.075 -> 0.034 on a
#: 10 s vbl hold). The step still has ~1.5 ms before the next tick.
REALTIME_YIELD_S = 2e-4
#: [s] realtime: the last stretch before a tick that the simulator spins instead of sleeping
#: (a sleep overshoots by ~75 µs median and ~95 µs p99 at Linux's default timer slack, ~20 / ~50 µs
#: with :func:`precise_timers`); the spin gives the GIL away on every turn.
REALTIME_SPIN_S = 2e-4
REALTIME_SPIN_PRECISE_S = 1e-4
#: [s simulated] after the controller is lost, the simulator runs on this long without waiting:
#: the watchdog (20 ms) damps the motors and the logs show it.
LOST_TAIL_S = 0.1


@dataclass(frozen=True)
class SimOptions:
    scenario: Scenario
    clock: Literal["lockstep", "realtime"] = "lockstep"
    link: LinkConfig = field(default_factory=LinkConfig)
    duration_s: float | None = None  # None: the scenario's duration
    out_dir: Path | None = None  # truth.mcap and sim_summary.json go here
    lockstep_timeout_s: float = 0.25  # [s wall] wait for the answering command
    connect_timeout_s: float = 60.0  # [s wall] wait for the first command, then give up
    controller_lost_s: float = 2.0  # [s wall] lockstep: nothing from the controller this long: it is lost
    #: lockstep: the simulator also injects the scenario's faults on the states it sends (seeded as
    #: the controller's receive side would be; run that controller with faults_on_receive off), so
    #: it knows which states the controller gets and waits for the answer to those only.
    state_faults: bool = False
    publish_truth: bool = True


@dataclass
class SimResult:
    sim_s: float
    wall_s: float
    ticks: int
    counters: dict
    drops: dict[str, int]
    injected: dict[str, int]
    reason: str  # why it stopped: duration | signal | no_controller | controller_lost
    controller_lost_at_s: float | None = None  # [s simulated] last command before the controller was lost
    io_threads: dict = field(default_factory=dict)  # IoThreads.to_dict() once a controller spoke
    physics_us: list[float] = field(default_factory=list)  # [µs wall] each tick's 10 physics steps
    process_cpu_s: float = 0.0  # the whole process's CPU time (all threads) over the run's loop [s]
    log_writer: dict = field(default_factory=dict)  # the truth log's writer process (LogWriter.close)
    link_refused: dict[str, int] = field(default_factory=dict)  # messages the link refused (oversize, queue full)
    state_injected: dict[str, int] = field(default_factory=dict)  # faults injected on the states sent

    def _physics_pct(self, p: float) -> float | None:
        return float(np.percentile(self.physics_us, p)) if self.physics_us else None

    def to_dict(self) -> dict:
        return {
            "sim_s": self.sim_s,
            "wall_s": self.wall_s,
            "ticks": self.ticks,
            "realtime_factor": self.sim_s / self.wall_s if self.wall_s > 0 else 0.0,
            "counters": self.counters,
            "frames_dropped": self.drops,
            "faults_injected": self.injected,
            "link_refused": self.link_refused,
            # Lockstep with state_faults: the faults the simulator injected on the states it sent
            # (what the controller's receive side would have injected); {} otherwise.
            "state_faults_injected": self.state_injected,
            "stop_reason": self.reason,
            "controller_lost_at_s": self.controller_lost_at_s,
            "peak_rss_mb": peak_rss_mb(),
            "io_threads": self.io_threads,
            # Wall time of a tick's physics alone (Go2Sim.step_tick): how much of the 2 ms period
            # this host needs for the simulation itself, whatever the controller does.
            "physics_us_p50": self._physics_pct(50),
            "physics_us_p99": self._physics_pct(99),
            # CPU time of the whole process (physics, codec, publishing, Zenoh's threads) over the
            # loop, and per tick: what the simulator costs the host besides its physics.
            "process_cpu_s": self.process_cpu_s,
            "process_cpu_us_per_tick": self.process_cpu_s / self.ticks * 1e6 if self.ticks else None,
            "log_writer": self.log_writer,
        }


def _fault_config(sc: Scenario) -> FaultConfig:
    return fault_config_for(sc.faults, seed=sc.seed + 1)


def run_sim(opts: SimOptions) -> SimResult:
    """Run the simulator process loop until the duration, a signal, or no controller."""
    sc = opts.scenario
    duration = opts.duration_s if opts.duration_s is not None else sc.duration_s
    sim = Go2Sim(sc)
    # Sender policy (go2.wire.Receiver, docs/wire-safety.md): a restart takes over only once the live
    # controller has been quiet for the watchdog time; one forged future seq is held, not obeyed.
    rx = wire.Receiver("command", takeover_quiet_s=WATCHDOG_S, max_forward_jump=wire.RESTART_JUMP)
    stop = StopOnSignals()
    truth_log = None
    if opts.out_dir is not None:
        # Written by another process (go2.logwriter): a tick's truth goes there as one frame.
        truth_log = LogWriter(
            Path(opts.out_dir) / "truth.mcap",
            metadata={"scenario": json.dumps(scenario_to_dict(sc)), "clock": opts.clock},
        )
    wall0 = time.monotonic()
    cpu0 = time.process_time()
    reason = "duration"
    link = SimLink(opts.link)
    io_threads: dict = {}
    physics_us: list[float] = []
    faulty = FaultyLink(link, _fault_config(sc), clock=lambda: sim.t)
    lost_at: float | None = None
    old_usr1: Any = None
    # States the controller will get: all of them, or with state_faults those the injector delivers
    # whole; awaited[0] is the seq of the newest one, whose answer the lockstep waits for.
    state_cfg = fault_config_for(sc.faults, seed=sc.seed + 2)
    any_fault = state_cfg.drop_rate or state_cfg.corrupt_rate or state_cfg.latency_ms or state_cfg.jitter_ms or (
        state_cfg.outage_at_s is not None and state_cfg.outage_ms
    )
    state_inj = FaultInjector(state_cfg) if opts.state_faults and opts.clock == "lockstep" and any_fault else None
    awaited = [0]
    try:
        last_footholds_t = -1.0
        last_footholds_n = -1

        def send_state(state: wire.State, payload: bytes) -> None:
            if state_inj is None:
                link.send_state(payload)
                awaited[0] = state.seq
                return
            state_inj.admit(payload, sim.t)
            while (out := state_inj.pop_due(sim.t)) is not None:
                link.send_state(out)
                try:
                    awaited[0] = wire.decode_state(out).seq  # a corrupted one is dropped there: no answer
                except wire.DecodeError:
                    pass

        def publish(state: wire.State, payload: bytes | None = None) -> None:
            nonlocal last_footholds_t, last_footholds_n
            t = sim.t
            recs = []
            # Footholds first, on the state's priority: Zenoh keeps their order, so the controller
            # sees a peg that appeared at this tick together with this tick's state (a lockstep run
            # is then repeatable tick for tick, footholds included).
            n_vis = len(sim.visible_pegs)
            if t - last_footholds_t >= FOOTHOLDS_PERIOD_S - 1e-9 or n_vis != last_footholds_n:
                fh = sim.footholds()
                link.publish_footholds(json.dumps(fh).encode())
                if truth_log is not None and n_vis != last_footholds_n:
                    recs.append(("/terrain/footholds", fh))
                last_footholds_t, last_footholds_n = t, n_vis
            if started:
                send_state(state, payload if payload is not None else wire.encode_state(state))
            else:
                link.send_state(payload if payload is not None else wire.encode_state(state))
            truth = sim.truth()
            if truth_log is not None:
                recs.append(("/sim/truth", truth))
                truth_log.send(records_frame(t, recs))
            if opts.publish_truth:
                # orjson: the same JSON values as json.dumps (shortest round-trip floats), compact,
                # ~10x faster; NaN/inf as null, as in truth.mcap.
                link.publish_truth(orjson.dumps(truth))

        started = False
        state = sim.state()
        publish(state)
        # Wait for the first valid command, republishing the first state.
        t_connect = time.monotonic()
        while not started and not stop.flag:
            # Faults start with the run: the first command comes straight from the link (a delay
            # measured in simulated time would never end while the simulator waits at t = 0).
            payload = link.recv_command(FIRST_STATE_REPEAT_S)
            if payload is None:
                if time.monotonic() - t_connect > opts.connect_timeout_s:
                    reason = "no_controller"
                    break
                link.send_state(wire.encode_state(state))
                continue
            cmd = rx.accept(payload, sim.t)
            if isinstance(cmd, wire.Command):
                sim.apply_command(cmd)
                faulty.max_raw_ack = max(faulty.max_raw_ack, cmd.ack)  # the first state is answered
                started = True
        quiet_gc()
        prompt_threads()
        precise = False
        if started:
            io = link.raise_io_priority()
            io_threads = report_io_threads("sim", io)
            # The realtime loop sleeps to its ticks with 1 ns timer slack; with SCHED_FIFO I/O
            # threads lockstep does too (a zero sleep after a put then costs ~6 µs, not ~56 µs;
            # with normal I/O threads that long zero sleep is what lets them send at once).
            if io.threads or opts.clock == "realtime":
                precise = precise_timers()
        wall0 = time.monotonic()
        cpu0 = time.process_time()
        if started:
            faulty.last_arrival_wall = wall0
            lost = _Lost(opts.controller_lost_s)
            if opts.clock == "lockstep" and threading.current_thread() is threading.main_thread():
                old_usr1 = signal.signal(signal.SIGUSR1, lambda *_: setattr(lost, "told", True))
            if opts.clock == "lockstep":
                state = _lockstep_loop(
                    sim, faulty, rx, publish, state, duration, opts.lockstep_timeout_s, stop, physics_us, lost, awaited
                )
            else:
                spin_s = REALTIME_SPIN_PRECISE_S if precise else REALTIME_SPIN_S
                state = _realtime_loop(sim, faulty, rx, publish, state, duration, stop, physics_us, spin_s)
            if lost.at_s is not None:
                reason = "controller_lost"
                lost_at = lost.at_s
            if stop.flag:
                reason = "signal"
        elif stop.flag:
            reason = "signal"
    finally:
        if old_usr1 is not None:
            signal.signal(signal.SIGUSR1, old_usr1)
        wall = time.monotonic() - wall0
        cpu_s = time.process_time() - cpu0
        link.close()
        truth_log_info = truth_log.close() if truth_log is not None else None
        stop.restore()
    c = sim.counters
    result = SimResult(
        sim_s=sim.t,
        wall_s=wall,
        ticks=c.ticks,
        counters={
            "commands_applied": c.commands_applied,
            "watchdog_ticks": c.watchdog_ticks,
            "watchdog_events": c.watchdog_events,
            "deadline_misses": c.deadline_misses,
            "realtime_overruns": c.overruns,
            "lockstep_timeouts": c.lockstep_timeouts,
            "commands_accepted": rx.accepted,
            "controller_restarts": rx.restarts,
            "restarts_refused": rx.restarts_refused,
            "seq_jumps_held": rx.jumps_held,
        },
        link_refused=link.rx_refused,
        state_injected=dict(state_inj.counters) if state_inj is not None else {},
        drops=dict(rx.counts),
        injected=dict(faulty.counters),
        reason=reason,
        controller_lost_at_s=lost_at,
        io_threads=io_threads,
        physics_us=physics_us,
        process_cpu_s=cpu_s,
        log_writer=truth_log_info or {},
    )
    if opts.out_dir is not None:
        (Path(opts.out_dir) / "sim_summary.json").write_text(json.dumps(result.to_dict(), indent=2))
    return result


def _timed_step(sim: Go2Sim, physics_us: list[float], answered_seq: int | None = None) -> None:
    """One tick's physics (:meth:`Go2Sim.step_tick`), its wall time [µs] appended to ``physics_us``."""
    t0 = time.perf_counter()
    sim.step_tick(answered_seq=answered_seq)
    physics_us.append((time.perf_counter() - t0) * 1e6)


@dataclass
class _Lost:
    """When the controller went silent: ``at_s`` [s simulated] of its last command, once lost."""

    after_s: float  # [s wall] of silence that make the controller lost
    at_s: float | None = None

    told: bool = False  # SIGUSR1: the supervisor saw the controller process end

    def check(self, sim: Go2Sim, link: FaultyLink, now: float) -> bool:
        if self.at_s is None and (self.told or now - link.last_arrival_wall > self.after_s):
            self.at_s = sim.last_valid_cmd_t if sim.last_valid_cmd_t is not None else sim.t
        return self.at_s is not None


def _lockstep_loop(sim, link, rx, publish, state, duration, timeout_s, stop, physics_us, lost, awaited) -> wire.State:  # type: ignore[no-untyped-def]
    """``awaited[0]``: seq of the newest state the controller gets (``publish`` sets it); the wait
    after each tick ends once the answer to it has reached the link."""
    tail_end: float | None = None
    while sim.t < duration - 1e-9 and not stop.flag:
        _timed_step(sim, physics_us, answered_seq=state.seq)
        sim.next_state_seq()
        state = sim.state()
        publish(state)
        if tail_end is not None:
            if sim.t >= tail_end - 1e-9:
                break
            continue  # the controller is lost: run the tail without waiting
        deadline = time.monotonic() + timeout_s
        while not stop.flag:
            # Commands due by now (a delayed one once its simulated delay has passed), in order.
            for payload in link.drain_commands():
                cmd = rx.accept(payload, sim.t)
                if isinstance(cmd, wire.Command):
                    sim.apply_command(cmd)
            if link.answered(awaited[0]):
                break  # the answer reached the link (applied above, or lost to an injected fault)
            now = time.monotonic()
            if lost.check(sim, link, now):
                tail_end = sim.t + LOST_TAIL_S
                break
            remaining = min(deadline, link.last_arrival_wall + lost.after_s + 1e-3) - now
            if remaining <= 0:
                if now >= deadline:
                    sim.counters.lockstep_timeouts += 1
                    break
                continue
            link.wait_arrival(min(remaining, 0.1))
    return state


def _realtime_loop(  # type: ignore[no-untyped-def]
    sim, link, rx, publish, state, duration, stop, physics_us, spin_s=REALTIME_SPIN_S
) -> wire.State:
    """Hardware timing. The state of tick k goes out at its own wall time T_k (not before: it
    would be a state from the future); the physics of [t_k, t_k+1] runs at once with the command
    in force, while the controller works on state k. At T_k+1 the newest command is applied for
    the next 2 ms, and it is a deadline miss unless it answers state k: a one-tick actuation
    delay, as on the robot, and a whole period for the round trip. Each tick's physics wall
    time [µs] is appended to ``physics_us``."""
    t0 = time.perf_counter()
    k = 0
    while sim.t < duration - 1e-9 and not stop.flag:
        _timed_step(sim, physics_us)
        sim.next_state_seq()
        nxt = sim.state()
        nxt_payload = wire.encode_state(nxt)
        k += 1
        target = t0 + k * CONTROL_DT
        if time.perf_counter() > target + CONTROL_DT:
            # More than a period late (the simulator itself stalled): do not run catch-up ticks back
            # to back — they would leave the controller no time and count as its misses. Re-anchor
            # the clock instead, as a real-time loop drops frames; the lost time shows in the rtf.
            sim.counters.overruns += 1
            t0 = time.perf_counter() - k * CONTROL_DT + CONTROL_DT
            target = t0 + k * CONTROL_DT
        # Sleep most of the way, then spin the last spin_s: a sleep overshoots (REALTIME_SPIN_S).
        # The spin gives the GIL away on every turn, so a command arriving now reaches the queue
        # (Zenoh's receive thread needs the GIL to run its callback) before the drain below.
        while True:
            now = time.perf_counter()
            rem = target - now
            if rem <= 0:
                break
            if rem > spin_s + 1e-4:
                link.wait(rem - spin_s)  # over CAN the command frames are read as they come
            else:
                time.sleep(0)
        # The state first, then the commands: what arrived by now is what the motors take.
        drained = link.drain_commands()
        publish(nxt, nxt_payload)
        newest: wire.Command | None = None
        for payload in drained:
            cmd = rx.accept(payload, sim.t)
            if isinstance(cmd, wire.Command):
                newest = cmd
        if newest is not None:
            sim.apply_command(newest)
        sim.count_deadline(state.seq)
        state = nxt
        time.sleep(REALTIME_YIELD_S)
    return state
