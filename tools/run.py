"""``ultraslow run``: the simulator and the controller as two OS processes, supervised.

Writes ``scenario.yaml`` (the resolved scenario both processes load), ``truth.mcap`` (sim),
``run.mcap`` (controller), ``sim_summary.json``, ``controller_summary.json`` and
``report.json`` into the run folder. A process that dies is reported with how it died; the
logs are kept and the exit code is non-zero.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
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


def launch(opts: RunOptions, echo: Callable[[str], None] | None = None) -> tuple[dict, int]:
    """Run both processes to the end; returns (report, exit code)."""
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
    env = dict(os.environ)
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env[var] = "1"
    if echo:
        echo(f"run: {sc.name} policy={opts.policy} clock={opts.clock} transport={opts.transport} -> {out}")
    t0 = time.monotonic()
    with open(out / "sim.log", "wb") as sim_log, open(out / "controller.log", "wb") as ctl_log:
        sim_p = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT, env=env)
        ctl_p = subprocess.Popen(ctl_cmd, stdout=ctl_log, stderr=subprocess.STDOUT, env=env)
        interrupted = False
        ctl_died_first: int | None = None
        # Ctrl-C must reach this loop even when the launcher was started with SIGINT ignored (a
        # background job of a non-interactive shell inherits SIG_IGN); its children handle it too.
        # Only the main thread may set handlers: a run launched from a worker thread (sweep-gait
        # --jobs N) leaves Ctrl-C to the main thread, and its children get it from the terminal.
        in_main = threading.current_thread() is threading.main_thread()
        old_int = signal.signal(signal.SIGINT, signal.default_int_handler) if in_main else None
        try:
            while sim_p.poll() is None:
                if ctl_died_first is None and ctl_p.poll() is not None:
                    ctl_died_first = ctl_p.returncode
                    if echo:
                        echo(f"run: controller {describe_exit(ctl_p.returncode)} while the simulator runs")
                time.sleep(0.05)
        except KeyboardInterrupt:
            interrupted = True
            for p in (sim_p, ctl_p):
                if p.poll() is None:
                    p.send_signal(signal.SIGINT)
        finally:
            if in_main:
                signal.signal(signal.SIGINT, old_int)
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
    if echo and sim_p.returncode != 0 and not interrupted:
        echo(f"run: simulator {describe_exit(sim_p.returncode)} (see {out / 'sim.log'})")
    if echo and ctl_died_first is None and ctl_p.returncode not in (0, None) and not interrupted:
        echo(f"run: controller {describe_exit(ctl_p.returncode)} (see {out / 'controller.log'})")
    processes = {
        "sim": {"exit": describe_exit(sim_p.returncode), "returncode": sim_p.returncode},
        "controller": {"exit": describe_exit(ctl_p.returncode), "returncode": ctl_p.returncode},
    }
    (out / "processes.json").write_text(json.dumps(processes, indent=2))
    report = build_report(out, policy=opts.policy, launcher_wall_s=wall, plots=opts.plots)
    report["processes"] = processes
    (out / "report.json").write_text(json.dumps(report, indent=2))
    rc = 0
    if interrupted:
        rc = 130
    elif sim_p.returncode != 0 or ctl_p.returncode != 0 or ctl_died_first not in (None, 0):
        rc = 1
    return report, rc
