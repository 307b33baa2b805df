"""Report metrics as pure functions of ground-truth and reference arrays.

Inputs are time series already loaded from the logs: truth at 500 Hz (``truth.mcap``) and
what the controller logged as its reference, stance and mode (``run.mcap``). Errors are
always ground truth minus the reference, never the estimator's belief.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

COM_SUCCESS_M = 0.05  # a sample counts as a success when its CoM error is at most this [m]
SWITCH_WINDOW_S = 1.0  # window after a mode switch for switch_error_max_m [s]
TWO_LEG_PREFIX = "TWO_LEG_"


@dataclass(frozen=True)
class Intervals:
    """Contiguous runs of one label: (label, t_start, t_end) with t_end exclusive."""

    items: list[tuple[str, float, float]]

    @staticmethod
    def from_series(t: np.ndarray, labels: list[str], t_end: float) -> Intervals:
        out: list[tuple[str, float, float]] = []
        if len(t) == 0:
            return Intervals(out)
        start = float(t[0])
        cur = labels[0]
        for ti, lab in zip(t[1:], labels[1:], strict=True):
            if lab != cur:
                out.append((cur, start, float(ti)))
                cur, start = lab, float(ti)
        out.append((cur, start, float(t_end)))
        return Intervals(out)

    def switches(self) -> list[float]:
        return [s for _, s, _ in self.items[1:]]


def align(t_src: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Index into ``t_src`` of the latest sample at or before each ``t_dst`` (clipped to 0)."""
    idx = np.searchsorted(t_src, t_dst + 1e-9, side="right") - 1
    return np.clip(idx, 0, len(t_src) - 1)


def com_errors(t_truth: np.ndarray, com_truth: np.ndarray, t_ref: np.ndarray, com_ref: np.ndarray) -> np.ndarray:
    """|CoM_truth − CoM_ref| [m] at each reference sample (truth taken at the same sim time)."""
    i = align(t_truth, t_ref)
    return np.linalg.norm(com_truth[i] - com_ref, axis=1)


def com_stats(err: np.ndarray) -> dict[str, float]:
    if err.size == 0:
        return {"com_rmse_m": float("nan"), "com_mae_m": float("nan"), "com_success_rate": float("nan")}
    return {
        "com_rmse_m": float(np.sqrt(np.mean(err**2))),
        "com_mae_m": float(np.mean(err)),
        "com_success_rate": float(np.mean(err <= COM_SUCCESS_M)),
    }


def switch_error_max(t: np.ndarray, err: np.ndarray, switch_times: list[float]) -> float:
    """Largest CoM error within ``SWITCH_WINDOW_S`` after any mode switch [m] (0 if none)."""
    worst = 0.0
    for ts in switch_times:
        m = (t >= ts) & (t < ts + SWITCH_WINDOW_S)
        if np.any(m):
            worst = max(worst, float(np.max(err[m])))
    return worst


def support_slip_max(
    t_truth: np.ndarray, feet_truth: np.ndarray, t_ref: np.ndarray, support: np.ndarray, min_len_s: float = 0.2
) -> tuple[float, list[dict]]:
    """Largest drift of a supporting foot from where its support began [m].

    support: (N_ref, 4) bool, the controller's designation of supporting feet. Each maximal
    run of ``True`` per foot (at least ``min_len_s`` long) is one stance; drift is the 3-D
    distance of the true foot centre from its position at the start of the stance.
    """
    worst = 0.0
    details: list[dict] = []
    for leg in range(support.shape[1]):
        s = support[:, leg].astype(np.int8)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], s, [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            t0, t1 = float(t_ref[a]), float(t_ref[b - 1])
            if t1 - t0 < min_len_s:
                continue
            i0 = align(t_truth, np.array([t0]))[0]
            i1 = align(t_truth, np.array([t1]))[0]
            seg = feet_truth[i0 : i1 + 1, leg]
            drift = float(np.max(np.linalg.norm(seg - seg[0], axis=1))) if len(seg) else 0.0
            details.append({"leg": leg, "t_start": t0, "t_end": t1, "drift_m": drift})
            worst = max(worst, drift)
    return worst, details


def two_leg_holds(modes: Intervals) -> dict[str, float]:
    """Longest completed two-leg interval per pair [s] (a hold followed by another mode)."""
    out = {"lfrh": 0.0, "rflh": 0.0}
    for k, (label, a, b) in enumerate(modes.items):
        if label.startswith(TWO_LEG_PREFIX) and k + 1 < len(modes.items):
            pair = label[len(TWO_LEG_PREFIX) :]
            if pair in out and not modes.items[k + 1][0].startswith("DAMP"):
                out[pair] = max(out[pair], b - a)
    return out


def placement_errors(touchdowns: list[dict], t_truth: np.ndarray, feet_truth: np.ndarray) -> np.ndarray:
    """Horizontal distance [m] from each touchdown's true foot position to its target foothold.

    touchdowns: ``[{"t": s, "leg": 0..3, "target": [x, y, z]}]`` as the sequencer logged them.
    """
    errs = []
    for td in touchdowns:
        i = align(t_truth, np.array([float(td["t"])]))[0]
        p = feet_truth[i, int(td["leg"])]
        errs.append(float(np.linalg.norm(p[:2] - np.asarray(td["target"], dtype=float)[:2])))
    return np.asarray(errs)


def two_leg_phases(modes: Intervals) -> list[tuple[str, float, float]]:
    """(pair, t_start, t_end) of each two-leg phase (a run of one TWO_LEG mode; a phase still
    open when the log ends ends there)."""
    return [(lab[len(TWO_LEG_PREFIX):], a, b) for lab, a, b in modes.items if lab.startswith(TWO_LEG_PREFIX)]


def network_phase_stats(phases: list[tuple[str, float, float]], t: np.ndarray, source: list[str],
                        eligible: np.ndarray) -> dict[str, float | int | None]:
    """Who balanced the two-leg phases, from the controller's per-tick log.

    t (N,) [s], source (N,) ("nn" | "qp" | "previous") of each force-controlled tick; eligible
    (N,): a tick on which a network may act at all (two support feet, no foot ramping). A phase
    counts in ``network_phases`` when the network acted on its last eligible tick: it ran the
    phase to its end (the selector's latch keeps the teacher once it took over). The share is
    network ticks over all ticks of the two-leg phases."""
    nn = np.array([s == "nn" for s in source], dtype=bool)
    ran, n_two, n_nn = 0, 0, 0
    for _, a, b in phases:
        m = (t >= a) & (t < b)
        n_two += int(m.sum())
        n_nn += int((m & nn).sum())
        el = np.flatnonzero(m & eligible)
        if el.size and nn[el[-1]]:
            ran += 1
    return {"two_leg_phases": len(phases), "network_phases": ran,
            "network_tick_share_two_leg": (n_nn / n_two) if n_two else None}


def region_levels(e: np.ndarray, P: np.ndarray, e_scale: np.ndarray) -> np.ndarray:
    """xᵀPx at x = e / e_scale for each row of e (N, 12) (≤ 1: inside the certified region)."""
    x = np.asarray(e, dtype=float) / np.asarray(e_scale, dtype=float)
    return np.einsum("ij,jk,ik->i", x, np.asarray(P, dtype=float), x)


def step_target_errors(phases: list[tuple[str, float, float]], t_truth: np.ndarray, com_truth: np.ndarray,
                       targets: list[np.ndarray | None]) -> np.ndarray:
    """Horizontal distance [m] of the true CoM at the end of each two-leg phase from that phase's
    step target (xy; None: the phase has none and is left out)."""
    out = []
    for (_, _, b), tgt in zip(phases, targets, strict=True):
        if tgt is None:
            continue
        i = align(t_truth, np.array([b - 1e-6]))[0]  # the phase's last tick, not the next mode's first
        out.append(float(np.linalg.norm(com_truth[i, :2] - np.asarray(tgt, dtype=float)[:2])))
    return np.asarray(out)


def truth_errors(t_truth: np.ndarray, com: np.ndarray, quat_wxyz: np.ndarray, w_body: np.ndarray,
                 t_ref: np.ndarray, p_d: np.ndarray, v_d: np.ndarray, quat_d: np.ndarray) -> np.ndarray:
    """The error e (N, 12) = [p, v, R, ω] of the controller's reference, on ground truth: the true
    whole-robot CoM (its velocity by central differences), base orientation (the rotation error the
    controller uses, :func:`controller.so3.rot_error`) and body rate, at each reference sample."""
    from controller.so3 import quat_to_rot, rot_error

    i = align(t_truth, t_ref)
    vcom = np.gradient(com, t_truth, axis=0) if len(t_truth) > 1 else np.zeros_like(com)
    e = np.empty((len(t_ref), 12))
    e[:, 0:3] = com[i] - p_d
    e[:, 3:6] = vcom[i] - v_d
    for k, (qi, qd) in enumerate(zip(quat_wxyz[i], quat_d, strict=True)):
        e[k, 6:9] = rot_error(quat_to_rot(qi), quat_to_rot(qd))
    e[:, 9:12] = w_body[i]
    return e
