"""Certified region of attraction with a built-in decay margin (the paper's Theorem 1, made robust).

Everything is in the scaled coordinates of ``controller.nn_policy`` (x = e / e_scale, δu =
du_scale ⊙ y), like ``trainer.certificate``, whose operator form, loop transformation and
conditioning this module reuses. What it adds, and why:

**A margin that numerics cannot fake.** Maximising log det Q1 drives LMI (5) to singularity at
its optimum, so a margin of 1e-8·I sits below the solver's accuracy (the re-assembled LMI of an
"optimal" point can be indefinite: V may grow). Here the decay is part of the LMI itself:

    [[β·Q1, 0, (AQ1 + BL1)ᵀ, L3ᵀ], [0, (1 − ε)·Q2, (BL2)ᵀ, L4ᵀ], [AQ1 + BL1, BL2, Q1, 0], [L3, L4, 0, Q2]] ⪰ 0

with β = 1 − 2σ·dt. With L = ÑQ this is blkdiag(β·P, (1 − ε)·Λ) − R ⪰ 0, R = M1ᵀPM1 + M2ᵀΛM2
(M1 = [A + BÑ_ux, BÑ_uw] maps [x; z] to x⁺, M2 = [Ñ_vx, Ñ_vw] to v): V(x⁺) ≤ β·V(x) on the sector
set by the S-procedure. A certificate is accepted on a test that does not depend on the
coordinates the SDP was solved in (``certified_decay``): from P and Λ alone, the largest
β_cert = λ_max(S, P), S = R_xx + R_xz (Λ − R_zz)⁻¹ R_zx (Λ − R_zz ≻ 0 required), gives
σ_cert = −ln β_cert / (2·dt), and σ_cert ≥ σ/2 is required, plus a sampled check with the real
tanh network. The equilibrated smallest eigenvalue of the LMI is reported, never used as a test.

**Sector bounds that follow the ellipsoid.** First layer: v̄1 = s1·|W1|·x_box with the rows
W1_i Q1 W1_iᵀ ≤ v̄1_i² (so |v1_i| ≤ v̄1_i on the ellipsoid). Second layer through the first
layer's centred linear part: tanh(a) = c·a + δ with |δ| ≤ r·|a| for |a| ≤ v̄ (c = (1 + α)/2,
r = (1 − α)/2, since tanh(a)/a ∈ [α, 1]), so v2 = W2 tanh(v1) = g·x + W2·δ1 with g = W2 C1 W1:
|v2_i| ≤ |g_i x| + |W2_i|·(r1 ⊙ v̄1). With the rows g_i Q1 g_iᵀ ≤ b2_i², b2_i = s2·|g_i|·x_box,
v̄2 = b2 + |W2|·(r1 ⊙ v̄1) holds on the ellipsoid (rigorous), and is far tighter than the interval
bound |W2| tanh(v̄1) propagated from the whole box.

**Force rows.** The ellipsoid must keep the feet's forces f = u_d + δu inside the force set the
robot has (f_z ≥ f_min, f_z ≤ f_max, |f_x|, |f_y| ≤ μ/√2·f_z per foot). For the network, each
row c·f ≤ d is bounded the same way: c·δu = c D W3 (C2 v2 + δ2) ≤ |c D W3 C2 g x| +
|c D W3 C2 W2|·(r1 ⊙ v̄1) + |c D W3|·(r2 ⊙ v̄2), giving the linear row (c D W3 C2 g)/b with
b = d − c·u_d − (the two residual terms) > 0. For the linear teacher δu = −K e the row is exact.

**A family of plants.** ``Plant`` is one linear model (A_d, B_d, u_d); the LMI and the force rows
are imposed at every plant of a family, with one (P, Λ): a common Lyapunov function.

The search over (s1, s2) screens each candidate before solving: the loop with every activation
replaced by a constant slope in its sector must be Schur stable at the sector vertices, and every
force row must keep a positive budget; only then is the SDP solved, warm-started from the nearest
solved point (cold starts ended "optimal_inaccurate" on the Go2 networks).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import cvxpy as cp
import numpy as np
import scipy.linalg

from controller.nn_policy import TanhPolicy
from go2.constants import F_MAX, F_MIN, MU_DEFAULT
from trainer.certificate import (
    OPTIMAL,
    CertificateError,
    Conditioning,
    LoopTransformed,
    Weights,
    _ellipsoid_geometry,
    equilibrated_min_eig,
    loop_transform,
    lyapunov_conditioning,
    operator_form,
    recentred_conditioning,
    sample_ellipsoid,
    sector_alpha,
    solve_problem,
    spectral_radius,
    stack_operator,
)

V_BAR_MIN = 1e-6
#: log grids of the two layer scales searched by ``certify_network`` (descending).
S1_GRID: tuple[float, ...] = tuple(round(0.1 * 2.0 ** (-k / 2.0), 6) for k in range(0, 12))
S2_GRID: tuple[float, ...] = tuple(round(0.05 * 2.0 ** (-k / 2.0), 6) for k in range(0, 14))
#: Statuses whose point may seed the next solve's coordinates.
_WITH_POINT = (OPTIMAL, "optimal_inaccurate", "user_limit")


# ---------------------------------------------------------------------------------------------
# Configuration and plants
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RoaConfig:
    """What a certificate must show, and how it is searched.

    sigma: decay rate built into the LMI [1/s] (V(x⁺) ≤ (1 − 2σ·dt)·V(x)); accepted when the
    certified decay rate recovered from (P, Λ) is ≥ ``accept_fraction``·sigma.
    eps: relative slack on the sector multipliers' block, (1 − ε)·Q2.
    dt: sample period [s]. mu, f_min, f_max: the force set [-, N, N] (``force_rows`` off: none).
    """

    sigma: float = 0.01
    eps: float = 0.01
    dt: float = 0.002
    accept_fraction: float = 0.5
    force_rows: bool = True
    mu: float = MU_DEFAULT
    f_min: float = F_MIN
    f_max: float = F_MAX
    solvers: tuple[str, ...] = ("CLARABEL", "SCS")
    n_verify: int = 4000
    seed: int = 0
    max_polish: int = 2

    def __post_init__(self) -> None:
        for name in ("sigma", "dt", "f_max", "mu"):
            if not getattr(self, name) > 0:
                raise CertificateError(f"{name}: {getattr(self, name)}, expected > 0")
        if not 0.0 <= self.eps < 1.0:
            raise CertificateError(f"eps: {self.eps}, expected in [0, 1)")
        if not 0.0 < self.accept_fraction <= 1.0:
            raise CertificateError(f"accept_fraction: {self.accept_fraction}, expected in (0, 1]")
        if not 2.0 * self.sigma * self.dt < 1.0:
            raise CertificateError(f"sigma: {self.sigma} /s, expected < 1 / (2 dt) = {0.5 / self.dt:g} /s")
        if not 0.0 <= self.f_min < self.f_max:
            raise CertificateError(f"f_min, f_max: {self.f_min}, {self.f_max} N, expected 0 <= f_min < f_max")

    @property
    def beta(self) -> float:
        return 1.0 - 2.0 * self.sigma * self.dt

    def to_dict(self) -> dict[str, Any]:
        return {"sigma_per_s": self.sigma, "eps": self.eps, "dt": self.dt, "accept_fraction": self.accept_fraction,
                "force_rows": self.force_rows, "mu": self.mu, "f_min_n": self.f_min, "f_max_n": self.f_max,
                "solvers": list(self.solvers), "n_verify": self.n_verify, "seed": self.seed}


@dataclass(frozen=True)
class Plant:
    """One linear two-leg model in physical units: e⁺ = A_d e + B_d δu about the reference
    forces u_d (6,) [N] (two stance feet × [f_x, f_y, f_z], world frame)."""

    A_d: np.ndarray
    B_d: np.ndarray
    u_d: np.ndarray
    name: str = "nominal"

    def __post_init__(self) -> None:
        n = self.A_d.shape[0]
        if self.A_d.shape != (n, n) or self.B_d.shape[0] != n or self.u_d.shape != (self.B_d.shape[1],):
            raise CertificateError(f"plant {self.name!r}: shapes A_d {self.A_d.shape}, B_d {self.B_d.shape}, "
                                   f"u_d {self.u_d.shape} do not match (n, n), (n, m), (m,)")


def force_set(n_feet: int, mu: float, f_min: float, f_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows C f ≤ d of the force set per foot: f_z ≥ f_min, f_z ≤ f_max, ±f_x, ±f_y ≤ μ/√2·f_z."""
    c = mu / math.sqrt(2.0)
    per = np.array([[0, 0, -1], [0, 0, 1], [1, 0, -c], [-1, 0, -c], [0, 1, -c], [0, -1, -c]], dtype=float)
    d_per = np.array([-f_min, f_max, 0, 0, 0, 0], dtype=float)
    C = scipy.linalg.block_diag(*([per] * n_feet))
    return C, np.tile(d_per, n_feet)


# ---------------------------------------------------------------------------------------------
# Sector bounds tied to the ellipsoid
# ---------------------------------------------------------------------------------------------


class Sectors(NamedTuple):
    """Sector data of one (s1, s2): v̄ (n1 + n2,), α, the centred slopes c and radii r, the second
    layer's linear part g = W2 C1 W1 (n2, n_x), and the rows r Q1 rᵀ ≤ 1 that make v̄ hold."""

    s1: float
    s2: float
    v_bar: np.ndarray
    alpha: np.ndarray
    c: np.ndarray
    r: np.ndarray
    g: np.ndarray
    rows: np.ndarray


def sectors(W: Weights, x_box: np.ndarray, s1: float, s2: float) -> Sectors:
    """Layer-tied sector bounds (module docstring) for the layer scales s1, s2 ∈ (0, 1]."""
    if not (0.0 < s1 <= 1.0 and 0.0 < s2 <= 1.0):
        raise CertificateError(f"s1, s2: {s1}, {s2}, expected each in (0, 1]")
    W1, W2, _ = W
    n1 = W1.shape[0]
    v1 = np.maximum(s1 * (np.abs(W1) @ x_box), V_BAR_MIN)
    a1 = sector_alpha(v1)
    c1, r1 = (1.0 + a1) / 2.0, (1.0 - a1) / 2.0
    g = W2 @ (c1[:, None] * W1)
    b2 = np.maximum(s2 * (np.abs(g) @ x_box), V_BAR_MIN)
    v2 = b2 + np.abs(W2) @ (r1 * v1)
    a2 = sector_alpha(v2)
    v_bar = np.concatenate([v1, v2])
    alpha = np.concatenate([a1, a2])
    rows = np.vstack([W1 / v1[:, None], g / b2[:, None]])
    assert rows.shape[0] == n1 + W2.shape[0]
    return Sectors(float(s1), float(s2), v_bar, alpha, (1.0 + alpha) / 2.0, (1.0 - alpha) / 2.0, g, rows)


def nn_force_rows(W: Weights, sec: Sectors, du_scale: np.ndarray, u_d: np.ndarray, C: np.ndarray,
                  d: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Rows r (r Q1 rᵀ ≤ 1) that keep u_d + δu(x) in {C f ≤ d} on the ellipsoid, or (None, why)."""
    _, W2, W3 = W
    n1 = W[0].shape[0]
    c2, r1, r2, v1, v2 = sec.c[n1:], sec.r[:n1], sec.r[n1:], sec.v_bar[:n1], sec.v_bar[n1:]
    CDW3 = C @ (du_scale[:, None] * W3)
    lin = (CDW3 * c2[None, :]) @ sec.g
    resid = np.abs((CDW3 * c2[None, :]) @ W2) @ (r1 * v1) + np.abs(CDW3) @ (r2 * v2)
    budget = d - C @ u_d - resid
    if not np.all(budget > 0):
        i = int(np.argmin(budget))
        return None, (f"force row {i}: budget {budget[i]:.3g} N <= 0 at (s1, s2) = ({sec.s1:g}, {sec.s2:g}) "
                      "(the sector residuals alone can leave the force set)")
    return lin / budget[:, None], ""


def linear_force_rows(Kx: np.ndarray, u_d: np.ndarray, C: np.ndarray, d: np.ndarray) -> tuple[np.ndarray | None, str]:
    """Rows for δu = −Kx·x (scaled x): exact, budget d − C u_d."""
    budget = d - C @ u_d
    if not np.all(budget > 0):
        i = int(np.argmin(budget))
        return None, f"force row {i}: the reference forces u_d themselves violate it (budget {budget[i]:.3g} N)"
    return (C @ -Kx) / budget[:, None], ""


# ---------------------------------------------------------------------------------------------
# The SDP
# ---------------------------------------------------------------------------------------------


class LmiSpec(NamedTuple):
    """One certificate problem in some coordinates. nn: plants (A, B) with the loop-transformed
    network ``lt``; linear: plants (A_cl, None). rows: r Q1 rᵀ ≤ 1 (safety box, sector ties,
    force rows)."""

    plants: tuple[tuple[np.ndarray, np.ndarray | None], ...]
    lt: LoopTransformed | None
    rows: np.ndarray
    beta: float
    eps: float

    @property
    def nn(self) -> bool:
        return self.lt is not None

    def conditioned(self, cond: Conditioning) -> LmiSpec:
        T, Ti = cond.T, cond.Ti
        plants = tuple((T @ A @ Ti, None if B is None else T @ B) for A, B in self.plants)
        lt = self.lt
        if lt is not None:
            dd = cond.d
            lt = LoopTransformed(dd[:, None] * (lt.Nt_vx @ Ti), dd[:, None] * lt.Nt_vw / dd[None, :],
                                 lt.Nt_ux @ Ti, lt.Nt_uw / dd[None, :])
        return LmiSpec(plants, lt, self.rows @ Ti, self.beta, self.eps)

    def blocks(self, A, B, Q1, Q2, L, zeros) -> list[list[Any]]:
        if self.lt is None:
            AQ = A @ Q1
            return [[self.beta * Q1, AQ.T], [AQ, Q1]]
        n_x = A.shape[0]
        n_u = B.shape[1]
        n_phi = self.lt.Nt_vw.shape[0]
        L1, L2, L3, L4 = L[:n_u, :n_x], L[:n_u, n_x:], L[n_u:, :n_x], L[n_u:, n_x:]
        AQ = A @ Q1 + B @ L1
        BL2 = B @ L2
        return [
            [self.beta * Q1, zeros(n_x, n_phi), AQ.T, L3.T],
            [zeros(n_phi, n_x), (1.0 - self.eps) * Q2, BL2.T, L4.T],
            [AQ, BL2, Q1, zeros(n_x, n_phi)],
            [L3, L4, zeros(n_phi, n_x), Q2],
        ]

    def lmis(self, Q1: np.ndarray, q2: np.ndarray | None) -> list[np.ndarray]:
        """The assembled LMIs (one per plant) in numpy, L = ÑQ."""
        out = []
        Q2 = None if q2 is None else np.diag(q2)
        L = None if self.lt is None else stack_operator(self.lt) @ scipy.linalg.block_diag(Q1, Q2)
        for A, B in self.plants:
            M = np.block(self.blocks(A, B, Q1, Q2, L, lambda r, c: np.zeros((r, c))))
            out.append(0.5 * (M + M.T))
        return out


def cp_problem(spec: LmiSpec, extra_objective: Any = None, L_var: Any = None
               ) -> tuple[cp.Problem, cp.Variable, cp.Variable | None, Any]:
    """max log det Q1 (+ extra_objective) s.t. every plant's LMI ⪰ 0 and the rows.
    L_var: a cvxpy expression for L (the ADMM step); None uses L = ÑQ (the certificate)."""
    n_x = spec.plants[0][0].shape[0]
    Q1 = cp.Variable((n_x, n_x), symmetric=True)
    q2 = None
    Q2 = None
    L = None
    if spec.nn:
        lt = spec.lt
        n_phi = lt.Nt_vw.shape[0]
        q2 = cp.Variable(n_phi)
        Q2 = cp.diag(q2)
        L = L_var(Q1, Q2) if L_var is not None else cp.bmat(
            [[lt.Nt_ux @ Q1, lt.Nt_uw @ Q2], [lt.Nt_vx @ Q1, lt.Nt_vw @ Q2]])
    cons = []
    for A, B in spec.plants:
        M = cp.bmat(spec.blocks(A, B, Q1, Q2, L, lambda r, c: np.zeros((r, c))))
        cons.append(0.5 * (M + M.T) >> 0)
    cons.append(cp.sum(cp.multiply(spec.rows @ Q1, spec.rows), axis=1) <= 1.0)
    if spec.nn:
        cons.append(q2 >= 0)
    obj = cp.log_det(Q1) if extra_objective is None else extra_objective(Q1, q2, L)
    return cp.Problem(cp.Maximize(obj), cons), Q1, q2, L


def solve_spec(spec: LmiSpec, cond: Conditioning, solvers: Sequence[str], max_polish: int = 2) -> dict[str, Any]:
    """Solve ``spec`` in the coordinates ``cond`` with the first of ``solvers``; a non-optimal answer
    with a point is recentred on itself and solved again (``max_polish`` times). The point comes back
    in the original coordinates."""
    attempts: list[dict] = []
    res: dict[str, Any] = {}
    for _ in range(max_polish + 1):
        cs = spec.conditioned(cond)
        prob, Q1, q2, _ = cp_problem(cs)
        # The first solver only: the others (SCS) ran minutes to an inaccurate point on these SDPs.
        status, solver, att = solve_problem(prob, solvers[:1])
        attempts += [{**a, "transform": cond.kind} for a in att]
        res = {"status": status, "solver": solver, "cond": cond}
        if Q1.value is None or (q2 is not None and q2.value is None):
            break
        Qt = 0.5 * (Q1.value + Q1.value.T)
        qt = None if q2 is None else np.maximum(np.asarray(q2.value, dtype=float), 0.0)
        res["Q1"], res["q2"] = cond.to_original(Qt, qt)
        res["Qt"] = Qt
        if status == OPTIMAL or status not in _WITH_POINT:
            break
        if np.linalg.eigvalsh(Qt)[0] <= 0 or (qt is not None and np.min(qt) <= 0):
            break
        cond = recentred_conditioning(res["Q1"], res["q2"])
    res["attempts"] = attempts
    return res


# ---------------------------------------------------------------------------------------------
# Coordinate-free acceptance
# ---------------------------------------------------------------------------------------------


def decay_factor(spec: LmiSpec, P: np.ndarray, lam: np.ndarray | None) -> float:
    """Largest β_cert over the plants with V(x⁺) ≤ β_cert·V(x) on the sector set, from P and Λ
    alone (module docstring); +inf where Λ − R_zz is not positive definite."""
    worst = 0.0
    for A, B in spec.plants:
        if spec.lt is None:
            S = A.T @ P @ A
        else:
            lt = spec.lt
            M1 = np.hstack([A + B @ lt.Nt_ux, B @ lt.Nt_uw])
            M2 = np.hstack([lt.Nt_vx, lt.Nt_vw])
            R = M1.T @ P @ M1 + M2.T @ (lam[:, None] * M2)
            n = A.shape[0]
            G = np.diag(lam) - R[n:, n:]
            try:
                cG = scipy.linalg.cho_factor(0.5 * (G + G.T))
            except np.linalg.LinAlgError:
                return float("inf")
            S = R[:n, :n] + R[:n, n:] @ scipy.linalg.cho_solve(cG, R[n:, :n])
        b = float(scipy.linalg.eigh(0.5 * (S + S.T), P, eigvals_only=True)[-1])
        worst = max(worst, b)
    return worst


def sigma_from_beta(beta: float, dt: float) -> float:
    if not np.isfinite(beta):
        return float("-inf")
    return float("inf") if beta <= 0 else -math.log(beta) / (2.0 * dt)


# ---------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------


@dataclass
class RoaCertificate:
    """A certified ellipsoid {x : xᵀPx ≤ 1} (x = e / e_scale) and how it was obtained."""

    kind: str  # "nn" | "linear"
    feasible: bool
    reason: str
    status: str
    solver: str
    P: np.ndarray | None
    Q1: np.ndarray | None
    lam: np.ndarray | None
    logdet_Q1: float
    sigma_cert: float  # [1/s], certified decay rate (coordinate-free)
    lmi_min_eig: float  # equilibrated, smallest over the plants (reported only)
    semi_axes: np.ndarray | None
    extent: np.ndarray | None
    s1: float | None
    s2: float | None
    v_bar: np.ndarray | None
    alpha: np.ndarray | None
    verify: dict
    e_scale: np.ndarray
    cfg: RoaConfig
    plants: list[str]
    search: dict = field(default_factory=dict)
    seconds: float = 0.0
    attempts: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        def lst(a):
            return None if a is None else np.asarray(a).tolist()

        return {
            "feasible": self.feasible, "reason": self.reason, "status": self.status, "solver": self.solver,
            "kind": self.kind, "rule": "roa-v2: decay in the LMI, sigma_cert >= accept_fraction * sigma, sampled check",
            "coordinates": "x = e / e_scale", "P": lst(self.P), "Q1": lst(self.Q1), "lam": lst(self.lam),
            "logdet_Q1": self.logdet_Q1, "sigma_cert_per_s": self.sigma_cert, "lmi_min_eig": self.lmi_min_eig,
            "semi_axes": lst(self.semi_axes), "extent": lst(self.extent),
            "vbar_scales": None if self.s1 is None else [self.s1, self.s2], "v_bar": lst(self.v_bar),
            "alpha": lst(self.alpha), "verify": self.verify, "e_scale": lst(self.e_scale),
            "config": self.cfg.to_dict(), "plants": list(self.plants), "search": self.search,
            "seconds": self.seconds, "verified": bool(self.verify.get("fraction") == 1.0),
        }


# ---------------------------------------------------------------------------------------------
# Building and solving
# ---------------------------------------------------------------------------------------------


def _scaled(pl: Plant, e_scale: np.ndarray, du_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return pl.A_d * e_scale[None, :] / e_scale[:, None], pl.B_d * du_scale[None, :] / e_scale[:, None]


def _box_rows(e_scale: np.ndarray, box: np.ndarray) -> np.ndarray:
    return np.diag(e_scale / box)


@dataclass(frozen=True)
class NnProblem:
    """The network, its plants and box, in scaled coordinates: everything a (s1, s2) needs."""

    W: Weights
    e_scale: np.ndarray
    du_scale: np.ndarray
    box: np.ndarray
    plants: tuple[Plant, ...]
    cfg: RoaConfig

    @property
    def x_box(self) -> np.ndarray:
        return self.box / self.e_scale

    def scaled_plants(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        return tuple(_scaled(p, self.e_scale, self.du_scale) for p in self.plants)

    def spec(self, s1: float, s2: float) -> tuple[LmiSpec | None, Sectors, str]:
        """The SDP of (s1, s2), or (None, sectors, why it is ruled out without solving)."""
        sec = sectors(self.W, self.x_box, s1, s2)
        rows = [_box_rows(self.e_scale, self.box), sec.rows]
        if self.cfg.force_rows:
            n_feet = self.W[2].shape[0] // 3
            C, d = force_set(n_feet, self.cfg.mu, self.cfg.f_min, self.cfg.f_max)
            for p in self.plants:
                fr, why = nn_force_rows(self.W, sec, self.du_scale, p.u_d, C, d)
                if fr is None:
                    return None, sec, f"plant {p.name}: {why}"
                rows.append(fr)
        lt = loop_transform(operator_form(*self.W), sec.alpha)
        return LmiSpec(self.scaled_plants(), lt, np.vstack(rows), self.cfg.beta, self.cfg.eps), sec, ""

    def vertex_radius(self, sec: Sectors, n: int = 128) -> float:
        """Largest spectral radius of the constant-slope loops at sector vertices (all α, all 1,
        random mixes) over the plants: ≥ 1 proves the LMI infeasible at these sectors."""
        W1, W2, W3 = self.W
        n1 = W1.shape[0]
        rng = np.random.default_rng(0)
        sig = np.vstack([sec.alpha, np.ones_like(sec.alpha),
                         np.where(rng.uniform(size=(n, sec.alpha.size)) < 0.5, sec.alpha, 1.0)])
        worst = 0.0
        for A, B in self.scaled_plants():
            loops = A + np.einsum("ij,kj,jl,kl,lm->kim", B @ W3, sig[:, n1:], W2, sig[:, :n1], W1)
            worst = max(worst, float(np.max(np.abs(np.linalg.eigvals(loops)))))
        return worst

    def linearisation(self) -> np.ndarray:
        A, B = self.scaled_plants()[0]
        W1, W2, W3 = self.W
        return A + B @ W3 @ W2 @ W1


def _finish(kind: str, res: dict | None, spec: LmiSpec | None, cfg: RoaConfig, e_scale: np.ndarray,
            plants: list[str], sec: Sectors | None, verify_fn, why: str, t0: float,
            search: dict, attempts: list[dict]) -> RoaCertificate:
    cert = RoaCertificate(
        kind=kind, feasible=False, reason=why, status=(res or {}).get("status", "not solved"),
        solver=(res or {}).get("solver", ""), P=None, Q1=None, lam=None, logdet_Q1=float("-inf"),
        sigma_cert=float("-inf"), lmi_min_eig=float("nan"), semi_axes=None, extent=None,
        s1=None if sec is None else sec.s1, s2=None if sec is None else sec.s2,
        v_bar=None if sec is None else sec.v_bar, alpha=None if sec is None else sec.alpha, verify={},
        e_scale=e_scale, cfg=cfg, plants=plants, search=search, attempts=attempts,
    )
    if res is not None and "Q1" in res and spec is not None:
        Q1, q2 = res["Q1"], res["q2"]
        w = np.linalg.eigvalsh(Q1)
        if w[0] > 0 and (q2 is None or np.min(q2) > 0):
            P = np.linalg.inv(Q1)
            P = 0.5 * (P + P.T)
            lam = None if q2 is None else 1.0 / q2
            cert.P, cert.Q1, cert.lam = P, Q1, lam
            cert.logdet_Q1 = float(np.linalg.slogdet(Q1)[1])
            cert.semi_axes, cert.extent = _ellipsoid_geometry(Q1, e_scale)
            cert.lmi_min_eig = min(equilibrated_min_eig(M) for M in spec.lmis(Q1, q2))
            cert.sigma_cert = sigma_from_beta(decay_factor(spec, P, lam), cfg.dt)
            cert.verify = verify_fn(P, Q1)
        elif not why:
            cert.reason = f"solution not positive definite (min eig Q1 {w[0]:.3g})"
    if not cert.reason:
        need = cfg.accept_fraction * cfg.sigma
        if cert.status != OPTIMAL:
            cert.reason = f"solver status {cert.status} ({cert.solver}), need optimal"
        elif not cert.sigma_cert >= need:
            cert.reason = (f"certified decay rate {cert.sigma_cert:.4g} /s < {need:g} /s "
                           f"({cfg.accept_fraction:g} of the built-in {cfg.sigma:g} /s)")
        elif cert.verify.get("fraction") != 1.0:
            v = cert.verify
            cert.reason = (f"sampled check: {v.get('fraction', 0):.4f} of {v.get('n_samples', 0)} pass "
                           f"(sector {v.get('n_fail_sector')}, decrease {v.get('n_fail_decrease')}, "
                           f"force {v.get('n_fail_force')}, box {v.get('n_fail_box')}), need all")
    cert.feasible = not cert.reason
    cert.seconds = time.perf_counter() - t0
    return cert


def _verify_nn(prob: NnProblem, sec: Sectors, P: np.ndarray, Q1: np.ndarray) -> dict[str, Any]:
    """Sample the ellipsoid (half on its boundary, plus the semi-axis ends) and check, with the real
    tanh network on every plant: the box, |v| ≤ v̄ (sector validity), the force set and V(x⁺) < V(x)."""
    cfg = prob.cfg
    rng = np.random.default_rng(cfg.seed)
    x = sample_ellipsoid(Q1, cfg.n_verify, rng)
    w, V = np.linalg.eigh(Q1)
    ax = (V * np.sqrt(np.maximum(w, 0.0))).T
    x = np.vstack([x, ax, -ax])
    W1, W2, W3 = prob.W
    v1 = x @ W1.T
    v2 = np.tanh(v1) @ W2.T
    y = np.tanh(v2) @ W3.T
    tol = 1e-9
    box_ok = np.all(np.abs(x * prob.e_scale) <= prob.box * (1 + tol), axis=1)
    sector_ok = np.all(np.abs(np.hstack([v1, v2])) <= sec.v_bar * (1 + tol) + 1e-12, axis=1)
    n_feet = W3.shape[0] // 3
    C, d = force_set(n_feet, cfg.mu, cfg.f_min, cfg.f_max)
    Vx = np.einsum("ij,jk,ik->i", x, P, x)
    force_ok = np.ones(len(x), dtype=bool)
    dec_ok = np.ones(len(x), dtype=bool)
    worst_ratio = 0.0
    for pl, (A, B) in zip(prob.plants, prob.scaled_plants(), strict=True):
        if cfg.force_rows:
            f = pl.u_d + y * prob.du_scale
            force_ok &= np.all(f @ C.T <= d + 1e-9, axis=1)
        xn = x @ A.T + y @ B.T
        Vn = np.einsum("ij,jk,ik->i", xn, P, xn)
        dec_ok &= Vn < Vx
        worst_ratio = max(worst_ratio, float(np.max(Vn / np.maximum(Vx, 1e-300))))
    ok = box_ok & sector_ok & force_ok & dec_ok
    return {"fraction": float(np.mean(ok)), "n_samples": int(len(x)), "n_fail_box": int(np.sum(~box_ok)),
            "n_fail_sector": int(np.sum(~sector_ok)), "n_fail_force": int(np.sum(~force_ok)),
            "n_fail_decrease": int(np.sum(~dec_ok)), "max_V_ratio": worst_ratio}


def _start(prob: NnProblem, spec: LmiSpec, sec: Sectors) -> Conditioning:
    return lyapunov_conditioning(prob.linearisation(), spec.rows, 1.0 / sec.v_bar)


def solve_nn_at(prob: NnProblem, s1: float, s2: float, warm: Conditioning | None = None
                ) -> tuple[RoaCertificate, Conditioning | None]:
    """The certificate of the network at fixed layer scales -> (certificate, its point recentred)."""
    t0 = time.perf_counter()
    names = [p.name for p in prob.plants]
    spec, sec, why = prob.spec(s1, s2)
    search = {"s1": s1, "s2": s2}
    if spec is None:
        return _finish("nn", None, None, prob.cfg, prob.e_scale, names, sec, None, why, t0, search, []), None
    rad = prob.vertex_radius(sec)
    if rad >= 1.0:
        why = f"sector-vertex loop spectral radius {rad:.6g} >= 1 at (s1, s2) = ({s1:g}, {s2:g}): LMI infeasible"
        return _finish("nn", None, spec, prob.cfg, prob.e_scale, names, sec, None, why, t0, search, []), None
    if warm is None:
        try:
            warm = _start(prob, spec, sec)
        except CertificateError as exc:
            return _finish("nn", None, spec, prob.cfg, prob.e_scale, names, sec, None, str(exc), t0, search, []), None
    elif warm.d is not None and warm.d.shape != sec.v_bar.shape:
        raise CertificateError("warm start: channel count differs from the network's")
    res = solve_spec(spec, warm, prob.cfg.solvers, prob.cfg.max_polish)
    cert = _finish("nn", res, spec, prob.cfg, prob.e_scale, names, sec,
                   lambda P, Q1: _verify_nn(prob, sec, P, Q1), "", t0, search, res["attempts"])
    nxt = None
    if cert.Q1 is not None and cert.lam is not None and res["status"] == OPTIMAL:
        nxt = recentred_conditioning(cert.Q1, 1.0 / cert.lam)
    return cert, nxt


def certify_network(prob: NnProblem, scales: Sequence[tuple[float, float]] | None = None, widen: bool = True,
                    progress: Any = None) -> RoaCertificate:
    """The largest accepted certificate of the network.

    scales: the (s1, s2) to try first (those training used); if none of them is accepted and
    ``widen``, or when scales is None, a hill climb on the log grids ``S1_GRID`` × ``S2_GRID``
    (screened, warm-started). The result's ``search`` says which scales were tried, whether the
    search had to widen beyond the given ones, and each candidate's outcome.
    """
    t0 = time.perf_counter()
    tried: dict[tuple[float, float], RoaCertificate] = {}
    warm: dict[tuple[float, float], Conditioning] = {}

    def attempt(s1: float, s2: float) -> RoaCertificate:
        key = (round(s1, 9), round(s2, 9))
        if key in tried:
            return tried[key]
        near = min(warm, key=lambda k: abs(math.log(k[0] / s1)) + abs(math.log(k[1] / s2)), default=None)
        cert, nxt = solve_nn_at(prob, s1, s2, None if near is None else warm[near])
        if nxt is None and near is not None and cert.status != OPTIMAL and cert.reason.startswith("solver"):
            cert, nxt = solve_nn_at(prob, s1, s2, None)  # the warm start did not help: cold start
        tried[key] = cert
        if nxt is not None:
            warm[key] = nxt
        if progress is not None:
            progress(f"(s1, s2) = ({s1:.4g}, {s2:.4g}): " + (
                f"log det Q1 {cert.logdet_Q1:.2f}, sigma_cert {cert.sigma_cert:.3g} /s"
                if cert.feasible else f"not accepted: {cert.reason}"))
        return cert

    def best_of() -> RoaCertificate | None:
        ok = [c for c in tried.values() if c.feasible]
        return max(ok, key=lambda c: c.logdet_Q1) if ok else None

    given = list(scales or [])
    for s1, s2 in given:
        attempt(s1, s2)
    best = best_of()
    widened = False
    if best is None and (widen or not given):
        widened = bool(given)
        best = _hill_climb(prob, attempt, given)
    out = best if best is not None else _least_bad(tried)
    out.search = {
        "given_scales": [list(s) for s in given],
        "widened": widened,
        "note": ("the given scales admitted no certificate; the search widened to the grid" if widened
                 else ("grid search" if not given else "the given scales")),
        "tried": [{"s1": k[0], "s2": k[1], "feasible": c.feasible, "logdet_Q1": c.logdet_Q1,
                   "sigma_cert_per_s": c.sigma_cert, "reason": c.reason} for k, c in tried.items()],
        "seconds": time.perf_counter() - t0,
    }
    return out


def _least_bad(tried: dict) -> RoaCertificate:
    with_point = [c for c in tried.values() if c.Q1 is not None]
    if with_point:
        return max(with_point, key=lambda c: c.sigma_cert)
    return next(iter(tried.values()))


def _hill_climb(prob: NnProblem, attempt, given: list[tuple[float, float]]) -> RoaCertificate | None:
    """Best accepted certificate by a greedy climb on the (S1_GRID × S2_GRID) index lattice from the
    screened start nearest the given scales (or the grid's middle)."""
    g1, g2 = list(S1_GRID), list(S2_GRID)

    def admissible(i: int, j: int) -> bool:
        spec, sec, _ = prob.spec(g1[i], g2[j])
        return spec is not None and prob.vertex_radius(sec) < 1.0

    cells = [(i, j) for i in range(len(g1)) for j in range(len(g2))]
    ok_cells = [c for c in cells if admissible(*c)]
    if not ok_cells:
        return None
    if given:
        s1, s2 = given[0]
        ref = (min(range(len(g1)), key=lambda i: abs(math.log(g1[i] / s1))),
               min(range(len(g2)), key=lambda j: abs(math.log(g2[j] / s2))))
    else:
        ref = (len(g1) // 2, len(g2) // 2)
    # Start from the admissible cell with the largest sectors nearest the reference.
    start = min(ok_cells, key=lambda c: (abs(c[0] - ref[0]) + abs(c[1] - ref[1]), c[0] + c[1]))
    score: dict[tuple[int, int], float] = {}

    def value(c: tuple[int, int]) -> float:
        if c not in score:
            cert = attempt(g1[c[0]], g2[c[1]]) if c in ok_cells else None
            score[c] = cert.logdet_Q1 if cert is not None and cert.feasible else float("-inf")
        return score[c]

    cur = start
    # If the start is not accepted, walk towards narrower sectors (larger indices) until one is.
    while not np.isfinite(value(cur)):
        nxt = [c for c in ((cur[0] + 1, cur[1] + 1), (cur[0], cur[1] + 1), (cur[0] + 1, cur[1]))
               if c in ok_cells]
        if not nxt:
            return None
        cur = nxt[0]
    for _ in range(40):
        nbrs = [(cur[0] + a, cur[1] + b) for a in (-1, 0, 1) for b in (-1, 0, 1) if (a, b) != (0, 0)]
        nbrs = [c for c in nbrs if 0 <= c[0] < len(g1) and 0 <= c[1] < len(g2)]
        best = max(nbrs, key=value)
        if value(best) <= value(cur):
            break
        cur = best
    return attempt(g1[cur[0]], g2[cur[1]])


def certify_linear(plants: Sequence[Plant], K: np.ndarray, e_scale: np.ndarray, box: np.ndarray,
                   cfg: RoaConfig, gains: Sequence[np.ndarray] | None = None) -> RoaCertificate:
    """The linear teacher δu = −K e (per plant its own gain if ``gains``) kept inside the box and
    the force set: the largest ellipsoid with V(x⁺) ≤ β·V(x), by the same rule as the network's."""
    t0 = time.perf_counter()
    Ks = list(gains) if gains is not None else [K] * len(plants)
    S = np.diag(e_scale)
    loops = []
    rows = [_box_rows(e_scale, box)]
    n_feet = K.shape[0] // 3
    C, d = force_set(n_feet, cfg.mu, cfg.f_min, cfg.f_max)
    for p, Kp in zip(plants, Ks, strict=True):
        A_cl = (p.A_d - p.B_d @ Kp) * e_scale[None, :] / e_scale[:, None]
        loops.append((A_cl, None))
        if cfg.force_rows:
            fr, why = linear_force_rows(Kp @ S, p.u_d, C, d)
            if fr is None:
                return _finish("linear", None, None, cfg, e_scale, [p.name for p in plants], None, None,
                               f"plant {p.name}: {why}", t0, {}, [])
            rows.append(fr)
    spec = LmiSpec(tuple(loops), None, np.vstack(rows), cfg.beta, cfg.eps)
    rho = max(spectral_radius(A) for A, _ in loops)
    names = [p.name for p in plants]
    if not rho < 1.0:
        return _finish("linear", None, spec, cfg, e_scale, names, None, None,
                       f"closed loop spectral radius {rho:.6g} >= 1", t0, {}, [])
    res = solve_spec(spec, lyapunov_conditioning(loops[0][0], spec.rows), cfg.solvers, cfg.max_polish)

    def verify(P: np.ndarray, Q1: np.ndarray) -> dict[str, Any]:
        rng = np.random.default_rng(cfg.seed)
        x = sample_ellipsoid(Q1, cfg.n_verify, rng)
        Vx = np.einsum("ij,jk,ik->i", x, P, x)
        dec = np.ones(len(x), dtype=bool)
        force_ok = np.ones(len(x), dtype=bool)
        for p, Kp, (A, _) in zip(plants, Ks, loops, strict=True):
            xn = x @ A.T
            dec &= np.einsum("ij,jk,ik->i", xn, P, xn) < Vx
            if cfg.force_rows:
                f = p.u_d - (x * e_scale) @ Kp.T
                force_ok &= np.all(f @ C.T <= d + 1e-9, axis=1)
        box_ok = np.all(np.abs(x * e_scale) <= box * (1 + 1e-9), axis=1)
        ok = dec & force_ok & box_ok
        return {"fraction": float(np.mean(ok)), "n_samples": int(len(x)), "n_fail_box": int(np.sum(~box_ok)),
                "n_fail_sector": 0, "n_fail_force": int(np.sum(~force_ok)), "n_fail_decrease": int(np.sum(~dec))}

    return _finish("linear", res, spec, cfg, e_scale, names, None, verify, "", t0, {}, res["attempts"])


def compare(nn: RoaCertificate, teacher: RoaCertificate) -> dict[str, Any]:
    """Volume ratio of the two ellipsoids (same coordinates x = e / e_scale) and per-axis ratios."""
    comparable = nn.feasible and teacher.feasible and np.allclose(nn.e_scale, teacher.e_scale)
    d = nn.logdet_Q1 - teacher.logdet_Q1 if comparable else None
    return {
        "comparable": comparable,
        "note": "" if comparable else "one or both certificates not accepted: nothing to compare",
        "logdet_Q1_nn_minus_teacher": d,
        "volume_ratio_nn_over_teacher": None if d is None else math.exp(min(d / 2.0, 700.0)),
        "per_axis_ratio_geomean": None if d is None else math.exp(d / (2.0 * nn.e_scale.size)),
        "extent_ratio": None if not comparable else (np.asarray(nn.extent) / np.asarray(teacher.extent)).tolist(),
        "nn_region_larger": None if d is None else bool(d > 0),
    }


def policy_problem(policy: TanhPolicy, plants: Sequence[Plant], cfg: RoaConfig, box: np.ndarray) -> NnProblem:
    return NnProblem((policy.W1, policy.W2, policy.W3), np.asarray(policy.e_scale, dtype=float),
                     np.asarray(policy.du_scale, dtype=float), np.asarray(box, dtype=float), tuple(plants), cfg)


def quiet(fn, *a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return fn(*a, **k)
