"""ADMM training of the tanh network with the LMI certificate (the paper's eq. 9, Table IV).

Augmented loss, in the scaled coordinates of ``trainer.roa``:
    η_NN·MSE − η_ROA·log det Q1 + tr(Yᵀ(Ñ(W)Q − L)) + ρ/2‖Ñ(W)Q − L‖²_F.
Start: (Q, L) from the certificate SDP of the initial weights (L = ÑQ, a feasible point of the
(Q, L) step) and Y = 0. Per macro-iteration:
(1) perturb the previous weights by ±``perturb`` (relative, uniform) and run Adam on the weights
    with Q, L, Y fixed (gradients flow through α(W) and the layer-tied bounds);
(2) the (Q, L) SDP with the network fixed: max η_ROA·log det Q1 − tr(Yᵀ(ÑQ − L)) − ρ/2‖ÑQ − L‖²_F
    s.t. the decay LMI of ``trainer.roa`` in (Q1, Q2, L) at every plant, the box, the layer-tied
    sector rows and the force rows of the current weights (warm-started from the last step);
(3) Y ← Y + ρ(ÑQ − L).
Stop when the relative change of ‖ÑQ − L‖_F is below ``tol_rel`` (the paper's 0.08, checked from
``min_iter`` macro-iterations on) or after ``max_iter``. ADMM only drives ÑQ ≈ L; the result's
certificate is a separate ``trainer.roa.certify_network`` at the same layer scales (s1, s2), and
only its accepted answer counts.

The layer scales are fixed for the whole run: those of the certificate the run is trained for.
``AdmmConfig.scales`` gives them; None takes the best scales of a certificate search on the
initial weights. Adam steps on the whole training set by default (``batch_size`` 0): the
network is 12-10-10-6, so a full-batch step over 80 000 samples costs about as much as a few
512-sample ones, and Table IV's epoch budget runs in seconds per macro-iteration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.linalg
import torch

from controller.nn_policy import TanhPolicy
from trainer.certificate import (
    OPTIMAL,
    CertificateError,
    Conditioning,
    loop_transform,
    lyapunov_conditioning,
    operator_form,
    recentred_conditioning,
    solve_problem,
    stack_operator,
)
from trainer.network import (
    TrainError,
    Weights,
    _check_xy,
    _progress,
    mse,
    single_threaded_torch,
    tied_operator_torch,
)
from trainer.roa import (
    NnProblem,
    Plant,
    RoaCertificate,
    RoaConfig,
    certify_network,
    cp_problem,
    sectors,
)

#: Statuses whose (Q, L) the ADMM step may use (the final certificate demands "optimal").
USABLE = (OPTIMAL, "optimal_inaccurate")


class AdmmError(TrainError):
    """The ADMM loop cannot proceed (one line: which step, what status)."""


@dataclass(frozen=True)
class AdmmConfig:
    """Defaults from the paper's Table IV (ρ, η_NN, η_ROA, 1500 epochs, 100 macro-iterations, 0.08)."""

    rho: float = 4000.0
    eta_nn: float = 2000.0
    eta_roa: float = 100.0
    epochs: int = 1500
    lr: float = 1e-3
    batch_size: int = 0  # 0: the whole training set per Adam step
    max_iter: int = 100
    min_iter: int = 2
    tol_rel: float = 0.08
    perturb: float = 0.1
    scales: tuple[float, float] | None = None  # (s1, s2); None: search on the initial weights
    roa: RoaConfig = field(default_factory=RoaConfig)
    seed: int = 0
    progress: bool = False
    final_certificate: bool = True

    def __post_init__(self) -> None:
        for name in ("rho", "eta_nn", "eta_roa", "lr", "tol_rel"):
            if not getattr(self, name) > 0:
                raise TrainError(f"{name}: {getattr(self, name)}, expected > 0")
        for name in ("epochs", "max_iter", "min_iter"):
            if getattr(self, name) < 1:
                raise TrainError(f"{name}: {getattr(self, name)}, expected >= 1")
        if self.batch_size < 0:
            raise TrainError(f"batch_size: {self.batch_size}, expected >= 1, or 0 for the whole set")
        if not 0.0 <= self.perturb < 1.0:
            raise TrainError(f"perturb: {self.perturb}, expected in [0, 1)")
        if self.scales is not None and not all(0.0 < s <= 1.0 for s in self.scales):
            raise TrainError(f"scales: {self.scales}, expected (s1, s2) each in (0, 1], or None (search)")


@dataclass
class AdmmResult:
    weights: Weights
    certificate: RoaCertificate | None
    log: list[dict]  # per macro-iteration, see ``admm_train``
    converged: bool  # stopped on the relative-change criterion
    n_iter: int
    scales: tuple[float, float]
    init_mse_val: float
    init: dict = field(default_factory=dict)  # the initial (Q, L): status, frobenius, log det


@dataclass
class _QL:
    Q1: np.ndarray
    q2: np.ndarray
    L: np.ndarray
    status: str
    solver: str
    logdet_Q1: float
    seconds: float
    attempts: list[dict] = field(default_factory=list)

    @property
    def Q(self) -> np.ndarray:
        return scipy.linalg.block_diag(self.Q1, np.diag(self.q2))


def _operator(W: Weights, x_box: np.ndarray, s: tuple[float, float]) -> np.ndarray:
    sec = sectors(W, x_box, *s)
    return stack_operator(loop_transform(operator_form(*W), sec.alpha))


def _ql_solve_in(prob: NnProblem, W: Weights, s: tuple[float, float], Y: np.ndarray, cfg: AdmmConfig,
                 cond: Conditioning, solvers: tuple[str, ...]) -> dict[str, Any]:
    """One (Q, L) SDP in the coordinates of ``cond`` (``trainer.certificate.Conditioning``).

    The variable is the residual R̃ = Ñ_c Q̃ − L̃ of the solve coordinates instead of L̃ (a linear
    bijection, so the same problem, with a smaller constraint matrix for the penalty's copy)."""
    spec, _, why = prob.spec(*s)
    if spec is None:
        return {"status": "infeasible", "solver": "", "attempts": [], "why": why}
    cs = spec.conditioned(cond)
    Nt_c = stack_operator(cs.lt)
    n_x = cs.plants[0][0].shape[0]
    n_u = cs.plants[0][1].shape[1]
    n_phi = cs.lt.Nt_vw.shape[0]
    Ru_i = np.diag(np.concatenate([np.ones(n_u), 1.0 / cond.d]))
    Rx_i = scipy.linalg.block_diag(cond.Ti, np.diag(1.0 / cond.d))
    Rt = cp.Variable((n_u + n_phi, n_x + n_phi))
    R = Ru_i @ Rt @ Rx_i.T  # ÑQ − L in the original coordinates

    def L_var(Q1, Q2):
        Q = cp.bmat([[Q1, np.zeros((n_x, n_phi))], [np.zeros((n_phi, n_x)), Q2]])
        return Nt_c @ Q - Rt

    def objective(Q1, q2, L):
        return cfg.eta_roa * cp.log_det(Q1) - cp.sum(cp.multiply(Y, R)) - cfg.rho / 2.0 * cp.sum_squares(R)

    problem, Q1, q2, _ = cp_problem(cs, objective, L_var)
    status, solver, attempts = solve_problem(problem, solvers)
    out: dict[str, Any] = {"status": status, "solver": solver, "attempts": attempts}
    if Q1.value is None or q2.value is None or Rt.value is None:
        return out
    Qt = 0.5 * (Q1.value + Q1.value.T)
    qt = np.maximum(np.asarray(q2.value, dtype=np.float64), 1e-300)
    Lt = Nt_c @ scipy.linalg.block_diag(Qt, np.diag(qt)) - np.asarray(Rt.value, dtype=np.float64)
    out["Q1"], out["q2"] = cond.to_original(Qt, qt)
    out["L"] = Ru_i @ Lt @ Rx_i.T
    return out


def ql_step(prob: NnProblem, W: Weights, s: tuple[float, float], Y: np.ndarray, cfg: AdmmConfig,
            start: Conditioning, max_polish: int = 2) -> _QL | dict:
    """Step (2) from the coordinates ``start`` (the previous point recentred): the first solver, a
    non-optimal point recentred and solved again (``max_polish`` times); the other solvers only
    when the first left no point at all.
    Returns _QL, or a dict with the failed status."""
    t0 = time.perf_counter()
    names = prob.cfg.solvers
    tried: list[dict] = []
    cond = start
    for _ in range(max_polish + 1):
        res = _ql_solve_in(prob, W, s, Y, cfg, cond, names[:1])
        tried.append(res)
        if "Q1" not in res and len(names) > 1:  # no point at all: the other solvers, from the same start
            res = _ql_solve_in(prob, W, s, Y, cfg, cond, names[1:])
            tried.append(res)
        if res["status"] == OPTIMAL or "Q1" not in res:
            break
        if np.linalg.eigvalsh(res["Q1"])[0] <= 0 or np.min(res["q2"]) <= 0:
            break
        cond = recentred_conditioning(res["Q1"], res["q2"])
    usable = [r for r in tried if r["status"] in USABLE and "Q1" in r]
    best = ([r for r in usable if r["status"] == OPTIMAL] or usable or tried)[-1]
    attempts = [a for r in tried for a in r["attempts"]]
    seconds = time.perf_counter() - t0
    if best["status"] not in USABLE or "Q1" not in best:
        return {"status": best["status"], "solver": best.get("solver", ""), "attempts": attempts,
                "seconds": seconds, "why": best.get("why", "")}
    sign, ld = np.linalg.slogdet(best["Q1"])
    return _QL(Q1=best["Q1"], q2=best["q2"], L=best["L"], status=best["status"], solver=best["solver"],
               logdet_Q1=float(ld) if sign > 0 else float("-inf"), seconds=seconds, attempts=attempts)


@single_threaded_torch()
def admm_train(
    plants: list[Plant],
    x_train: np.ndarray,
    y_train: np.ndarray,
    x_val: np.ndarray,
    y_val: np.ndarray,
    init_weights: Weights,
    cfg: AdmmConfig,
    *,
    e_scale: np.ndarray,
    du_scale: np.ndarray,
    box: np.ndarray,
    on_iteration: Any = None,
) -> AdmmResult:
    """ADMM on (W; Q, L; Y) over the plants (physical e⁺ = A_d e + B_d δu about u_d each).

    x_*, y_*: data in network coordinates (x = e / e_scale, y = δu / du_scale); box: the safety
    box [physical units]. on_iteration(entry, weights): called after every macro-iteration (a
    checkpoint hook). Log entries: iter, mse_train, mse_val, frobenius (‖ÑQ − L‖_F after step 2),
    rel_change, logdet_Q1, solver, status, adam_seconds, sdp_seconds, sdp_solves, seconds.
    Raises AdmmError when no certificate exists for the initial weights at the scales (nothing
    to start from) or the initial (Q, L) step fails.
    """
    t_start = time.perf_counter()
    x_train, y_train = _check_xy(x_train, y_train)
    x_val, y_val = _check_xy(x_val, y_val)
    W: Weights = tuple(np.array(w, dtype=np.float64) for w in init_weights)  # type: ignore[assignment]
    n_x = W[0].shape[1]
    if x_train.shape[1] != n_x or y_train.shape[1] != W[2].shape[0]:
        raise TrainError(f"x_train, y_train: widths {x_train.shape[1]}, {y_train.shape[1]}, "
                         f"expected {n_x}, {W[2].shape[0]} from the weights")
    e_scale = np.asarray(e_scale, dtype=np.float64)
    du_scale = np.asarray(du_scale, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64)

    def problem(w: Weights) -> NnProblem:
        return NnProblem(w, e_scale, du_scale, box, tuple(plants), cfg.roa)

    # The certificate of the initial weights: the scales to train at and a feasible (Q, L) start.
    c0 = certify_network(problem(W), None if cfg.scales is None else [cfg.scales], widen=False)
    init: dict[str, Any] = {"certificate_feasible": c0.feasible, "certificate_logdet_Q1": c0.logdet_Q1,
                            "certificate_reason": c0.reason, "certificate_seconds": c0.seconds}
    if cfg.scales is None and c0.s1 is None:
        raise AdmmError(f"initial certificate search: no admissible layer scales ({c0.reason})")
    s = (float(c0.s1), float(c0.s2)) if cfg.scales is None else tuple(cfg.scales)
    init["scales"] = list(s)
    x_box = box / e_scale
    x_box_t = torch.from_numpy(x_box)
    Y = np.zeros((W[2].shape[0] + W[0].shape[0] + W[1].shape[0], n_x + W[0].shape[0] + W[1].shape[0]))
    if c0.Q1 is not None and c0.lam is not None:  # a certified start: its point, recentred
        start = recentred_conditioning(c0.Q1, 1.0 / c0.lam)
        init["start"] = "the initial weights' certificate"
    else:  # not certified at these scales: the (Q, L) step still has L free
        spec, sec, why = problem(W).spec(*s)
        if spec is None:
            raise AdmmError(f"initial (Q, L) SDP: {why}")
        try:
            start = lyapunov_conditioning(problem(W).linearisation(), spec.rows, 1.0 / sec.v_bar)
        except CertificateError:
            start = Conditioning(np.eye(n_x), 1.0 / sec.v_bar, "identity")
        init["start"] = f"{start.kind} coordinates (the initial weights are not certified: {c0.reason})"
    ql = ql_step(problem(W), W, s, Y, cfg, start)
    if not isinstance(ql, _QL):
        raise AdmmError(f"initial (Q, L) SDP: status {ql['status']} ({ql['solver']}) {ql.get('why', '')}, need optimal")
    frob_prev = float(np.linalg.norm(_operator(W, x_box, s) @ ql.Q - ql.L))
    init.update(status=ql.status, solver=ql.solver, frobenius=frob_prev, logdet_Q1=ql.logdet_Q1,
                seconds=time.perf_counter() - t_start)
    init_mse_val = mse(W, x_val, y_val)

    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    xt, yt = torch.from_numpy(x_train), torch.from_numpy(y_train)
    bs = len(xt) if cfg.batch_size == 0 else cfg.batch_size
    log: list[dict] = []
    converged = False
    bar = _progress(cfg.progress, cfg.max_iter, "ADMM")
    try:
        for k in range(cfg.max_iter):
            t0 = time.perf_counter()
            # (1) weights, with Q, L, Y fixed.
            W0 = tuple(w * (1.0 + cfg.perturb * rng.uniform(-1.0, 1.0, size=w.shape)) for w in W)
            params = [torch.tensor(w, dtype=torch.float64, requires_grad=True) for w in W0]
            Q_t, L_t, Y_t = torch.from_numpy(ql.Q), torch.from_numpy(ql.L), torch.from_numpy(Y)
            opt = torch.optim.Adam(params, lr=cfg.lr)
            for ep in range(cfg.epochs):
                order = torch.randperm(len(xt), generator=gen) if bs < len(xt) else None
                for i in range(0, len(xt), bs):
                    W1, W2, W3 = params
                    xb, yb = (xt, yt) if order is None else (xt[order[i:i + bs]], yt[order[i:i + bs]])
                    pred = torch.tanh(torch.tanh(xb @ W1.T) @ W2.T) @ W3.T
                    loss_nn = torch.mean((pred - yb) ** 2)
                    Rt = tied_operator_torch(W1, W2, W3, x_box_t, s[0], s[1]) @ Q_t - L_t
                    loss = cfg.eta_nn * loss_nn + torch.sum(Y_t * Rt) + cfg.rho / 2.0 * torch.sum(Rt**2)
                    opt.zero_grad()
                    loss.backward()
                    opt.step()
                if bar is not None and ep % 50 == 0:
                    bar[0].update(bar[1], description=f"ADMM {k + 1}: Adam epoch {ep}/{cfg.epochs}")
            W = tuple(p.detach().numpy().copy() for p in params)  # type: ignore[assignment]
            if not all(np.all(np.isfinite(w)) for w in W):
                raise AdmmError(f"iteration {k}: weights became non-finite after Adam (lr {cfg.lr})")
            t1 = time.perf_counter()
            if bar is not None:
                bar[0].update(bar[1], description=f"ADMM {k + 1}: (Q, L) SDP")
            # (2) (Q, L) with the network fixed, from the last point.
            new = ql_step(problem(W), W, s, Y, cfg, recentred_conditioning(ql.Q1, ql.q2))
            t2 = time.perf_counter()
            if isinstance(new, _QL):
                ql, status, solver, n_solves = new, new.status, new.solver, len(new.attempts)
            else:  # keep the previous (Q, L); the log says the step failed
                status, solver, n_solves = str(new["status"]), str(new["solver"]), len(new["attempts"])
            # (3) multiplier.
            R = _operator(W, x_box, s) @ ql.Q - ql.L
            Y = Y + cfg.rho * R
            frob = float(np.linalg.norm(R))
            rel = abs(frob - frob_prev) / max(frob_prev, 1e-12)
            frob_prev = frob
            entry = {"iter": k, "mse_train": mse(W, x_train, y_train), "mse_val": mse(W, x_val, y_val),
                     "frobenius": frob, "rel_change": rel, "logdet_Q1": ql.logdet_Q1, "solver": solver,
                     "status": status, "adam_seconds": t1 - t0, "sdp_seconds": t2 - t1, "sdp_solves": n_solves,
                     "seconds": time.perf_counter() - t0}
            log.append(entry)
            if on_iteration is not None:
                on_iteration(entry, W)
            if bar is not None:
                bar[0].update(bar[1], advance=1,
                              description=f"ADMM {k + 1}: ‖ÑQ−L‖ {frob:.3e} (Δ {rel:.2f}) mse {entry['mse_val']:.3e}")
            if rel < cfg.tol_rel and status in USABLE and k + 1 >= cfg.min_iter:
                converged = True
                break
    finally:
        if bar is not None:
            bar[0].stop()
    cert = certify_network(problem(W), [s], widen=True) if cfg.final_certificate else None
    return AdmmResult(weights=W, certificate=cert, log=log, converged=converged, n_iter=len(log), scales=s,
                      init_mse_val=init_mse_val, init=init)


def policy_of(W: Weights, e_scale: np.ndarray, du_scale: np.ndarray) -> TanhPolicy:
    return TanhPolicy(*W, e_scale=e_scale, du_scale=du_scale)
