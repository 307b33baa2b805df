"""``ultraslow bench``: performance figures measured side by side in one run.

Each figure says how it was measured (runs, warm-up, statistic). Ratios compare figures
taken in the same run on the same machine, since machines here are noisy. Nothing here is a
pass/fail test: targets are printed next to the figures.
"""

from __future__ import annotations

import json
import platform
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tools.docs import header


@dataclass(frozen=True)
class BenchConfig:
    quick: bool = False

    @property
    def sim_ticks(self) -> int:
        return 1000 if self.quick else 5000

    @property
    def stack_hold_s(self) -> float:
        return 0.5 if self.quick else 10.0

    @property
    def realtime_s(self) -> float:
        return 1.0 if self.quick else 60.0

    @property
    def rtt_n(self) -> int:
        return 200 if self.quick else 1000

    @property
    def step_n(self) -> int:
        return 300 if self.quick else 2000

    @property
    def collect_s(self) -> float:
        return 2.0 if self.quick else 20.0

    @property
    def pretrain_epochs(self) -> int:
        return 5 if self.quick else 30

    @property
    def admm_iters(self) -> int:
        return 1 if self.quick else 2

    @property
    def certify_scales(self) -> list[tuple[float, float]]:
        """Layer scales (s1, s2) of the certificate solves (quick: one SDP)."""
        return [(0.0177, 0.00625)] if self.quick else [(0.0177, 0.00625), (0.0125, 0.0044)]


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def machine() -> dict[str, Any]:
    import os

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}


# ---- simulator alone ------------------------------------------------------------------
def bench_sim(cfg: BenchConfig) -> dict[str, Any]:
    """The simulator core standing under PD: state, encode, decode command, physics."""
    from go2 import wire
    from go2.constants import CONTROL_DT, HOME_Q, N_MOTORS
    from go2.scenario import load_scenario
    from sim_server.sim import Go2Sim

    sim = Go2Sim(load_scenario("flat"))
    z = np.zeros(N_MOTORS)
    kp, kd = np.full(N_MOTORS, 60.0), np.full(N_MOTORS, 2.0)

    def tick(i: int) -> None:
        st = sim.state()
        wire.encode_state(st)
        cmd = wire.decode_command(wire.encode_command(wire.Command(i, st.seq, HOME_Q, z, kp, kd, z)))
        sim.apply_command(cmd)
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()

    warm = 250
    for i in range(warm):
        tick(i)
    t0 = time.perf_counter()
    for i in range(cfg.sim_ticks):
        tick(warm + i)
    wall = time.perf_counter() - t0
    height = sim.truth()["base_pos"][2]
    return {
        "sim_rtf": cfg.sim_ticks * CONTROL_DT / wall,
        "_sim_rtf": {
            "how": f"in-process Go2Sim, flat, standing under joint PD (kp 60, kd 2), {cfg.sim_ticks} ticks of 2 ms "
            f"(10 physics steps of 0.2 ms each) after {warm} warm-up ticks, incl. state/command codec",
            "base_height_m": height,
            "target": ">= 5",
        },
    }


# ---- transports -------------------------------------------------------------------------
def bench_rtt(cfg: BenchConfig) -> dict[str, Any]:
    import os

    from go2.procinfo import IO_THREAD_PRIORITY
    from go2.transport import LinkConfig, measure_rtt
    from tools.run import free_multicast_channel, free_tcp_endpoint

    out: dict[str, Any] = {}

    def zenoh_cfg(io_priority: int) -> LinkConfig:
        ep = free_tcp_endpoint()
        return LinkConfig(transport="zenoh", sim_listen=(ep,), connect=(ep,), io_priority=io_priority)

    z = measure_rtt(zenoh_cfg(IO_THREAD_PRIORITY), cfg.rtt_n)
    ep2 = free_tcp_endpoint()
    c = measure_rtt(
        LinkConfig(
            transport="can",
            sim_listen=(ep2,),
            connect=(ep2,),
            can_interface="auto",
            can_channel=free_multicast_channel(),
            can_port=43000 + (int(time.time()) % 2000),
        ),
        cfg.rtt_n,
    )
    for name, r in (("zenoh", z), ("can", c)):
        out[f"{name}_rtt_us_p50"] = r["p50_us"]
        out[f"{name}_rtt_us_p99"] = r["p99_us"]
        out[f"_{name}_rtt"] = {
            "how": f"{r['n']} round trips, 224-byte command -> 288-byte state echo in a second process, "
            f"no work; interface {r.get('interface')}; lost {r.get('lost')}; "
            f"I/O threads {r['io_threads'].get('policy')}",
        }
    # On a busy machine (one spinning process per core, as in a control run on two cores), the
    # same round trip with both processes' Zenoh I/O threads under the normal scheduler and under
    # SCHED_FIFO, one after the other in this run.
    n_load = os.cpu_count() or 2
    normal = measure_rtt(zenoh_cfg(0), cfg.rtt_n, load_procs=n_load)
    fifo = measure_rtt(zenoh_cfg(IO_THREAD_PRIORITY), cfg.rtt_n, load_procs=n_load)
    for q in ("p50", "p90", "p99"):
        out[f"zenoh_loaded_rtt_us_{q}"] = fifo[f"{q}_us"]
        out[f"zenoh_loaded_rtt_us_{q}_io_normal"] = normal[f"{q}_us"]
        out[f"zenoh_loaded_rtt_{q}_ratio_io_fifo_over_normal"] = fifo[f"{q}_us"] / normal[f"{q}_us"]
    out["_zenoh_loaded_rtt"] = {
        "how": f"{cfg.rtt_n} round trips each while {n_load} processes spin (every core busy); "
        f"I/O threads normal, then SCHED_FIFO {IO_THREAD_PRIORITY} "
        f"({fifo['io_threads'].get('policy')}; {fifo['io_threads'].get('error') or 'granted'}); "
        f"lost {normal['lost']} / {fifo['lost']}",
    }
    return out


# ---- whole stack --------------------------------------------------------------------------
def _stack_run(policy: str, clock: str, hold_s: float, out: Path) -> dict[str, Any]:
    from go2.scenario import load_scenario
    from tools.run import RunOptions, launch

    settle = 1.0
    sc = load_scenario(
        "balance",
        [f"gait.settle_s={settle}", f"gait.hold_s={hold_s}", "gait.pairs=[rflh]", "pushes=[]"],
    )
    duration = 2.0 + settle + 4.0 + hold_s
    rep, rc = launch(RunOptions(scenario=sc, policy=policy, clock=clock, duration_s=duration, out_dir=out, plots=False))
    sim_sum = json.loads((out / "sim_summary.json").read_text())
    ctl_sum = json.loads((out / "controller_summary.json").read_text())
    return {"report": rep, "rc": rc, "sim": sim_sum, "ctl": ctl_sum}


def bench_stack(cfg: BenchConfig, policies: list[str], tmp: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pol in policies:
        r = _stack_run(pol, "lockstep", cfg.stack_hold_s, tmp / f"lockstep-{pol}")
        rep = r["report"]
        out[f"stack_lockstep_rtf_{pol}"] = rep["realtime_factor"]
        out[f"tick_latency_us_p50_{pol}"] = r["ctl"]["tick_latency_us_p50"]
        out[f"tick_latency_us_p99_{pol}"] = r["ctl"]["tick_latency_us_p99"]
        out[f"controller_rss_mb_{pol}"] = r["ctl"].get("peak_rss_mb")
        out["sim_rss_mb"] = max(out.get("sim_rss_mb", 0.0), r["sim"].get("peak_rss_mb", 0.0))
        out[f"controller_cpu_us_per_tick_{pol}"] = r["ctl"]["process_cpu_us_per_tick"]
        out[f"sim_cpu_us_per_tick_{pol}"] = r["sim"]["process_cpu_us_per_tick"]
        # The log writer processes (the controller's run.mcap, the simulator's truth.mcap), apart.
        for who, summ in (("controller", r["ctl"]), ("sim", r["sim"])):
            lw = summ.get("log_writer") or {}
            ticks = summ.get("ticks") or 0
            if lw.get("cpu_s") is not None and ticks:
                out[f"{who}_log_writer_cpu_us_per_tick_{pol}"] = lw["cpu_s"] / ticks * 1e6
        out[f"_stack_lockstep_{pol}"] = {
            "how": f"`ultraslow run --scenario balance --policy {pol}` (one diagonal, {cfg.stack_hold_s} s hold) in "
            "lockstep over Zenoh, two OS processes; rtf = simulated s / sim-process wall s; latency = state "
            "received to command sent in the controller, every tick",
            "fell": rep["fell"],
            "exit_code": r["rc"],
            # Where the controller thread's state-to-command CPU went in the live run (medians, µs).
            "tick_cpu_split_us_p50": r["ctl"].get("tick_cpu_split_us_p50"),
        }
    if policies:
        out["tick_latency_us_p50"] = out[f"tick_latency_us_p50_{policies[-1]}"]
        out["tick_latency_us_p99"] = out[f"tick_latency_us_p99_{policies[-1]}"]
        out["controller_rss_mb"] = max(out[f"controller_rss_mb_{p}"] or 0.0 for p in policies)
        last = policies[-1]
        out["controller_cpu_us_per_tick"] = out[f"controller_cpu_us_per_tick_{last}"]
        out["sim_cpu_us_per_tick"] = out[f"sim_cpu_us_per_tick_{last}"]
        out["_process_cpu"] = {
            "how": f"the lockstep {last} run above, logs on: each process's CPU time (all its threads; "
            "time.process_time) from its first state/command to its last, divided by its ticks; the log "
            "writer processes apart: "
            + ", ".join(f"{k} {v:.0f}" for k, v in out.items() if "_log_writer_cpu_us_per_tick_" in k),
            "target": "controller <= 600, simulator <= 1000",
        }
    return out


def host_yardstick(n: int = 300_000) -> float:
    """Seconds of a fixed pure-Python loop (integer and float arithmetic, a list append): how fast
    this host runs plain Python right now, to read the figures measured beside it."""
    t0 = time.perf_counter()
    acc: list[float] = []
    x = 0.0
    for i in range(n):
        x = x * 0.5 + (i % 7) * 1.25
        if i % 1000 == 0:
            acc.append(x)
    return time.perf_counter() - t0


def bench_tick(policies: list[str], tmp: Path) -> dict[str, Any]:
    """The state-to-command path's CPU time per tick in process: each lockstep log of
    :func:`bench_stack` replayed through a fresh controller of its policy (``ultraslow replay``:
    decode state -> step_command -> encode command, the thread's CPU time), four-leg and two-leg
    ticks apart; the headline keys are the worst of the four groups."""
    from tools.replay import replay

    out: dict[str, Any] = {}
    groups: dict[str, dict[str, float]] = {}
    diffs: dict[str, float] = {}
    for pol in policies:
        res = replay(tmp / f"lockstep-{pol}" / "run.mcap")
        diffs[pol] = max(res.max_abs_diff.values())
        for name, us in res.cpu_by_mode().items():
            key = f"{pol}_{name}"
            groups[key] = {"p50": _pct(us, 50), "p99": _pct(us, 99), "max": float(us.max()), "ticks": len(us)}
            out[f"step_cpu_us_p50_{key}"] = groups[key]["p50"]
            out[f"step_cpu_us_p99_{key}"] = groups[key]["p99"]
    if not groups:
        raise RuntimeError("bench: the replayed logs hold no four-leg or two-leg tick")
    out["step_cpu_us_p50"] = max(g["p50"] for g in groups.values())
    out["step_cpu_us_p99"] = max(g["p99"] for g in groups.values())
    out["_step_cpu"] = {
        "how": "`ultraslow replay` of each lockstep log above in this process: per tick the thread's CPU time "
        "from the state's bytes to the command's bytes (decode, Controller.step_command, encode); the work after "
        "the command (after_command, take_log) untimed; headline = worst over "
        + ", ".join(f"{k} ({g['ticks']} ticks)" for k, g in groups.items()),
        "groups": groups,
        "replay_max_abs_diff": diffs,
        "target": "p50 <= 300, p99 <= 700",
    }
    return out


def bench_realtime(cfg: BenchConfig, policy: str, tmp: Path) -> dict[str, Any]:
    r = _stack_run(policy, "realtime", cfg.realtime_s, tmp / f"realtime-{policy}")
    rep = r["report"]
    return {
        "realtime_deadline_miss_rate": rep["deadline_miss_rate"],
        "_realtime_deadline_miss_rate": {
            "how": f"`ultraslow run --clock realtime --policy {policy}`, {cfg.realtime_s} s two-leg hold; a miss is a "
            "2 ms tick whose applied command did not answer the state just published",
            "fell": rep["fell"],
            "ticks": r["sim"]["ticks"],
            "target": "<= 0.001",
            # What the host gave the run: the physics alone and the controller's own CPU time per tick.
            "sim_physics_us_p50": rep["sim_physics_us_p50"],
            "sim_physics_us_p99": rep["sim_physics_us_p99"],
            "tick_cpu_us_p50": rep["tick_cpu_us_p50"],
            "tick_cpu_us_p99": rep["tick_cpu_us_p99"],
        },
    }


def _timeit(fn: Callable[[int], Any], n: int, warm: int = 50) -> np.ndarray:
    for i in range(warm):
        fn(i)
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - t0
    return out * 1e6


SHIPPED_MODELS = Path(__file__).resolve().parents[1] / "controller" / "models"


def available_policies() -> list[str]:
    """vbl always; nn when both shipped networks exist."""
    have_nn = all((SHIPPED_MODELS / f"{p}.npz").is_file() for p in ("lfrh", "rflh"))
    return ["vbl", "nn"] if have_nn else ["vbl"]


def _collect(tmp: Path, seconds: float, settle_s: float | None = None) -> Path:
    """A short teacher collect run on rflh: the recorded inputs of the step benchmarks
    (settle_s: the four-leg settles' length [s], the scenario's when None)."""
    import subprocess
    import sys

    out = tmp / "collect"
    cmd = [
        sys.executable,
        "-m",
        "tools.cli",
        "collect",
        "--pair",
        "rflh",
        "--duration",
        str(seconds),
        "--out",
        str(out),
        "--no-plots",
    ]
    if settle_s is not None:
        cmd += ["--set", f"gait.settle_s={settle_s}"]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"bench: collect failed ({res.returncode}): {res.stdout[-400:]} {res.stderr[-400:]}")
    return out / "run.mcap"


@dataclass(frozen=True)
class BenchData:
    """What the step and trainer benchmarks run on (:func:`recorded_data`, :func:`synthetic_data`).

    inputs: two-leg inputs (e (12,), mass [kg], inertia (3, 3) [kg m²], r (2, 3) [m], u_d (2, 3)
    [N]) of the step benchmark; x, y, x_val, y_val: training samples in network coordinates
    (x = e / e_scale, y = δu / du_scale); A_d, B_d: the nominal model; start: ADMM start weights
    (None: pre-train on x, y); what: where it all comes from.
    """

    pair: str
    inputs: list[tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]]
    x: np.ndarray
    y: np.ndarray
    x_val: np.ndarray
    y_val: np.ndarray
    A_d: np.ndarray
    B_d: np.ndarray
    u_d: np.ndarray  # (6,) [N] the nominal model's reference forces
    e_scale: np.ndarray
    du_scale: np.ndarray
    start: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    what: str


def recorded_data(cfg: BenchConfig, log: Path) -> BenchData:
    """The full bench's data: a teacher collect log (recorded inputs, its dataset, pre-training)."""
    from go2.mcaplog import read_topics
    from trainer.dataset import load_dataset

    logs = read_topics(log, ["/dataset/model", "/dataset/sample"])
    models = {m["segment"]: m for _, m in logs["/dataset/model"]}
    samples = [m for _, m in logs["/dataset/sample"] if m["segment"] in models]
    if not samples:
        raise RuntimeError(f"bench: {log} holds no dataset samples")
    rng = np.random.default_rng(0)
    pick = [samples[i] for i in rng.integers(0, len(samples), cfg.step_n)]
    inputs = []
    for smp in pick:
        m = models[smp["segment"]]
        inputs.append((
            np.asarray(smp["e"]), float(m["mass"]), np.asarray(m["inertia"]).reshape(3, 3),
            np.asarray(m["r"]).reshape(2, 3), np.asarray(m["u_d"]).reshape(2, 3),
        ))
    pair = pick[0]["pair"]
    ds = load_dataset([log], pair)
    n = min(2000, len(ds.x_train))
    return BenchData(
        pair=pair, inputs=inputs, x=ds.x_train[:n], y=ds.y_train[:n], x_val=ds.x_val, y_val=ds.y_val,
        A_d=ds.nominal.A_d, B_d=ds.nominal.B_d, u_d=ds.nominal.u_d, e_scale=ds.e_scale, du_scale=ds.du_scale,
        start=None,
        what=f"recorded two-leg inputs and {n} dataset samples of a teacher collect log ({pair})",
    )


def synthetic_data(cfg: BenchConfig, model_file: Path, n_train: int = 2000, n_val: int = 300) -> BenchData:
    """The quick bench's data, without a collect run: the shipped network's nominal plant (its
    model file's ``nominal_model``), errors drawn uniformly within 0.3 % of the Table I box (recorded
    two-leg errors: 99th percentiles 0.06-0.8 % of it), and as
    targets the teacher's unconstrained two-foot answer δu = −R⁻¹BᵀP e (continuous Riccati on
    that plant, the teacher's weights); the ADMM starts from the shipped weights. The timed work
    (Riccati, QP, forward pass, Adam, the SDPs) is the full bench's; only its inputs differ."""
    from controller.nn_policy import load_model
    from go2.constants import SAFETY_BOX
    from trainer.pipeline import teacher_gain

    net, _c, meta = load_model(model_file)
    nm = meta["nominal_model"]
    mass, inertia = float(nm["mass"]), np.asarray(nm["inertia"], dtype=float).reshape(3, 3)
    r, u_d = np.asarray(nm["r_feet_world"], dtype=float).reshape(2, 3), np.asarray(nm["u_d"], dtype=float).reshape(2, 3)
    A, B = np.asarray(nm["A"], dtype=float).reshape(12, 12), np.asarray(nm["B"], dtype=float).reshape(12, 6)
    K = teacher_gain(A, B)
    rng = np.random.default_rng(0)
    e = rng.uniform(-0.003, 0.003, (max(cfg.step_n, n_train) + n_val, 12)) * SAFETY_BOX
    y_all = -(e @ K.T) / net.du_scale
    x_all = e / net.e_scale
    return BenchData(
        pair=str(meta["pair"]),
        inputs=[(e[i], mass, inertia, r, u_d) for i in range(cfg.step_n)],
        x=x_all[:n_train], y=y_all[:n_train], x_val=x_all[-n_val:], y_val=y_all[-n_val:],
        A_d=np.asarray(nm["A_d"], dtype=float).reshape(12, 12), B_d=np.asarray(nm["B_d"], dtype=float).reshape(12, 6),
        u_d=np.asarray(nm["u_d"], dtype=float).reshape(6),
        e_scale=net.e_scale, du_scale=net.du_scale, start=(net.W1, net.W2, net.W3),
        what=f"synthetic (quick): the nominal plant of {model_file.name}, e uniform within 0.3 % of the Table I box, "
        f"targets the teacher's unconstrained LQR answer; {n_train} samples, ADMM from the shipped weights",
    )


def bench_steps(cfg: BenchConfig, data: BenchData) -> dict[str, Any]:
    """Network step vs the teacher's full optimal step on the same inputs (in process)."""
    from controller.force_qp import ForceQP, ForceQPConfig
    from controller.nn_policy import TanhPolicy, load_model
    from controller.vbl import lqr_weights, riccati, vbl_matrices
    from go2.constants import PAIRS, leg_index

    pair, inputs = data.pair, data.inputs
    stance = np.zeros(4, dtype=bool)
    for leg in PAIRS[pair]:
        stance[leg_index(leg)] = True
    model_file = SHIPPED_MODELS / f"{pair}.npz"
    if model_file.is_file():
        net, _, _ = load_model(model_file)
        net_note = f"shipped network {model_file.name}"
    else:
        r = np.random.default_rng(1)
        net = TanhPolicy(r.normal(0, 0.3, (10, 12)), r.normal(0, 0.3, (10, 10)), r.normal(0, 0.3, (6, 10)))
        net_note = "random weights (no shipped network yet; timing does not depend on the weights)"
    Q, R = lqr_weights(2)
    qp = ForceQP(ForceQPConfig())
    eye = np.eye(3)
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def full(i: int) -> None:
        e, mass, inertia, r, u_d = inputs[i % len(inputs)]
        A, B = vbl_matrices(mass, inertia, eye, r, u_d)
        P = riccati(A, B, Q, R)
        res = qp.solve(e, P, B, u_d, stance)
        cache[i % len(inputs)] = (P, B)
        if not res.ok:
            raise RuntimeError(f"bench: teacher QP failed on a benchmark input: {res.status}")

    def cached(i: int) -> None:
        e, _m, _I, _r, u_d = inputs[i % len(inputs)]
        P, B = cache[i % len(inputs)]
        qp.solve(e, P, B, u_d, stance)

    def nn(i: int) -> None:
        net(inputs[i % len(inputs)][0])

    n = len(inputs)
    t_full = _timeit(full, n, warm=min(20, n))
    t_cached = _timeit(cached, n)
    t_nn = _timeit(nn, n)
    out: dict[str, Any] = {
        "nn_step_us": float(np.median(t_nn)),
        "vbl_qp_step_us": float(np.median(t_full)),
        "vbl_qp_cached_step_us": float(np.median(t_cached)),
    }
    out["nn_vs_qp_speedup"] = out["vbl_qp_step_us"] / out["nn_step_us"]
    out["nn_vs_qp_cached_speedup"] = out["vbl_qp_cached_step_us"] / out["nn_step_us"]
    out["_steps"] = {
        "how": f"in process, one thread, {n} two-leg inputs ({pair}): {data.what}; "
        "full teacher step = vbl_matrices at the input's r, u_d + continuous Riccati + OSQP force QP; "
        "cached = the QP alone with P cached; nn = the 12-10-10-6 numpy forward pass; medians, "
        f"p99 full/cached/nn = {_pct(t_full, 99):.0f}/{_pct(t_cached, 99):.0f}/{_pct(t_nn, 99):.1f} us; {net_note}",
        "target": "nn_vs_qp_speedup >= 100",
    }
    return out


def bench_trainer(cfg: BenchConfig, data: BenchData) -> dict[str, Any]:
    """ADMM macro-iterations and one certificate on a fixed small dataset."""
    from controller.nn_policy import TanhPolicy, load_model
    from go2.constants import SAFETY_BOX
    from trainer.admm import AdmmConfig, admm_train
    from trainer.network import PretrainConfig, pretrain
    from trainer.roa import Plant, RoaConfig, certify_network, policy_problem, quiet

    x, y = data.x, data.y
    k = cfg.admm_iters
    roa = RoaConfig(n_verify=300 if cfg.quick else 1000)
    shipped = SHIPPED_MODELS / "rflh.npz"
    scales = cfg.certify_scales
    if shipped.is_file():  # the layer scales the shipped network was trained and certified at
        stored = (load_model(shipped)[2].get("certify") or {}).get("vbar_scales")
        if stored:
            scales = [tuple(float(v) for v in sc) for sc in stored]
    acfg = AdmmConfig(epochs=10 if cfg.quick else 100, max_iter=k, min_iter=k, scales=scales[0],
                      roa=roa, final_certificate=False)
    if data.start is None:
        w, _hist = pretrain(x, y, PretrainConfig(epochs=cfg.pretrain_epochs, patience=10))
        start_note = f"{cfg.pretrain_epochs} pre-training epochs"
    else:
        w, start_note = data.start, "the given weights"
    plants = [Plant(data.A_d, data.B_d, data.u_d)]
    res = quiet(admm_train, plants, x, y, data.x_val, data.y_val, w, acfg, e_scale=data.e_scale,
                du_scale=data.du_scale, box=SAFETY_BOX)
    per_iter = [float(row["seconds"]) for row in res.log]
    sdp = ", ".join(
        f"{row['status']} ({row['solver']}, {row.get('sdp_solves', 1)} solve(s), {row['sdp_seconds']:.1f} s)"
        for row in res.log
    )
    # certify_s: the certificate of the shipped rflh network (the one a user re-derives) at its
    # layer scales on its nominal plant, so the figure is a real SDP solve with verification.
    if shipped.is_file():
        pol, _c, meta = load_model(shipped)
        nm = meta["nominal_model"]
        cplants = [Plant(np.asarray(nm["A_d"]).reshape(12, 12), np.asarray(nm["B_d"]).reshape(12, 6),
                         np.asarray(nm["u_d"], dtype=float).reshape(6))]
        what = "the shipped rflh network"
    else:
        pol = TanhPolicy(*res.weights, e_scale=data.e_scale, du_scale=data.du_scale)
        cplants = plants
        what = "the bench's own network"
    t0 = time.perf_counter()
    cert = quiet(certify_network, policy_problem(pol, cplants, roa, SAFETY_BOX), scales, False)
    certify_s = time.perf_counter() - t0
    return {
        "phase2_macro_iter_s": float(np.median(per_iter)) if per_iter else float("nan"),
        "certify_s": certify_s,
        "_trainer": {
            "how": f"{data.what}; start: {start_note}, {acfg.epochs} full-batch Adam epochs per macro-iteration, "
            f"{k} macro-iteration(s) (median of their seconds, Adam + (Q, L) SDP; SDP steps: {sdp}; the initial "
            f"certificate and (Q, L) step, not counted, {res.init.get('seconds', float('nan')):.1f} s); certify = "
            f"certify_network of {what} on its nominal plant at (s1, s2) {scales} incl. verification; accepted: "
            f"{cert.feasible} ({cert.reason or cert.status})",
            "target": "<= 5 s (paper: ~20 s in MATLAB)",
        },
    }


def run_bench(cfg: BenchConfig, echo: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Every figure of the performance issue, measured in this one run."""
    res: dict[str, Any] = {"machine": machine(), "quick": cfg.quick}
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ultraslow-bench-") as td:
        tmp = Path(td)
        stages: list[tuple[str, Callable[[], dict[str, Any]]]] = [
            ("simulator", lambda: bench_sim(cfg)),
            ("transports", lambda: bench_rtt(cfg)),
            ("stack", lambda: bench_stack(cfg, available_policies(), tmp)),
            ("tick", lambda: bench_tick(available_policies(), tmp)),
            ("realtime", lambda: bench_realtime(cfg, available_policies()[-1], tmp)),
        ]
        data: list[BenchData] = []
        quick_model = SHIPPED_MODELS / "rflh.npz"
        if cfg.quick and quick_model.is_file():
            # Quick (CI): no collect run (its 13 s of wall time); the inputs are synthetic.
            def synthetic() -> dict[str, Any]:
                data.append(synthetic_data(cfg, quick_model))
                return {}

            stages.append(("data", synthetic))
        else:
            def collect() -> dict[str, Any]:
                log = _collect(tmp, cfg.collect_s, 1.0 if cfg.quick else None)
                data.append(recorded_data(cfg, log))
                return {"_collect_log": str(log)}

            stages.append(("collect", collect))
        stages += [("steps", lambda: bench_steps(cfg, data[0])), ("trainer", lambda: bench_trainer(cfg, data[0]))]
        yard: dict[str, float] = {}
        for name, fn in stages:
            yard[name] = host_yardstick()  # before each stage: the host's speed in that spell
            t0 = time.perf_counter()
            if echo:
                echo(f"bench: {name} ...")
            res.update(fn())
            res[f"_stage_s_{name}"] = time.perf_counter() - t0
    res["host_yardstick_s"] = float(np.median(list(yard.values())))
    res["_host_yardstick"] = {
        "how": "a fixed pure-Python loop (300 000 iterations of float and integer arithmetic), timed before each "
        "stage; the key is the median, per stage in `stages`: a figure from a slow spell shows as a larger yardstick",
        "stages": yard,
    }
    res["bench_s"] = time.perf_counter() - t_all
    return res


#: Keys of the markdown table, in its order (those present in the result).
MARKDOWN_KEYS = (
    "step_cpu_us_p50", "step_cpu_us_p99", "controller_cpu_us_per_tick", "sim_cpu_us_per_tick",
    "stack_lockstep_rtf_nn", "stack_lockstep_rtf_vbl", "realtime_deadline_miss_rate", "host_yardstick_s",
    "tick_latency_us_p50", "tick_latency_us_p99", "sim_rtf", "zenoh_rtt_us_p50", "zenoh_rtt_us_p99",
    "can_rtt_us_p50", "can_rtt_us_p99", "nn_step_us", "vbl_qp_step_us", "nn_vs_qp_speedup",
    "phase2_macro_iter_s", "certify_s", "controller_rss_mb", "sim_rss_mb",
)


def _how_of(res: dict[str, Any], key: str) -> dict[str, Any]:
    """The ``_...`` entry that explains ``key`` (its ``how`` and ``target``)."""
    names = {
        "step_cpu_us_p50": "_step_cpu", "step_cpu_us_p99": "_step_cpu",
        "controller_cpu_us_per_tick": "_process_cpu", "sim_cpu_us_per_tick": "_process_cpu",
        "realtime_deadline_miss_rate": "_realtime_deadline_miss_rate", "host_yardstick_s": "_host_yardstick",
        "sim_rtf": "_sim_rtf", "nn_step_us": "_steps", "vbl_qp_step_us": "_steps", "nn_vs_qp_speedup": "_steps",
        "phase2_macro_iter_s": "_trainer", "certify_s": "_trainer",
    }
    name = names.get(key)
    if name is None:
        for pre in ("stack_lockstep_", "tick_latency_"):
            if key.startswith(pre):
                pol = key.rsplit("_", 1)[-1]
                if pol in ("p50", "p99"):  # the headline latency: that of the last policy run
                    runs = [k for k in res if k.startswith("_stack_lockstep_")]
                    name = runs[-1] if runs else None
                else:
                    name = f"_stack_lockstep_{pol}"
        for t in ("zenoh", "can"):
            if key.startswith(f"{t}_rtt"):
                name = f"_{t}_rtt"
    v = res.get(name or "", {})
    return v if isinstance(v, dict) else {}


def to_markdown(res: dict[str, Any], command: str) -> str:
    """The measured table of a bench result, headed by the command, the commit and the date."""
    m = res.get("machine", {})
    lines = [
        header("Performance", command.split()[1:]).rstrip("\n"),
        "",
        f"{m.get('cpu', '?')}, {m.get('cores', '?')} cores, Python {m.get('python', '?')}"
        f"{', quick (indicative only)' if res.get('quick') else ''}. "
        f"Host yardstick {res.get('host_yardstick_s', float('nan')):.4f} s (a larger one: a slower spell).",
        "",
        "| key | value | target | how it was measured |",
        "|---|---|---|---|",
    ]
    for k in MARKDOWN_KEYS:
        if k not in res:
            continue
        v = res[k]
        val = f"{v:.4g}" if isinstance(v, float) else str(v)
        how = _how_of(res, k)
        text = str(how.get("how", "")).replace("|", "/").replace("\n", " ")
        lines.append(f"| `{k}` | {val} | {how.get('target', '')} | {text} |")
    groups = res.get("_step_cpu", {}).get("groups", {})
    if groups:
        lines += ["", "State to command, CPU per tick in process [µs]:", "",
                  "| policy, support | ticks | p50 | p99 | max |", "|---|---|---|---|---|"]
        for g, v in groups.items():
            lines.append(f"| {g} | {v['ticks']} | {v['p50']:.0f} | {v['p99']:.0f} | {v['max']:.0f} |")
    return "\n".join(lines) + "\n"

