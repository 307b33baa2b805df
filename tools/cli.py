"""``ultraslow``: the command line of the stack (typer).

Heavy modules are imported inside each command so that ``--help`` is instant and the
controller process never imports the trainer (torch).
"""

from __future__ import annotations

import os

# Control processes pin BLAS to one thread: multi-threaded OpenBLAS gave 4 ms p99 spikes.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated, Any, NoReturn  # noqa: E402

import typer  # noqa: E402

from go2.procinfo import IO_THREAD_PRIORITY, check_io_priority  # noqa: E402

app = typer.Typer(
    add_completion=False,
    rich_markup_mode=None,  # help texts carry units in brackets, e.g. "[s]"
    no_args_is_help=True,
    help="ultraslow: certified ultra-slow diagonal gait for the Unitree Go2 (MuJoCo, VBL-QP, neural nets).",
)

# ---- shared option types ---------------------------------------------------------------
ScenarioOpt = Annotated[
    str,
    typer.Option("--scenario", "-s", help="Built-in scenario name (see `ultraslow scenarios`) or a YAML file."),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a scenario field: dotted.key=value, value read as YAML. Repeatable."),
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Random seed (overrides the scenario's `seed`).")]
ClockOpt = Annotated[
    str,
    typer.Option(
        "--clock",
        help="lockstep: sim waits for each command (deterministic); realtime: sim runs at 1x wall time, "
        "each state sent at its own time and the command answering it applied at the next 2 ms tick, "
        "as on the robot (a later one counts as a deadline miss).",
    ),
]
TransportOpt = Annotated[
    str, typer.Option("--transport", help="zenoh (default, peer-to-peer on loopback) or can (python-can).")
]
DurationOpt = Annotated[
    float | None,
    typer.Option("--duration", help="Simulated duration [s]; default: the scenario's duration_s."),
]
PrefixOpt = Annotated[str, typer.Option("--prefix", help="Zenoh key prefix (keys <prefix>/lowstate, <prefix>/lowcmd).")]
CanIfOpt = Annotated[
    str,
    typer.Option(
        "--can-interface",
        help="auto (socketcan if the channel exists, else udp_multicast), socketcan, udp_multicast.",
    ),
]
CanChOpt = Annotated[
    str | None,
    typer.Option("--can-channel", help="CAN channel: vcan0/can0 for socketcan, a multicast address for udp_multicast."),
]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print only the result as JSON.")]
IoPriorityOpt = Annotated[
    int,
    typer.Option(
        "--io-priority",
        help="SCHED_FIFO priority (1-99) for the process's Zenoh I/O threads, so a state or command is "
        "sent and received at once rather than when a busy control loop's time slice ends; 0: normal "
        "scheduler. Needs CAP_SYS_NICE or `ulimit -r`; if refused the run goes on and its summary says so.",
    ),
]
ZenohModeOpt = Annotated[
    str,
    typer.Option(
        "--zenoh-mode",
        help="peer: the simulator listens on --endpoint and peers connect to it (default, no router); "
        "client: every process connects to a Zenoh router at --endpoint (multi-host runs).",
    ),
]


def _fail(msg: str) -> NoReturn:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


def _check_choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        _fail(f"{name}: {value!r} is not allowed; allowed: {', '.join(allowed)}")


def _load_scenario(scenario: str, sets: list[str] | None, seed: int | None) -> Any:
    from go2.scenario import ScenarioError, load_scenario

    try:
        return load_scenario(scenario, sets or (), seed=seed)
    except ScenarioError as exc:
        _fail(str(exc))


def _check_io_priority(io_priority: int) -> int:
    try:
        return check_io_priority(io_priority)
    except ValueError:
        _fail(f"--io-priority: {io_priority} is not allowed; allowed: 0 (off) to 99")


def _link_config(
    transport: str,
    prefix: str,
    endpoint: str | None,
    can_interface: str,
    can_channel: str | None,
    role: str,
    zenoh_mode: str = "peer",
    io_priority: int = IO_THREAD_PRIORITY,
) -> Any:
    from go2.transport import LinkConfig

    _check_choice("--transport", transport, ("zenoh", "can"))
    _check_choice("--can-interface", can_interface, ("auto", "socketcan", "udp_multicast"))
    _check_choice("--zenoh-mode", zenoh_mode, ("peer", "client"))
    kwargs: dict[str, Any] = {
        "transport": transport,
        "prefix": prefix,
        "can_interface": can_interface,
        "zenoh_mode": zenoh_mode,
        "io_priority": _check_io_priority(io_priority),
    }
    if can_channel:
        kwargs["can_channel"] = can_channel
    if endpoint:
        if role == "sim":
            kwargs["sim_listen"] = (endpoint,)
        kwargs["connect"] = (endpoint,)
    return LinkConfig(**kwargs)


# ---- commands --------------------------------------------------------------------------
@app.command()
def scenarios() -> None:
    """List the built-in scenarios, one line each."""
    from go2.scenario import builtin_scenarios

    for name, desc in builtin_scenarios():
        typer.echo(f"{name:10s} {desc}")


@app.command()
def sim(
    scenario: ScenarioOpt = "flat",
    set_: SetOpt = None,
    seed: SeedOpt = None,
    clock: ClockOpt = "lockstep",
    transport: TransportOpt = "zenoh",
    duration: DurationOpt = None,
    endpoint: Annotated[
        str | None,
        typer.Option("--endpoint", help="Zenoh endpoint the simulator listens on (default tcp/127.0.0.1:7447)."),
    ] = None,
    prefix: PrefixOpt = "go2",
    zenoh_mode: ZenohModeOpt = "peer",
    can_interface: CanIfOpt = "auto",
    can_channel: CanChOpt = None,
    lockstep_timeout: Annotated[
        float,
        typer.Option("--lockstep-timeout", help="Wall time to wait for the answering command in lockstep [s]."),
    ] = 0.25,
    connect_timeout: Annotated[
        float,
        typer.Option("--connect-timeout", help="Wall time to wait for the first command before giving up [s]."),
    ] = 60.0,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for truth.mcap and sim_summary.json.")] = None,
    io_priority: IoPriorityOpt = IO_THREAD_PRIORITY,
    json_: JsonOpt = False,
) -> None:
    """Run the simulator process alone (the Go2's low-level interface over Zenoh or CAN)."""
    _check_choice("--clock", clock, ("lockstep", "realtime"))
    if duration is not None and duration <= 0:
        _fail(f"--duration: {duration} must be > 0 s")
    if lockstep_timeout <= 0:
        _fail(f"--lockstep-timeout: {lockstep_timeout} must be > 0 s")
    sc = _load_scenario(scenario, set_, seed)
    link = _link_config(transport, prefix, endpoint, can_interface, can_channel, "sim", zenoh_mode, io_priority)
    from sim_server.main import SimOptions, run_sim

    res = run_sim(
        SimOptions(
            scenario=sc,
            clock=clock,  # type: ignore[arg-type]
            link=link,
            duration_s=duration,
            out_dir=out,
            lockstep_timeout_s=lockstep_timeout,
            connect_timeout_s=connect_timeout,
        )
    )
    d = res.to_dict()
    typer.echo(
        json.dumps(d)
        if json_
        else f"sim: {d['sim_s']:.2f} s simulated in {d['wall_s']:.2f} s wall "
        f"(rtf {d['realtime_factor']:.2f}), stop: {d['stop_reason']}, dropped: {d['frames_dropped']}"
        + (f", physics p50 {d['physics_us_p50']:.0f} us p99 {d['physics_us_p99']:.0f} us a tick"
           if d["physics_us_p50"] is not None else "")
    )
    if res.reason == "no_controller":
        raise typer.Exit(3)


@app.command()
def controller(
    scenario: ScenarioOpt = "flat",
    set_: SetOpt = None,
    seed: SeedOpt = None,
    policy: Annotated[
        str,
        typer.Option("--policy", help="stand (joint PD home pose), vbl (VBL-QP teacher), nn (certified networks)."),
    ] = "stand",
    transport: TransportOpt = "zenoh",
    duration: DurationOpt = None,
    endpoint: Annotated[
        str | None,
        typer.Option("--endpoint", help="Zenoh endpoint of the simulator to connect to (default tcp/127.0.0.1:7447)."),
    ] = None,
    prefix: PrefixOpt = "go2",
    zenoh_mode: ZenohModeOpt = "peer",
    can_interface: CanIfOpt = "auto",
    can_channel: CanChOpt = None,
    connect_timeout: Annotated[
        float, typer.Option("--connect-timeout", help="Wall time to wait for the first state [s].")
    ] = 60.0,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for run.mcap and controller_summary.json.")] = None,
    models: Annotated[
        Path | None,
        typer.Option("--models", help="Folder with lfrh.npz and rflh.npz for --policy nn; default: the shipped ones."),
    ] = None,
    collect: Annotated[
        str | None,
        typer.Option(
            "--collect",
            help="Teacher data collection on this support pair (lfrh | rflh; needs --policy vbl): "
            "logs /dataset/model and /dataset/sample. Targets seeded by the scenario seed.",
        ),
    ] = None,
    collect_duration: Annotated[
        float, typer.Option("--collect-duration", help="With --collect: two-leg samples to record [s].")
    ] = 180.0,
    collect_segment: Annotated[
        float, typer.Option("--collect-segment", help="With --collect: time each CoM target is held [s].")
    ] = 3.0,
    collect_displacement: Annotated[
        float, typer.Option("--collect-displacement", help="With --collect: largest CoM target offset [m].")
    ] = 0.20,
    collect_ramp: Annotated[
        float, typer.Option("--collect-ramp", help="With --collect: 0 steps to each target, else its ramp time [s].")
    ] = 0.0,
    io_priority: IoPriorityOpt = IO_THREAD_PRIORITY,
    json_: JsonOpt = False,
) -> None:
    """Run the controller process alone; it talks to the simulator only through the interface."""
    from controller.core import POLICIES, ControllerError

    _check_choice("--policy", policy, POLICIES)
    sc = _load_scenario(scenario, set_, seed)
    collect_cfg = None
    if collect is not None:
        if policy != "vbl":
            _fail(f"--policy: {policy!r} is not allowed with --collect; allowed: vbl (the teacher)")
        collect_cfg = _collect_config(collect, collect_duration, collect_segment, collect_displacement,
                                      collect_ramp, sc.seed)
    link = _link_config(transport, prefix, endpoint, can_interface, can_channel, "controller", zenoh_mode, io_priority)
    from controller.main import ControllerOptions, run_controller

    try:
        summary = run_controller(
            ControllerOptions(
                scenario=sc,
                policy=policy,
                link=link,
                duration_s=duration,
                out_dir=out,
                connect_timeout_s=connect_timeout,
                models_dir=models,
                collect=collect_cfg,
            )
        )
    except ControllerError as exc:
        _fail(str(exc))
    typer.echo(
        json.dumps(summary)
        if json_
        else f"controller: {summary['ticks']} ticks, stop: {summary['stop_reason']}, "
        f"latency p50 {summary['tick_latency_us_p50']:.0f} us p99 {summary['tick_latency_us_p99']:.0f} us, "
        f"CPU p50 {summary['tick_cpu_us_p50']:.0f} us p99 {summary['tick_cpu_us_p99']:.0f} us"
    )
    if summary["stop_reason"] == "no_simulator":
        raise typer.Exit(3)


@app.command()
def run(
    scenario: ScenarioOpt = "pegs",
    set_: SetOpt = None,
    seed: SeedOpt = None,
    policy: Annotated[
        str,
        typer.Option(
            "--policy",
            help="nn (the shipped certified networks on two legs, VBL-QP on four), vbl (VBL-QP teacher "
            "throughout), stand (joint PD to the home pose).",
        ),
    ] = "nn",
    clock: ClockOpt = "lockstep",
    transport: TransportOpt = "zenoh",
    duration: DurationOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Output folder; default runs/<scenario>-<policy>-<time>.")
    ] = None,
    lockstep_timeout: Annotated[
        float | None,
        typer.Option(
            "--lockstep-timeout", help="Simulator's wall time to wait for the answering command in lockstep [s]."
        ),
    ] = None,
    io_priority: IoPriorityOpt = IO_THREAD_PRIORITY,
    json_: JsonOpt = False,
) -> None:
    """Launch simulator and controller as two OS processes, supervise them, write logs and report.json."""
    from controller.core import POLICIES

    _check_choice("--policy", policy, POLICIES)
    _check_choice("--clock", clock, ("lockstep", "realtime"))
    _check_choice("--transport", transport, ("zenoh", "can"))
    if duration is not None and duration <= 0:
        _fail(f"--duration: {duration} must be > 0 s")
    if lockstep_timeout is not None and lockstep_timeout <= 0:
        _fail(f"--lockstep-timeout: {lockstep_timeout} must be > 0 s")
    _check_io_priority(io_priority)
    sc = _load_scenario(scenario, set_, seed)
    from tools.run import RunOptions, launch

    report, rc = launch(
        RunOptions(
            scenario=sc,
            policy=policy,
            clock=clock,
            transport=transport,
            duration_s=duration,
            out_dir=out,
            lockstep_timeout_s=lockstep_timeout,
            io_priority=io_priority,
        ),
        echo=None if json_ else typer.echo,
    )
    if json_:
        typer.echo(json.dumps(report, indent=2))
    else:
        from tools.report import format_summary

        typer.echo(format_summary(report))
    raise typer.Exit(rc)


def _collect_config(pair: str, duration: float, segment: float, displacement: float, ramp: float, seed: int) -> Any:
    from controller.collect import CollectConfig, CollectError
    from go2.constants import PAIRS

    _check_choice("--pair", pair, tuple(PAIRS))
    try:
        return CollectConfig(
            pair=pair, duration_s=duration, segment_s=segment, displacement_m=displacement, ramp_s=ramp, seed=seed
        )
    except CollectError as exc:
        _fail(str(exc))


@app.command()
def collect(
    pair: Annotated[str, typer.Option("--pair", help="Support diagonal: lfrh (FL+RR) or rflh (FR+RL).")],
    duration: Annotated[
        float, typer.Option("--duration", help="Seconds of two-leg samples [s] (500 per second: 180 s = 90,000).")
    ] = 180.0,
    out: Annotated[
        Path | None, typer.Option("--out", help="Output folder; default runs/collect-<pair>-<time>.")
    ] = None,
    seed: SeedOpt = None,
    clock: ClockOpt = "lockstep",
    displacement: Annotated[
        float, typer.Option("--displacement", help="Largest CoM target offset [m] (along the support line, height).")
    ] = 0.20,
    segment: Annotated[float, typer.Option("--segment", help="Time each CoM target is held [s].")] = 3.0,
    ramp: Annotated[float, typer.Option("--ramp", help="0: step to each new target; else its ramp time [s].")] = 0.0,
    plots: Annotated[
        bool, typer.Option("--plots/--no-plots", help="Draw the run report's PNG plots (the dataset is the same).")
    ] = True,
    set_: SetOpt = None,
    json_: JsonOpt = False,
) -> None:
    """Teacher (VBL-QP) run on one diagonal that records the imitation dataset into OUT/run.mcap."""
    import dataclasses

    _check_choice("--clock", clock, ("lockstep", "realtime"))
    sc = _load_scenario("balance", set_, seed)
    cc = _collect_config(pair, duration, segment, displacement, ramp, sc.seed)
    if sc.terrain.kind != "flat":
        _fail(f"--set terrain.kind: {sc.terrain.kind!r} is not allowed for collect; allowed: flat")
    from controller.schedule import ScheduleConfig
    from go2.scenario import ScenarioError

    total = cc.run_duration_s(ScheduleConfig.from_gait(sc.gait))
    try:
        sc = dataclasses.replace(
            sc,
            name=f"collect-{pair}",
            description=f"Teacher data collection on {pair}: {cc.n_samples} two-leg samples in "
            f"{cc.n_segments} segments of {segment:g} s, CoM targets within {displacement:g} m",
            duration_s=total,
            gait=dataclasses.replace(sc.gait, pairs=(pair,)),
        )
    except ScenarioError as exc:
        _fail(str(exc))
    import time as _time

    from tools.run import RunOptions, launch

    out_dir = out if out is not None else Path("runs") / f"collect-{pair}-{_time.strftime('%Y%m%d-%H%M%S')}"
    args = (
        "--collect", pair, "--collect-duration", repr(duration), "--collect-segment", repr(segment),
        "--collect-displacement", repr(displacement), "--collect-ramp", repr(ramp),
    )
    report, rc = launch(
        RunOptions(scenario=sc, policy="vbl", clock=clock, duration_s=total, out_dir=out_dir,
                   extra_controller_args=args, plots=plots),
        echo=None if json_ else typer.echo,
    )
    summary_file = out_dir / "controller_summary.json"
    col: dict[str, Any] = {}
    if summary_file.is_file():
        try:
            col = json.loads(summary_file.read_text()).get("collect") or {}
        except (OSError, ValueError):
            col = {}
    fell = bool(report.get("fell", True))
    complete = bool(col.get("complete"))
    result = {
        "log": str(out_dir / "run.mcap"),
        "pair": pair,
        "fell": fell,
        "complete": complete,
        "samples": col.get("samples", 0),
        "samples_expected": cc.n_samples,
        "segments": col.get("segments", 0),
        "along_line_m": col.get("along_line_m"),
        "dz_m": col.get("dz_m"),
        "saturated_ticks": col.get("saturated_ticks"),
        "qp_failed_ticks": col.get("qp_failed_ticks"),
        "wall_s": report.get("wall_s"),
        "per_segment": col.get("per_segment", []),
    }
    if json_:
        typer.echo(json.dumps(result, indent=2))
    else:
        typer.echo(f"collect: log {result['log']}")
        for r in result["per_segment"]:
            off = ", ".join(f"{x:+.3f}" for x in r["target_offset_m"])
            typer.echo(
                f"  segment {r['segment']:3d}: {r['samples']:5d} samples, target offset [{off}] m, "
                f"saturated {r['saturated_ticks']} ticks"
            )
        typer.echo(
            f"collect: {result['samples']} of {cc.n_samples} samples in {result['segments']} segments; "
            f"along the line {result['along_line_m']} m, height {result['dz_m']} m; fell: {fell}; "
            f"wall {result['wall_s']} s"
        )
    if rc == 0 and (fell or not complete):
        if not json_:
            why = "the robot fell" if fell else f"only {result['samples']} of {cc.n_samples} samples"
            typer.echo(f"collect: failed: {why}", err=True)
        rc = 1
    raise typer.Exit(rc)


@app.command()
def report(
    dirs: Annotated[list[Path], typer.Argument(help="Run folder(s) holding truth.mcap (two folders: side by side).")],
    json_: JsonOpt = False,
) -> None:
    """Rebuild report.json and plots from a run's logs; with two folders, compare them side by side."""
    from go2.mcaplog import LogError
    from tools.report import build_report, format_side_by_side, format_summary

    if len(dirs) > 2:
        _fail(f"DIRS: {len(dirs)} folders given; allowed: one or two")
    try:
        reps = [build_report(d) for d in dirs]
    except LogError as exc:
        _fail(str(exc))
    if json_:
        typer.echo(json.dumps(reps[0] if len(reps) == 1 else reps, indent=2))
    elif len(reps) == 1:
        typer.echo(format_summary(reps[0]))
    else:
        typer.echo(format_side_by_side(reps[0], reps[1], [str(d) for d in dirs]))


@app.command()
def bench(
    quick: Annotated[
        bool,
        typer.Option(
            "--quick",
            help="Short version for CI: every key from smaller runs (0.5 s lockstep holds, a 1 s realtime hold, "
            "a 2 s collect, 1 ADMM macro-iteration, one certificate scale); the figures are indicative only.",
        ),
    ] = False,
    json_: JsonOpt = False,
) -> None:
    """Performance figures and ratios, measured side by side in one run (see README, Performance)."""
    from tools.bench import BenchConfig, run_bench

    res = run_bench(BenchConfig(quick=quick), echo=None if json_ else lambda m: typer.echo(m, err=True))
    if json_:
        typer.echo(json.dumps(res, indent=2))
        return
    for k, v in res.items():
        if not k.startswith("_"):
            typer.echo(f"{k:34s} {v}")


@app.command()
def replay(
    log: Annotated[Path, typer.Argument(help="A controller log (run.mcap) written by `ultraslow run`.")],
    policy: Annotated[
        str | None,
        typer.Option("--policy", help="Replay through another policy (stand, vbl, nn); default: the logged one."),
    ] = None,
    json_: JsonOpt = False,
) -> None:
    """Feed a log's state messages through the controller offline; print the largest command difference per field."""
    from controller.core import POLICIES
    from go2.mcaplog import LogError
    from tools.replay import replay as do_replay

    if policy is not None:
        _check_choice("--policy", policy, POLICIES)
    try:
        res = do_replay(log, policy)
    except LogError as exc:
        _fail(str(exc))
    d = res.to_dict()
    if json_:
        typer.echo(json.dumps(d, indent=2))
        return
    typer.echo(
        f"replayed {d['ticks']} ticks of {d['logged_policy']} through {d['policy']}; "
        f"identical commands: {d['identical_commands']}"
    )
    for f, v in d["max_abs_diff"].items():
        typer.echo(f"  max |difference| {f:6s} {v:.6g}")
    if "step_us_p50" in d:
        typer.echo(
            "  controller state-to-command path in process (decode state -> step_command -> encode command): "
            f"median {d['step_us_p50']:.0f} us, "
            f"p99 {d['step_us_p99']:.0f} us, max {d['step_us_max']:.0f} us"
        )


@app.command()
def train(
    logs: Annotated[list[Path], typer.Argument(help="Collect logs (run.mcap from `ultraslow collect`), any number.")],
    pair: Annotated[str, typer.Option("--pair", help="Support diagonal: lfrh (FL+RR) or rflh (FR+RL).")],
    out: Annotated[Path, typer.Option("--out", help="Folder for <pair>.npz, <pair>_train_log.json, the plot.")] = Path(
        "models"
    ),
    config: Annotated[
        Path | None, typer.Option("--config", help="Training config YAML (TrainConfig fields; default: Table IV).")
    ] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override a training config field: key=value (YAML). Repeatable.")
    ] = None,
    json_: JsonOpt = False,
) -> None:
    """MSE pre-training, ADMM with the LMI constraints, and the final certificate of one pair's network."""
    from go2.constants import PAIRS

    _check_choice("--pair", pair, tuple(PAIRS))
    import yaml

    from trainer.config import TrainConfig
    from trainer.network import TrainError
    from trainer.pipeline import train as do_train

    try:
        raw: dict[str, Any] = {}
        if config is not None:
            raw = TrainConfig.from_yaml(config).to_dict()
        for item in set_ or ():
            if "=" not in item:
                _fail(f"--set: {item!r} is not key=value")
            k, v = item.split("=", 1)
            raw[k.strip()] = yaml.safe_load(v)
        cfg = TrainConfig.from_dict(raw)
        res = do_train(logs, pair, out, cfg, progress=not json_)
    except TrainError as exc:
        _fail(str(exc))
    summary = res.summary()
    typer.echo(json.dumps(summary, indent=2))  # the summary is small and readable as it is


@app.command()
def certify(
    model: Annotated[Path | None, typer.Argument(help="A model file (.npz); default: each shipped network.")] = None,
    n_verify: Annotated[int, typer.Option("--n-verify", help="Sampled states for the numeric verification.")] = 4000,
    json_: JsonOpt = False,
) -> None:
    """Re-derive the Lyapunov/LMI certificate from the weights alone; verify it numerically."""
    from controller.nn_policy import ModelError
    from trainer.network import TrainError
    from trainer.pipeline import certify as do_certify

    if n_verify < 100:
        _fail(f"--n-verify: {n_verify} is too small; allowed: >= 100")
    from controller.main import SHIPPED_MODELS_DIR

    paths = [model] if model is not None else sorted(SHIPPED_MODELS_DIR.glob("*.npz"))
    if not paths:
        _fail(f"no MODEL given and no shipped networks in {SHIPPED_MODELS_DIR}")
    results = {}
    for p in paths:
        try:
            results[str(p)] = do_certify(p, n_verify=n_verify)
        except (ModelError, TrainError) as exc:
            _fail(str(exc))
    if json_:
        typer.echo(json.dumps(results if model is None else results[str(model)], indent=2))
        return
    for p, r in results.items():
        typer.echo(f"{p}:")
        for k in (
            "pair",
            "feasible",
            "reason",
            "status",
            "solver",
            "lmi_min_eig",
            "verified",
            "verify_fraction",
            "logdet_P",
        ):
            if k in r:
                typer.echo(f"  {k:16s} {r[k]}")
        if "semi_axes" in r:
            typer.echo(f"  {'semi_axes':16s} {r['semi_axes']}")
        if "teacher_lqr" in r:
            typer.echo(f"  {'teacher logdet_P':16s} {r['teacher_lqr'].get('logdet_P')}")
        if "comparison" in r:
            typer.echo(f"  {'comparison':16s} {r['comparison']}")
        if "force_bound" in r:
            typer.echo(f"  {'force_bound':16s} {r['force_bound']}")
    if any(not r.get("feasible") for r in results.values()):
        raise typer.Exit(1)


def _sweep_progress(enabled: bool) -> Any:
    """A rich progress bar on stderr (a no-op context when ``enabled`` is false)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        disable=not enabled,
        transient=False,
    )


EngineOpt = Annotated[
    str,
    typer.Option("--engine", help="Where runs execute: local (a pool of processes on this machine) or ray (a Ray "
                 "cluster: --address, else a local one on 127.0.0.1; needs pip install '.[cluster]')."),
]
AddressOpt = Annotated[
    str | None,
    typer.Option("--address", help="Ray cluster to use with --engine ray (host:port of its head, or 'auto'); "
                 "default: start a local cluster on 127.0.0.1 and stop it at the end."),
]
RetriesOpt = Annotated[
    int, typer.Option("--retries", help="Times a run is started again when its worker is killed (SIGKILL, a lost "
                      "Ray worker or node); a run that fails otherwise is recorded as failed, not retried.")
]


def _engine(engine: str, jobs: int, address: str | None, retries: int) -> Any:
    import signal
    import threading

    from tools.campaign import CampaignError, make_engine

    # Ctrl-C stops the campaign even when it was started with SIGINT ignored (a background job of a
    # non-interactive shell), as `ultraslow run` does: finished runs are kept, the rest run next time.
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.default_int_handler)

    try:
        return make_engine(engine, jobs=jobs, address=address, workers=jobs, retries=retries)
    except CampaignError as exc:
        _fail(str(exc))


def _print_campaign(summary: dict[str, Any]) -> None:
    from tools.campaign import format_summary

    if summary:
        typer.echo(format_summary(summary), err=True)


@app.command("sweep-push")
def sweep_push(
    policy: Annotated[
        str, typer.Option("--policy", help="Policy under test: vbl (VBL-QP teacher) or nn (certified networks).")
    ] = "vbl",
    direction: Annotated[
        str,
        typer.Option("--direction", help="Push direction: lateral (world +y), forward (world +x) or both."),
    ] = "both",
    pair: Annotated[
        str, typer.Option("--pair", help="Support diagonal held when pushed: rflh (FR+RL) or lfrh (FL+RR).")
    ] = "rflh",
    push_duration: Annotated[float, typer.Option("--push-duration", help="Push duration [s].")] = 0.1,
    push_at: Annotated[
        float, typer.Option("--push-at", help="Push start after the two-leg hold starts [s].")
    ] = 2.0,
    max_force: Annotated[
        float, typer.Option("--max-force", help="Largest push tried, and tried first [N].")
    ] = 100.0,
    tol: Annotated[
        float, typer.Option("--tol", help="Bisection stops when [survived, failed] is this narrow [N].")
    ] = 1.0,
    settle: Annotated[
        float, typer.Option("--settle", help="Four-leg settle before the shift (gait.settle_s) [s].")
    ] = 2.0,
    hold: Annotated[float, typer.Option("--hold", help="Two-leg hold (gait.hold_s) [s].")] = 6.0,
    set_: SetOpt = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Sweep folder (runs/<trial>-<hash>/, sweep.json, campaign.json); a folder of an earlier "
            "sweep is reused: finished trials are not run again. Default runs/sweep-push-<time>."
        ),
    ] = None,
    engine: EngineOpt = "local",
    address: AddressOpt = None,
    jobs: Annotated[
        int, typer.Option("--jobs", help="Runs at a time (local pool threads or local Ray workers); the two "
                          "directions search side by side, each trial waits for the one before.")
    ] = 1,
    retries: RetriesOpt = 2,
    json_: JsonOpt = False,
) -> None:
    """Largest push [N] the policy survives on two legs, per direction, by bisection over lockstep balance runs."""
    import time as _time

    from tools.sweep import PushSweepConfig, SweepError, bisection_trials, format_push_result, parse_directions
    from tools.sweep import sweep_push as do_sweep

    out_dir = out if out is not None else Path("runs") / f"sweep-push-{_time.strftime('%Y%m%d-%H%M%S')}"
    try:
        dirs = parse_directions(direction)
        cfg = PushSweepConfig(
            policy=policy, directions=dirs, pair=pair, push_duration_s=push_duration, push_at_s=push_at,
            max_force_n=max_force, tol_n=tol, settle_s=settle, hold_s=hold, sets=tuple(set_ or ()), out_dir=out_dir,
        )
        from tools.sweep import push_scenario

        push_scenario(cfg, dirs[0], max_force)  # a bad --set fails here, before any run
    except SweepError as exc:
        _fail(str(exc))
    per_dir = bisection_trials(max_force, tol)
    eng = _engine(engine, jobs, address, retries)  # before any output: a bad engine option fails cleanly
    with _sweep_progress(not json_) as prog:
        task = prog.add_task("sweep-push", total=per_dir * len(dirs))
        counts: dict[str, int] = {}

        def start(d: str, f: float) -> None:
            prog.update(task, description=f"{d} {f:7.2f} N")

        def done(t: dict[str, Any]) -> None:
            counts[t["direction"]] = counts.get(t["direction"], 0) + 1
            prog.advance(task)
            verdict = "survived" if t["survived"] else "failed"
            prog.console.print(
                f"{t['direction']:8s} {t['force_n']:7.2f} N: fell {t['fell']}, two-leg hold {t['hold_s']:.2f} s, "
                f"hold completed {t['hold_completed']} -> {verdict}{' (reused)' if t.get('reused') else ''}  "
                f"({t['run_dir']})",
                soft_wrap=True, markup=False, highlight=False,
            )
            if t["survived"] and t["force_n"] >= max_force:  # the search stops at once
                prog.advance(task, per_dir - counts[t["direction"]])

        try:
            res = do_sweep(cfg, on_start=start, on_done=done, engine=eng)
        except SweepError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            typer.echo(f"sweep-push: interrupted; trials so far in {out_dir / 'sweep.json'} (run it again with "
                       "the same --out to go on)", err=True)
            raise typer.Exit(130) from None
        finally:
            eng.close()
        prog.update(task, completed=per_dir * len(dirs), description="sweep-push done")
    _print_campaign(res.get("campaign") or {})
    if json_:
        typer.echo(json.dumps(res, indent=2))
    else:
        typer.echo(format_push_result(res))
        typer.echo(f"\nsweep.json: {out_dir / 'sweep.json'}")


@app.command("sweep-gait")
def sweep_gait(
    policies: Annotated[
        str, typer.Option("--policies", help="Comma list of policies, each run on every variant (nn, vbl, stand).")
    ] = "nn,vbl",
    variant: Annotated[
        list[str] | None,
        typer.Option(
            "--variant",
            help="'name:key=value,key=value' (scenario --set overrides; seed=N sets the seed); repeatable, "
            "replaces the default variants (seeds 0-2, peg jitter 0.03 m, friction 0.5, payload 1 kg, pegs 3 cm).",
        ),
    ] = None,
    scenario: ScenarioOpt = "pegs",
    clock: ClockOpt = "lockstep",
    duration: DurationOpt = None,
    jobs: Annotated[
        int, typer.Option("--jobs", help="Runs at a time: local pool threads, or the local Ray cluster's workers "
                          "(each run is two processes; keep 1 with --clock realtime).")
    ] = 1,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Sweep folder (runs/<variant>-<policy>-<hash>/, sweep.json, table.md, "
                     "campaign.json); a folder of an earlier sweep is reused: finished runs are not run again. "
                     "Default runs/sweep-gait-<time>."),
    ] = None,
    engine: EngineOpt = "local",
    address: AddressOpt = None,
    retries: RetriesOpt = 2,
    json_: JsonOpt = False,
) -> None:
    """Matrix of course runs (variants x policies): a markdown table of the metrics against the targets."""
    import time as _time

    from tools.sweep import GaitSweepConfig, SweepError, gait_scenarios, parse_policies, parse_variants
    from tools.sweep import sweep_gait as do_sweep

    out_dir = out if out is not None else Path("runs") / f"sweep-gait-{_time.strftime('%Y%m%d-%H%M%S')}"
    try:
        cfg = GaitSweepConfig(
            variants=parse_variants(variant), policies=parse_policies(policies), scenario=scenario, clock=clock,
            duration_s=duration, jobs=jobs, out_dir=out_dir,
        )
        n = len(gait_scenarios(cfg))  # every variant is validated before any run
    except SweepError as exc:
        _fail(str(exc))
    eng = _engine(engine, jobs, address, retries)  # before any output: a bad engine option fails cleanly
    with _sweep_progress(not json_) as prog:
        task = prog.add_task("sweep-gait", total=n)

        def start(v: str, p: str) -> None:
            prog.update(task, description=f"{v} / {p}")

        def done(r: dict[str, Any]) -> None:
            prog.advance(task)
            verdict = "pass" if r["pass"] else "FAIL: " + ", ".join(r["failed"])
            prog.console.print(
                f"{r['variant']} / {r['policy']}: {verdict}{' (reused)' if r.get('reused') else ''}  "
                f"({r['run_dir']})", soft_wrap=True, markup=False,
                highlight=False,
            )

        try:
            res = do_sweep(cfg, on_start=start, on_done=done, engine=eng)
        except KeyboardInterrupt:
            typer.echo(f"sweep-gait: interrupted; runs so far in {out_dir / 'sweep.json'} (run it again with "
                       "the same --out to go on)", err=True)
            raise typer.Exit(130) from None
        finally:
            eng.close()
        prog.update(task, description="sweep-gait done")
    _print_campaign(res.get("campaign") or {})
    if json_:
        typer.echo(json.dumps(res, indent=2))
    else:
        typer.echo(res["table_md"])
        n_pass = sum(1 for r in res["rows"] if r["pass"])
        typer.echo(f"\n{n_pass} of {len(res['rows'])} runs pass; sweep.json, table.md: {out_dir}")
    if any(r["rc"] != 0 for r in res["rows"]):
        raise typer.Exit(1)


@app.command("sweep-map")
def sweep_map(
    x: Annotated[
        str, typer.Option("--x", help="First axis, key=v1,v2,...: push_n (push force [N]) or a scenario key "
                          "(e.g. payload_kg [kg], terrain.friction).")
    ],
    y: Annotated[str, typer.Option("--y", help="Second axis, key=v1,v2,... (as --x, another key).")],
    policy: Annotated[
        str, typer.Option("--policy", help="Policy under test: vbl (VBL-QP teacher) or nn (certified networks).")
    ] = "vbl",
    metric: Annotated[
        str, typer.Option("--metric", help="Number shown per cell: com_max_hold_m [m], support_slip_max_m [m], "
                          "hold_s [s], com_rmse_m [m], fell_at_s [s], base_height_final_m [m].")
    ] = "com_max_hold_m",
    push: Annotated[
        float, typer.Option("--push", help="Push force when neither axis is push_n [N] (0: no push).")
    ] = 0.0,
    direction: Annotated[
        str, typer.Option("--direction", help="Push direction: lateral (world +y) or forward (world +x).")
    ] = "lateral",
    pair: Annotated[
        str, typer.Option("--pair", help="Support diagonal held: rflh (FR+RL) or lfrh (FL+RR).")
    ] = "rflh",
    push_duration: Annotated[float, typer.Option("--push-duration", help="Push duration [s].")] = 0.1,
    push_at: Annotated[float, typer.Option("--push-at", help="Push start after the two-leg hold starts [s].")] = 0.5,
    settle: Annotated[float, typer.Option("--settle", help="Four-leg settle before the shift [s].")] = 1.0,
    hold: Annotated[float, typer.Option("--hold", help="Two-leg hold [s] (a cell passes when 0.9 of it held).")] = 2.0,
    set_: SetOpt = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Campaign folder (runs/, campaign.json, map.json, map.md, map.png); an earlier "
                     "map's folder is reused: finished cells are not run again. Default runs/sweep-map-<time>."),
    ] = None,
    doc: Annotated[
        Path | None,
        typer.Option("--doc", help="Also write the map's markdown here (headed by this command, the commit and "
                     "the date) and its PNG beside it (same name, .png).")
    ] = None,
    engine: EngineOpt = "local",
    address: AddressOpt = None,
    jobs: Annotated[int, typer.Option("--jobs", help="Runs at a time (local pool threads or local Ray workers).")] = 1,
    retries: RetriesOpt = 2,
    json_: JsonOpt = False,
) -> None:
    """Robustness map: a grid of lockstep two-leg balance trials over two parameters, pass/fail and a metric."""
    import shutil
    import subprocess as _sp
    import time as _time

    from tools.sweep import MapConfig, SweepError, format_map_doc, format_map_table, map_cells, map_spec, parse_axis
    from tools.sweep import sweep_map as do_map

    out_dir = out if out is not None else Path("runs") / f"sweep-map-{_time.strftime('%Y%m%d-%H%M%S')}"
    try:
        cfg = MapConfig(
            x=parse_axis("--x", x), y=parse_axis("--y", y), policy=policy, pair=pair, direction=direction,
            push_n=push, push_duration_s=push_duration, push_at_s=push_at, settle_s=settle, hold_s=hold,
            metric=metric, sets=tuple(set_ or ()), out_dir=out_dir,
        )
        cells = map_cells(cfg)
        for c in cells:
            map_spec(cfg, *c)  # every cell is validated before any run
    except SweepError as exc:
        _fail(str(exc))
    # the code that runs the cells: taken before the runs
    command = "ultraslow " + " ".join(_shlex_quote(a) for a in sys.argv[1:])
    try:
        commit = _sp.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parent).stdout.strip()
        dirty = _sp.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True,
                        cwd=Path(__file__).resolve().parent).stdout.strip()
        commit += " (with uncommitted changes)" if dirty else ""
    except (OSError, _sp.CalledProcessError):
        commit = "unknown (not a git checkout)"
    eng = _engine(engine, jobs, address, retries)  # before any output: a bad engine option fails cleanly
    with _sweep_progress(not json_) as prog:
        task = prog.add_task("sweep-map", total=len(cells))

        def done(c: dict[str, Any]) -> None:
            prog.advance(task)
            verdict = "pass" if c["passed"] else "FAIL: " + ", ".join(c.get("why", []))
            prog.console.print(f"{cfg.x.key}={c['x']:g} {cfg.y.key}={c['y']:g}: {verdict}  ({c['run_dir']})",
                               soft_wrap=True, markup=False, highlight=False)

        try:
            res = do_map(cfg, engine=eng, on_done=done)
        except KeyboardInterrupt:
            typer.echo(f"sweep-map: interrupted; finished cells are kept in {out_dir / 'runs'} (run it again with "
                       "the same --out to go on)", err=True)
            raise typer.Exit(130) from None
        finally:
            eng.close()
    date = _time.strftime("%Y-%m-%d %H:%M UTC", _time.gmtime())
    (out_dir / "map.md").write_text(format_map_doc(res, command, commit, date, "map.png"))
    if doc is not None:
        doc.parent.mkdir(parents=True, exist_ok=True)
        png = doc.with_suffix(".png")
        shutil.copyfile(out_dir / "map.png", png)
        doc.write_text(format_map_doc(res, command, commit, date, png.name))
    _print_campaign(res["campaign"])
    if json_:
        typer.echo(json.dumps(res, indent=2))
    else:
        typer.echo(format_map_table(res))
        typer.echo(f"\nmap.md, map.png, map.json: {out_dir}" + (f"; doc: {doc}" if doc else ""))
    if res["campaign"]["failed"]:
        raise typer.Exit(1)


def _shlex_quote(a: str) -> str:
    import shlex

    return shlex.quote(a)


@app.command("collect-many")
def collect_many(
    pair: Annotated[str, typer.Option("--pair", help="Support diagonal: lfrh (FL+RR) or rflh (FR+RL).")],
    variant: Annotated[
        list[str],
        typer.Option("--variant", help="'name:key=value,key=value' (balance scenario --set overrides, e.g. "
                     "payload_kg=1.0 or seed=3): one collect run per variant; repeatable."),
    ],
    duration: Annotated[
        float, typer.Option("--duration", help="Seconds of two-leg samples per run [s] (500 per second).")
    ] = 180.0,
    displacement: Annotated[
        float, typer.Option("--displacement", help="Largest CoM target offset [m] (along the support line, height).")
    ] = 0.20,
    segment: Annotated[float, typer.Option("--segment", help="Time each CoM target is held [s].")] = 3.0,
    ramp: Annotated[float, typer.Option("--ramp", help="0: step to each new target; else its ramp time [s].")] = 0.0,
    clock: ClockOpt = "lockstep",
    plots: Annotated[bool, typer.Option("--plots/--no-plots", help="Draw each run report's PNG plots.")] = False,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Campaign folder (runs/<variant>-<pair>-<hash>/run.mcap, collect.json, "
                     "campaign.json); an earlier one is reused. Default runs/collect-many-<pair>-<time>."),
    ] = None,
    engine: EngineOpt = "local",
    address: AddressOpt = None,
    jobs: Annotated[int, typer.Option("--jobs", help="Runs at a time (local pool threads or local Ray workers).")] = 1,
    retries: RetriesOpt = 2,
    json_: JsonOpt = False,
) -> None:
    """Teacher (VBL-QP) data over a family of plants: one collect run per variant, as one campaign."""
    import time as _time

    from tools.sweep import SweepError, collect_spec, parse_variants
    from tools.sweep import collect_many as do_collect

    _check_choice("--clock", clock, ("lockstep", "realtime"))
    out_dir = out if out is not None else Path("runs") / f"collect-many-{pair}-{_time.strftime('%Y%m%d-%H%M%S')}"
    try:
        specs = [collect_spec(v, pair, duration, segment, displacement, ramp, clock, plots)
                 for v in parse_variants(variant)]
    except SweepError as exc:
        _fail(str(exc))
    eng = _engine(engine, jobs, address, retries)  # before any output: a bad engine option fails cleanly
    with _sweep_progress(not json_) as prog:
        task = prog.add_task("collect-many", total=len(specs))

        def done(r: dict[str, Any]) -> None:
            prog.advance(task)
            verdict = "complete" if r["pass"] else "FAIL: " + ", ".join(r["failed"])
            prog.console.print(f"{r['variant']}: {r['samples']} of {r['samples_expected']} samples, {verdict}  "
                               f"({r['log']})", soft_wrap=True, markup=False, highlight=False)

        try:
            res = do_collect(specs, out_dir, engine=eng, on_done=done)
        except KeyboardInterrupt:
            typer.echo(f"collect-many: interrupted; finished runs are kept in {out_dir / 'runs'}", err=True)
            raise typer.Exit(130) from None
        finally:
            eng.close()
    _print_campaign(res["campaign"])
    if json_:
        typer.echo(json.dumps(res, indent=2))
    else:
        for r in res["rows"]:
            typer.echo(f"{r['variant']}: {r['log']}: {r['samples']} samples, complete {r['complete']}, "
                       f"fell {r['fell']}")
    if any(not r["pass"] for r in res["rows"]):
        raise typer.Exit(1)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
