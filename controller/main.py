"""The controller process: receive state, decide, send command; log every tick.

Talks to the simulator (or the robot) only through the low-level interface of WIRE.md. The
policy is a pure core (:mod:`controller.core`); this runner owns the link, the clock, the
signals and the MCAP log.
"""

from __future__ import annotations

import json
import struct
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from go2 import wire
from go2.constants import TICK_UNIT_S
from go2.logwriter import LogWriter
from go2.procinfo import StopOnSignals, peak_rss_mb, precise_timers, prompt_threads, quiet_gc, report_io_threads
from go2.scenario import Scenario, scenario_to_dict
from go2.transport import CAN_ID_STATE_HEADER, ControllerLink, FaultyLink, LinkConfig, fault_config_for

from .collect import CollectConfig
from .core import Controller, ControllerConfig, Mode
from .faults import FaultRules, FaultRulesConfig
from .ticklog import TickPacker


@dataclass(frozen=True)
class ControllerOptions:
    scenario: Scenario
    policy: str = "stand"
    models_dir: Path | None = None  # nn: <models_dir>/<pair>.npz; default: the shipped networks
    link: LinkConfig = field(default_factory=LinkConfig)
    duration_s: float | None = None  # stop after this much simulated time (from the state ticks)
    out_dir: Path | None = None  # run.mcap and controller_summary.json go here
    connect_timeout_s: float = 60.0  # [s wall] wait for the first state
    idle_exit_s: float = 2.0  # [s wall] exit when states stop coming after they came
    faults_on_receive: bool = True  # apply the scenario's faults to received states
    collect: CollectConfig | None = None  # teacher data collection (policy vbl): /dataset/* topics
    fault_rules: FaultRulesConfig = field(default_factory=FaultRulesConfig)  # lost/damped states (/fault)


#: Non-hold /fault decisions kept in controller_summary.json (all are counted and logged).
FAULT_LOG_MAX = 200


class _ArrivalClockLink(ControllerLink):
    """The controller's link, noting the simulated time of each state as it arrives (its header
    tick, read before any injected fault): the clock of the receive-side fault injector. The
    controller's own time stops while states are lost, so an outage or a delay measured on it
    would never end; the simulator's time, as the arriving states tell it, goes on."""

    def __init__(self, cfg: LinkConfig) -> None:
        super().__init__(cfg)
        self.arrival_t = 0.0  # [s] simulated time of the newest state that arrived
        self.arrival_wall: float | None = None  # [s] time.monotonic() of the newest message that arrived

    def _note(self, payload: bytes | None) -> None:
        if payload is not None:
            self.arrival_wall = time.monotonic()
        if payload is not None and len(payload) >= 16:
            can_id, tick = struct.unpack_from("<I", payload, 0)[0], struct.unpack_from("<I", payload, 12)[0]
            if can_id == CAN_ID_STATE_HEADER:
                self.arrival_t = tick * TICK_UNIT_S

    def _recv(self, timeout_s: float) -> bytes | None:
        got = super()._recv(timeout_s)
        self._note(got)
        return got

    def _drain(self) -> list[bytes]:
        out = super()._drain()
        for p in out:
            self._note(p)
        return out


def _split_p50(split_s: list[tuple[float, float, float]]) -> dict[str, float | None]:
    a = np.asarray(split_s, dtype=float).reshape(-1, 3) * 1e6
    return {k: (float(np.median(a[:, i])) if len(a) else None) for i, k in enumerate(("receive", "step", "send"))}


#: The certified networks shipped with the package (one per pair: lfrh.npz, rflh.npz).
SHIPPED_MODELS_DIR = Path(__file__).resolve().parent / "models"


def run_controller(opts: ControllerOptions) -> dict:
    """Run until the duration, a signal, or the state stream stops. Returns the summary."""
    sc = opts.scenario
    models_dir = opts.models_dir
    if models_dir is None and opts.policy == "nn":
        models_dir = SHIPPED_MODELS_DIR
    if opts.collect is not None:
        ctrl = Controller(ControllerConfig.for_collect(sc, opts.collect))
    else:
        ctrl = Controller(ControllerConfig.for_scenario(sc, opts.policy, models_dir=models_dir))
    rx = wire.Receiver("state")
    stop = StopOnSignals()
    log = None
    if opts.out_dir is not None:
        metadata = {"scenario": json.dumps(scenario_to_dict(sc)), "policy": opts.policy}
        if opts.collect is not None:
            metadata["collect_pair"] = opts.collect.pair
            metadata["collect"] = json.dumps(opts.collect.to_dict())
        # The log is written by another process (go2.logwriter): each tick hands it one frame
        # of raw bytes, once its command is out; encoding, compressing and writing run there.
        log = LogWriter(Path(opts.out_dir) / "run.mcap", metadata=metadata, unpack="controller.ticklog:unpack")
        packer = TickPacker()
    link = _ArrivalClockLink(opts.link)
    rx_link = (
        FaultyLink(
            link,
            fault_config_for(sc.faults, seed=sc.seed + 2),
            clock=lambda: link.arrival_t,
        )
        if opts.faults_on_receive
        else link
    )
    rules = FaultRules(opts.fault_rules)
    fault_log: list[dict] = []
    seq = -1  # the first command has seq 0: a restarted controller is always recognised as one
    ticks = 0
    latencies_us: list[float] = []
    cpu_us: list[float] = []  # the main thread's CPU time over the same span [µs]
    split_us: list[tuple[float, float, float]] = []  # that span in three: receive, step, send [s]
    overruns = 0
    last_state_wall: float | None = None
    last_footholds: bytes | None = None
    io_threads: dict | None = None
    log_warned = False
    states_skipped = 0  # stale states skipped because a newer one was already waiting
    quiet_gc()
    prompt_threads()
    t_start = time.monotonic()
    cpu_start = time.process_time()
    cpu_first: float | None = None  # process CPU time when the first state was accepted
    reason = "duration"
    try:
        while not stop.flag:
            # Faults start with the run: until the first command is sent the states (the
            # simulator's first one, republished at t = 0) come straight from the link.
            src = rx_link if seq >= 0 else link
            payload = src.recv_state(0.05)
            now = time.monotonic()
            if payload is None:
                if last_state_wall is None and now - t_start > opts.connect_timeout_s:
                    reason = "no_simulator"
                    break
                # States that arrive but are lost to injected faults (an outage) keep the stream alive.
                last_heard = max(last_state_wall or 0.0, link.arrival_wall or 0.0)
                if last_state_wall is not None and now - last_heard > opts.idle_exit_s:
                    reason = "state_stream_ended"
                    break
                continue
            t_recv = time.perf_counter()
            c_recv = time.thread_time()
            msg = rx.accept(payload)
            # A controller that fell behind answers the newest state, not a backlog: states already
            # waiting are accepted in order (seq tracking, drop counts) and all but the newest skipped.
            # In lockstep nothing waits (the simulator waits for the answer), so this never changes it.
            for later in (rx_link if seq >= 0 else link).drain_states():
                newer = rx.accept(later)
                if isinstance(newer, wire.State):
                    if isinstance(msg, wire.State):
                        states_skipped += 1
                    msg, payload = newer, later
            if not isinstance(msg, wire.State):
                continue
            if io_threads is None:  # the link is up: its I/O threads exist now
                io = link.raise_io_priority()
                io_threads = report_io_threads("controller", io)
                if io.threads:
                    # With SCHED_FIFO I/O threads, 1 ns timer slack: the zero sleeps after a put and
                    # while the log is stored then cost ~6 µs, not ~56 µs (a zero-length sleep waits
                    # out the 50 µs default slack). Not without them: that long zero sleep is what
                    # lets a normal I/O thread send the command (realtime deadline misses 0.0023-0.0048
                    # here with the slack, 0.015-0.025 with 1 ns slack and normal I/O threads).
                    precise_timers()
            last_state_wall = now
            if cpu_first is None:
                cpu_first = time.process_time()
            footholds = link.latest_footholds()
            mode_before = ctrl.mem.mode
            decisions = []
            d = rules.observe(msg.tick, msg.flags, sum(rx.counts.values()), mode_before.value)
            if d is not None:
                decisions.append(d)
                if d.rule == "four_leg":
                    ctrl.request_four_leg(d.why)
                elif d.rule == "damp":
                    ctrl.request_damp(d.why)
            c_step = time.thread_time()
            jc = ctrl.step_command(msg, footholds)
            c_stepped = time.thread_time()
            if ctrl.mem.mode == Mode.DAMP and mode_before != Mode.DAMP and ctrl.mem.mode_log:
                d = rules.fall(ctrl.t, ctrl.mem.mode_log[-1][2], mode_before.value)
                if d is not None:
                    decisions.append(d)
            seq += 1
            cmd = wire.Command(seq=seq, ack=msg.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
            cmd_payload = wire.encode_command(cmd)
            link.send_command(cmd_payload)
            t_sent = time.perf_counter()
            c_sent = time.thread_time()
            # Everything below is bookkeeping and logs: after the command went out.
            lat_us = (t_sent - t_recv) * 1e6
            tick_cpu_us = (c_sent - c_recv) * 1e6
            latencies_us.append(lat_us)
            cpu_us.append(tick_cpu_us)
            split_us.append((c_step - c_recv, c_stepped - c_step, c_sent - c_stepped))
            if lat_us > 2000.0:
                overruns += 1
            ticks += 1
            t = ctrl.t
            fault_recs = [d.to_log() for d in decisions]
            for d, rec in zip(decisions, fault_recs, strict=True):
                if d.rule != "hold" and len(fault_log) < FAULT_LOG_MAX:
                    fault_log.append(rec)
            ctrl.after_command()  # the work the command did not wait for
            records = ctrl.take_log_later()
            if log is not None:
                new_footholds = footholds if footholds is not None and footholds != last_footholds else None
                if new_footholds is not None:
                    last_footholds = new_footholds
                # The tick's whole log as one frame of raw values, to the writer process.
                log.send(
                    packer.pack(
                        t, msg, payload, seq, cmd_payload, jc, lat_us, tick_cpu_us, fault_recs, new_footholds, records
                    )
                )
                if not log.alive and not log_warned:
                    print(f"error: {log.error}; control goes on, the log ends there", file=sys.stderr, flush=True)
                    log_warned = True
            if opts.duration_s is not None and t >= opts.duration_s - 1e-9:
                reason = "duration"
                break
        if stop.flag:
            reason = "signal"
    finally:
        cpu_end = time.process_time()
        link.close()
        log_info = log.close() if log is not None else None
        stop.restore()
    lat = np.asarray(latencies_us) if latencies_us else np.zeros(1)
    cpu = np.asarray(cpu_us) if cpu_us else np.zeros(1)
    summary = {
        "policy": opts.policy,
        "ticks": ticks,
        "stop_reason": reason,
        "tick_latency_us_p50": float(np.percentile(lat, 50)),
        "tick_latency_us_p99": float(np.percentile(lat, 99)),
        # CPU time of the same span (state received to command sent): where it is well below the
        # latency, the loop waited (another thread or process had the core, or the GIL).
        "tick_cpu_us_p50": float(np.percentile(cpu, 50)),
        "tick_cpu_us_p99": float(np.percentile(cpu, 99)),
        # The same span in its three parts (median of each, so they need not add up): decoding
        # and accepting the state (and any waiting behind it), the controller's step, building,
        # encoding and sending the command.
        "tick_cpu_split_us_p50": _split_p50(split_us),
        "tick_overruns": overruns,
        "frames_dropped": dict(rx.counts),
        "states_accepted": rx.accepted,
        "states_skipped_stale": states_skipped,
        "io_threads": io_threads or {},
        "faults_injected": dict(getattr(rx_link, "counters", {})),
        "modes": ctrl.mode_history(),
        "fault_rules": rules.summary(),
        "fault_log": fault_log,
        "selector": list(ctrl.selector_log),
        "riccati": ctrl.riccati_stats(),
        "peak_rss_mb": peak_rss_mb(),
        # CPU time of the whole process (control, log, Zenoh's threads) from the first state to the
        # last command, and per tick; the log writer's own process is not in it (log_writer.cpu_s).
        "process_cpu_s": cpu_end - (cpu_first if cpu_first is not None else cpu_start),
        "process_cpu_us_per_tick": (cpu_end - (cpu_first or cpu_start)) / ticks * 1e6 if ticks else None,
    }
    if log_info is not None:
        # The writer process's frames, exit and CPU time (not in process_cpu_s above); an error
        # says from which tick on the log is missing.
        summary["log_writer"] = log_info
    if ctrl.collector is not None:
        summary["collect"] = ctrl.collector.summary()
    if opts.out_dir is not None:
        (Path(opts.out_dir) / "controller_summary.json").write_text(json.dumps(summary, indent=2))
    return summary
