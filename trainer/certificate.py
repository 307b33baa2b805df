"""Lyapunov/LMI stability certificate for the bias-free tanh network (the paper's Theorem 1).

Everything here works in the **scaled coordinates** of ``controller.nn_policy``:
x = e / e_scale (Table I box ⇒ |x_i| <= 1) and network output y with δu = du_scale ⊙ y, so
the plant the SDP sees is A_x = S⁻¹ A_d S, B_x = S⁻¹ B_d D (S = diag(e_scale), D = diag(du_scale))
and the safety rows become H_x = diag(1/h) H S with bound 1 (the pitfall: unscaled LMIs fail).

Operator form: [v; u] = N [x; w], w = tanh(v), v = [v1; v2] (first, second hidden layer).
Local sector: for |v_i| <= v̄_i, tanh lies in [α_i, 1], α_i = tanh(v̄_i)/v̄_i. Loop transformation
to [-1, 1] with A = diag(α), B = I gives Ñ (``loop_transform``) and the LMI (5) in
Q1 = P⁻¹, Q2 = Λ⁻¹ = diag(q2), L = ÑQ (Q = blkdiag(Q1, Q2)):

    [[Q1, 0, Q1Aᵀ + L1ᵀBᵀ, L3ᵀ], [0, Q2, L2ᵀBᵀ, L4ᵀ], [AQ1 + BL1, BL2, Q1, 0], [L3, L4, 0, Q2]] ≻ margin·I

with L1 = Ñ_ux Q1, L2 = Ñ_uw Q2, L3 = Ñ_vx Q1, L4 = Ñ_vw Q2, and (6): H_iᵀ Q1 H_i <= 1.

**v̄ ↔ ellipsoid consistency (choice made here).** v̄ is *fixed* before each SDP and tied to
the ellipsoid by constraints: first layer v̄1 = s·r with r the interval (IBP) bound of W1 x over
the scaled safety box, and the linear constraints W1_i Q1 W1_iᵀ <= v̄1_i² (so |v1_i| <= v̄1_i on
E(P)); second layer v̄2 = |W2| tanh(v̄1), the interval bound through the first layer's tanh range
(valid wherever |v1| <= v̄1, needing no constraint of its own). The scale s ∈ (0, 1] trades the
sector width (α) against the ellipsoid size; ``solve_certificate`` searches it on a log grid and
keeps the largest log det Q1. v̄ is floored at ``V_BAR_MIN`` so a zero row of W1 stays defined.

**Numerics (``Conditioning``).** At 500 Hz the closed loop has modes from about −3 /s to −335 /s,
A_Σ ≈ I with ~1 % contraction per step on the slow mode, and in the Table-I coordinates the
optimal Q1 has a condition number of 1e4–1e5 and the multipliers q2 spread over 1e5: Clarabel
stopped with NumericalError on every 12-state network SDP. Each SDP is therefore solved after a
congruence C = blkdiag(T, D, T, D) (x̃ = T x, network channels v̂ = D v), which maps a certificate
to a certificate (P = Tᵀ P̃ T, q2 = q̂ / d², log det Q1 = log det Q̃1 − 2 log|det T|): the first T
from the discrete Lyapunov matrix of the nominal closed loop (so the loop contracts in the
identity metric), d = 1/v̄; later ones recentred on the previous solution (Q̃1 = I, q̂ = 1,
continuation along the s grid), a non-optimal answer is re-solved recentred on itself, and a
phase-1 max-margin SDP separates an infeasible LMI from a numerical failure. ``margin`` applies in
these coordinates, where the LMI's diagonal blocks are ≈ I (a relative margin). The answer is
always mapped back to x = e / e_scale and checked there.

Only an "optimal" solver status, a positive minimum eigenvalue of the LMI re-assembled in numpy
from the solution in x = e / e_scale (equilibrated by its diagonal, ``equilibrated_min_eig``), and a
sampled verification with the real nonlinear network count as feasible.
"""

from __future__ import annotations

import contextlib
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cvxpy as cp
import numpy as np
import scipy.linalg
from threadpoolctl import threadpool_limits

from controller.nn_policy import TanhPolicy
from go2.constants import N_E, SAFETY_BOX

V_BAR_MIN = 1e-6
#: Coarse log grid of v̄ scales s searched by ``solve_certificate`` (descending).
DEFAULT_SCALES: tuple[float, ...] = tuple(2.0 ** (-k) for k in range(0, 13))
OPTIMAL = "optimal"
SCS_MAX_ITERS = 50_000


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


def ibp_bounds(W1: np.ndarray, W2: np.ndarray, x_box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interval bounds (v̄1, v̄2) of |v1| = |W1 x| and |v2| = |W2 tanh(v1)| over |x| <= x_box."""
    W1 = np.asarray(W1, dtype=np.float64)
    W2 = np.asarray(W2, dtype=np.float64)
    x_box = np.asarray(x_box, dtype=np.float64)
    if x_box.shape != (W1.shape[1],):
        raise CertificateError(f"x_box: shape {x_box.shape}, expected ({W1.shape[1]},)")
    v1 = np.abs(W1) @ x_box
    return v1, np.abs(W2) @ np.tanh(v1)


def ellipsoid_bounds(W1: np.ndarray, W2: np.ndarray, Q1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact first-layer bounds over E = {x: xᵀQ1⁻¹x <= 1}: v̄1_i = sqrt(W1_i Q1 W1_iᵀ);
    second layer through the first layer's tanh range: v̄2 = |W2| tanh(v̄1)."""
    W1 = np.asarray(W1, dtype=np.float64)
    W2 = np.asarray(W2, dtype=np.float64)
    v1 = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", W1, Q1, W1), 0.0))
    return v1, np.abs(W2) @ np.tanh(v1)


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


def vbar_from_scale(W1: np.ndarray, W2: np.ndarray, x_box: np.ndarray, scale: float) -> np.ndarray:
    """v̄ = [v̄1; v̄2] with v̄1 = max(scale·IBP(W1, x_box), V_BAR_MIN), v̄2 = |W2| tanh(v̄1) (floored)."""
    r1, _ = ibp_bounds(W1, W2, x_box)
    v1 = np.maximum(scale * r1, V_BAR_MIN)
    v2 = np.maximum(np.abs(np.asarray(W2, dtype=np.float64)) @ np.tanh(v1), V_BAR_MIN)
    return np.concatenate([v1, v2])


def transformed_operator(weights: Weights, v_bar: np.ndarray) -> tuple[np.ndarray, LoopTransformed]:
    """(Ñ stacked, its blocks) for weights and full v̄ (n1 + n2,)."""
    lt = loop_transform(operator_form(*weights), sector_alpha(v_bar))
    return stack_operator(lt), lt


# ---------------------------------------------------------------------------------------------
# Scaled system
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ScaledSystem:
    """x⁺ = A_x x + B_x y in scaled coordinates; safety rows |H_x x| <= 1."""

    A_x: np.ndarray
    B_x: np.ndarray
    H_x: np.ndarray
    e_scale: np.ndarray
    du_scale: np.ndarray
    x_box: np.ndarray  # box |x| <= x_box used as the IBP reference for v̄


def scale_system(
    A_d: np.ndarray,
    B_d: np.ndarray,
    e_scale: np.ndarray,
    du_scale: np.ndarray,
    H: np.ndarray | None = None,
    h: np.ndarray | None = None,
) -> ScaledSystem:
    """A_x = S⁻¹A_dS, B_x = S⁻¹B_dD, H_x = diag(1/h) H S. H None means the box |e_i| <= h_i.

    h: bounds in physical units (default the Table I box when n_x = 12).
    """
    A_d = np.asarray(A_d, dtype=np.float64)
    B_d = np.asarray(B_d, dtype=np.float64)
    n_x = A_d.shape[0]
    if A_d.shape != (n_x, n_x):
        raise CertificateError(f"A_d: shape {A_d.shape}, expected a square matrix")
    e_scale = np.asarray(e_scale, dtype=np.float64)
    du_scale = np.asarray(du_scale, dtype=np.float64)
    if e_scale.shape != (n_x,):
        raise CertificateError(f"e_scale: shape {e_scale.shape}, expected ({n_x},) to match A_d")
    if B_d.shape != (n_x, du_scale.shape[0]):
        raise CertificateError(f"B_d: shape {B_d.shape}, expected ({n_x}, {du_scale.shape[0]})")
    if h is None:
        if n_x != N_E:
            raise CertificateError(f"h: None, allowed only for the 12-D error (n_x = {n_x}); give the bounds")
        h = SAFETY_BOX
    h = np.asarray(h, dtype=np.float64)
    if H is None:
        H = np.eye(n_x)
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 2 or H.shape[1] != n_x or h.shape != (H.shape[0],):
        raise CertificateError(f"H, h: shapes {H.shape}, {h.shape}, expected (n_h, {n_x}) and (n_h,)")
    if np.any(h <= 0):
        raise CertificateError(f"h: {h.tolist()}, all bounds must be > 0")
    A_x = A_d * e_scale[None, :] / e_scale[:, None]
    B_x = B_d * du_scale[None, :] / e_scale[:, None]
    H_x = H * e_scale[None, :] / h[:, None]
    if np.allclose(H, np.eye(n_x)):
        x_box = h / e_scale
    else:  # general polytope: the box of the unit-bounded rows is not cheap; use the unit box.
        x_box = np.ones(n_x)
    return ScaledSystem(A_x, B_x, H_x, e_scale, du_scale, x_box)


def _split_policy(
    policy_or_weights: TanhPolicy | Sequence[np.ndarray],
) -> tuple[Weights, np.ndarray, np.ndarray]:
    if isinstance(policy_or_weights, TanhPolicy):
        p = policy_or_weights
        return (p.W1, p.W2, p.W3), p.e_scale, p.du_scale
    if len(policy_or_weights) != 3:
        raise CertificateError(f"policy_or_weights: {len(policy_or_weights)} arrays, expected (W1, W2, W3)")
    W = _weights(*policy_or_weights)
    return W, np.ones(W[0].shape[1]), np.ones(W[2].shape[0])


# ---------------------------------------------------------------------------------------------
# LMI assembly (cvxpy and numpy)
# ---------------------------------------------------------------------------------------------


def lmi_blocks(A_x, B_x, Q1, Q2, L1, L2, L3, L4, zeros) -> list[list[Any]]:
    """Block rows of LMI (5); works for numpy arrays and cvxpy expressions (``zeros`` makes 0 blocks)."""
    n_x = A_x.shape[0]
    n_phi = L4.shape[1]
    AQ = A_x @ Q1 + B_x @ L1
    BL2 = B_x @ L2
    return [
        [Q1, zeros(n_x, n_phi), AQ.T, L3.T],
        [zeros(n_phi, n_x), Q2, BL2.T, L4.T],
        [AQ, BL2, Q1, zeros(n_x, n_phi)],
        [L3, L4, zeros(n_phi, n_x), Q2],
    ]


def lmi_matrix(A_x: np.ndarray, B_x: np.ndarray, Q1: np.ndarray, q2: np.ndarray, L: np.ndarray) -> np.ndarray:
    """The assembled LMI (5) in numpy (symmetrised), L = [[L1, L2], [L3, L4]] of shape (n_u+n_φ, n_x+n_φ)."""
    n_x = Q1.shape[0]
    n_u = B_x.shape[1]
    L1, L2, L3, L4 = L[:n_u, :n_x], L[:n_u, n_x:], L[n_u:, :n_x], L[n_u:, n_x:]
    M = np.block(lmi_blocks(A_x, B_x, Q1, np.diag(q2), L1, L2, L3, L4, lambda r, c: np.zeros((r, c))))
    return 0.5 * (M + M.T)


def cp_lmi(
    A_x: np.ndarray, B_x: np.ndarray, Q1: cp.Expression, Q2: cp.Expression, L: cp.Expression, n_u: int
) -> cp.Expression:
    """LMI (5) as a symmetric cvxpy expression."""
    n_x = A_x.shape[0]
    L1, L2, L3, L4 = L[:n_u, :n_x], L[:n_u, n_x:], L[n_u:, :n_x], L[n_u:, n_x:]
    M = cp.bmat(lmi_blocks(A_x, B_x, Q1, Q2, L1, L2, L3, L4, lambda r, c: np.zeros((r, c))))
    return 0.5 * (M + M.T)


#: Solver options. Clarabel: the compact chordal format (cvxpy's default) failed with
#: NumericalError on most conditioned 12-state network SDPs where the non-compact one solved them.
CLARABEL_OPTIONS: dict[str, Any] = {"chordal_decomposition_compact": False}
SCS_OPTIONS: dict[str, Any] = {"eps_abs": 1e-7, "eps_rel": 1e-7}
#: Statuses after which the variables hold no usable point.
_NO_POINT = ("solver_error", "infeasible", "unbounded", "infeasible_inaccurate", "unbounded_inaccurate")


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


#: Random sector vertices tried by ``sector_vertex_radius`` (besides all-α): ~10 ms in all.
N_SECTOR_VERTICES = 128


def sector_vertex_radius(
    A_x: np.ndarray, B_x: np.ndarray, weights: Weights, v_bar: np.ndarray, n: int = N_SECTOR_VERTICES, seed: int = 0
) -> float:
    """Largest spectral radius of the linear loops A_x + B_x W3 Σ2 W2 Σ1 W1 over sector vertices
    Σ = diag(σ), σ_i ∈ {α_i, 1} (all α_i, then ``n`` random ones). A solution of LMI (5) makes V
    decrease along every one of them (a constant slope σ_i ∈ [α_i, 1] satisfies the sector
    inequality), so a radius >= 1 shows that LMI (5) is infeasible at this v̄; below 1 shows nothing.
    Used only to order the solves (``_solve_conditioned``'s phase1_first), never as a verdict."""
    W1, W2, W3 = weights
    alpha = sector_alpha(v_bar)
    n1 = W1.shape[0]
    rng = np.random.default_rng(seed)
    sig = np.vstack([alpha, np.where(rng.uniform(size=(n, alpha.shape[0])) < 0.5, alpha, 1.0)])
    loops = A_x + np.einsum("ij,kj,jl,kl,lm->kim", B_x @ W3, sig[:, n1:], W2, sig[:, :n1], W1)
    return float(np.max(np.abs(np.linalg.eigvals(loops))))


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


class _Spec(NamedTuple):
    """One certificate SDP in scaled coordinates. nn: x⁺ = A x + B y with the network (lt, W1, v1);
    linear: x⁺ = A x (the closed loop, B and lt None)."""

    A: np.ndarray
    B: np.ndarray | None
    H: np.ndarray
    lt: LoopTransformed | None
    W1: np.ndarray | None
    v1: np.ndarray | None

    @property
    def nn(self) -> bool:
        return self.lt is not None

    def rows(self) -> np.ndarray:
        """Linear rows r with r Q1 rᵀ <= 1: safety rows and (nn) the sector ties W1_i / v̄1_i."""
        return self.H if not self.nn else np.vstack([self.H, self.W1 / self.v1[:, None]])

    def lmi(self, Q1: np.ndarray, q2: np.ndarray | None) -> np.ndarray:
        """LMI (5) (or the linear [[Q1, Q1Aᵀ], [AQ1, Q1]]) in numpy, these coordinates."""
        if not self.nn:
            m = np.block([[Q1, (self.A @ Q1).T], [self.A @ Q1, Q1]])
            return 0.5 * (m + m.T)
        L = stack_operator(self.lt) @ scipy.linalg.block_diag(Q1, np.diag(q2))
        return lmi_matrix(self.A, self.B, Q1, q2, L)

    def conditioned(self, cond: Conditioning) -> _Spec:
        """The same SDP in the coordinates of ``cond`` (see ``Conditioning``)."""
        T, Ti = cond.T, cond.Ti
        A = T @ self.A @ Ti
        H = self.H @ Ti
        if not self.nn:
            return _Spec(A, None, H, None, None, None)
        d = cond.d
        lt = LoopTransformed(
            d[:, None] * (self.lt.Nt_vx @ Ti),
            d[:, None] * self.lt.Nt_vw / d[None, :],
            self.lt.Nt_ux @ Ti,
            self.lt.Nt_uw / d[None, :],
        )
        return _Spec(A, T @ self.B, H, lt, self.W1 @ Ti, self.v1)


def _sdp(spec: _Spec, objective: str, margin: float) -> tuple[cp.Problem, cp.Variable, cp.Variable | None, Any]:
    """cvxpy problem of ``spec`` (already conditioned). objective "logdet": max log det Q1 s.t.
    LMI ≻ margin·I and the linear rows; "margin" (phase 1): max t s.t. LMI ⪰ t·I,
    tr Q1 + Σ q2 <= n_x + n_φ (the LMI is homogeneous, so t* > 0 iff it is strictly feasible)."""
    n_x = spec.A.shape[0]
    Q1 = cp.Variable((n_x, n_x), symmetric=True)
    q2 = None
    if spec.nn:
        lt = spec.lt
        n_phi = lt.Nt_vw.shape[0]
        q2 = cp.Variable(n_phi)
        Q2 = cp.diag(q2)
        L = cp.bmat([[lt.Nt_ux @ Q1, lt.Nt_uw @ Q2], [lt.Nt_vx @ Q1, lt.Nt_vw @ Q2]])
        M = cp_lmi(spec.A, spec.B, Q1, Q2, L, spec.B.shape[1])
        size = n_x + n_phi
    else:
        M = cp.bmat([[Q1, (spec.A @ Q1).T], [spec.A @ Q1, Q1]])
        M = 0.5 * (M + M.T)
        size = n_x
    rows = spec.rows()
    if objective == "logdet":
        cons = [M >> margin * np.eye(M.shape[0]), cp.sum(cp.multiply(rows @ Q1, rows), axis=1) <= 1.0]
        return cp.Problem(cp.Maximize(cp.log_det(Q1)), cons), Q1, q2, None
    t = cp.Variable()
    tr = cp.trace(Q1) + (cp.sum(q2) if q2 is not None else 0.0)
    cons = [M >> t * np.eye(M.shape[0]), tr <= size, t <= 1.0]
    return cp.Problem(cp.Maximize(t), cons), Q1, q2, t


def _solve_in(spec: _Spec, cond: Conditioning, objective: str, margin: float, solvers: Sequence[str]) -> dict:
    """Solve ``spec`` in the coordinates of ``cond``; the point comes back in the original ones."""
    cs = spec.conditioned(cond)
    prob, Q1, q2, t = _sdp(cs, objective, margin)
    status, solver, attempts = solve_problem(prob, solvers)
    for a in attempts:
        a.update(transform=cond.kind, objective=objective)
    out: dict[str, Any] = {"status": status, "solver": solver, "attempts": attempts, "cond": cond}
    if status in _NO_POINT or Q1.value is None or (q2 is not None and q2.value is None):
        return out
    Qt = 0.5 * (Q1.value + Q1.value.T)
    qt = None if q2 is None else np.asarray(q2.value, dtype=np.float64)
    out["Qt"], out["qt"] = Qt, qt
    out["Q1"], out["q2"] = cond.to_original(Qt, qt)
    if t is not None and t.value is not None:
        out["t"] = float(t.value)
        attempts[-1]["t"] = out["t"]
    sign, ld_t = np.linalg.slogdet(Qt)
    _, ld_T = np.linalg.slogdet(cond.T)
    out["logdet"] = float(ld_t - 2.0 * ld_T) if sign > 0 else float("-inf")
    out["lmi_min_eig_conditioned"] = float(np.linalg.eigvalsh(cs.lmi(Qt, qt))[0])
    return out


def _solve_conditioned(
    spec: _Spec,
    margin: float,
    solvers: Sequence[str],
    start: Conditioning,
    max_polish: int = 2,
    phase1_first: bool = False,
) -> dict:
    """max log det Q1 for ``spec``, numerically guarded:

    1. solve in the coordinates ``start`` (a Lyapunov transform, or the previous solution recentred);
    2. if the answer is not optimal but has a point, recentre on it (Q̃1 = I, q̂ = 1) and re-solve
       (up to ``max_polish`` times);
    3. if there is still no optimal answer, phase 1: max t with LMI ⪰ t·I (homogeneous, normalised).
       t* <= margin: no strictly feasible point in these coordinates -> reported as infeasible
       (``phase1_t``). Otherwise recentre on the phase-1 point, shrunk onto the linear rows, and
       solve (and polish) again.
    The result is the optimal answer, else the last one with a point, else the last one.

    phase1_first (for a start that is not a solved point: the Lyapunov transform): phase 1 runs
    before step 1. A computed t* <= 0 means no (Q1, q2) has LMI ≻ 0 at all (an interior phase-1
    iterate has t < λ_min(LMI) <= 0 then), so the log-det SDP is infeasible for every margin > 0
    and is not solved: the result has status "infeasible", no point, and ``logdet_solved`` False.
    Otherwise steps 1-2 run from the phase-1 point when t* > margin, then (if that gave no optimal
    answer, or 0 < t* <= margin) from ``start`` as without the flag. Why: on the shipped rflh
    network the log-det solve of each infeasible v̄ scale ran ~6 s to NumericalError before phase
    1 (~3 s, t* ≈ −5e-7) settled it, two of the three scales of ``ultraslow certify``; callers set
    the flag where ``sector_vertex_radius`` >= 1, since on a feasible scale phase 1 is an extra solve.
    """
    tried: list[dict] = []

    def chain(cond: Conditioning) -> dict | None:
        res = _solve_in(spec, cond, "logdet", margin, solvers)
        tried.append(res)
        for _ in range(max_polish):
            if res["status"] == OPTIMAL or "Q1" not in res:
                break
            res = _solve_in(spec, recentred_conditioning(res["Q1"], res["q2"]), "logdet", margin, solvers)
            tried.append(res)
        return res if res["status"] == OPTIMAL else None

    def run_phase1() -> tuple[dict, Conditioning | None]:
        p1 = _solve_in(spec, start, "margin", margin, solvers)
        tried.append(p1)
        t_star = p1.get("t")
        if p1["status"] != OPTIMAL or t_star is None or not t_star > margin:
            return p1, None
        Q1, q2 = p1["Q1"], p1["q2"]
        rows = spec.rows()
        k = float(np.max(np.einsum("ij,jk,ik->i", rows, Q1, rows)))  # shrink onto the rows
        return p1, recentred_conditioning(Q1 / k, None if q2 is None else q2 / k, "phase1")

    phase1: dict | None = None
    best: dict | None = None
    if phase1_first:
        phase1, c1 = run_phase1()
        t_star = phase1.get("t")
        if phase1["status"] == OPTIMAL and t_star is not None and t_star <= 0.0:
            return {"status": "infeasible", "solver": phase1["solver"], "attempts": list(phase1["attempts"]),
                    "cond": start, "phase1_status": phase1["status"], "phase1_t": t_star, "logdet_solved": False}
        if c1 is not None:
            best = chain(c1)
        if best is None:
            best = chain(start)
    else:
        best = chain(start)
        if best is None:
            phase1, c1 = run_phase1()
            if c1 is not None:
                best = chain(c1)
    if best is None:
        logdet = [r for r in tried if r is not phase1]
        with_point = [r for r in logdet if "Q1" in r]
        best = with_point[-1] if with_point else logdet[0]
    out = dict(best)
    out["attempts"] = [a for r in tried for a in r["attempts"]]
    if phase1 is not None:
        out["phase1_status"] = phase1["status"]
        out["phase1_t"] = phase1.get("t")
    return out


# ---------------------------------------------------------------------------------------------
# Certificate
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class VerifyReport:
    """Sampled check of a certificate with the real (nonlinear) closed loop."""

    fraction: float  # fraction of samples passing every check (1.0 for verified)
    n_samples: int
    n_fail_box: int  # outside the safety rows
    n_fail_sector: int  # pre-activation beyond v̄ or outside the sector [α, 1]
    n_fail_decrease: int  # V(x⁺) >= V(x)
    max_decrease_ratio: float  # max V(x⁺)/V(x) over the samples (< 1 when verified)


@dataclass
class Certificate:
    """Result of a certificate SDP. P, Q1 are in scaled coordinates x = e / e_scale.

    semi_axes: ellipsoid semi-axes in physical units (descending), e-space extent: the largest
    |e_i| reached on the ellipsoid [units of e_i].
    lmi_min_eig: smallest eigenvalue of the LMI re-assembled in numpy in the scaled coordinates
    (x = e / e_scale) from (Q1, q2) and equilibrated by its diagonal (``equilibrated_min_eig``; > 0
    exactly when the LMI is positive definite). lmi_min_eig_raw: the same without the equilibration;
    lmi_min_eig_conditioned: in the coordinates the SDP was solved in (``transform``, ``channel_scale``).
    """

    feasible: bool
    reason: str
    status: str
    solver: str
    kind: str  # "nn" | "linear"
    P: np.ndarray | None
    Q1: np.ndarray | None
    lam: np.ndarray | None
    logdet_Q1: float
    semi_axes: np.ndarray | None
    extent: np.ndarray | None
    lmi_min_eig: float
    margin: float
    v_bar: np.ndarray | None
    alpha: np.ndarray | None
    vbar_scale: float | None
    verified: bool
    verify_fraction: float
    e_scale: np.ndarray
    du_scale: np.ndarray
    seconds: float
    attempts: list[dict] = field(default_factory=list)
    # The closed loop the certificate is for (scaled coordinates), for ``verify``.
    A_x: np.ndarray | None = field(default=None, repr=False)
    B_x: np.ndarray | None = field(default=None, repr=False)
    H_x: np.ndarray | None = field(default=None, repr=False)
    weights: Weights | None = field(default=None, repr=False)
    lmi_min_eig_raw: float = float("nan")
    lmi_min_eig_conditioned: float = float("nan")
    transform: np.ndarray | None = field(default=None, repr=False)  # T of the solve (x̃ = T x)
    channel_scale: np.ndarray | None = field(default=None, repr=False)  # d of the solve (q̂ = d² q2)
    transform_kind: str = ""
    spectral_radius: float = float("nan")  # of the linearised closed loop (slope 1 / the LQR loop)
    condition_number: dict = field(default_factory=dict)
    phase1_t: float | None = None  # phase-1 max LMI margin, when it ran

    @property
    def logdet_P(self) -> float:
        return -self.logdet_Q1

    def P_error(self) -> np.ndarray:
        """P in physical error coordinates: V(e) = eᵀ P_e e with P_e = S⁻¹ P S⁻¹."""
        if self.P is None:
            raise CertificateError("P: None (no solution), a certificate with a solution is required")
        return self.P / np.outer(self.e_scale, self.e_scale)

    def closed_loop(self, x: np.ndarray) -> np.ndarray:
        """x⁺ for scaled states x, shape (N, n_x)."""
        if self.kind == "linear":
            return x @ self.A_x.T
        W1, W2, W3 = self.weights
        y = np.tanh(np.tanh(x @ W1.T) @ W2.T) @ W3.T
        return x @ self.A_x.T + y @ self.B_x.T

    def verify(self, n_samples: int = 4000, seed: int = 0) -> VerifyReport:
        """Sample E(P) (half on its boundary), check box rows, sector bounds and V(x⁺) < V(x)."""
        if self.Q1 is None or self.A_x is None:
            return VerifyReport(0.0, 0, 0, 0, 0, float("nan"))
        rng = np.random.default_rng(seed)
        x = sample_ellipsoid(self.Q1, n_samples, rng)
        tol = 1e-9
        box_ok = np.all(np.abs(x @ self.H_x.T) <= 1.0 + tol, axis=1)
        if self.kind == "nn":
            W1, W2, _ = self.weights
            v1 = x @ W1.T
            w1 = np.tanh(v1)
            v2 = w1 @ W2.T
            w2 = np.tanh(v2)
            v = np.hstack([v1, v2])
            w = np.hstack([w1, w2])
            within = np.abs(v) <= self.v_bar * (1.0 + tol) + 1e-12
            in_sector = (w - self.alpha * v) * (v - w) >= -1e-12
            sector_ok = np.all(within & in_sector, axis=1)
        else:
            sector_ok = np.ones(len(x), dtype=bool)
        x_next = self.closed_loop(x)
        V = np.einsum("ij,jk,ik->i", x, self.P, x)
        V_next = np.einsum("ij,jk,ik->i", x_next, self.P, x_next)
        dec_ok = V_next < V
        ok = box_ok & sector_ok & dec_ok
        return VerifyReport(
            fraction=float(np.mean(ok)),
            n_samples=int(len(x)),
            n_fail_box=int(np.sum(~box_ok)),
            n_fail_sector=int(np.sum(~sector_ok)),
            n_fail_decrease=int(np.sum(~dec_ok)),
            max_decrease_ratio=float(np.max(V_next / V)),
        )

    def to_dict(self) -> dict:
        """JSON-ready summary (lists, floats), as stored in a model file."""

        def lst(a: np.ndarray | None) -> list | None:
            return None if a is None else np.asarray(a).tolist()

        return {
            "feasible": self.feasible,
            "reason": self.reason,
            "status": self.status,
            "solver": self.solver,
            "kind": self.kind,
            "coordinates": "x = e / e_scale",
            "P": lst(self.P),
            "Q1": lst(self.Q1),
            "lam": lst(self.lam),
            "logdet_Q1": self.logdet_Q1,
            "semi_axes": lst(self.semi_axes),
            "extent": lst(self.extent),
            "lmi_min_eig": self.lmi_min_eig,
            "lmi_min_eig_raw": self.lmi_min_eig_raw,
            "lmi_min_eig_conditioned": self.lmi_min_eig_conditioned,
            "margin": self.margin,
            "v_bar": lst(self.v_bar),
            "alpha": lst(self.alpha),
            "vbar_scale": self.vbar_scale,
            "verified": self.verified,
            "verify_fraction": self.verify_fraction,
            "e_scale": lst(self.e_scale),
            "du_scale": lst(self.du_scale),
            "seconds": self.seconds,
            "attempts": self.attempts,
            "transform": {"kind": self.transform_kind, "T": lst(self.transform), "d": lst(self.channel_scale)},
            "spectral_radius": self.spectral_radius,
            "condition_number": dict(self.condition_number),
            "phase1_t": self.phase1_t,
        }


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


def _nn_spec(sysx: ScaledSystem, W: Weights, v_bar: np.ndarray) -> _Spec:
    _, lt = transformed_operator(W, v_bar)
    n1 = W[0].shape[0]
    return _Spec(sysx.A_x, sysx.B_x, sysx.H_x, lt, W[0], v_bar[:n1])


def _cond(M: np.ndarray) -> float:
    s = np.linalg.svd(M, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def _finish(
    kind: str,
    res: dict | None,
    sysx: ScaledSystem,
    spec: _Spec | None,
    W: Weights | None,
    v_bar: np.ndarray | None,
    scale: float | None,
    margin: float,
    attempts: list[dict],
    t0: float,
    n_verify: int,
    seed: int,
    rho: float,
    early_reason: str = "",
) -> Certificate:
    """Re-assemble and check the solution ``res`` of ``_solve_conditioned`` (or none: early_reason)."""
    reason = ""
    status = res["status"] if res else "not_solved"
    solver = res["solver"] if res else ""
    Q1 = res.get("Q1") if res else None
    q2 = res.get("q2") if res else None
    cond: Conditioning | None = res.get("cond") if res else None
    A_x = sysx.A_x if kind == "nn" else (spec.A if spec is not None else None)
    cert = Certificate(
        feasible=False, reason="", status=status, solver=solver, kind=kind, P=None, Q1=None, lam=None,
        logdet_Q1=float("-inf"), semi_axes=None, extent=None, lmi_min_eig=float("nan"), margin=margin,
        v_bar=v_bar, alpha=None if v_bar is None else sector_alpha(v_bar), vbar_scale=scale,
        verified=False, verify_fraction=0.0, e_scale=sysx.e_scale, du_scale=sysx.du_scale, seconds=0.0,
        attempts=attempts, A_x=A_x, B_x=sysx.B_x, H_x=sysx.H_x, weights=W,
        transform=None if cond is None else cond.T, channel_scale=None if cond is None else cond.d,
        transform_kind="" if cond is None else cond.kind, spectral_radius=rho,
        phase1_t=res.get("phase1_t") if res else None,
    )
    if Q1 is not None:
        eig_q1 = np.linalg.eigvalsh(Q1)
        Qt = res["Qt"]
        eig_qt = np.linalg.eigvalsh(Qt)
        if eig_qt[0] <= 0:
            reason = f"Q1: min eigenvalue {eig_qt[0]:.3g} (solve coordinates), must be > 0"
        else:
            P = cond.T.T @ np.linalg.solve(Qt, cond.T)  # P = Tᵀ Q̃1⁻¹ T
            cert.P = 0.5 * (P + P.T)
            cert.Q1 = Q1
            cert.lam = None if q2 is None else 1.0 / q2
            cert.semi_axes, cert.extent = _ellipsoid_geometry(Q1, sysx.e_scale)
            cert.logdet_Q1 = res["logdet"]
            M = spec.lmi(Q1, q2)
            cert.lmi_min_eig = equilibrated_min_eig(M)
            cert.lmi_min_eig_raw = float(np.linalg.eigvalsh(M)[0])
            cert.lmi_min_eig_conditioned = res.get("lmi_min_eig_conditioned", float("nan"))
            cert.condition_number = {
                "Q1": float(eig_q1[-1] / eig_q1[0]) if eig_q1[0] > 0 else float("inf"),
                "Q1_conditioned": float(eig_qt[-1] / eig_qt[0]),
                "T": _cond(cond.T),
                "lmi": _cond(M),
                "lmi_conditioned": _cond(spec.conditioned(cond).lmi(Qt, res.get("qt"))),
            }
            if q2 is not None:
                cert.condition_number["q2_spread"] = float(np.max(q2) / np.min(q2)) if np.min(q2) > 0 else float("inf")
    if cert.P is not None:
        rep = cert.verify(n_verify, seed)
        cert.verify_fraction = rep.fraction
        cert.verified = rep.fraction == 1.0
        if not cert.verified:
            reason = reason or (
                f"verification: {rep.fraction:.4f} of {rep.n_samples} samples pass (box fails "
                f"{rep.n_fail_box}, sector {rep.n_fail_sector}, decrease {rep.n_fail_decrease}), need 1.0"
            )
    if early_reason:
        reason = early_reason
    elif status != OPTIMAL:
        tried = ", ".join(f"{a['solver']} {a['status']}" for a in (res or {}).get("attempts", attempts)[-4:])
        reason = f"solver status: {status} ({tried or 'none'}), need optimal"
        pt = res.get("phase1_t") if res else None
        if res and res.get("phase1_status") == OPTIMAL and pt is not None and pt <= margin:
            last = "log-det SDP not solved (t* <= 0)" if res.get("logdet_solved") is False else f"last solve {status}"
            reason = (f"LMI infeasible: phase-1 max margin t* = {pt:.3g} <= margin {margin:.3g} "
                      f"(no strictly feasible point); {last}")
    elif not reason and not cert.lmi_min_eig > 0:
        reason = f"lmi_min_eig: {cert.lmi_min_eig:.3g} (equilibrated), must be > 0"
    cert.reason = reason
    cert.feasible = not reason and status == OPTIMAL and cert.verified and cert.lmi_min_eig > 0
    cert.seconds = time.perf_counter() - t0
    return cert


def solve_certificate(
    A_d: np.ndarray,
    B_d: np.ndarray,
    policy_or_weights: TanhPolicy | Sequence[np.ndarray],
    H: np.ndarray | None = None,
    h: np.ndarray | None = None,
    v_bar: np.ndarray | None = None,
    margin: float = 1e-6,
    solvers: Sequence[str] = ("CLARABEL", "SCS"),
    n_verify: int = 4000,
    seed: int = 0,
    scales: Sequence[float] | None = None,
) -> Certificate:
    """Certificate SDP of eq. (5)-(6) with L = ÑQ fixed for the given network.

    A_d, B_d: discrete plant in physical units (e⁺ = A_d e + B_d δu). A TanhPolicy brings its own
    e_scale/du_scale and the SDP runs in its scaled coordinates; bare weights (W1, W2, W3) act on
    A_d's coordinates directly (S = D = I). H, h: safety rows H e <= h (default the box |e| <= h,
    h default the Table I box for n_x = 12). v_bar: first-layer bounds (n1,) to use as they are;
    None searches the scale s of v̄1 = s·IBP(box) over ``scales`` (descending, stopping once
    log det Q1 falls; default ``DEFAULT_SCALES`` plus one 2^±1/2 step around the best) and keeps
    the largest log det Q1. solvers: tried in order per SDP; in the search the first solver
    covers the grid alone and the others only if it finds nothing.

    Numerics (``Conditioning``): each SDP is solved in conditioned coordinates, the first from the
    Lyapunov transform of the network's linearisation A_x + B_x W3 W2 W1 (d = 1/v̄), each later
    one from the previous solution recentred (continuation along the s grid), with the polish and
    phase-1 fallbacks of ``_solve_conditioned``; ``margin`` applies there (Q̃1 ≈ I, q̂ ≈ 1, so it is
    relative to the LMI's scale). If the linearisation is not Schur stable no sector argument can
    certify the network: the result is infeasible with that reason and no SDP is solved.
    """
    t0 = time.perf_counter()
    W, e_scale, du_scale = _split_policy(policy_or_weights)
    sysx = scale_system(A_d, B_d, e_scale, du_scale, H, h)
    n1, n_x = W[0].shape
    if n_x != sysx.A_x.shape[0] or W[2].shape[0] != sysx.B_x.shape[1]:
        raise CertificateError(
            f"weights: n_x = {n_x}, n_u = {W[2].shape[0]}, "
            f"expected {sysx.A_x.shape[0]} and {sysx.B_x.shape[1]} from A_d, B_d"
        )
    if not margin >= 0:
        raise CertificateError(f"margin: {margin}, expected >= 0")

    A_lin = sysx.A_x + sysx.B_x @ W[2] @ W[1] @ W[0]  # tanh'(0) = 1: the slope-1 member of the sector
    rho = spectral_radius(A_lin)
    attempts: list[dict] = []

    def finish(res: dict | None, spec: _Spec | None, vb: np.ndarray | None, s: float | None, early: str = ""):
        return _finish("nn", res, sysx, spec, W, vb, s, margin, attempts, t0, n_verify, seed, rho, early)

    if v_bar is not None:
        v1 = np.asarray(v_bar, dtype=np.float64)
        if v1.shape != (n1,) or np.any(~np.isfinite(v1)) or np.any(v1 <= 0):
            raise CertificateError(f"v_bar: shape {v1.shape}, expected ({n1},) finite values > 0")
        vb_fixed = np.concatenate([v1, np.maximum(np.abs(W[1]) @ np.tanh(v1), V_BAR_MIN)])
    else:
        vb_fixed = None
        grid = sorted(DEFAULT_SCALES if scales is None else scales, reverse=True)
        if not grid or any(not 0.0 < g for g in grid):
            raise CertificateError(f"scales: {list(grid)}, expected a non-empty list of values > 0")

    if not rho < 1.0:
        vb = vb_fixed if vb_fixed is not None else vbar_from_scale(W[0], W[1], sysx.x_box, grid[0])
        return finish(None, None, vb, None if vb_fixed is not None else grid[0], (
            f"linearisation: spectral radius of A_x + B_x W3 W2 W1 is {rho:.6g} >= 1, the network does not "
            "stabilise the plant at 0, so no sector bound can certify it (no SDP solved)"))

    def start_for(spec: _Spec, vb: np.ndarray) -> Conditioning:
        return lyapunov_conditioning(A_lin, spec.rows(), 1.0 / vb)

    def run(vb: np.ndarray, s: float | None, names: Sequence[str], start: Conditioning | None) -> tuple[dict, _Spec]:
        spec = _nn_spec(sysx, W, vb)
        # From the Lyapunov start, phase 1 first where a sector-vertex loop is unstable (the
        # log-det SDP is then infeasible; ``_solve_conditioned``): on the shipped rflh network
        # the log-det solve of such a scale ran ~6 s to NumericalError before phase 1 (~3 s) said so.
        vr = {"vertex_radius": sector_vertex_radius(sysx.A_x, sysx.B_x, W, vb)} if start is None else {}
        res = _solve_conditioned(spec, margin, names, start or start_for(spec, vb),
                                 phase1_first=vr.get("vertex_radius", 0.0) >= 1.0)
        for a in res["attempts"]:
            attempts.append({**a, "vbar_scale": s, "logdet_Q1": res.get("logdet"), **vr})
        return res, spec

    if vb_fixed is not None:
        res, spec = run(vb_fixed, None, solvers, None)
        return finish(res, spec, vb_fixed, None)

    best: tuple[float, float, dict, np.ndarray, _Spec] | None = None  # (logdet, scale, res, vb, spec)
    last: tuple[dict, np.ndarray, float, _Spec] | None = None
    warm: dict[float, Conditioning] = {}  # s -> its optimal solution, recentred

    proven_infeasible: set[float] = set()  # phase 1 optimal with t* <= margin: no solver can do better

    def consider(s: float, names: Sequence[str], tried: set[float]) -> float:
        nonlocal best, last
        tried.add(s)
        if s in proven_infeasible:
            return float("-inf")
        vb = vbar_from_scale(W[0], W[1], sysx.x_box, s)
        near = min(warm, key=lambda k: abs(np.log(k / s)), default=None)  # continuation
        res, spec = run(vb, s, names, None if near is None else warm[near])
        last = (res, vb, s, spec)
        pt = res.get("phase1_t")
        if res.get("phase1_status") == OPTIMAL and pt is not None and pt <= margin:
            proven_infeasible.add(s)
        ld = res.get("logdet", float("-inf")) if res["status"] == OPTIMAL else float("-inf")
        if res["status"] == OPTIMAL:
            warm[s] = recentred_conditioning(res["Q1"], res["q2"])
        if best is None or ld > best[0]:
            best = (ld, s, res, vb, spec)
        return ld

    # Clarabel alone over the grid; the fallback solvers get the grid only if the first found nothing.
    passes = [solvers[:1], solvers[1:]] if len(solvers) > 1 else [solvers]
    for names in passes:
        if proven_infeasible.issuperset(grid):
            break
        tried: set[float] = set()
        warm.clear()
        prev = float("-inf")
        for s in grid:
            ld = consider(s, names, tried)
            if np.isfinite(prev) and ld < prev:  # past the peak of log det(s)
                break
            prev = ld if np.isfinite(ld) else prev
        if best is not None and np.isfinite(best[0]):
            if scales is None:  # one refinement step of 2^±1/2 around the best grid point
                s0 = best[1]
                for s in (s0 * 2.0**0.5, s0 / 2.0**0.5):
                    if s <= 1.0 and s not in tried:
                        consider(s, names, tried)
            break
    if best is not None and np.isfinite(best[0]):
        _, s, res, vb, spec = best
    else:
        res, vb, s, spec = last
    return finish(res, spec, vb, s)


def lqr_certificate(
    A_d: np.ndarray,
    B_d: np.ndarray,
    K: np.ndarray,
    box: np.ndarray | None = None,
    margin: float = 1e-6,
    solvers: Sequence[str] = ("CLARABEL", "SCS"),
    n_verify: int = 4000,
    seed: int = 0,
) -> Certificate:
    """Largest invariant ellipsoid in the box for the linear teacher δu = −K e.

    Scaled by the box (x = e / box): A_x = S⁻¹(A_d − B_d K)S, LMI [[Q1, Q1A_xᵀ], [A_xQ1, Q1]] ≻ 0,
    (Q1)_ii <= 1, max log det Q1. Solved like ``solve_certificate`` in Lyapunov-conditioned
    coordinates (margin·I there), with the same polish and phase-1 fallbacks.
    box: physical bounds (default the Table I box for n_x = 12).
    """
    t0 = time.perf_counter()
    A_d = np.asarray(A_d, dtype=np.float64)
    B_d = np.asarray(B_d, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    n_x = A_d.shape[0]
    if K.shape != (B_d.shape[1], n_x):
        raise CertificateError(f"K: shape {K.shape}, expected ({B_d.shape[1]}, {n_x})")
    if box is None and n_x != N_E:
        raise CertificateError(f"box: None, allowed only for the 12-D error (n_x = {n_x})")
    if not margin >= 0:
        raise CertificateError(f"margin: {margin}, expected >= 0")
    box = SAFETY_BOX if box is None else np.asarray(box, dtype=np.float64)
    sysx = scale_system(A_d, B_d, box, np.ones(B_d.shape[1]), None, box)
    A_cl = (A_d - B_d @ K) * box[None, :] / box[:, None]
    spec = _Spec(A_cl, None, sysx.H_x, None, None, None)
    rho = spectral_radius(A_cl)
    if not rho < 1.0:
        return _finish("linear", None, sysx, spec, None, None, None, margin, [], t0, n_verify, seed, rho, (
            f"closed loop: spectral radius of A_d − B_d K is {rho:.6g} >= 1, no invariant ellipsoid (no SDP solved)"))
    res = _solve_conditioned(spec, margin, solvers, lyapunov_conditioning(A_cl, spec.rows()))
    return _finish("linear", res, sysx, spec, None, None, None, margin, res["attempts"], t0, n_verify, seed, rho)


# ---------------------------------------------------------------------------------------------
# Force bounds over the certified set
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ForceBoundReport:
    """Whether f = u_d + δu stays within f_min <= f_z <= f_max and |f_x|, |f_y| <= μ/√2 f_z."""

    ok: bool
    worst_violation_n: float  # max over samples and feet of the largest constraint excess [N] (<= 0 ok)
    fraction_ok: float
    worst_e: np.ndarray  # error state [physical units] of the worst sample
    n_samples: int


def force_bound_check(
    cert: Certificate,
    policy: TanhPolicy,
    u_d: np.ndarray,
    mu: float,
    f_min: float,
    f_max: float,
    n_samples: int = 4000,
    seed: int = 0,
) -> ForceBoundReport:
    """Sample the certified ellipsoid (half on its boundary, plus the ± semi-axis ends) and
    check the force bounds and friction pyramid of u_d + δu (per foot, [f_x, f_y, f_z] in N)."""
    if cert.Q1 is None:
        raise CertificateError("cert.Q1: None, a certificate with a solution is required")
    u_d = np.asarray(u_d, dtype=np.float64)
    if u_d.shape != (policy.n_u,) or policy.n_u % 3:
        raise CertificateError(f"u_d: shape {u_d.shape}, expected ({policy.n_u},) = 3 per stance foot")
    rng = np.random.default_rng(seed)
    x = sample_ellipsoid(cert.Q1, n_samples, rng)
    w, V = np.linalg.eigh(cert.Q1)
    axes = (V * np.sqrt(np.maximum(w, 0.0))).T
    x = np.vstack([x, axes, -axes])
    e = x * cert.e_scale
    f = (u_d + policy.batch(e)).reshape(len(e), -1, 3)
    c = mu / np.sqrt(2.0)
    excess = np.stack(
        [
            f_min - f[..., 2],
            f[..., 2] - f_max,
            np.abs(f[..., 0]) - c * f[..., 2],
            np.abs(f[..., 1]) - c * f[..., 2],
        ],
        axis=-1,
    ).reshape(len(e), -1)
    per_sample = excess.max(axis=1)
    i = int(np.argmax(per_sample))
    return ForceBoundReport(
        ok=bool(per_sample[i] <= 0.0),
        worst_violation_n=float(per_sample[i]),
        fraction_ok=float(np.mean(per_sample <= 0.0)),
        worst_e=e[i],
        n_samples=int(len(e)),
    )
