"""ADMM training of the tanh network with the LMI certificate (the paper's eq. 9, Table IV).

Augmented loss, in the scaled coordinates of ``trainer.certificate``:
    η_NN·MSE − η_ROA·log det Q1 + tr(Yᵀ(Ñ(W)Q − L)) + ρ/2‖Ñ(W)Q − L‖²_F.
Start: (Q, L) from the SDP step with the initial weights and Y = 0. Per macro-iteration:
(1) perturb the previous weights by ±``perturb`` (relative, uniform) and run Adam on the weights
    with Q, L, Y fixed (gradients flow through α(W));
(2) the (Q, L) SDP with the network fixed: max η_ROA·log det Q1 − tr(Yᵀ(ÑQ − L)) − ρ/2‖ÑQ − L‖²_F
    s.t. LMI (5) in (Q1, Q2, L) ≻ margin·I, (6) and the sector tie W1_i Q1 W1_iᵀ <= v̄1_i²
    (solved in the conditioned coordinates of ``trainer.certificate``, warm-started from the last step);
(3) Y ← Y + ρ(ÑQ − L).
Stop when the relative change of ‖ÑQ − L‖_F is below ``tol_rel`` (checked from ``min_iter``
macro-iterations on: the first change is measured against the Y = 0 start) or after ``max_iter``.
ADMM only drives ÑQ ≈ L; the result's certificate is a separate ``solve_certificate`` with
L = ÑQ fixed, and only its feasible, verified answer counts.

v̄ parametrisation: v̄1 = s·IBP(W1, box), v̄2 = |W2| tanh(v̄1) with the scale s fixed for the
whole run (``AdmmConfig.vbar_scale``, or the best scale of a certificate search on the initial
weights).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.linalg
import torch

from controller.nn_policy import TanhPolicy
from go2.constants import N_E, SAFETY_BOX
from trainer.certificate import (
    _NO_POINT,
    DEFAULT_SCALES,
    OPTIMAL,
    Certificate,
    CertificateError,
    Conditioning,
    ScaledSystem,
    _nn_spec,
    _solve_conditioned,
    _Spec,
    cp_lmi,
    lyapunov_conditioning,
    recentred_conditioning,
    scale_system,
    sector_vertex_radius,
    solve_certificate,
    solve_problem,
    stack_operator,
    transformed_operator,
    vbar_from_scale,
)
from trainer.network import (
    TrainError,
    Weights,
    _check_xy,
    _progress,
    mse,
    single_threaded_torch,
    transformed_operator_torch,
)

#: Statuses whose (Q, L) the ADMM step may use (the final certificate demands "optimal").
USABLE = (OPTIMAL, "optimal_inaccurate")
#: Iteration cap of the (Q, L) presolve whose last iterate only gives coordinates (``ql_step``):
#: on the Go2 bench's first step, 15 Clarabel iterations from the 1/v̄ start moved q2 from ~0.05
#: to 5–40, enough for the full solve from there (76 iterations in all; a cap of 8: 63, of 20: 55).
#: Clarabel's own failure came at ~23 iterations, and a cap of 25 hit it (no point, then SCS,
#: 104 s); a presolve without a point is repeated once with a third of the cap.
PRESOLVE_ITERS = 15


class AdmmError(TrainError):
    """The ADMM loop cannot proceed (one line: which step, what status)."""


@dataclass(frozen=True)
class AdmmConfig:
    """Defaults from the paper's Table IV (ρ, η_NN, η_ROA, 1500 epochs, 100 macro-iterations)."""

    rho: float = 4000.0
    eta_nn: float = 2000.0
    eta_roa: float = 100.0
    epochs: int = 1500
    lr: float = 1e-3
    batch_size: int = 512
    max_iter: int = 100
    min_iter: int = 2  # the stopping rule is checked from this many macro-iterations on
    tol_rel: float = 0.08
    perturb: float = 0.1
    margin: float = 1e-6
    vbar_scale: float | None = None
    solvers: tuple[str, ...] = ("CLARABEL", "SCS")
    seed: int = 0
    progress: bool = False
    final_certificate: bool = True
    n_verify: int = 4000

    def __post_init__(self) -> None:
        for name in ("rho", "eta_nn", "eta_roa", "lr", "tol_rel"):
            if not getattr(self, name) > 0:
                raise TrainError(f"{name}: {getattr(self, name)}, expected > 0")
        for name in ("epochs", "batch_size", "max_iter", "min_iter"):
            if getattr(self, name) < 1:
                raise TrainError(f"{name}: {getattr(self, name)}, expected >= 1")
        if not 0.0 <= self.perturb < 1.0:
            raise TrainError(f"perturb: {self.perturb}, expected in [0, 1)")
        if self.vbar_scale is not None and not 0.0 < self.vbar_scale <= 1.0:
            raise TrainError(f"vbar_scale: {self.vbar_scale}, expected in (0, 1] or None (search)")
        if not self.solvers:
            raise TrainError("solvers: empty, expected e.g. ('CLARABEL', 'SCS')")


@dataclass
class AdmmResult:
    weights: Weights
    certificate: Certificate | None
    log: list[dict]  # per macro-iteration, see ``admm_train``
    converged: bool  # stopped on the relative-change criterion
    n_iter: int
    vbar_scale: float
    init_mse_val: float
    init: dict = field(default_factory=dict)  # the initial (Q, L) step: status, solver, frobenius


@dataclass
class _QL:
    Q1: np.ndarray
    q2: np.ndarray
    L: np.ndarray
    status: str
    solver: str
    logdet_Q1: float
    seconds: float
    attempts: list[dict] = field(default_factory=list)  # every solve of the step, in order

    @property
    def Q(self) -> np.ndarray:
        return scipy.linalg.block_diag(self.Q1, np.diag(self.q2))


def _start_conditioning(
    sysx: ScaledSystem, spec: _Spec, W: Weights, v_bar: np.ndarray, prev: _QL | None, cfg: AdmmConfig
) -> tuple[Conditioning, list[dict]]:
    """Solve coordinates of the (Q, L) step (``trainer.certificate.Conditioning``) and the solves
    spent on them: the previous (Q1, q2) recentred; for the first step the certificate SDP (L = ÑQ,
    a restriction of this one) from the Lyapunov transform of the linearised loop, recentred on its
    point when it has one (seconds with Clarabel, where the first step alone fell back to SCS for
    ~80 s on the Go2 model) and not tried where a sector-vertex loop is unstable (it is infeasible
    then, ``sector_vertex_radius``); else that Lyapunov transform; else the identity (kind
    "identity", "lyapunov": not from a solved point, see ``ql_step``)."""
    if prev is not None and np.all(np.isfinite(prev.Q1)) and np.all(prev.q2 > 0):
        return recentred_conditioning(prev.Q1, prev.q2), []
    try:
        lyap = lyapunov_conditioning(sysx.A_x + sysx.B_x @ W[2] @ W[1] @ W[0], spec.rows(), 1.0 / v_bar)
    except (CertificateError, np.linalg.LinAlgError):
        return Conditioning(np.eye(sysx.A_x.shape[0]), 1.0 / v_bar, "identity"), []
    if sector_vertex_radius(sysx.A_x, sysx.B_x, W, v_bar) >= 1.0:  # the certificate SDP is infeasible
        return lyap, []
    res = _solve_conditioned(spec, cfg.margin, cfg.solvers[:1], lyap)
    attempts = [{**a, "purpose": "start: certificate SDP"} for a in res["attempts"]]
    if "Q1" in res and np.all(np.isfinite(res["Q1"])) and np.all(res["q2"] > 0):
        return recentred_conditioning(res["Q1"], res["q2"]), attempts
    return lyap, attempts


def _ql_solve_in(
    spec: _Spec,
    Y: np.ndarray,
    cfg: AdmmConfig,
    cond: Conditioning,
    solvers: tuple[str, ...],
    max_iter: int | None = None,
) -> dict[str, Any]:
    """One (Q, L) SDP in the coordinates of ``cond`` -> {"status", "solver", "attempts", "cond"},
    plus "Q1", "q2", "L" (the original scaled coordinates), "Qt", "qt" when the solver left a point.
    max_iter: iteration cap (``solve_problem``), for a solve whose point only picks coordinates.

    The variable is the residual R̃ = Ñ_c Q̃ − L̃ of the solve coordinates instead of L̃ (a linear
    bijection, L̃ = Ñ_c Q̃ − R̃, so the same problem): the copy of the residual that cvxpy makes for
    the penalty is then tied to R̃ alone instead of to Q̃ and L̃ (15 k instead of 36 k nonzeros in
    the Go2 step's constraint matrix). Why: on the Go2 bench's second step, in the coordinates of
    the old SCS answer, Clarabel stopped with NumericalError on the L̃ form and reached a point
    (AlmostSolved, then optimal recentred) on this one; the time per iteration is the same.
    """
    cs = spec.conditioned(cond)
    if cs.lt is None or cs.B is None or cond.d is None:
        raise AdmmError("(Q, L) SDP: a network spec and channel scales d are required")
    Nt_c = stack_operator(cs.lt)
    n_x = cs.A.shape[0]
    n_u = cs.B.shape[1]
    n_phi = cs.lt.Nt_vw.shape[0]
    Ru_i = np.diag(np.concatenate([np.ones(n_u), 1.0 / cond.d]))
    Rx_i = scipy.linalg.block_diag(cond.Ti, np.diag(1.0 / cond.d))
    Q1 = cp.Variable((n_x, n_x), symmetric=True)
    q2 = cp.Variable(n_phi)
    Q2 = cp.diag(q2)
    Rt = cp.Variable((n_u + n_phi, n_x + n_phi))
    Q = cp.bmat([[Q1, np.zeros((n_x, n_phi))], [np.zeros((n_phi, n_x)), Q2]])
    L = Nt_c @ Q - Rt
    R = Ru_i @ Rt @ Rx_i.T  # ÑQ − L in the original coordinates
    M = cp_lmi(cs.A, cs.B, Q1, Q2, L, n_u)
    rows = cs.rows()
    cons = [
        M >> cfg.margin * np.eye(M.shape[0]),
        cp.sum(cp.multiply(rows @ Q1, rows), axis=1) <= 1.0,
    ]
    obj = cfg.eta_roa * cp.log_det(Q1) - cp.sum(cp.multiply(Y, R)) - cfg.rho / 2.0 * cp.sum_squares(R)
    prob = cp.Problem(cp.Maximize(obj), cons)
    status, solver, attempts = solve_problem(prob, solvers, max_iter)
    for a in attempts:
        a["transform"] = cond.kind
    out: dict[str, Any] = {"status": status, "solver": solver, "attempts": attempts, "cond": cond}
    if status in _NO_POINT or Q1.value is None or q2.value is None or Rt.value is None:
        return out
    Qt = 0.5 * (Q1.value + Q1.value.T)
    qt = np.asarray(q2.value, dtype=np.float64)
    Lt = Nt_c @ scipy.linalg.block_diag(Qt, np.diag(qt)) - np.asarray(Rt.value, dtype=np.float64)
    out["Qt"], out["qt"] = Qt, qt
    out["Q1"], out["q2"] = cond.to_original(Qt, qt)
    out["L"] = Ru_i @ Lt @ Rx_i.T
    return out


def ql_step(
    sysx: ScaledSystem,
    W: Weights,
    v_bar: np.ndarray,
    Y: np.ndarray,
    cfg: AdmmConfig,
    prev: _QL | None = None,
    max_polish: int = 2,
) -> _QL | dict:
    """Step (2): the (Q, L) SDP with the network fixed. Returns _QL, or a dict with the failed status.

    Solved in the conditioned coordinates of ``trainer.certificate`` (x̃ = T x, channels scaled by
    d; ``prev``: the previous step's answer, recentred): LMI (5) is a congruence of the original
    one, the linear rows are unchanged, and L maps as L = R_u⁻¹ L̃ R_x⁻ᵀ with R_u = blkdiag(I, D),
    R_x = blkdiag(T, D). The objective is the original one (log det Q1 up to a constant; the
    multiplier and penalty terms on ÑQ − L in the original coordinates), so only the numerics
    change. The returned Q1, q2, L are in the original scaled coordinates.

    Numerics, as ``trainer.certificate._solve_conditioned``: the first solver alone, from
    coordinates of a solved point (``_start_conditioning``; from a start that is not one, first a
    ``PRESOLVE_ITERS``-capped solve whose last iterate only gives the coordinates: Clarabel only,
    an interior-point iterate being centred); a non-optimal answer with a point is re-solved
    recentred on itself (up to ``max_polish`` times); a failure without a point gets the capped
    presolve and is tried again; only then the other solvers, from the last point recentred, and a
    non-optimal point of theirs is polished with the first solver again. Why: on the Go2 bench the
    objective is nearly flat in q2 (the optimum has q2 ≈ 2e3–1e5 where the 1/v̄ start puts
    q2 ≈ v̄² ≈ 0.05), Clarabel stopped with NumericalError unless the coordinates were close to the
    optimum, and each failure fell through to SCS, which ran its 50 000 iterations (~36 s) to an
    "optimal_inaccurate" point whose LMI had a min eigenvalue of −5e-3. Recentred, Clarabel
    reaches "optimal" in ~25–30 iterations. The answer kept is the first optimal one, else the
    last usable one (its status is the one reported); ``attempts`` lists every solve of the step,
    the capped ones and those for the start marked "purpose".
    """
    t0 = time.perf_counter()
    spec = _nn_spec(sysx, W, v_bar)
    cond, attempts = _start_conditioning(sysx, spec, W, v_bar, prev, cfg)
    first = cfg.solvers[:1]
    tried: list[dict[str, Any]] = []

    def presolve(c: Conditioning) -> Conditioning | None:
        for cap in (PRESOLVE_ITERS, PRESOLVE_ITERS // 3):  # the shorter one if the solver failed first
            res = _ql_solve_in(spec, Y, cfg, c, first, max_iter=cap)
            attempts.extend({**a, "purpose": "coordinates: capped presolve"} for a in res["attempts"])
            if "Q1" in res and np.all(np.isfinite(res["Q1"])) and np.all(res["q2"] > 0):
                return recentred_conditioning(res["Q1"], res["q2"], "presolve")
        return None

    def chain(c: Conditioning, names: tuple[str, ...]) -> dict[str, Any]:
        res = _ql_solve_in(spec, Y, cfg, c, names)
        tried.append(res)
        for _ in range(max_polish):
            if res["status"] == OPTIMAL or "Q1" not in res:
                break
            res = _ql_solve_in(spec, Y, cfg, recentred_conditioning(res["Q1"], res["q2"]), names)
            tried.append(res)
        return res

    can_presolve = first == ("CLARABEL",)  # an interior-point iterate: centred, q2 > 0
    presolved = can_presolve and cond.kind in ("identity", "lyapunov")
    if presolved:
        cond = presolve(cond) or cond
    res = chain(cond, first)
    if res["status"] != OPTIMAL and not any("Q1" in r for r in tried) and can_presolve and not presolved:
        again = presolve(cond)
        if again is not None:
            res = chain(again, first)
    if res["status"] != OPTIMAL and len(cfg.solvers) > 1:
        with_point = [r for r in tried if "Q1" in r]
        start = recentred_conditioning(with_point[-1]["Q1"], with_point[-1]["q2"]) if with_point else cond
        res = _ql_solve_in(spec, Y, cfg, start, cfg.solvers[1:])
        tried.append(res)
        if res["status"] != OPTIMAL and "Q1" in res:
            chain(recentred_conditioning(res["Q1"], res["q2"]), first)
    usable = [r for r in tried if r["status"] in USABLE and "Q1" in r]
    optimal = [r for r in usable if r["status"] == OPTIMAL]
    best = optimal[0] if optimal else (usable[-1] if usable else tried[-1])
    attempts.extend(a for r in tried for a in r["attempts"])
    seconds = time.perf_counter() - t0
    if best["status"] not in USABLE or "Q1" not in best:
        return {"status": best["status"], "solver": best["solver"], "attempts": attempts, "seconds": seconds}
    sign, ld = np.linalg.slogdet(best["Q1"])
    return _QL(
        Q1=best["Q1"],
        q2=best["q2"],
        L=best["L"],
        status=best["status"],
        solver=best["solver"],
        logdet_Q1=float(ld) if sign > 0 else float("-inf"),
        seconds=seconds,
        attempts=attempts,
    )


def _residual(W: Weights, v_bar: np.ndarray, ql: _QL) -> np.ndarray:
    Nt, _ = transformed_operator(W, v_bar)
    return Nt @ ql.Q - ql.L


@single_threaded_torch()
def admm_train(
    A_d: np.ndarray,
    B_d: np.ndarray,
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    init_weights: Weights,
    cfg: AdmmConfig,
    *,
    e_scale: np.ndarray | None = None,
    du_scale: np.ndarray | None = None,
    H: np.ndarray | None = None,
    h: np.ndarray | None = None,
) -> AdmmResult:
    """ADMM on (W; Q, L; Y). A_d, B_d: physical discrete plant (e⁺ = A_d e + B_d δu).

    x_*, y_*: data in network coordinates (x = e / e_scale, y = δu / du_scale). e_scale defaults
    to the Table I box (n_x = 12) and du_scale to ones; H, h as in ``solve_certificate``.
    Log entries: iter, mse_train, mse_val, frobenius (‖ÑQ − L‖_F after step 2), rel_change,
    logdet_Q1, solver, status, adam_seconds, sdp_seconds, sdp_solves (solver calls of the step,
    ``ql_step``), seconds.
    """
    t_start = time.perf_counter()
    x_train, y_train = _check_xy(x_train, y_train)
    x_val, y_val = _check_xy(x_val, y_val)
    W = tuple(np.array(w, dtype=np.float64) for w in init_weights)
    n_x = W[0].shape[1]
    if x_train.shape[1] != n_x or y_train.shape[1] != W[2].shape[0]:
        raise TrainError(
            f"x_train, y_train: widths {x_train.shape[1]}, {y_train.shape[1]}, "
            f"expected {n_x}, {W[2].shape[0]} from the weights"
        )
    if e_scale is None:
        if n_x != N_E:
            raise TrainError(f"e_scale: None, allowed only for the 12-D error (n_x = {n_x})")
        e_scale = SAFETY_BOX
    du_scale = np.ones(W[2].shape[0]) if du_scale is None else np.asarray(du_scale, dtype=np.float64)
    sysx = scale_system(A_d, B_d, e_scale, du_scale, H, h)

    init: dict[str, Any] = {}
    s = cfg.vbar_scale
    if s is None:
        c0 = solve_certificate(
            A_d, B_d, TanhPolicy(*W, e_scale=e_scale, du_scale=du_scale), H, h,
            margin=cfg.margin, solvers=cfg.solvers, n_verify=cfg.n_verify, seed=cfg.seed,
        )
        s = c0.vbar_scale if c0.vbar_scale is not None and c0.Q1 is not None else min(DEFAULT_SCALES)
        init.update(init_certificate_feasible=c0.feasible, init_certificate_logdet_Q1=c0.logdet_Q1,
                    init_certificate_seconds=c0.seconds)
    init["vbar_scale"] = s
    x_box_t = torch.from_numpy(sysx.x_box)

    def vbar(w: Weights) -> np.ndarray:
        return vbar_from_scale(w[0], w[1], sysx.x_box, s)

    Y = np.zeros((W[2].shape[0] + sum(w.shape[0] for w in W[:2]), n_x + sum(w.shape[0] for w in W[:2])))
    ql = ql_step(sysx, W, vbar(W), Y, cfg)
    if not isinstance(ql, _QL):
        raise AdmmError(f"initial (Q, L) SDP: status {ql['status']} ({ql['solver']}), need optimal")
    frob_prev = float(np.linalg.norm(_residual(W, vbar(W), ql)))
    init.update(status=ql.status, solver=ql.solver, frobenius=frob_prev, logdet_Q1=ql.logdet_Q1,
                sdp_solves=len(ql.attempts), seconds=time.perf_counter() - t_start)
    init_mse_val = mse(W, x_val, y_val)

    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    xt, yt = torch.from_numpy(x_train), torch.from_numpy(y_train)
    log: list[dict] = []
    converged = False
    bar = _progress(cfg.progress, cfg.max_iter, "ADMM")
    try:
        for k in range(cfg.max_iter):
            t0 = time.perf_counter()
            # (1) weights, Q, L, Y fixed.
            W0 = tuple(w * (1.0 + cfg.perturb * rng.uniform(-1.0, 1.0, size=w.shape)) for w in W)
            params = [torch.tensor(w, dtype=torch.float64, requires_grad=True) for w in W0]
            Q_t = torch.from_numpy(ql.Q)
            L_t = torch.from_numpy(ql.L)
            Y_t = torch.from_numpy(Y)
            opt = torch.optim.Adam(params, lr=cfg.lr)
            for _ in range(cfg.epochs):
                order = torch.randperm(len(xt), generator=gen)
                for i in range(0, len(order), cfg.batch_size):
                    idx = order[i : i + cfg.batch_size]
                    W1, W2, W3 = params
                    pred = torch.tanh(torch.tanh(xt[idx] @ W1.T) @ W2.T) @ W3.T
                    loss_nn = torch.mean((pred - yt[idx]) ** 2)
                    Rt = transformed_operator_torch(W1, W2, W3, x_box_t, s) @ Q_t - L_t
                    loss = cfg.eta_nn * loss_nn + torch.sum(Y_t * Rt) + cfg.rho / 2.0 * torch.sum(Rt**2)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
            W = tuple(p.detach().numpy().copy() for p in params)
            if not all(np.all(np.isfinite(w)) for w in W):
                raise AdmmError(f"iteration {k}: weights became non-finite after Adam (lr {cfg.lr})")
            t1 = time.perf_counter()
            # (2) (Q, L) with the network fixed.
            vb = vbar(W)
            new = ql_step(sysx, W, vb, Y, cfg, prev=ql)
            t2 = time.perf_counter()
            if isinstance(new, _QL):
                ql, status, solver, n_solves = new, new.status, new.solver, len(new.attempts)
            else:  # keep the previous (Q, L); the log says the step failed
                status, solver, n_solves = str(new["status"]), str(new["solver"]), len(new["attempts"])
            # (3) multiplier.
            R = _residual(W, vb, ql)
            Y = Y + cfg.rho * R
            frob = float(np.linalg.norm(R))
            rel = abs(frob - frob_prev) / max(frob_prev, 1e-12)
            frob_prev = frob
            entry = {
                "iter": k,
                "mse_train": mse(W, x_train, y_train),
                "mse_val": mse(W, x_val, y_val),
                "frobenius": frob,
                "rel_change": rel,
                "logdet_Q1": ql.logdet_Q1,
                "solver": solver,
                "status": status,
                "adam_seconds": t1 - t0,
                "sdp_seconds": t2 - t1,
                "sdp_solves": n_solves,
                "seconds": time.perf_counter() - t0,
            }
            log.append(entry)
            if bar is not None:
                bar[0].update(bar[1], advance=1, description=f"ADMM ‖ÑQ−L‖ {frob:.3e} mse {entry['mse_val']:.3e}")
            if rel < cfg.tol_rel and status in USABLE and k + 1 >= cfg.min_iter:
                converged = True
                break
    finally:
        if bar is not None:
            bar[0].stop()
    cert = None
    if cfg.final_certificate:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            scales = sorted({min(1.0, s * 2.0**0.5), s, s / 2.0**0.5}, reverse=True)
            cert = solve_certificate(
                A_d, B_d, TanhPolicy(*W, e_scale=e_scale, du_scale=du_scale), H, h,
                margin=cfg.margin, solvers=cfg.solvers, n_verify=cfg.n_verify, seed=cfg.seed, scales=scales,
            )
    return AdmmResult(
        weights=W,  # type: ignore[arg-type]
        certificate=cert,
        log=log,
        converged=converged,
        n_iter=len(log),
        vbar_scale=s,
        init_mse_val=init_mse_val,
        init=init,
    )
