"""``ultraslow run``: the simulator and the controller as two OS processes, supervised.

Writes ``scenario.yaml`` (the resolved scenario both processes load), ``truth.mcap`` (sim),
``run.mcap`` (controller), ``sim_summary.json``, ``controller_summary.json`` and
``report.json`` into the run folder. A process that dies is reported with how it died; the
logs are kept and the exit code is non-zero.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import yaml

from go2.procinfo import IO_THREAD_PRIORITY
from go2.scenario import Scenario, scenario_to_dict


@dataclass(frozen=True)
class RunOptions:
    scenario: Scenario
    policy: str = "stand"
    clock: str = "lockstep"
    transport: str = "zenoh"
    duration_s: float | None = None
    out_dir: Path | None = None
    endpoint: str | None = None  # default: a free loopback port, so runs never collide
    can_channel: str | None = None
    extra_controller_args: tuple[str, ...] = ()
    lockstep_timeout_s: float | None = None  # [s wall] sim's --lockstep-timeout; None: the sim's default
    plots: bool = True  # the report's PNG plots (a benchmark run needs only its figures)
    io_priority: int = IO_THREAD_PRIORITY  # both processes' --io-priority (0: normal scheduler)


def free_tcp_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"tcp/127.0.0.1:{port}"


def free_multicast_channel() -> str:
    """A udp_multicast channel unique to this run (group and port derived from the pid)."""
    return "239.74.163." + str(2 + os.getpid() % 250)


def default_out_dir(sc: Scenario, policy: str) -> Path:
    return Path("runs") / f"{sc.name}-{policy}-{time.strftime('%Y%m%d-%H%M%S')}"


def describe_exit(rc: int | None) -> str:
    if rc is None:
        return "still running"
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return "exited 0" if rc == 0 else f"exited with code {rc}"


#: Exit codes of ``ultraslow run`` (and ``collect``), as ``--help`` states them.
EXIT_OK = 0  # both processes ran to the end and the robot did not fall
EXIT_FAILED = 1  # the robot fell, the controller was lost, or a process failed
EXIT_INTERRUPTED = 130  # Ctrl-C


@dataclass
class Progress:
    """What a run has done so far, from the simulator's ground truth (``<prefix>/sim/truth``)."""

    t_s: float = 0.0  # [s simulated]
    duration_s: float = 0.0  # [s simulated] the run's length
    support: str = ""  # feet on the ground, e.g. "4 legs" or "FL+RR"
    steps: int = 0  # two-leg phases begun (as the report's ``steps``)
    damping: bool = False  # the watchdog damps the motors

    _LEGS = ("FR", "FL", "RR", "RL")

    def take(self, truth: dict) -> None:
        contact = [bool(c) for c in truth.get("feet_contact", [])]
        support = "4 legs" if all(contact) else "+".join(n for n, c in zip(self._LEGS, contact, strict=False) if c)
        if sum(contact) == 2 and self.support in ("4 legs", "3 legs") and support != self.support:
            self.steps += 1
        self.support = support if sum(contact) != 3 else "3 legs"
        self.t_s = float(truth.get("t", self.t_s))
        self.damping = bool(truth.get("damping", False))


class _TruthWatch:
    """Follows the simulator's truth side channel for :class:`Progress` (never fails the run).

    The simulator is started just before and may take seconds to listen (importing MuJoCo on a
    slow host): until it does, each poll tries to connect again, at most twice a second.
    """

    _RETRY_S = 0.5  # [s] between connection attempts

    def __init__(self, endpoint: str, duration_s: float) -> None:
        self.progress = Progress(duration_s=duration_s)
        self._endpoint = endpoint
        self._listener = None
        self._next_try = 0.0
        self._connect()

    def _connect(self) -> None:
        from go2.transport import LinkConfig, TransportError, TruthListener

        self._next_try = time.monotonic() + self._RETRY_S
        try:
            self._listener = TruthListener(LinkConfig(connect=(self._endpoint,)))
        except TransportError:
            self._listener = None

    def poll(self) -> Progress:
        if self._listener is None and time.monotonic() >= self._next_try:
            self._connect()
        if self._listener is not None:
            import orjson

            for _t, payload in self._listener.drain_truth():
                try:
                    self.progress.take(orjson.loads(payload))
                except (ValueError, TypeError):
                    continue
        return self.progress

    def close(self) -> None:
        if self._listener is not None:
            self._listener.close()
            self._listener = None


def launch(
    opts: RunOptions,
    echo: Callable[[str], None] | None = None,
    progress: Callable[[Progress], None] | None = None,
    stop: threading.Event | None = None,
) -> tuple[dict, int]:
    """Run both processes to the end; returns (report, exit code: EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED).

    progress: called about four times a second with the run's :class:`Progress` (None: not followed).
    stop: set by another thread to stop the run as Ctrl-C does (a run launched from a worker thread,
    which never sees KeyboardInterrupt itself).

    The run is interrupted (EXIT_INTERRUPTED) after Ctrl-C here, after ``stop``, and also when its
    processes were stopped from outside: the simulator stopped on a signal (``stop_reason``
    ``signal``: in a worker thread the launcher's children get Ctrl-C straight from the terminal and
    exit 0) or a process died of SIGINT or exited 130. Such a run did not run to its end.
    """
    from tools.report import build_report

    sc = opts.scenario
    out = Path(opts.out_dir) if opts.out_dir is not None else default_out_dir(sc, opts.policy)
    out.mkdir(parents=True, exist_ok=True)
    for stale in ("truth.mcap", "run.mcap", "sim_summary.json", "controller_summary.json", "report.json"):
        (out / stale).unlink(missing_ok=True)
    scen_file = out / "scenario.yaml"
    scen_file.write_text(yaml.safe_dump(scenario_to_dict(sc), sort_keys=False))
    endpoint = opts.endpoint or free_tcp_endpoint()
    common = ["--scenario", str(scen_file), "--transport", opts.transport, "--out", str(out),
              "--io-priority", str(opts.io_priority)]
    if opts.duration_s is not None:
        common += ["--duration", str(opts.duration_s)]
    if opts.transport == "zenoh":
        common += ["--endpoint", endpoint]
    else:
        common += ["--endpoint", endpoint, "--can-channel", opts.can_channel or free_multicast_channel()]
    py = [sys.executable, "-m", "tools.cli"]
    sim_cmd = py + ["sim", "--clock", opts.clock, "--json"] + common
    if opts.lockstep_timeout_s is not None:
        sim_cmd += ["--lockstep-timeout", str(opts.lockstep_timeout_s)]
    ctl_cmd = py + ["controller", "--policy", opts.policy, "--json"] + common + list(opts.extra_controller_args)
    if opts.clock == "lockstep":
        # Both directions' faults at the simulator, which then knows which states the controller gets
        # (and waits for the answers to those only): a lost state costs the robot a tick, not a timeout.
        sim_cmd.append("--state-faults")
        ctl_cmd.append("--no-receive-faults")
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    if echo:
        echo(f"run: {sc.name} policy={opts.policy} clock={opts.clock} transport={opts.transport} -> {out}")
    t0 = time.monotonic()
    duration = opts.duration_s if opts.duration_s is not None else sc.duration_s
    with open(out / "sim.log", "wb") as sim_log, open(out / "controller.log", "wb") as ctl_log:
        for log, cmd in ((sim_log, sim_cmd), (ctl_log, ctl_cmd)):
            log.write(("$ ultraslow " + " ".join(cmd[3:]) + "\n").encode())  # the process's own output follows
            log.flush()
        sim_p = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT, env=env)
        ctl_p = subprocess.Popen(ctl_cmd, stdout=ctl_log, stderr=subprocess.STDOUT, env=env)
        pids = {"sim": sim_p.pid, "controller": ctl_p.pid}
        (out / "processes.json").write_text(json.dumps({k: {"pid": v} for k, v in pids.items()}, indent=2))
        watch = _TruthWatch(endpoint, duration) if progress is not None else None
        next_progress = 0.0
        interrupted = False
        ctl_died_first: int | None = None  # the controller's exit code if it ended before the simulator
        # Ctrl-C must reach this loop even when the launcher was started with SIGINT ignored (a
        # background job of a non-interactive shell inherits SIG_IGN); its children handle it too.
        # Only the main thread may set handlers: a run launched from a worker thread (a campaign's
        # pool) leaves Ctrl-C to the main thread, which sets ``stop``; its children get it from the
        # terminal too.
        in_main = threading.current_thread() is threading.main_thread()
        old_int = signal.signal(signal.SIGINT, signal.default_int_handler) if in_main else None
        try:
            while sim_p.poll() is None:
                if ctl_died_first is None and ctl_p.poll() is not None:
                    ctl_died_first = ctl_p.returncode
                    if opts.clock == "lockstep" and ctl_p.returncode != 0:
                        # Lockstep waits for the controller: tell the simulator it is gone (it stops
                        # after its damped tail; it would find out itself after --controller-lost).
                        with contextlib.suppress(ProcessLookupError):
                            sim_p.send_signal(signal.SIGUSR1)
                    if echo and ctl_p.returncode != 0:
                        echo(f"run: controller {describe_exit(ctl_p.returncode)} while the simulator runs")
                if stop is not None and stop.is_set():
                    raise KeyboardInterrupt
                if watch is not None and progress is not None and time.monotonic() >= next_progress:
                    next_progress = time.monotonic() + 0.25
                    progress(watch.poll())
                time.sleep(0.05)
        except KeyboardInterrupt:
            interrupted = True
            for p in (sim_p, ctl_p):
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
        finally:
            if in_main:
                signal.signal(signal.SIGINT, old_int)
            if watch is not None:
                if progress is not None and not interrupted:
                    progress(watch.poll())
                watch.close()
        # The simulator is done (or interrupted): stop the controller cleanly.
        if ctl_p.poll() is None:
            try:
                ctl_p.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                ctl_p.send_signal(signal.SIGTERM)
        for p in (sim_p, ctl_p):
            try:
                p.wait(timeout=15.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    wall = time.monotonic() - t0
    # A run launched from a worker thread sees no Ctrl-C itself: the main thread sets ``stop``, and
    # the processes get the SIGINT straight from the terminal and stop early on their own.
    interrupted = (interrupted or (stop is not None and stop.is_set())
                   or stopped_from_outside(_sim_stop_reason(out), (sim_p.returncode, ctl_p.returncode)))
    lost_at = _controller_lost_at(out)
    if echo and lost_at is not None:
        echo(
            f"run: controller lost at t = {lost_at:.3f} s (controller {describe_exit(ctl_p.returncode)}); "
            "the simulator damped the motors and stopped"
        )
    elif echo and sim_p.returncode != 0 and not interrupted:
        echo(f"run: simulator {describe_exit(sim_p.returncode)} (see {out / 'sim.log'})")
    if echo and ctl_died_first is None and ctl_p.returncode not in (0, None) and not interrupted:
        echo(f"run: controller {describe_exit(ctl_p.returncode)} (see {out / 'controller.log'})")
    for name, p in (("sim", sim_p), ("controller", ctl_p)):
        if p.returncode not in (0, None):
            with open(out / f"{name}.log", "ab") as f:
                f.write(f"run: the {name} process {describe_exit(p.returncode)}\n".encode())
    processes = {
        "sim": {"pid": sim_p.pid, "exit": describe_exit(sim_p.returncode), "returncode": sim_p.returncode},
        "controller": {"pid": ctl_p.pid, "exit": describe_exit(ctl_p.returncode), "returncode": ctl_p.returncode},
    }
    (out / "processes.json").write_text(json.dumps(processes, indent=2))
    recovered = _recover_cut_logs(out)
    try:
        report = build_report(out, policy=opts.policy, launcher_wall_s=wall, plots=opts.plots)
    except Exception as exc:
        if not interrupted:
            raise
        # stopped before its logs were written (Ctrl-C while the processes started): nothing to report on
        report = {"report_error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    report["processes"] = processes
    if recovered:
        report["logs_recovered"] = recovered
    report["outcome"] = outcome(report, processes)
    if interrupted:
        report["interrupted"] = True
        report["outcome"] = "interrupted" + ("" if report["outcome"] == "ok" else "; " + report["outcome"])
    (out / "report.json").write_text(json.dumps(report, indent=2))
    return report, exit_code(report, interrupted)


#: how a process ends when Ctrl-C reaches it before its own handler does: killed by SIGINT, or exit 130
_SIGINT_EXITS = (-signal.SIGINT, EXIT_INTERRUPTED)


def stopped_from_outside(sim_stop_reason: str | None, returncodes: Iterable[int | None]) -> bool:
    """True when the run was cut short by a signal the launcher did not send: the simulator stopped
    on one (SIGINT or SIGTERM: its ``stop_reason`` is ``signal``), or a process died of SIGINT or
    exited 130 (Ctrl-C before its own handler was set, e.g. while it imported). The launcher's own
    SIGTERM to a controller lingering after the simulator's end stops nothing that was still to run:
    the controller's stop reason is not looked at."""
    if sim_stop_reason == "signal":
        return True
    return any(rc in _SIGINT_EXITS for rc in returncodes)


def _sim_stop_reason(out: Path) -> str | None:
    try:
        v = json.loads((out / "sim_summary.json").read_text()).get("stop_reason")
    except (OSError, ValueError, AttributeError):
        return None
    return v if isinstance(v, str) else None


def exit_code(report: dict, interrupted: bool = False) -> int:
    """EXIT_OK only when both processes ran to the end (exit 0), the controller was not lost and the
    robot did not fall; EXIT_INTERRUPTED after Ctrl-C; else EXIT_FAILED."""
    if interrupted:
        return EXIT_INTERRUPTED
    procs = report.get("processes", {})
    if any(procs.get(n, {}).get("returncode") != 0 for n in ("sim", "controller")):
        return EXIT_FAILED
    if report.get("fell") or report.get("controller_lost_at_s") is not None:
        return EXIT_FAILED
    return EXIT_OK


def _controller_lost_at(out: Path) -> float | None:
    try:
        v = json.loads((out / "sim_summary.json").read_text()).get("controller_lost_at_s")
    except (OSError, ValueError, AttributeError):
        return None
    return float(v) if isinstance(v, int | float) else None


def outcome(report: dict, processes: dict) -> str:
    """One line: how the run ended (``ok`` when both processes ran to the end and the robot stood)."""
    parts = []
    if report.get("controller_lost_at_s") is not None:
        parts.append(f"controller lost at t = {report['controller_lost_at_s']:.3f} s")
    lost = report.get("controller_lost_at_s") is not None
    for name in ("controller", "sim"):
        p = processes.get(name, {})
        if name == "sim" and lost and p.get("returncode") == 1:
            continue  # the simulator's exit code for a lost controller, said above
        if p.get("returncode") not in (0, None):
            parts.append(f"{name} {p.get('exit')}")
    if report.get("watchdog_events"):
        parts.append(f"watchdog damped the motors {report['watchdog_events']} time(s)")
    if report.get("fell"):
        parts.append(f"fell at t = {report.get('fell_at_s') or 0.0:.3f} s ({report.get('fell_reason')})")
    if report.get("logs_cut"):
        parts.append("cut logs: " + ", ".join(report["logs_cut"]))
    if report.get("logs_recovered"):
        parts.append("logs cut by a killed process, recovered: " + ", ".join(report["logs_recovered"]))
    return "; ".join(parts) if parts else "ok"


def _recover_cut_logs(out: Path) -> list[str]:
    """Rewrite every cut log of the run folder so that any MCAP reader opens it (see go2.mcaplog)."""
    from go2.mcaplog import LogError, is_cut, recover

    done = []
    for name in ("truth.mcap", "run.mcap"):
        p = out / name
        try:
            if p.is_file() and is_cut(p):
                recover(p)
                done.append(name)
        except LogError:
            continue
    return done
