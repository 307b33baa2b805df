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
    def certify_scales(self) -> tuple[float, ...]:
        """v-bar scales of the certificate search (quick: the first only, one SDP search)."""
        return (0.0055,) if self.quick else (0.0055, 0.0028, 0.0014)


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
    from go2.transport import LinkConfig, measure_rtt
    from tools.run import free_multicast_channel, free_tcp_endpoint

    out: dict[str, Any] = {}
    ep = free_tcp_endpoint()
    z = measure_rtt(LinkConfig(transport="zenoh", sim_listen=(ep,), connect=(ep,)), cfg.rtt_n)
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
            f"no work; interface {r.get('interface')}; lost {r.get('lost')}",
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
        out[f"_stack_lockstep_{pol}"] = {
            "how": f"`ultraslow run --scenario balance --policy {pol}` (one diagonal, {cfg.stack_hold_s} s hold) in "
            "lockstep over Zenoh, two OS processes; rtf = simulated s / sim-process wall s; latency = state "
            "received to command sent in the controller, every tick",
            "fell": rep["fell"],
            "exit_code": r["rc"],
        }
    if policies:
        out["tick_latency_us_p50"] = out[f"tick_latency_us_p50_{policies[-1]}"]
        out["tick_latency_us_p99"] = out[f"tick_latency_us_p99_{policies[-1]}"]
        out["controller_rss_mb"] = max(out[f"controller_rss_mb_{p}"] or 0.0 for p in policies)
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


def bench_steps(cfg: BenchConfig, log: Path) -> dict[str, Any]:
    """Network step vs the teacher's full optimal step on the same recorded inputs (in process)."""
    from controller.force_qp import ForceQP, ForceQPConfig
    from controller.nn_policy import TanhPolicy, load_model
    from controller.vbl import lqr_weights, riccati, vbl_matrices
    from go2.constants import PAIRS, leg_index
    from go2.mcaplog import read_topics

    logs = read_topics(log, ["/dataset/model", "/dataset/sample"])
    models = {m["segment"]: m for _, m in logs["/dataset/model"]}
    samples = [m for _, m in logs["/dataset/sample"] if m["segment"] in models]
    if not samples:
        raise RuntimeError(f"bench: {log} holds no dataset samples")
    rng = np.random.default_rng(0)
    pick = [samples[i] for i in rng.integers(0, len(samples), cfg.step_n)]
    pair = pick[0]["pair"]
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
    inputs = []
    for smp in pick:
        m = models[smp["segment"]]
        inputs.append(
            (
                np.asarray(smp["e"]),
                float(m["mass"]),
                np.asarray(m["inertia"]).reshape(3, 3),
                np.asarray(m["r"]).reshape(2, 3),
                np.asarray(m["u_d"]).reshape(2, 3),
            )
        )
    eye = np.eye(3)
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def full(i: int) -> None:
        e, mass, inertia, r, u_d = inputs[i % len(inputs)]
        A, B = vbl_matrices(mass, inertia, eye, r, u_d)
        P = riccati(A, B, Q, R)
        res = qp.solve(e, P, B, u_d, stance)
        cache[i % len(inputs)] = (P, B)
        if not res.ok:
            raise RuntimeError(f"bench: teacher QP failed on a recorded input: {res.status}")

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
    out = {
        "nn_step_us": float(np.median(t_nn)),
        "vbl_qp_step_us": float(np.median(t_full)),
        "vbl_qp_cached_step_us": float(np.median(t_cached)),
    }
    out["nn_vs_qp_speedup"] = out["vbl_qp_step_us"] / out["nn_step_us"]
    out["nn_vs_qp_cached_speedup"] = out["vbl_qp_cached_step_us"] / out["nn_step_us"]
    out["_steps"] = {
        "how": f"in process, one thread, {n} recorded two-leg inputs ({pair}) from a teacher collect log; "
        "full teacher step = vbl_matrices at the recorded r, u_d + continuous Riccati + OSQP force QP; "
        "cached = the QP alone with P cached; nn = the 12-10-10-6 numpy forward pass; medians, "
        f"p99 full/cached/nn = {_pct(t_full, 99):.0f}/{_pct(t_cached, 99):.0f}/{_pct(t_nn, 99):.1f} us; {net_note}",
        "target": "nn_vs_qp_speedup >= 100",
    }
    return out


def bench_trainer(cfg: BenchConfig, log: Path) -> dict[str, Any]:
    """One ADMM macro-iteration and one certificate on a fixed small dataset."""
    from controller.nn_policy import TanhPolicy, load_model
    from trainer.admm import AdmmConfig, admm_train
    from trainer.certificate import solve_certificate
    from trainer.dataset import load_dataset
    from trainer.network import PretrainConfig, pretrain

    ds = load_dataset([log], "rflh")
    n = min(2000, len(ds.x_train))
    x, y = ds.x_train[:n], ds.y_train[:n]
    k = cfg.admm_iters
    acfg = AdmmConfig(epochs=10, max_iter=k, min_iter=k, vbar_scale=0.125, final_certificate=False)
    shipped = SHIPPED_MODELS / "rflh.npz"
    if cfg.quick and shipped.is_file():
        # Quick (CI): the macro-iteration starts from the shipped rflh network on its own nominal
        # model, a certified point, so the initial (Q, L) step starts from a solved certificate SDP
        # instead of a few-epoch pre-trained network's (two to three times as many solves). The
        # samples are rescaled to that network's output scale; the macro-iteration is the same work.
        start, _c, meta = load_model(shipped)
        nm = meta["nominal_model"]
        A_d, B_d = np.asarray(nm["A_d"]).reshape(12, 12), np.asarray(nm["B_d"]).reshape(12, 6)
        w = (start.W1, start.W2, start.W3)
        e_scale, du_scale = start.e_scale, start.du_scale
        y, y_val = y * (ds.du_scale / du_scale), ds.y_val * (ds.du_scale / du_scale)
        x_val = ds.x_val * (ds.e_scale / e_scale)
        x = x * (ds.e_scale / e_scale)
        start_note = f"from the shipped network {shipped.name} (quick)"
    else:
        w, _hist = pretrain(x, y, PretrainConfig(epochs=cfg.pretrain_epochs, patience=10))
        A_d, B_d, x_val, y_val = ds.nominal.A_d, ds.nominal.B_d, ds.x_val, ds.y_val
        e_scale, du_scale = ds.e_scale, ds.du_scale
        start_note = f"{cfg.pretrain_epochs} pre-training epochs"
    res = admm_train(A_d, B_d, x, y, x_val, y_val, w, acfg, e_scale=e_scale, du_scale=du_scale)
    per_iter = [float(row["seconds"]) for row in res.log]
    sdp = ", ".join(
        f"{row['status']} ({row['solver']}, {row.get('sdp_solves', 1)} solve(s), {row['sdp_seconds']:.1f} s)"
        for row in res.log
    )
    # certify_s: the certificate of the shipped rflh network (the one a user re-derives), at the v-bar
    # scale grid that `ultraslow certify` settles on for it, so the figure is one real SDP search.
    if shipped.is_file():
        pol, _c, meta = load_model(shipped)
        nm = meta["nominal_model"]
        A_d, B_d = np.asarray(nm["A_d"]).reshape(12, 12), np.asarray(nm["B_d"]).reshape(12, 6)
        what = "the shipped rflh network"
    else:
        pol = TanhPolicy(*res.weights, e_scale=ds.e_scale, du_scale=ds.du_scale)
        A_d, B_d = ds.nominal.A_d, ds.nominal.B_d
        what = "the bench's own 2-iteration network"
    t0 = time.perf_counter()
    cert = solve_certificate(A_d, B_d, pol, scales=cfg.certify_scales, n_verify=300 if cfg.quick else 1000)
    certify_s = time.perf_counter() - t0
    return {
        "phase2_macro_iter_s": float(np.median(per_iter)) if per_iter else float("nan"),
        "certify_s": certify_s,
        "_trainer": {
            "how": f"{n} samples of a teacher collect log, start: {start_note}, 10 Adam epochs "
            f"per macro-iteration, {k} macro-iteration(s) "
            f"(median of their seconds, Adam + (Q, L) SDP; SDP steps: {sdp}; the initial (Q, L) step, not counted, "
            f"{res.init.get('seconds', float('nan')):.1f} s); certify = solve_certificate of {what} over v-bar "
            f"scales {'/'.join(f'{v:g}' for v in cfg.certify_scales)} incl. verification; feasible: {cert.feasible} "
            f"({cert.reason or cert.status})",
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
            ("realtime", lambda: bench_realtime(cfg, available_policies()[-1], tmp)),
            ("collect", lambda: {"_collect_log": str(_collect(tmp, cfg.collect_s, 1.0 if cfg.quick else None))}),
            ("steps", lambda: bench_steps(cfg, Path(res["_collect_log"]))),
            ("trainer", lambda: bench_trainer(cfg, Path(res["_collect_log"]))),
        ]
        for name, fn in stages:
            t0 = time.perf_counter()
            if echo:
                echo(f"bench: {name} ...")
            res.update(fn())
            res[f"_stage_s_{name}"] = time.perf_counter() - t0
    res["bench_s"] = time.perf_counter() - t_all
    return res
