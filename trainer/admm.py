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
    DEFAULT_SCALES,
    OPTIMAL,
    Certificate,
    CertificateError,
    Conditioning,
    ScaledSystem,
    _nn_spec,
    _solve_conditioned,
    cp_lmi,
    lyapunov_conditioning,
    recentred_conditioning,
    scale_system,
    solve_certificate,
    solve_problem,
    stack_operator,
    transformed_operator,
    vbar_from_scale,
)
from trainer.network import TrainError, Weights, _check_xy, _progress, mse, transformed_operator_torch

#: Statuses whose (Q, L) the ADMM step may use (the final certificate demands "optimal").
USABLE = (OPTIMAL, "optimal_inaccurate")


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

    @property
    def Q(self) -> np.ndarray:
        return scipy.linalg.block_diag(self.Q1, np.diag(self.q2))


def _start_conditioning(
    sysx: ScaledSystem, W: Weights, v_bar: np.ndarray, prev: _QL | None, cfg: AdmmConfig
) -> Conditioning:
    """Solve coordinates of the (Q, L) step (``trainer.certificate.Conditioning``): the previous
    (Q1, q2) recentred; for the first step the certificate SDP (L = ÑQ, a restriction of this one)
    from the Lyapunov transform of the linearised loop, recentred on its point when it has one
    (seconds with Clarabel, where the first step alone fell back to SCS for ~80 s on the Go2
    model); else that Lyapunov transform; else the identity."""
    if prev is not None and np.all(np.isfinite(prev.Q1)) and np.all(prev.q2 > 0):
        return recentred_conditioning(prev.Q1, prev.q2)
    spec = _nn_spec(sysx, W, v_bar)
    try:
        lyap = lyapunov_conditioning(sysx.A_x + sysx.B_x @ W[2] @ W[1] @ W[0], spec.rows(), 1.0 / v_bar)
    except (CertificateError, np.linalg.LinAlgError):
        return Conditioning(np.eye(sysx.A_x.shape[0]), 1.0 / v_bar, "identity")
    res = _solve_conditioned(spec, cfg.margin, cfg.solvers[:1], lyap)
    if "Q1" in res and np.all(np.isfinite(res["Q1"])) and np.all(res["q2"] > 0):
        return recentred_conditioning(res["Q1"], res["q2"])
    return lyap


def ql_step(
    sysx: ScaledSystem, W: Weights, v_bar: np.ndarray, Y: np.ndarray, cfg: AdmmConfig, prev: _QL | None = None
) -> _QL | dict:
    """Step (2): the (Q, L) SDP with the network fixed. Returns _QL, or a dict with the failed status.

    Solved in the conditioned coordinates of ``trainer.certificate`` (x̃ = T x, channels scaled by
    d; ``prev``: the previous step's answer, recentred): LMI (5) is a congruence of the original
    one, the linear rows are unchanged, and L maps as L = R_u⁻¹ L̃ R_x⁻ᵀ with R_u = blkdiag(I, D),
    R_x = blkdiag(T, D). The objective is the original one (log det Q1 up to a constant; the
    multiplier and penalty terms on ÑQ − L in the original coordinates), so only the numerics
    change. The returned Q1, q2, L are in the original scaled coordinates.
    """
    t0 = time.perf_counter()
    cond = _start_conditioning(sysx, W, v_bar, prev, cfg)
    spec = _nn_spec(sysx, W, v_bar)
    cs = spec.conditioned(cond)
    Nt_c = stack_operator(cs.lt)
    n_x = sysx.A_x.shape[0]
    n_u = sysx.B_x.shape[1]
    n_phi = v_bar.shape[0]
    Ru_i = np.diag(np.concatenate([np.ones(n_u), 1.0 / cond.d]))
    Rx_i = scipy.linalg.block_diag(cond.Ti, np.diag(1.0 / cond.d))
    Q1 = cp.Variable((n_x, n_x), symmetric=True)
    q2 = cp.Variable(n_phi)
    Q2 = cp.diag(q2)
    L = cp.Variable((n_u + n_phi, n_x + n_phi))
    Q = cp.bmat([[Q1, np.zeros((n_x, n_phi))], [np.zeros((n_phi, n_x)), Q2]])
    R = Ru_i @ (Nt_c @ Q - L) @ Rx_i.T  # ÑQ − L in the original coordinates
    M = cp_lmi(cs.A, cs.B, Q1, Q2, L, n_u)
    rows = cs.rows()
    cons = [
        M >> cfg.margin * np.eye(M.shape[0]),
        cp.sum(cp.multiply(rows @ Q1, rows), axis=1) <= 1.0,
    ]
    obj = cfg.eta_roa * cp.log_det(Q1) - cp.sum(cp.multiply(Y, R)) - cfg.rho / 2.0 * cp.sum_squares(R)
    prob = cp.Problem(cp.Maximize(obj), cons)
    status, solver, attempts = solve_problem(prob, cfg.solvers)
    seconds = time.perf_counter() - t0
    if status not in USABLE or Q1.value is None or q2.value is None or L.value is None:
        return {"status": status, "solver": solver, "attempts": attempts, "seconds": seconds}
    Q1v, q2v = cond.to_original(0.5 * (Q1.value + Q1.value.T), np.asarray(q2.value, dtype=np.float64))
    sign, ld = np.linalg.slogdet(Q1v)
    return _QL(
        Q1=Q1v,
        q2=q2v,
        L=Ru_i @ np.asarray(L.value, dtype=np.float64) @ Rx_i.T,
        status=status,
        solver=solver,
        logdet_Q1=float(ld) if sign > 0 else float("-inf"),
        seconds=seconds,
    )


def _residual(W: Weights, v_bar: np.ndarray, ql: _QL) -> np.ndarray:
    Nt, _ = transformed_operator(W, v_bar)
    return Nt @ ql.Q - ql.L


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
    logdet_Q1, solver, status, adam_seconds, sdp_seconds, seconds.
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
                seconds=time.perf_counter() - t_start)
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
                ql, status, solver = new, new.status, new.solver
            else:  # keep the previous (Q, L); the log says the step failed
                status, solver = str(new["status"]), str(new["solver"])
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
