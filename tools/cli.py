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
import typing  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Annotated, Any, NoReturn  # noqa: E402

import typer  # noqa: E402
import typer.core  # noqa: E402

from go2.procinfo import IO_THREAD_PRIORITY, check_io_priority  # noqa: E402


class _ProjectError(typer._click.exceptions.ClickException):
    """A command-line error shown in the project's style: one ``error:`` line, exit code 2."""

    exit_code = 2

    def show(self, file: Any = None) -> None:
        typer.echo(f"error: {self.message}", err=True)


def _value_of(args: list[str], hint: str) -> str | None:
    """The raw value given for an option (``--x v`` or ``--x=v``) among the command-line args."""
    for opt in hint.strip("'\"").split("/"):
        opt = opt.strip().strip("'\"")
        for i, a in enumerate(args):
            if a == opt and i + 1 < len(args):
                return args[i + 1]
            if a.startswith(opt + "="):
                return a.split("=", 1)[1]
    return None


#: Options whose values are one of a few words: listed in --help as [a|b|c].
_CHOICES = {
    "--clock": ("lockstep", "realtime"),
    "--transport": ("zenoh", "can"),
    "--zenoh-mode": ("peer", "client"),
    "--can-interface": ("auto", "socketcan", "udp_multicast"),
    "--pair": ("lfrh", "rflh"),
    "--collect": ("lfrh", "rflh"),
    "--direction": ("lateral", "forward", "both"),
}
_POLICY_CHOICES = {"sweep-push": ("vbl", "nn")}
_TYPE_LABELS = {"float": "NUMBER", "int": "INTEGER", "str": "TEXT", "Path": "PATH", "path": "PATH"}


def _polish_params(name: str, cmd: Any) -> None:
    """--help labels: the choices of a few-word option, NUMBER / INTEGER / TEXT / PATH otherwise (not
    typer's ``<str>``, ``<list[str]>``)."""
    for p in getattr(cmd, "params", []):
        if getattr(p, "metavar", None) is not None or getattr(p, "is_flag", False):
            continue
        opts = getattr(p, "opts", [])
        choices = next((_CHOICES[o] for o in opts if o in _CHOICES), None)
        if "--policy" in opts:
            choices = _POLICY_CHOICES.get(name, ("stand", "vbl", "nn"))
        if choices is not None:
            p.metavar = "[" + "|".join(choices) + "]"
            continue
        ann = p.type_descriptor.annotation
        args = typing.get_args(ann)
        if typing.get_origin(ann) is list and args:
            ann = args[0]
        if p.param_type_name == "argument":
            p.metavar = (p.name or "value").upper()  # LOGS, DIRS, MODEL ...
            p.display_type_rich = lambda ctx: None  # the help text says what it is
            continue
        p.metavar = _TYPE_LABELS.get(getattr(ann, "__name__", str(ann)), "VALUE")


class _Group(typer.core.TyperGroup):
    """The command group, with usage errors (a bad number, an unknown option) as one ``error:`` line
    and --help labels that say what a value is (:func:`_polish_params`)."""

    def get_command(self, ctx: Any, cmd_name: str) -> Any:
        cmd = super().get_command(ctx, cmd_name)
        if cmd is not None:
            _polish_params(cmd_name, cmd)
            for sub_name, sub in getattr(cmd, "commands", {}).items():
                _polish_params(sub_name, sub)
        return cmd

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except typer._click.exceptions.BadParameter as exc:
            hint = exc.param_hint if isinstance(exc.param_hint, str) else (
                "/".join(exc.param.opts) if exc.param is not None and getattr(exc.param, "opts", None) else "value"
            )
            hint = hint.strip("'\"")
            value = _value_of(sys.argv[1:] + list(getattr(ctx, "args", [])), hint)
            what = f"{value!r} is not allowed" if value is not None else "invalid value"
            msg = exc.message
            if "valid integer" in msg:
                msg = "allowed: an integer"
            elif "valid number" in msg:
                msg = "allowed: a number"
            raise _ProjectError(f"{hint}: {what}; {msg} (see --help)") from None
        except typer._click.exceptions.UsageError as exc:
            raise _ProjectError(f"{exc.format_message()} (see --help)") from None


app = typer.Typer(
    cls=_Group,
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


DocOpt = Annotated[
    Path | None,
    typer.Option(
        "--doc",
        help="Also write the result table to this markdown file, headed by the command, the commit and the date "
        "(e.g. docs/gait-sweep.md).",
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


def _log_file(path: Path, what: str) -> Path:
    """A controller log: the file itself, or a run folder's run.mcap."""
    if path.is_dir():
        if not (path / "run.mcap").is_file():
            _fail(f"{what}: folder {str(path)!r} holds no run.mcap; allowed: a run folder or a run.mcap file")
        return path / "run.mcap"
    if not path.exists():
        _fail(f"{what}: {str(path)!r}: no such file or folder; allowed: a run folder or a run.mcap file")
    return path


def _check_io_priority(io_priority: int) -> int:
    try:
        return check_io_priority(io_priority)
    except ValueError:
        _fail(f"--io-priority: {io_priority} is not allowed; allowed: 0 (off) to 99")


_ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "unixsock-stream")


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
        proto, _, addr = endpoint.partition("/")
        if not proto or not addr or proto not in _ZENOH_PROTOCOLS:
            _fail(
                f"--endpoint: {endpoint!r} is not allowed; allowed: <protocol>/<host>:<port> like "
                f"tcp/127.0.0.1:7447 (protocols: {', '.join(_ZENOH_PROTOCOLS)})"
            )
        if role == "sim":
            kwargs["sim_listen"] = (endpoint,)
        kwargs["connect"] = (endpoint,)
    from go2.transport import TransportError

    try:
        return LinkConfig(**kwargs)
    except TransportError as exc:
        _fail(str(exc))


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
    controller_lost: Annotated[
        float,
        typer.Option(
            "--controller-lost",
            help="Lockstep: wall time without any message from the controller after which it is lost and the "
            "simulator stops (after 0.1 s of simulated time with the motors damped; SIGUSR1 does it at once) [s].",
        ),
    ] = 2.0,
    state_faults: Annotated[
        bool,
        typer.Option(
            "--state-faults/--no-state-faults",
            help="Lockstep: the simulator injects the scenario's faults on the states it sends too, so it waits "
            "only for the answers to states the controller gets (run the controller with --no-receive-faults; "
            "`ultraslow run` does both).",
        ),
    ] = False,
    out: Annotated[Path | None, typer.Option("--out", help="Folder for truth.mcap and sim_summary.json.")] = None,
    io_priority: IoPriorityOpt = IO_THREAD_PRIORITY,
    json_: JsonOpt = False,
) -> None:
    """Run the simulator process alone (the Go2's low-level interface over Zenoh or CAN).

    Exit codes: 0 ran to the end (or stopped by a signal), 1 the controller was lost (lockstep),
    2 bad arguments or a transport error, 3 no controller ever spoke.
    """
    _check_choice("--clock", clock, ("lockstep", "realtime"))
    if controller_lost <= 0:
        _fail(f"--controller-lost: {controller_lost} must be > 0 s")
    if duration is not None and duration <= 0:
        _fail(f"--duration: {duration} must be > 0 s")
    if lockstep_timeout <= 0:
        _fail(f"--lockstep-timeout: {lockstep_timeout} must be > 0 s")
    sc = _load_scenario(scenario, set_, seed)
    link = _link_config(transport, prefix, endpoint, can_interface, can_channel, "sim", zenoh_mode, io_priority)
    from go2.transport import TransportError
    from sim_server.main import SimOptions, run_sim

    try:
        res = run_sim(
            SimOptions(
                scenario=sc,
                clock=clock,  # type: ignore[arg-type]
                link=link,
                duration_s=duration,
                out_dir=out,
                lockstep_timeout_s=lockstep_timeout,
                connect_timeout_s=connect_timeout,
                controller_lost_s=controller_lost,
                state_faults=state_faults,
            )
        )
    except TransportError as exc:
        _fail(str(exc))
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
    if res.reason == "controller_lost":
        if not json_:
            typer.echo(f"sim: controller lost at t = {res.controller_lost_at_s:.3f} s", err=True)
        raise typer.Exit(1)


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
    receive_faults: Annotated[
        bool,
        typer.Option(
            "--receive-faults/--no-receive-faults",
            help="Inject the scenario's faults on the states received (off when the simulator injects them: "
            "`sim --state-faults`).",
        ),
    ] = True,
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
    from go2.transport import TransportError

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
                faults_on_receive=receive_faults,
            )
        )
    except (ControllerError, TransportError) as exc:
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
    models: Annotated[
        Path | None,
        typer.Option("--models", help="Folder with lfrh.npz and rflh.npz for --policy nn (the controller's "
                     "--models); default: the shipped ones."),
    ] = None,
    clock: ClockOpt = "lockstep",
    transport: TransportOpt = "zenoh",
    duration: DurationOpt = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="Output folder; default runs/<scenario>-<policy>-<time>.")
    ] = None,
    lockstep_timeout: Annotated[
        float,
        typer.Option(
            "--lockstep-timeout",
            help="Simulator's wall time to wait for the answering command in lockstep [s] (the controller is "
            "lost after 2 s without a message).",
        ),
    ] = 0.25,
    io_priority: IoPriorityOpt = IO_THREAD_PRIORITY,
    json_: JsonOpt = False,
) -> None:
    """Launch simulator and controller as two OS processes, supervise them, write logs and report.json.

    On a terminal a progress line shows simulated time, the feet on the ground and the steps so far
    (nothing but the JSON under --json). Exit codes: 0 both processes ran to the end and the robot did
    not fall, 1 the robot fell, the controller was lost (lockstep: "controller lost at t = ... s") or a
    process failed, 2 bad arguments, 130 interrupted.
    """
    from controller.core import POLICIES

    _check_choice("--policy", policy, POLICIES)
    _check_choice("--clock", clock, ("lockstep", "realtime"))
    _check_choice("--transport", transport, ("zenoh", "can"))
    if duration is not None and duration <= 0:
        _fail(f"--duration: {duration} must be > 0 s")
    if lockstep_timeout <= 0:
        _fail(f"--lockstep-timeout: {lockstep_timeout} must be > 0 s")
    _check_io_priority(io_priority)
    if models is not None and policy != "nn":
        _fail(f"--models: {str(models)!r} is not allowed with --policy {policy}; allowed: with --policy nn")
    if models is not None and not models.is_dir():
        _fail(f"--models: {str(models)!r} is not a folder; allowed: a folder with lfrh.npz and rflh.npz")
    sc = _load_scenario(scenario, set_, seed)
    from tools.run import RunOptions, launch

    with _RunProgress(not json_, "run") as prog:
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
                extra_controller_args=() if models is None else ("--models", str(models.resolve())),
            ),
            echo=None if json_ else typer.echo,
            progress=prog.update if prog.enabled else None,
        )
    if json_:
        typer.echo(json.dumps(report, indent=2))
    else:
        from tools.report import format_summary

        typer.echo(format_summary(report))
    raise typer.Exit(rc)


class _RunProgress:
    """A live line on stderr for a run (simulated time, feet on the ground, steps); only on a terminal."""

    def __init__(self, enabled: bool, label: str) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self._label = label
        self._prog: Any = None
        self._task: Any = None

    def __enter__(self) -> _RunProgress:
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._prog = Progress(
                TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                TimeElapsedColumn(), console=Console(stderr=True), transient=True,
            )
            self._prog.__enter__()
            self._task = self._prog.add_task(self._label, total=None, info="starting")
        return self

    def update(self, pr: Any) -> None:
        if self._prog is None:
            return
        info = f"t {pr.t_s:6.2f} / {pr.duration_s:.2f} s  {pr.support or '-':8s} steps {pr.steps}"
        if pr.damping:
            info += "  damped"
        self._prog.update(self._task, total=pr.duration_s, completed=pr.t_s, info=info)

    def __exit__(self, *exc: object) -> None:
        if self._prog is not None:
            self._prog.__exit__(None, None, None)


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


def _round(v: Any, digits: int = 3) -> Any:
    """Figures for a person: floats (also inside lists) rounded to ``digits`` decimals."""
    if isinstance(v, float):
        return round(v, digits)
    if isinstance(v, list | tuple):
        return [_round(x, digits) for x in v]
    return v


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
    """Teacher (VBL-QP) run on one diagonal that records the imitation dataset into OUT/run.mcap.

    On a terminal a progress line shows simulated time, the feet on the ground and the steps so far (nothing
    under --json). Exit codes: 0 every sample recorded and the robot did not fall, 1 otherwise, 2 bad arguments.
    """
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
    with _RunProgress(not json_, f"collect {pair}") as prog:
        report, rc = launch(
            RunOptions(scenario=sc, policy="vbl", clock=clock, duration_s=total, out_dir=out_dir,
                       extra_controller_args=args, plots=plots),
            echo=None if json_ else typer.echo,
            progress=prog.update if prog.enabled else None,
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
            f"along the line {_round(result['along_line_m'])} m, height {_round(result['dz_m'])} m; "
            f"fell: {fell}; wall {_round(result['wall_s'], 1)} s"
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
    for d, r in zip(dirs, reps, strict=True):
        for name in r.get("logs_cut", []):
            typer.echo(
                f"report: {d / name} is cut (its writer was killed): the figures cover the part before the cut; "
                f"`ultraslow log recover {d}` rewrites it so that any MCAP reader opens it",
                err=True,
            )
    if json_:
        typer.echo(json.dumps(reps[0] if len(reps) == 1 else reps, indent=2))
    elif len(reps) == 1:
        typer.echo(format_summary(reps[0]))
    else:
        typer.echo(format_side_by_side(reps[0], reps[1], [str(d) for d in dirs]))


log_app = typer.Typer(no_args_is_help=True, help="Log files (MCAP): recover a log cut by a killed process.")
app.add_typer(log_app, name="log")


@log_app.command("recover")
def log_recover(
    paths: Annotated[list[Path], typer.Argument(help="MCAP files, or run folders (their truth.mcap and run.mcap).")],
    json_: JsonOpt = False,
) -> None:
    """Rewrite each cut log (no closing magic: its writer was killed) as a closed MCAP file with its summary and
    indexes, so that mcap.reader.make_reader(f).iter_messages() opens it; logs that are whole are left alone.

    Exit codes: 0 every log is whole now, 2 a file is missing, foreign or damaged in the middle (left as it was).
    """
    from go2.mcaplog import LogError, is_cut, recover

    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = [p / n for n in ("truth.mcap", "run.mcap") if (p / n).is_file()]
            if not found:
                _fail(f"PATHS: {str(p)!r} holds neither truth.mcap nor run.mcap")
            files += found
        else:
            files.append(p)
    results = []
    for f in files:
        try:
            cut = is_cut(f)
            n = recover(f)
        except LogError as exc:
            _fail(str(exc))
        results.append({"log": str(f), "was_cut": cut, "messages": n})
        if not json_:
            typer.echo(f"{f}: {'recovered' if cut else 'whole, left alone'}, {n} messages")
    if json_:
        typer.echo(json.dumps(results, indent=2))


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
    markdown: Annotated[
        Path | None,
        typer.Option(
            "--markdown",
            metavar="PATH",
            help="Also write the measured figures as a markdown table to PATH (e.g. docs/performance.md), "
            "headed by the command, the commit and the date.",
        ),
    ] = None,
    json_: JsonOpt = False,
) -> None:
    """Performance figures and ratios, measured side by side in one run (docs/performance.md)."""
    from tools.bench import BenchConfig, run_bench, to_markdown

    res = run_bench(BenchConfig(quick=quick), echo=None if json_ else lambda m: typer.echo(m, err=True))
    if markdown is not None:
        cmd = "ultraslow bench" + (" --quick" if quick else "") + f" --markdown {markdown}"
        try:
            markdown.parent.mkdir(parents=True, exist_ok=True)
            markdown.write_text(to_markdown(res, cmd))
        except OSError as exc:
            _fail(f"--markdown: cannot write {str(markdown)!r}: {exc.strerror}")
    if json_:
        typer.echo(json.dumps(res, indent=2))
        return
    for k, v in res.items():
        if not k.startswith("_"):
            typer.echo(f"{k:34s} {v}")


@app.command()
def replay(
    log: Annotated[Path, typer.Argument(help="A run folder of `ultraslow run`, or its controller log (run.mcap).")],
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
    log = _log_file(log, "LOG")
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
    logs: Annotated[
        list[Path],
        typer.Argument(help="Folders of `ultraslow collect` (or their run.mcap files), any number."),
    ],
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
    logs = [_log_file(p, "LOGS") for p in logs]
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
    n_verify: Annotated[int, typer.Option("--n-verify", help="Sampled states for the numeric verification "
                                          "(count, >= 100).")] = 4000,
    markdown: Annotated[Path | None, typer.Option(
        "--markdown", help="Also write the figures as a markdown page here (e.g. docs/certificate.md), headed by "
        "this command, the commit and the date, with each network's ADMM Frobenius curve as a PNG beside it.")] = None,
    family: Annotated[str | None, typer.Option(
        "--family", metavar="OFFSET_M,MASS_KG[,COM_M]",
        help="Certify jointly over a family of plants: the support line moved ±OFFSET_M [m] along and across, "
        "+MASS_KG [kg] at ±COM_M [m] (default 0.05) off the CoM; one Lyapunov function for every vertex. "
        "Default: the family the file records, if any.")] = None,
    store: Annotated[bool, typer.Option(
        "--store", help="Write the re-derived certificate (and --family) into the model file, weights untouched; "
        "refused unless it is accepted at the trained scales.")] = False,
    json_: JsonOpt = False,
) -> None:
    """Re-derive each network's Lyapunov/LMI certificate from its weights and stored plant alone.

    The certificate has a decay rate built into the LMI and is accepted when the rate recovered
    from (P, Λ) is at least half of it and every sampled state passes with the real network. The
    force-limited linear teacher is certified by the same rule for comparison. Exit code 0 only
    when every certificate is accepted at the scales it was trained for (no widened search) and
    agrees with the one stored in its file; 1 otherwise (text and --json alike).
    """
    from controller.nn_policy import ModelError
    from trainer.network import TrainError
    from trainer.pipeline import certify as do_certify

    if n_verify < 100:
        _fail(f"--n-verify: {n_verify} is too small; allowed: >= 100")
    from controller.main import SHIPPED_MODELS_DIR

    paths = [model] if model is not None else sorted(SHIPPED_MODELS_DIR.glob("*.npz"))
    if not paths:
        _fail(f"no MODEL given and no shipped networks in {SHIPPED_MODELS_DIR}")
    fam = None
    if family is not None:
        from trainer.certificate import CertificateError
        from trainer.family import FamilySpec

        parts = family.split(",")
        try:
            vals = [float(v) for v in parts]
            if len(vals) not in (2, 3):
                raise ValueError
            fam = FamilySpec(vals[0], (0.0, vals[1]), vals[2] if len(vals) == 3 else 0.05)
        except ValueError:
            _fail(f"--family: {family!r} is not OFFSET_M,MASS_KG[,COM_M] (numbers, e.g. 0.03,1)")
        except CertificateError as exc:
            _fail(f"--family: {exc}")
    results = {}
    for p in paths:
        say = None if json_ else (lambda m, p=p: typer.echo(f"  {p.stem}: {m}", err=True))
        try:
            results[str(p)] = do_certify(p, n_verify=n_verify, progress=say, joint_family=fam, store=store)
        except (ModelError, TrainError) as exc:
            _fail(str(exc))
    if json_:
        typer.echo(json.dumps(results if model is None else results[str(model)], indent=2))
    else:
        for p, r in results.items():
            _print_certificate(p, r)
    if markdown is not None:
        from tools.docs import write_doc
        from trainer.report import certificate_markdown

        markdown.parent.mkdir(parents=True, exist_ok=True)
        write_doc(markdown, "Certified regions of the networks", sys.argv[1:],
                  certificate_markdown(results, markdown.parent))
        if not json_:
            typer.echo(f"wrote {markdown}")
    if not all(r.get("ok") for r in results.values()):
        raise typer.Exit(1)


def _fmt_extent(ext: Any) -> str:
    if ext is None:
        return "-"
    e = [float(v) for v in ext]
    return (f"p {e[0] * 1e3:.0f}/{e[1] * 1e3:.0f}/{e[2] * 1e3:.0f} mm, v {e[3]:.2f}/{e[4]:.2f}/{e[5]:.2f} m/s, "
            f"R {e[6] * 1e3:.0f}/{e[7] * 1e3:.0f}/{e[8] * 1e3:.0f} mrad, w {e[9]:.2f}/{e[10]:.2f}/{e[11]:.2f} rad/s")


def _family_line(fam: dict) -> str:
    if fam.get("family"):
        f = fam["family"]
        return (f"certified: support line ±{f['support_line_offset_m'] * 100:.1f} cm, "
                f"+{f['added_mass_kg'][1]:g} kg at {f['com_offset_m'] * 100:.0f} cm")
    tried = fam.get("tried") or []
    if not tried:
        return fam.get("method", "not checked")
    last = tried[-1]
    worst = min(last["vertices"], key=lambda v: v["sigma_cert_per_s"] if v["sigma_cert_per_s"] is not None else -1e9)
    f = last["family"]
    return (f"none: even ±{f['support_line_offset_m'] * 100:.2g} cm / +{f['added_mass_kg'][1]:g} kg fails "
            f"({worst['name']}: {worst['why']}); the nominal plant only")


def _print_certificate(path: str, r: dict) -> None:
    """The text form of one ``trainer.pipeline.certify`` report."""
    t = r.get("teacher", {})
    c = r.get("comparison", {})
    m = r.get("matches_stored", {})
    s = r.get("search", {})
    verdict = "ACCEPTED" if r.get("feasible") else f"NOT ACCEPTED: {r.get('reason')}"
    lines = [
        f"{path} ({r.get('pair')}): {verdict}",
        f"  sigma_cert        {r.get('sigma_cert_per_s')} /s "
        f"(built in {r.get('roa_config', {}).get('sigma_per_s')} /s)",
        f"  lmi_min_eig       {r.get('lmi_min_eig')} (equilibrated, reported only)",
        f"  layer scales      {r.get('vbar_scales')} ({s.get('note', '')})",
        f"  verify            {r.get('verify')}",
        f"  extent (network)  {_fmt_extent(r.get('extent'))}",
        f"  extent (teacher)  {_fmt_extent(t.get('extent'))} ({'accepted' if t.get('feasible') else t.get('reason')})",
        f"  volume ratio      {c.get('volume_ratio_nn_over_teacher')} (network / force-limited teacher)",
        f"  matches stored    {m.get('agrees')} (log det diff {m.get('logdet_Q1_diff')}, P diff {m.get('P_rel_diff')})",
        f"  plant family      {_family_line(r.get('family') or {})}",
    ]
    typer.echo("\n".join(lines))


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
JobsOpt = Annotated[int, typer.Option("--jobs", help="Runs at a time (local pool threads or local Ray workers).")]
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


def _interrupted_line(name: str, noun: str, out_dir: Path, summary: dict[str, Any] | None) -> str:
    """What an interrupted campaign command says: how many runs finished (kept) and how many did not."""
    kept = out_dir / "runs"
    if summary is None:  # interrupted again while the runs were stopping: the counts are not known
        return (f"{name}: interrupted; finished {noun} are kept in {kept} (run it again with the same --out: "
                f"only the unfinished {noun} run again)")
    done, left = summary.get("runs", 0), summary.get("interrupted", 0)
    return (f"{name}: interrupted: {done} {noun} finished ({summary.get('ran', 0)} ran, {summary.get('reused', 0)} "
            f"reused), kept in {kept}; {left} did not finish (run it again with the same --out: only those run "
            "again)")


def _run_campaign(
    name: str,
    engine_args: tuple[str, int, str | None, int],
    json_: bool,
    total: int,
    run: Callable[[Any, Any, Any], dict[str, Any]],
    out_dir: Path,
    noun: str = "runs",
) -> dict[str, Any]:
    """The block every campaign command shares: the engine (``engine_args``: engine, jobs, address,
    retries; made before any output, so a bad option fails cleanly), a progress bar of ``total``
    runs, ``run(engine, progress, task)`` (the sweep itself, in the campaign folder ``out_dir``; its
    result), the engine closed at the end, and the campaign's summary on stderr.

    Ctrl-C: the runs stop (none is kept as finished), then the command says how many finished and
    exits 130; started again with the same --out, it runs only the others."""
    eng = _engine(*engine_args)
    with _sweep_progress(not json_) as prog:
        task = prog.add_task(name, total=total)
        try:
            try:
                res = run(eng, prog, task)
            finally:
                eng.close()  # waits for the runs still going (stopped, after Ctrl-C)
        except KeyboardInterrupt as exc:
            typer.echo(_interrupted_line(name, noun, out_dir, getattr(exc, "summary", None)), err=True)
            raise typer.Exit(130) from None
    _print_campaign(res.get("campaign") or {})
    return res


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
    survive: Annotated[
        str, typer.Option("--survive", help="What a survived trial is: robot (not fell, the hold completed) or "
                          "network (that, with no hand-over from the network to the teacher in the hold: the "
                          "network's own figure; --policy nn only). Choices: robot, network.")
    ] = "robot",
    set_: SetOpt = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Sweep folder (runs/<trial>-<hash>/, sweep.json, campaign.json); a folder of an earlier "
            "sweep is reused: finished trials are not run again. Default runs/sweep-push-<time>."
        ),
    ] = None,
    doc: DocOpt = None,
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
            rule=survive,
        )
        from tools.sweep import push_scenario

        push_scenario(cfg, dirs[0], max_force)  # a bad --set fails here, before any run
    except SweepError as exc:
        _fail(str(exc))
    per_dir = bisection_trials(max_force, tol)

    def run(eng: Any, prog: Any, task: Any) -> dict[str, Any]:
        counts: dict[str, int] = {}

        def start(d: str, f: float) -> None:
            prog.update(task, description=f"{d} {f:7.2f} N")

        def done(t: dict[str, Any]) -> None:
            counts[t["direction"]] = counts.get(t["direction"], 0) + 1
            prog.advance(task)
            verdict = "survived" if t["survived"] else "failed"
            prog.console.print(
                f"{t['direction']:8s} {t['force_n']:7.2f} N: fell {t['fell']}, two-leg hold {t['hold_s']:.2f} s, "
                f"hold completed {t['hold_completed']}"
                + (f", hand-overs {len(t['handoffs'])}" if policy == "nn" else "")
                + f" -> {verdict}{' (reused)' if t.get('reused') else ''}  "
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
        prog.update(task, completed=per_dir * len(dirs), description="sweep-push done")
        return res

    res = _run_campaign("sweep-push", (engine, jobs, address, retries), json_, per_dir * len(dirs), run,
                        out_dir, noun="trials")
    if doc is not None:
        from tools.docs import write_doc

        write_doc(doc, f"Push sweep: policy {policy}, pair {pair}", sys.argv[1:], format_push_result(res))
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
    doc: DocOpt = None,
    engine: EngineOpt = "local",
    address: AddressOpt = None,
    retries: RetriesOpt = 2,
    json_: JsonOpt = False,
) -> None:
    """Matrix of course runs (variants x policies): a markdown table of the metrics against the targets.

    Exit codes: 0 every run ran and met every target, 1 a run failed or missed a target, 2 bad arguments,
    130 interrupted.
    """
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

    def run(eng: Any, prog: Any, task: Any) -> dict[str, Any]:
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

        res = do_sweep(cfg, on_start=start, on_done=done, engine=eng)
        prog.update(task, description="sweep-gait done")
        return res

    res = _run_campaign("sweep-gait", (engine, jobs, address, retries), json_, n, run, out_dir)
    if doc is not None:
        from tools.docs import write_doc

        n_pass = sum(1 for r in res["rows"] if r.get("pass"))
        write_doc(doc, f"Gait sweep: the {scenario} course", sys.argv[1:],
                  res["table_md"] + f"\n\n{n_pass} of {len(res['rows'])} runs pass.")
    if json_:
        typer.echo(json.dumps(res, indent=2))
    else:
        typer.echo(res["table_md"])
        n_pass = sum(1 for r in res["rows"] if r["pass"])
        typer.echo(f"\n{n_pass} of {len(res['rows'])} runs pass; sweep.json, table.md: {out_dir}")
    raise typer.Exit(_sweep_exit_code(res["rows"]))


def _sweep_exit_code(rows: list[dict[str, Any]]) -> int:
    """0 only when every run of the sweep ran (exit 0) and met every target; else 1."""
    return 0 if rows and all(r.get("rc") == 0 and r.get("pass") for r in rows) else 1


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
    jobs: JobsOpt = 1,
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

    def run(eng: Any, prog: Any, task: Any) -> dict[str, Any]:
        def done(c: dict[str, Any]) -> None:
            prog.advance(task)
            verdict = "pass" if c["passed"] else "FAIL: " + ", ".join(c.get("why", []))
            prog.console.print(f"{cfg.x.key}={c['x']:g} {cfg.y.key}={c['y']:g}: {verdict}  ({c['run_dir']})",
                               soft_wrap=True, markup=False, highlight=False)

        return do_map(cfg, engine=eng, on_done=done)

    res = _run_campaign("sweep-map", (engine, jobs, address, retries), json_, len(cells), run, out_dir,
                        noun="cells")
    date = _time.strftime("%Y-%m-%d %H:%M UTC", _time.gmtime())
    (out_dir / "map.md").write_text(format_map_doc(res, command, commit, date, "map.png"))
    if doc is not None:
        doc.parent.mkdir(parents=True, exist_ok=True)
        png = doc.with_suffix(".png")
        shutil.copyfile(out_dir / "map.png", png)
        doc.write_text(format_map_doc(res, command, commit, date, png.name))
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
    jobs: JobsOpt = 1,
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

    def run(eng: Any, prog: Any, task: Any) -> dict[str, Any]:
        def done(r: dict[str, Any]) -> None:
            prog.advance(task)
            verdict = "complete" if r["pass"] else "FAIL: " + ", ".join(r["failed"])
            prog.console.print(f"{r['variant']}: {r['samples']} of {r['samples_expected']} samples, {verdict}  "
                               f"({r['log']})", soft_wrap=True, markup=False, highlight=False)

        return do_collect(specs, out_dir, engine=eng, on_done=done)

    res = _run_campaign("collect-many", (engine, jobs, address, retries), json_, len(specs), run, out_dir)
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
