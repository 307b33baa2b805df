"""Building blocks of the Lyapunov/LMI certificate for the bias-free tanh network (Theorem 1).

The certificate itself (its LMI with a built-in decay, the layer-tied sector bounds, force rows,
the acceptance rule and the search) is ``trainer.roa``; this module holds what it is built from:

* the ZOH discretisation of the two-leg model (``zoh``);
* the operator form [v; u] = N [x; w], w = tanh(v), v = [v1; v2] (``operator_form``), the local
  sector of tanh on |v_i| <= v̄_i, [α_i, 1] with α_i = tanh(v̄_i)/v̄_i (``sector_alpha``), and the
  loop transformation to [-1, 1] (``loop_transform``, ``stack_operator``: Ñ, the rows of L = ÑQ);
* the numerics: ``Conditioning``, a congruence C = blkdiag(T, D, T, D) (x̃ = T x, network channels
  v̂ = D v) that maps a certificate to a certificate (P = Tᵀ P̃ T, q2 = q̂ / d², log det Q1 =
  log det Q̃1 − 2 log|det T|). At 500 Hz the closed loop has modes from about −3 /s to −335 /s,
  A ≈ I with ~1 % contraction per step on the slow mode, and in the Table-I coordinates the
  optimal Q1 has a condition number of 1e4–1e5 and the multipliers q2 spread over 1e5: Clarabel
  stopped with NumericalError on the 12-state network SDPs unless solved in coordinates where
  the point is near (I, 1): the discrete Lyapunov matrix of the nominal closed loop first
  (``lyapunov_conditioning``), then the previous solution recentred (``recentred_conditioning``);
* ``solve_problem`` (solvers in turn, BLAS on one thread), ``equilibrated_min_eig`` (a
  scale-free smallest eigenvalue, reported, never used as a test), ``sample_ellipsoid``.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import cvxpy as cp
import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

V_BAR_MIN = 1e-6
OPTIMAL = "optimal"


class CertificateError(Exception):
    """Bad input to the certificate maths (one-line message: field, value, what is allowed)."""


Weights = tuple[np.ndarray, np.ndarray, np.ndarray]


# ---------------------------------------------------------------------------------------------
# Discretisation, operator form, sectors, loop transformation
# ---------------------------------------------------------------------------------------------


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: expm([[A, B], [0, 0]] dt) = [[A_d, B_d], [0, I]].

    A: (n, n) [1/s], B: (n, m), dt: sample period [s].
    """
    A = np.asarray(A, dtype=np.float64)
    B = np.asarray(B, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise CertificateError(f"A: shape {A.shape}, expected a square matrix (n, n)")
    if B.ndim != 2 or B.shape[0] != A.shape[0]:
        raise CertificateError(f"B: shape {B.shape}, expected ({A.shape[0]}, m)")
    if not dt > 0:
        raise CertificateError(f"dt: {dt}, expected a period > 0 [s]")
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = scipy.linalg.expm(M * dt)
    return E[:n, :n].copy(), E[:n, n:].copy()


class OperatorForm(NamedTuple):
    """[v; u] = [[N_vx, N_vw], [N_ux, N_uw]] [x; w], w = tanh(v)."""

    N_vx: np.ndarray  # (n1 + n2, n_x)
    N_vw: np.ndarray  # (n1 + n2, n1 + n2)
    N_ux: np.ndarray  # (n_u, n_x)
    N_uw: np.ndarray  # (n_u, n1 + n2)


class LoopTransformed(NamedTuple):
    """Ñ after the loop transformation to the sector [-1, 1]: v = Ñ_vx x + Ñ_vw z, u = Ñ_ux x + Ñ_uw z."""

    Nt_vx: np.ndarray
    Nt_vw: np.ndarray
    Nt_ux: np.ndarray
    Nt_uw: np.ndarray


def _weights(W1: np.ndarray, W2: np.ndarray, W3: np.ndarray) -> Weights:
    W1, W2, W3 = (np.asarray(w, dtype=np.float64) for w in (W1, W2, W3))
    if W1.ndim != 2 or W2.ndim != 2 or W3.ndim != 2:
        raise CertificateError(f"weights: shapes {W1.shape}, {W2.shape}, {W3.shape}, expected three matrices")
    if W2.shape[1] != W1.shape[0] or W3.shape[1] != W2.shape[0]:
        raise CertificateError(
            f"weights: shapes {W1.shape}, {W2.shape}, {W3.shape} do not chain (n1, n_x), (n2, n1), (n_u, n2)"
        )
    return W1, W2, W3


def operator_form(W1: np.ndarray, W2: np.ndarray, W3: np.ndarray) -> OperatorForm:
    """N_vx = [W1; 0], N_vw = [[0, 0], [W2, 0]], N_ux = 0, N_uw = [0, W3]."""
    W1, W2, W3 = _weights(W1, W2, W3)
    n1, n_x = W1.shape
    n2 = W2.shape[0]
    n_u = W3.shape[0]
    n_phi = n1 + n2
    N_vx = np.zeros((n_phi, n_x))
    N_vx[:n1] = W1
    N_vw = np.zeros((n_phi, n_phi))
    N_vw[n1:, :n1] = W2
    N_ux = np.zeros((n_u, n_x))
    N_uw = np.zeros((n_u, n_phi))
    N_uw[:, n1:] = W3
    return OperatorForm(N_vx, N_vw, N_ux, N_uw)


def sector_alpha(v_bar: np.ndarray) -> np.ndarray:
    """Lower sector slope α_i = tanh(v̄_i)/v̄_i of tanh on |v| <= v̄_i (α = 1 at v̄ = 0)."""
    v = np.abs(np.asarray(v_bar, dtype=np.float64))
    small = v < 1e-4
    safe = np.where(small, 1.0, v)
    return np.where(small, 1.0 - v**2 / 3.0 + 2.0 * v**4 / 15.0, np.tanh(safe) / safe)


def loop_transform(opf: OperatorForm, alpha: np.ndarray) -> LoopTransformed:
    """Transform the sector [α, 1] to [-1, 1] (A = diag(α), B = I), DESIGN.md formulas."""
    alpha = np.asarray(alpha, dtype=np.float64)
    n_phi = opf.N_vw.shape[0]
    if alpha.shape != (n_phi,):
        raise CertificateError(f"alpha: shape {alpha.shape}, expected ({n_phi},)")
    s_plus = np.diag((alpha + 1.0) / 2.0)
    s_minus = np.diag((1.0 - alpha) / 2.0)
    M = np.eye(n_phi) - opf.N_vw @ s_plus
    Nt_vx = np.linalg.solve(M, opf.N_vx)
    Nt_vw = np.linalg.solve(M, opf.N_vw @ s_minus)
    Nt_ux = opf.N_ux + opf.N_uw @ s_plus @ Nt_vx
    Nt_uw = opf.N_uw @ s_minus + opf.N_uw @ s_plus @ Nt_vw
    return LoopTransformed(Nt_vx, Nt_vw, Nt_ux, Nt_uw)


def stack_operator(lt: LoopTransformed) -> np.ndarray:
    """Ñ = [[Ñ_ux, Ñ_uw], [Ñ_vx, Ñ_vw]], shape (n_u + n_φ, n_x + n_φ) (rows of L in eq. 8)."""
    return np.block([[lt.Nt_ux, lt.Nt_uw], [lt.Nt_vx, lt.Nt_vw]])


# ---------------------------------------------------------------------------------------------
# Scaled system
# ---------------------------------------------------------------------------------------------


# ---------------------------------------------------------------------------------------------
# LMI assembly (cvxpy and numpy)
# ---------------------------------------------------------------------------------------------


#: Solver options. Clarabel: the compact chordal format (cvxpy's default) failed with
#: NumericalError on most conditioned 12-state network SDPs where the non-compact one solved them.
CLARABEL_OPTIONS: dict[str, Any] = {"chordal_decomposition_compact": False}
SCS_OPTIONS: dict[str, Any] = {"eps_abs": 1e-7, "eps_rel": 1e-7}
SCS_MAX_ITERS = 50_000


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """BLAS (OpenBLAS) on one thread inside the block, its previous counts restored after
    (``threadpoolctl``).

    Why, around the solver calls: Clarabel's PSD cones call LAPACK/BLAS through scipy's OpenBLAS on
    matrices of at most 64 × 64, too small for its threads to help, and between calls its worker
    spin-waits: over one Go2 (Q, L) SDP solve on the 2-core bench host 30 % of the CPU samples were
    OpenBLAS's ``blas_thread_server``, competing with Clarabel's own (faer) threads. On one thread
    the iterates are bit-identical (checked on the four solves of a bench run) and the solve took
    8.1–8.4 s instead of 12.5–14.1 s with the other core busy. Clarabel's own threads are left alone.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def solve_problem(
    problem: cp.Problem, solvers: Sequence[str], max_iter: int | None = None
) -> tuple[str, str, list[dict]]:
    """Solve with each solver in turn until one reports optimal -> (status, solver, attempts).

    attempts: [{"solver", "status", "seconds", "iterations"?, "error"?}]. When none is optimal the
    returned status is the last one seen (or "solver_error") and the variables hold that attempt.
    max_iter: an iteration cap for a solve whose point only picks coordinates (a capped solve ends
    "user_limit" with its last iterate; the tolerances are unchanged).
    """
    attempts: list[dict] = []
    status, used = "solver_error", ""
    for name in solvers:
        t0 = time.perf_counter()
        entry: dict[str, Any] = {"solver": name}
        try:
            with warnings.catch_warnings(), single_threaded_blas():
                warnings.simplefilter("ignore", UserWarning)  # inaccuracy shows in the status
                if name == "SCS":
                    iters = SCS_MAX_ITERS if max_iter is None else max_iter
                    problem.solve(solver=name, max_iters=iters, **SCS_OPTIONS)
                elif name == "CLARABEL":
                    cap = {} if max_iter is None else {"max_iter": max_iter}
                    problem.solve(solver=name, **CLARABEL_OPTIONS, **cap)
                else:
                    problem.solve(solver=name)
            entry["status"] = str(problem.status)
            if problem.solver_stats is not None and problem.solver_stats.num_iters is not None:
                entry["iterations"] = int(problem.solver_stats.num_iters)
        except cp.error.SolverError as exc:
            entry["status"] = "solver_error"
            entry["error"] = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        entry["seconds"] = time.perf_counter() - t0
        attempts.append(entry)
        status, used = entry["status"], name
        if status == OPTIMAL:
            break
    return status, used, attempts


# ---------------------------------------------------------------------------------------------
# Conditioning (a congruence that leaves the certificate unchanged)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Conditioning:
    """Coordinates the SDP is solved in: x̃ = T x (state), v̂ = d ⊙ v and ẑ = d ⊙ z (network channels).

    With C = blkdiag(T, diag(d), T, diag(d)), LMI (5) in (Q1, q2) equals Cᵀ⁻¹·(LMI (5) of the
    transformed data in Q̃1 = T Q1 Tᵀ, q̂ = d² q2)·C⁻¹, a congruence: one is positive definite exactly
    when the other is, the safety rows and sector ties are unchanged, and
    log det Q1 = log det Q̃1 − 2 log|det T|. The transformed data: A_t = T A_x T⁻¹, B_t = T B_x,
    H_t = H_x T⁻¹, W1_t = W1 T⁻¹, Ñ_vx → D Ñ_vx T⁻¹, Ñ_vw → D Ñ_vw D⁻¹, Ñ_ux → Ñ_ux T⁻¹,
    Ñ_uw → Ñ_uw D⁻¹ (D = diag(d)). d is None for the linear (LQR) certificate.
    """

    T: np.ndarray
    d: np.ndarray | None
    kind: str  # "identity" | "lyapunov" | "recentred" | "phase1"

    @property
    def Ti(self) -> np.ndarray:
        return np.linalg.inv(self.T)

    def to_original(self, Qt: np.ndarray, qt: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """(Q̃1, q̂) -> (Q1, q2) in the scaled coordinates x = e / e_scale."""
        Ti = self.Ti
        Q1 = Ti @ Qt @ Ti.T
        q2 = None if qt is None or self.d is None else np.asarray(qt) / self.d**2
        return 0.5 * (Q1 + Q1.T), q2


def spectral_radius(A: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(A))))


def equilibrated_min_eig(M: np.ndarray) -> float:
    """Smallest eigenvalue of D^-1/2 M D^-1/2, D = diag(M): a diagonal congruence (positive definite
    exactly when M is) that is free of M's scale (unit diagonal, so the value is in (0, 1] when M ≻ 0).

    The plain min eigenvalue carries a rounding error of about 1e-16·‖M‖, and ‖M‖ reaches 1e10+
    when a sector multiplier q2_i is large (an inactive channel); this one does not.
    """
    dg = np.diag(M)
    if np.any(~np.isfinite(M)) or np.any(dg <= 0):
        return float(np.min(dg)) if np.all(np.isfinite(dg)) else float("nan")
    s = 1.0 / np.sqrt(dg)
    return float(np.linalg.eigvalsh(s[:, None] * M * s[None, :])[0])


def lyapunov_conditioning(
    A_cl: np.ndarray, rows: np.ndarray, d: np.ndarray | None = None
) -> Conditioning:
    """T from the discrete Lyapunov matrix of a Schur-stable closed loop: A_clᵀPA_cl − P = −I,
    P = LLᵀ, T = c·Lᵀ, so the nominal loop T A_cl T⁻¹ contracts in the identity metric and Q̃1 = I is
    the Lyapunov ellipsoid, shrunk by c until every linear row r (safety rows, sector ties) has
    r Q1 rᵀ <= 1. Raises CertificateError when A_cl is not Schur stable."""
    rho = spectral_radius(A_cl)
    if not rho < 1.0:
        raise CertificateError(f"A_cl: spectral radius {rho:.6g}, expected < 1 for a Lyapunov transform")
    n = A_cl.shape[0]
    P = scipy.linalg.solve_discrete_lyapunov(A_cl.T, np.eye(n))
    Lc = np.linalg.cholesky(0.5 * (P + P.T))
    Q0 = scipy.linalg.cho_solve((Lc, True), np.eye(n))
    c = np.sqrt(np.max(np.einsum("ij,jk,ik->i", rows, Q0, rows)))
    return Conditioning(c * Lc.T, d, "lyapunov")


def recentred_conditioning(Q1: np.ndarray, q2: np.ndarray | None, kind: str = "recentred") -> Conditioning:
    """T, d with T Q1 Tᵀ = I and d² q2 = 1: the given point becomes (I, 1) (eigenvalues floored at
    1e-12 of the largest, so an inaccurate or nearly singular point still gives a transform)."""
    w, V = np.linalg.eigh(0.5 * (Q1 + Q1.T))
    w = np.maximum(w, 1e-12 * max(float(w[-1]), 1e-300))
    T = (V / np.sqrt(w)).T
    d = None
    if q2 is not None:
        q = np.asarray(q2, dtype=np.float64)
        d = 1.0 / np.sqrt(np.maximum(q, 1e-12 * max(float(np.max(q)), 1e-300)))
    return Conditioning(T, d, kind)


# ---------------------------------------------------------------------------------------------
# Certificate
# ---------------------------------------------------------------------------------------------


def sample_ellipsoid(Q1: np.ndarray, n: int, rng: np.random.Generator, boundary: float = 0.5) -> np.ndarray:
    """n points of E = {x: xᵀQ1⁻¹x <= 1}: a fraction ``boundary`` on its surface, the rest uniform inside."""
    n_x = Q1.shape[0]
    C = np.linalg.cholesky(0.5 * (Q1 + Q1.T))
    u = rng.standard_normal((n, n_x))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = rng.uniform(size=(n, 1)) ** (1.0 / n_x)
    n_b = int(round(boundary * n))
    r[:n_b] = 1.0
    return (u * r) @ C.T


def _ellipsoid_geometry(Q1: np.ndarray, e_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Q_e = Q1 * np.outer(e_scale, e_scale)
    semi = np.sqrt(np.maximum(np.linalg.eigvalsh(0.5 * (Q_e + Q_e.T)), 0.0))[::-1]
    return semi, np.sqrt(np.maximum(np.diag(Q_e), 0.0))


# ---------------------------------------------------------------------------------------------
# Force bounds over the certified set
# ---------------------------------------------------------------------------------------------


