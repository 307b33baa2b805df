"""``report.json`` from a run's logs: ground truth (``truth.mcap``) and the process summaries.

Errors are measured against the simulator's ground truth, never against the estimator.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from go2.mcaplog import LogError, is_cut, read_metadata, read_topics

FALL_HEIGHT_M = 0.15
FALL_TILT_RAD = 0.8
ARMED_HEIGHT_M = 0.20  # fall checks start once the base has stood this high (start: lying)


def _quat_roll_pitch(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    return roll, pitch


def load_truth(run_dir: Path) -> dict[str, np.ndarray]:
    """The truth log as arrays: t, base_pos, base_quat, com_pos, feet_pos, feet_contact, nonfoot."""
    msgs = read_topics(run_dir / "truth.mcap", ["/sim/truth"])["/sim/truth"]
    if not msgs:
        raise LogError(f"log {str(run_dir / 'truth.mcap')!r}: no /sim/truth messages")
    return {
        "t": np.array([m["t"] for _, m in msgs]),
        "base_pos": np.array([m["base_pos"] for _, m in msgs]),
        "base_quat": np.array([m["base_quat"] for _, m in msgs]),
        "base_linvel": np.array([m["base_linvel"] for _, m in msgs]),
        "base_angvel": np.array([m["base_angvel"] for _, m in msgs]),
        "com_pos": np.array([m["com_pos"] for _, m in msgs]),
        "feet_pos": np.array([m["feet_pos"] for _, m in msgs]),
        "feet_contact": np.array([m["feet_contact"] for _, m in msgs], dtype=bool),
        "feet_slip_vel": np.array([m.get("feet_slip_vel", [[0.0] * 3] * 4) for _, m in msgs]),
        "has_slip_vel": np.array(all("feet_slip_vel" in m for _, m in msgs)),
        "nonfoot": np.array([m.get("nonfoot_contact", False) for _, m in msgs], dtype=bool),
    }


def fall_check(tr: dict[str, np.ndarray]) -> tuple[bool, str, float | None]:
    """(fell, why, when [s]) by the DESIGN.md rule, once the robot has stood up."""
    z = tr["base_pos"][:, 2]
    armed_idx = np.flatnonzero(z >= ARMED_HEIGHT_M)
    if armed_idx.size == 0:
        return True, "never stood up", float(tr["t"][0])
    a = int(armed_idx[0])
    roll, pitch = _quat_roll_pitch(tr["base_quat"])
    checks = [
        (z[a:] < FALL_HEIGHT_M, f"base below {FALL_HEIGHT_M} m"),
        (
            (np.abs(roll[a:]) > FALL_TILT_RAD) | (np.abs(pitch[a:]) > FALL_TILT_RAD),
            f"roll or pitch beyond {FALL_TILT_RAD} rad",
        ),
        (tr["nonfoot"][a:], "a non-foot body touched the ground"),
    ]
    first: tuple[int, str] | None = None
    for mask, why in checks:
        idx = np.flatnonzero(mask)
        if idx.size and (first is None or idx[0] < first[0]):
            first = (int(idx[0]), why)
    if first is None:
        return False, "", None
    return True, first[1], float(tr["t"][a + first[0]])


def _read_json(p: Path) -> dict[str, Any]:
    """A process summary (a JSON object); {} if the process never wrote one."""
    if not p.is_file():
        return {}
    try:
        obj = json.loads(p.read_bytes().decode("utf-8"))
    except (ValueError, UnicodeDecodeError):
        raise LogError(f"summary {str(p)!r}: not valid JSON (damaged file)") from None
    if not isinstance(obj, dict):
        raise LogError(f"summary {str(p)!r}: holds a {type(obj).__name__}, expected a JSON object")
    return obj


def _field(d: dict[str, Any], path: str, kind: type, default: Any, source: str) -> Any:
    """``d[a][b]...`` for a dotted ``path``, checked to be of ``kind`` (numbers finite)."""
    cur: Any = d
    for part in path.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return default
        cur = cur[part]
    if cur is None:
        return default
    ok = isinstance(cur, kind) and not isinstance(cur, bool)
    if kind is dict:
        ok = isinstance(cur, dict) and all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in cur.values()
        )
    elif kind in (int, float):
        ok = isinstance(cur, int | float) and not isinstance(cur, bool) and math.isfinite(cur)
    if not ok:
        raise LogError(f"summary {source!r}: field {path!r} is {cur!r}; expected {kind.__name__}")
    return kind(cur) if kind in (int, float) else cur


def _sum_kinds(*dicts: dict[str, int]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in dicts:
        for k, v in d.items():
            out[k] = out.get(k, 0) + int(v)
    return out


def build_report(
    run_dir: str | Path, policy: str | None = None, launcher_wall_s: float | None = None, plots: bool = True
) -> dict[str, Any]:
    """Every report key that the logs of ``run_dir`` support."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise LogError(f"run folder {str(run_dir)!r}: no such folder")
    tr = load_truth(run_dir)
    sim_sum = _read_json(run_dir / "sim_summary.json")
    ctl_sum = _read_json(run_dir / "controller_summary.json")
    scen: dict[str, Any] = {}
    sp = run_dir / "scenario.yaml"
    if sp.is_file():
        import yaml

        try:
            scen = yaml.safe_load(sp.read_bytes().decode("utf-8")) or {}
        except (yaml.YAMLError, UnicodeDecodeError):
            raise LogError(f"scenario {str(sp)!r}: not valid YAML (damaged file)") from None
        if not isinstance(scen, dict):
            raise LogError(f"scenario {str(sp)!r}: holds a {type(scen).__name__}, expected a mapping")
    fell, why, when = fall_check(tr)
    duration = float(tr["t"][-1] - tr["t"][0])
    sim_src, ctl_src = str(run_dir / "sim_summary.json"), str(run_dir / "controller_summary.json")
    ticks = _field(sim_sum, "ticks", int, len(tr["t"]), sim_src)
    misses = _field(sim_sum, "counters.deadline_misses", int, 0, sim_src)
    to_sim = _field(sim_sum, "frames_dropped", dict, {}, sim_src)
    to_ctl = _field(ctl_sum, "frames_dropped", dict, {}, ctl_src)
    rep: dict[str, Any] = {
        "fell": fell,
        "fell_reason": why,
        "fell_at_s": when,
        "duration_s": duration,
        "wall_s": _field(sim_sum, "wall_s", float, launcher_wall_s or 0.0, sim_src),
        "realtime_factor": _field(sim_sum, "realtime_factor", float, 0.0, sim_src),
        "deadline_miss_rate": misses / ticks if ticks else 0.0,
        "frames_dropped": _sum_kinds(to_sim, to_ctl),
        "frames_dropped_by_direction": {"to_sim": to_sim, "to_controller": to_ctl},
        # Injected faults by direction: commands at the simulator; states at the controller, or (lockstep
        # runs of `ultraslow run`) at the simulator on their way out.
        "faults_injected_by_direction": {
            "to_sim": _field(sim_sum, "faults_injected", dict, {}, sim_src),
            "to_controller": _field(ctl_sum, "faults_injected", dict, {}, ctl_src)
            or _field(sim_sum, "state_faults_injected", dict, {}, sim_src),
        },
        "policy": policy or _field(ctl_sum, "policy", str, "", ctl_src),
        "scenario": scen.get("name", ""),
        "seed": scen.get("seed"),
        "base_height_final_m": float(tr["base_pos"][-1, 2]),
        "watchdog_events": _field(sim_sum, "counters.watchdog_events", int, 0, sim_src),
        "tick_latency_us_p50": _field(ctl_sum, "tick_latency_us_p50", float, None, ctl_src),
        "tick_latency_us_p99": _field(ctl_sum, "tick_latency_us_p99", float, None, ctl_src),
        "tick_cpu_us_p50": _field(ctl_sum, "tick_cpu_us_p50", float, None, ctl_src),
        "tick_cpu_us_p99": _field(ctl_sum, "tick_cpu_us_p99", float, None, ctl_src),
        "sim_physics_us_p50": _field(sim_sum, "physics_us_p50", float, None, sim_src),
        "sim_physics_us_p99": _field(sim_sum, "physics_us_p99", float, None, sim_src),
    }
    rep["stop_reason"] = _field(sim_sum, "stop_reason", str, "", sim_src)
    rep["controller_lost_at_s"] = _field(sim_sum, "controller_lost_at_s", float, None, sim_src)
    cut = [n for n in ("truth.mcap", "run.mcap") if (run_dir / n).is_file() and is_cut(run_dir / n)]
    rep["logs_cut"] = cut
    if launcher_wall_s is not None:
        rep["launcher_wall_s"] = launcher_wall_s
    if (run_dir / "run.mcap").is_file():
        if not rep["policy"]:
            rep["policy"] = read_metadata(run_dir / "run.mcap").get("policy", "")
        if rep["tick_latency_us_p50"] is None:  # no controller summary (a killed controller): its log
            rep.update(_timing_from_log(run_dir / "run.mcap"))
        rep.update(controller_metrics(run_dir, tr, plots=plots))
    return rep


def _timing_from_log(path: Path) -> dict[str, float]:
    """Tick latency and CPU percentiles from the controller log's ``/timing`` topic."""
    tm = [(t, m) for t, m in read_topics(path, ["/timing"])["/timing"] if "recv_to_send_us" in m and "cpu_us" in m]
    if not tm:
        return {}
    lat = np.array([m["recv_to_send_us"] for _, m in tm], dtype=float)
    cpu = np.array([m["cpu_us"] for _, m in tm], dtype=float)
    return {
        "tick_latency_us_p50": float(np.percentile(lat, 50)),
        "tick_latency_us_p99": float(np.percentile(lat, 99)),
        "tick_cpu_us_p50": float(np.percentile(cpu, 50)),
        "tick_cpu_us_p99": float(np.percentile(cpu, 99)),
    }


def _stack(msgs: list[tuple[float, dict[str, Any]]], key: str) -> np.ndarray:
    return np.array([m[key] for _, m in msgs], dtype=float)


def controller_metrics(run_dir: Path, tr: dict[str, np.ndarray], plots: bool = True) -> dict[str, Any]:
    """Metrics against the reference the controller logged, measured on ground truth."""
    from tools import metrics as M

    topics = ["/reference", "/mode", "/estimate", "/gait/touchdown", "/gait/step", "/du", "/e", "/selector"]
    logs = read_topics(run_dir / "run.mcap", topics)
    out: dict[str, Any] = {}
    modes_msgs = logs["/mode"]
    t_end = float(tr["t"][-1])
    if modes_msgs:
        t_mode = np.array([t for t, _ in modes_msgs])
        modes = M.Intervals.from_series(t_mode, [m["mode"] for _, m in modes_msgs], t_end)
    else:
        modes = M.Intervals([])
    out["two_leg_hold_s"] = M.two_leg_holds(modes)
    out["steps"] = sum(1 for lab, _, _ in modes.items if lab.startswith(M.TWO_LEG_PREFIX))
    out["cycles"] = out["steps"] // 2
    ref = logs["/reference"]
    if ref:
        t_ref = np.array([t for t, _ in ref])
        com_ref = _stack(ref, "p_com_d")
        err = M.com_errors(tr["t"], tr["com_pos"], t_ref, com_ref)
        out.update(M.com_stats(err))
        in_hold = np.array([m.get("pair", "") != "" and not all(m.get("support", [True] * 4)) for _, m in ref])
        hold_stats = M.com_stats(err[in_hold])
        out["com_rmse_hold_m"] = hold_stats["com_rmse_m"]
        out["com_max_hold_m"] = float(np.max(err[in_hold])) if np.any(in_hold) else float("nan")
        out["switch_error_max_m"] = M.switch_error_max(t_ref, err, modes.switches())
        support = np.array([m["support"] for _, m in ref], dtype=bool)
        if bool(tr["has_slip_vel"]):
            # Slip of the contact material point (rolling of the foot sphere excluded).
            dt = np.gradient(tr["t"])[:, None, None]
            slip_disp = np.cumsum(tr["feet_slip_vel"] * dt, axis=0)
            out["support_slip_max_m"], _ = M.support_slip_max(tr["t"], slip_disp, t_ref, support)
            out["support_centre_drift_max_m"], _ = M.support_slip_max(tr["t"], tr["feet_pos"], t_ref, support)
        else:  # logs from before feet_slip_vel: the sphere centre's drift (includes rolling)
            out["support_slip_max_m"], _ = M.support_slip_max(tr["t"], tr["feet_pos"], t_ref, support)
        i0 = M.align(tr["t"], t_ref[:1])[0]
        out["distance_m"] = float(tr["com_pos"][-1, 0] - tr["com_pos"][i0, 0])
        out.update(network_metrics(logs, modes, tr, t_ref))
        if plots:
            from tools.plots import plot_com_error

            plot_com_error(run_dir / "com_error.png", t_ref, err, modes)
    tds = [m for _, m in logs["/gait/touchdown"]]
    if tds:
        pe = M.placement_errors(tds, tr["t"], tr["feet_pos"])
        out["foot_placement_error_mean_m"] = float(np.mean(pe))
        out["foot_placement_error_max_m"] = float(np.max(pe))
        if plots:
            from tools.plots import plot_placement_errors

            plot_placement_errors(run_dir / "placement.png", pe, [int(m["leg"]) for m in tds])
    est = logs["/estimate"]
    if est:
        out.update(estimator_accuracy(tr, est))
    if plots:
        from tools.plots import plot_trajectories_3d

        fh = read_topics(run_dir / "truth.mcap", ["/terrain/footholds"])["/terrain/footholds"]
        footholds = fh[-1][1]["footholds"] if fh else []
        plot_trajectories_3d(run_dir / "trajectories_3d.png", tr["com_pos"], tr["feet_pos"], footholds)
    return out


def network_metrics(logs: dict[str, list], modes: Any, tr: dict[str, np.ndarray], t_ref: np.ndarray) -> dict[str, Any]:
    """Who balanced the two-leg phases, how much of the network's time its error was inside its
    certified region, and the true CoM's distance from the planner's step target at each phase's end.

    ``two_leg_phases``, ``network_phases`` (phases the network ran to their end) and
    ``network_tick_share_two_leg``: :func:`tools.metrics.network_phase_stats` on the per-tick
    ``/du`` source and ``/reference`` stance. ``network_ticks_in_region_share``: network ticks whose
    logged error e (the controller's, the one the selector judged) is inside the region of the
    /selector "loaded" record of their pair, over the network ticks of pairs that have one (None
    when none has: no certified region); ``network_ticks_in_region_by_pair`` the same per pair;
    ``network_ticks_in_region_share_truth`` the same with the error on ground truth
    (:func:`tools.metrics.truth_errors`), where the estimate's error would hide a tick outside.
    ``selector_handoffs``: the selector's events other than "loaded" ``[{t, pair, event, why}]``.
    ``com_error_to_step_target_{mean,max}_m``: ground truth (truth.mcap) at the last tick of each
    two-leg phase against the step's CoM target (the gait's /gait/step ``com_target``; on the balance
    schedule the set-point of the phase's first tick: the support-line point the plan chose, on the
    feet as they stood at lift-off), horizontal [m]; ``..._phases`` how many phases it covers.
    """
    from tools import metrics as M

    out: dict[str, Any] = {}
    phases = M.two_leg_phases(modes)
    # One /reference, /e and /du per force-controlled tick, paired by their tick time (a log cut
    # short by a signal may lack the last tick's records).
    key = [round(t * 1e4) for t, _ in logs["/reference"]]
    du_by = {round(t * 1e4): m for t, m in logs["/du"]}
    e_by = {round(t * 1e4): m for t, m in logs["/e"]}
    keep = [k in du_by and k in e_by for k in key]
    ref = [r for r, ok in zip(logs["/reference"], keep, strict=True) if ok]
    t_ref = t_ref[np.asarray(keep, dtype=bool)]
    du = [du_by[k] for k, ok in zip(key, keep, strict=True) if ok]
    e_msgs = [e_by[k] for k, ok in zip(key, keep, strict=True) if ok]
    source = [m["source"] for m in du]
    support = np.array([m["support"] for _, m in ref], dtype=bool)
    load = np.array([m.get("load", [0.0] * 4) for _, m in ref], dtype=float)
    eligible = (support.sum(axis=1) == 2) & ~np.any((~support) & (load > 0.0), axis=1)
    out.update(M.network_phase_stats(phases, t_ref, source, eligible))
    regions = {m.get("pair"): m.get("region") for _, m in logs["/selector"] if m.get("event") == "loaded"}
    nn = np.array([s == "nn" for s in source], dtype=bool)
    pairs = np.array([m.get("pair", "") for _, m in ref])
    e = np.array([m["e"] for m in e_msgs], dtype=float).reshape(-1, 12)
    by_pair: dict[str, float | None] = {}
    n_in = n_in_true = n_all = 0
    for pair, region in sorted((k, v) for k, v in regions.items() if k):
        sel = nn & (pairs == pair)
        if region is None or not sel.any():
            by_pair[pair] = None
            continue
        P, scale = np.asarray(region["P"], dtype=float), np.asarray(region["e_scale"], dtype=float)
        inside = M.region_levels(e[sel], P, scale) <= 1.0
        rs = [m for (_, m), keep in zip(ref, sel, strict=True) if keep]
        e_true = M.truth_errors(tr["t"], tr["com_pos"], tr["base_quat"], tr["base_angvel"], t_ref[sel],
                                np.array([m["p_com_d"] for m in rs], dtype=float),
                                np.array([m["v_com_d"] for m in rs], dtype=float),
                                np.array([m["quat_d"] for m in rs], dtype=float))
        by_pair[pair] = float(inside.mean())
        n_in, n_all = n_in + int(inside.sum()), n_all + int(sel.sum())
        n_in_true += int((M.region_levels(e_true, P, scale) <= 1.0).sum())
    out["network_ticks_in_region_share"] = n_in / n_all if n_all else None
    out["network_ticks_in_region_share_truth"] = n_in_true / n_all if n_all else None
    out["network_ticks_in_region_by_pair"] = by_pair
    # Every hand-over from a network to the teacher (or back), as the selector logged it.
    out["selector_handoffs"] = [
        {"t": round(float(t), 4), "pair": m.get("pair"), "event": m.get("event"), "why": m.get("why")}
        for t, m in logs["/selector"] if m.get("event") != "loaded"
    ]
    steps = [m for _, m in logs["/gait/step"]]
    targets: list[np.ndarray | None] = []
    for _, a, b in phases:
        if steps:
            cands = [m for m in steps if float(m["t"]) <= a + 1e-6]  # the step being taken: the last planned
            targets.append(np.asarray(cands[-1]["com_target"], dtype=float) if cands else None)
        else:
            first = np.flatnonzero((t_ref >= a) & (t_ref < b))
            targets.append(np.asarray(ref[int(first[0])][1]["p_com_d"][:2], dtype=float) if first.size else None)
    err = M.step_target_errors(phases, tr["t"], tr["com_pos"], targets)
    out["com_error_to_step_target_mean_m"] = float(np.mean(err)) if err.size else None
    out["com_error_to_step_target_max_m"] = float(np.max(err)) if err.size else None
    out["com_error_to_step_target_phases"] = int(err.size)
    return out


def estimator_accuracy(tr: dict[str, np.ndarray], est: list[tuple[float, dict[str, Any]]]) -> dict[str, float]:
    """The estimator against ground truth: base position drift, velocity RMSE, orientation error."""
    from tools.metrics import align

    t_est = np.array([t for t, _ in est])
    i = align(tr["t"], t_est)
    p_err = _stack(est, "p") - tr["base_pos"][i]
    v_err = _stack(est, "v") - tr["base_linvel"][i]
    q_est = _stack(est, "quat")
    q_true = tr["base_quat"][i]
    dots = np.clip(np.abs(np.sum(q_est * q_true, axis=1)) / np.linalg.norm(q_est, axis=1), 0.0, 1.0)
    rot_err = 2.0 * np.arccos(dots)
    drift = np.linalg.norm(p_err - p_err[0], axis=1)
    return {
        "estimator_pos_drift_max_m": float(np.max(drift)),
        "estimator_pos_err_max_m": float(np.max(np.linalg.norm(p_err, axis=1))),
        "estimator_vel_rmse_m_s": float(np.sqrt(np.mean(np.sum(v_err**2, axis=1)))),
        "estimator_rot_err_max_rad": float(np.max(rot_err)),
    }


_SUMMARY_KEYS = (
    "scenario",
    "policy",
    "seed",
    "fell",
    "fell_reason",
    "stop_reason",
    "watchdog_events",
    "duration_s",
    "wall_s",
    "realtime_factor",
    "deadline_miss_rate",
    "frames_dropped",
    "base_height_final_m",
    "com_rmse_m",
    "com_mae_m",
    "com_success_rate",
    "switch_error_max_m",
    "support_slip_max_m",
    "foot_placement_error_mean_m",
    "foot_placement_error_max_m",
    "steps",
    "cycles",
    "distance_m",
    "two_leg_hold_s",
    "two_leg_phases",
    "network_phases",
    "network_tick_share_two_leg",
    "network_ticks_in_region_share",
    "network_ticks_in_region_share_truth",
    "com_error_to_step_target_mean_m",
    "com_error_to_step_target_max_m",
    "com_rmse_hold_m",
    "com_max_hold_m",
    "estimator_pos_drift_max_m",
    "estimator_vel_rmse_m_s",
    "estimator_rot_err_max_rad",
    "tick_latency_us_p50",
    "tick_latency_us_p99",
    "tick_cpu_us_p50",
    "tick_cpu_us_p99",
    "sim_physics_us_p50",
    "sim_physics_us_p99",
)


def _fmt(v: Any) -> str:
    if v is None:  # not recorded (e.g. a key that logs of older versions do not hold)
        return "-"
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, dict):
        return ", ".join(f"{k}={_fmt(x)}" for k, x in v.items()) or "{}"
    return str(v)


def _outcome_line(rep: dict[str, Any]) -> str:
    if "outcome" in rep:
        return str(rep["outcome"])
    from tools.run import outcome

    return outcome(rep, rep.get("processes", {}))


def format_summary(rep: dict[str, Any]) -> str:
    """The report as aligned lines, the outcome first (``ok``, or what went wrong)."""
    lines = [f"{'outcome':28s} {_outcome_line(rep)}"]
    lines += [f"{k:28s} {_fmt(rep[k])}" for k in _SUMMARY_KEYS if k in rep]
    return "\n".join(lines)


def format_side_by_side(a: dict[str, Any], b: dict[str, Any], names: list[str]) -> str:
    w = max(20, *(len(n) for n in names))
    lines = [f"{'key':28s} {names[0]:>{w}s} {names[1]:>{w}s}"]
    for k in _SUMMARY_KEYS:
        if k in a or k in b:
            lines.append(f"{k:28s} {_fmt(a.get(k, '-')):>{w}s} {_fmt(b.get(k, '-')):>{w}s}")
    return "\n".join(lines)
