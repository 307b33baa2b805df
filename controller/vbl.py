"""VBL (variational-based linearisation) model of the Go2's single rigid body, and its LQR.

Error state e = [e_p, e_v, e_R, e_ω] (12,), layout ``go2.constants.E_P .. E_W``:
e_p = p − p_d [m], e_v = v − v_d [m/s], e_R = ½(R_dᵀR − RᵀR_d)^∨ [rad],
e_ω = ω_b − RᵀR_d ω_d [rad/s] (ω_b body frame). Input δu (3n,) = world-frame ground reaction
force increments δf_i [N] of the n stance feet, in interface leg order. About a static
reference (ω_d = 0, Σ f_ref = m g e_z) the model is ė = A e + B δu.

Derivation of the angular rows (body frame, J = R_dᵀ I_world R_d, r_i = p_foot,i − p_com):
J ω̇ = Rᵀ Σ r_i × f_i − ω × Jω. With r_i = r_i,d − e_p, Rᵀ ≈ (I − [e_R]^) R_dᵀ and
f_i = f_ref,i + δf_i, to first order
ω̇ = J⁻¹R_dᵀ τ_d + J⁻¹R_dᵀ Σ[f_ref,i]^ e_p + J⁻¹[R_dᵀ τ_d]^ e_R + J⁻¹R_dᵀ Σ[r_i]^ δf_i,
τ_d = Σ r_i,d × f_ref,i (world). At moment balance τ_d = 0 and A[ω,R] vanishes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from controller.so3 import hat, rot_error
from go2 import gesv
from go2.constants import E_P, E_R, E_V, E_W, GRAVITY, N_E


class VblError(RuntimeError):
    """Root error of the VBL-QP teacher (model, reference forces, Riccati, force QP)."""


@dataclass(frozen=True)
class RigidBodyState:
    """Whole-robot rigid-body state.

    p_com_world: CoM position [m] (3,); v_com_world: CoM velocity [m/s] (3,);
    R_world_base: base orientation (3, 3); w_base: angular velocity, base frame [rad/s] (3,).
    """

    p_com_world: np.ndarray
    v_com_world: np.ndarray
    R_world_base: np.ndarray
    w_base: np.ndarray


@dataclass(frozen=True)
class Reference:
    """Desired rigid-body state; ``w_world`` is the desired angular velocity [rad/s] (0 in practice)."""

    p_com_world: np.ndarray
    v_com_world: np.ndarray
    R_world_base: np.ndarray
    w_world: np.ndarray


def error_state(x: RigidBodyState, ref: Reference) -> np.ndarray:
    """Error e (12,) = [e_p, e_v, e_R, e_ω] of ``x`` against ``ref`` (see module docstring).

    ``ref.w_world`` is the desired angular velocity in the world frame, so the desired body
    rate is R_dᵀ ω_d and e_ω = ω_b − RᵀR_d (R_dᵀ ω_d) = ω_b − Rᵀ ω_d.
    """
    e = np.empty(N_E)
    e[E_P] = x.p_com_world - ref.p_com_world
    e[E_V] = x.v_com_world - ref.v_com_world
    e[E_R] = rot_error(x.R_world_base, ref.R_world_base)
    e[E_W] = x.w_base - x.R_world_base.T @ ref.w_world
    return e


def reference_forces(
    mass: float, p_com_world: np.ndarray, p_feet_world: np.ndarray, gravity: float = GRAVITY
) -> np.ndarray:
    """Vertical reference forces f_ref (n, 3) [N] of n = 2..4 stance feet carrying m g.

    Moments about the CoM balance: Σ f_z,i (x_i − x_c) = Σ f_z,i (y_i − y_c) = 0.
    Two feet: the CoM's horizontal projection onto the support line sets the lever-rule split
    (m g / 2 each at the midpoint); the moment about that line cannot be balanced by vertical
    forces and is left to the feedback. Three or four feet: the minimum-norm split that meets
    the weight and both moments. Raises VblError if a negative force would be needed (CoM
    outside the support) or the feet are degenerate.

    mass [kg]; p_com_world (3,) [m]; p_feet_world (n, 3) [m]; gravity [m/s²].
    """
    p_feet = np.asarray(p_feet_world, dtype=float)
    if p_feet.ndim != 2 or p_feet.shape[1] != 3 or not 2 <= p_feet.shape[0] <= 4:
        raise VblError(f"p_feet_world: shape {p_feet.shape} is not allowed (needs (n, 3), n = 2..4)")
    if not mass > 0.0:
        raise VblError(f"mass: {mass} kg is not allowed (needs > 0)")
    weight = mass * gravity
    n = p_feet.shape[0]
    r_xy = p_feet[:, :2] - np.asarray(p_com_world, dtype=float)[:2]
    if n == 2:
        d = r_xy[1] - r_xy[0]
        dd = float(d @ d)
        if dd < 1e-12:
            raise VblError("p_feet_world: the two stance feet coincide (needs distinct feet)")
        s = float(-r_xy[0] @ d) / dd  # CoM projection: 0 at foot 0, 1 at foot 1
        fz = [(1.0 - s) * weight, s * weight]
    else:
        # Minimum-norm solution of M f = (m g, 0, 0): f = Mᵀ (M Mᵀ)⁻¹ b, a 3×3 solve (runs every tick).
        M = np.empty((3, n))
        M[0] = 1.0
        M[1:] = r_xy.T
        G = M @ M.T
        # Collinear feet make G singular; compare its determinant with its scale (feet spread² ~ 0.01 m²).
        (g00, g01, g02), (g10, g11, g12), (g20, g21, g22) = G.tolist()
        det = g00 * (g11 * g22 - g12 * g21) - g01 * (g10 * g22 - g12 * g20) + g02 * (g10 * g21 - g11 * g20)
        if abs(det) <= 1e-12 * max(g00 + g11 + g22, 1.0) ** 3:
            raise VblError(f"p_feet_world: the {n} stance feet are collinear (needs a support polygon)")
        fz = (M.T @ gesv.solve(G, np.array([weight, 0.0, 0.0]))).tolist()
    # Python floats from here: this runs every tick, and numpy's reductions cost more than the check.
    if min(fz) < -1e-9 * weight:
        raise VblError(
            f"p_com_world: CoM {np.round(p_com_world, 4).tolist()} is outside the support "
            f"(vertical forces {[round(f, 2) for f in fz]} N; needs all >= 0)"
        )
    f_ref = np.zeros((n, 3))
    f_ref[:, 2] = [max(f, 0.0) for f in fz]
    return f_ref


def vbl_matrices(
    mass: float,
    inertia_world: np.ndarray,
    R_d: np.ndarray,
    r_feet_world: np.ndarray,
    f_ref: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """A (12, 12) and B (12, 3n) of ė = A e + B δu about the reference (module docstring).

    mass [kg]; inertia_world: composite inertia about the CoM, world axes, at R_d [kg·m²];
    R_d: desired orientation (3, 3); r_feet_world: stance foot − CoM (n, 3) [m];
    f_ref: reference ground reaction forces (n, 3) [N], world frame.
    """
    r = np.asarray(r_feet_world, dtype=float)
    f = np.asarray(f_ref, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3 or r.shape != f.shape:
        raise VblError(
            f"r_feet_world, f_ref: shapes {r.shape}, {f.shape} are not allowed (need equal (n, 3))"
        )
    if not mass > 0.0:
        raise VblError(f"mass: {mass} kg is not allowed (needs > 0)")
    n = r.shape[0]
    J_body = R_d.T @ inertia_world @ R_d
    try:
        J_inv = gesv.inv(J_body)
    except np.linalg.LinAlgError:
        raise VblError("inertia_world: singular (needs a positive-definite inertia)") from None
    JiRt = J_inv @ R_d.T
    A = np.zeros((N_E, N_E))
    A[E_P, E_V] = np.eye(3)
    A[E_R, E_W] = np.eye(3)
    A[E_W, E_P] = JiRt @ hat(f.sum(axis=0))
    # Σ rᵢ × fᵢ by components: np.cross's own arithmetic (so the same bits) without its ~90 µs of
    # argument handling, the most of this function's time.
    rx, ry, rz = r.T
    fx, fy, fz = f.T
    tau_d_world = np.array([(ry * fz - rz * fy).sum(), (rz * fx - rx * fz).sum(), (rx * fy - ry * fx).sum()])
    A[E_W, E_R] = J_inv @ hat(R_d.T @ tau_d_world)
    B = np.zeros((N_E, 3 * n))
    for i in range(n):
        cols = slice(3 * i, 3 * i + 3)
        B[E_V, cols] = np.eye(3) / mass
        B[E_W, cols] = JiRt @ hat(r[i])
    return A, B


#: Default LQR state weights (feasibility findings) for [p, v, e_R, ω body].
Q_DIAG_DEFAULT = np.array([2e4, 2e4, 5e4] + [2e3] * 3 + [3e4] * 3 + [3e3] * 3)


def lqr_weights(
    n_feet: int, q_diag: np.ndarray | None = None, r_per_force: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Q (12, 12) and R (3n, 3n) for the Riccati equation; defaults from the feasibility study."""
    if not 1 <= n_feet <= 4:
        raise VblError(f"n_feet: {n_feet} is not allowed (needs 1..4)")
    qd = Q_DIAG_DEFAULT if q_diag is None else np.asarray(q_diag, dtype=float)
    if qd.shape != (N_E,) or np.any(qd < 0.0):
        raise VblError(f"q_diag: shape {qd.shape} is not allowed (needs ({N_E},) with entries >= 0)")
    if not r_per_force > 0.0:
        raise VblError(f"r_per_force: {r_per_force} is not allowed (needs > 0)")
    return np.diag(qd), r_per_force * np.eye(3 * n_feet)


def riccati(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """P (12, 12) of the continuous algebraic Riccati equation AᵀP + PA − PBR⁻¹BᵀP + Q = 0.

    Raises VblError if the solver fails or the closed loop A − BR⁻¹BᵀP is not Hurwitz.
    """
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise VblError(f"riccati: solve_continuous_are failed ({exc})") from None
    if not np.all(np.isfinite(P)):
        raise VblError("riccati: P is not finite (needs a stabilisable (A, B))")
    P = 0.5 * (P + P.T)
    K = gesv.solve(R, B.T @ P)
    max_re = float(np.max(np.linalg.eigvals(A - B @ K).real))
    if not max_re < 0.0:
        raise VblError(f"riccati: closed loop max Re(eig) = {max_re:.3g} (needs < 0, Hurwitz)")
    return P


class SignRiccati:
    """The same CARE solved by the matrix sign function of its Hamiltonian, one bounded piece at a time.

    ``scipy.linalg.solve_continuous_are`` takes ~0.9 ms for the 12-state model (a QZ decomposition
    with Python around it); one determinant-scaled Newton step of the sign iteration
    Z ← ½(cZ + (cZ)⁻¹) on the 24 × 24 Hamiltonian H = [[A, −BR⁻¹Bᵀ], [−Q, −Aᵀ]] takes ~35-80 µs, and
    ~8 of them converge. The controller spreads the work over consecutive ticks (:meth:`step` once
    per tick), so no tick carries much of a solve: the constructor only keeps its arguments, the
    first step also builds H, and once the iteration has converged one step recovers P (a least
    squares solve) and one more checks it (an eigenvalue solve): ~150 µs each, as much as two
    Newton steps, so each gets a tick of its own. :meth:`solve`
    runs all the steps at once (support changes, the first tick) and gives the same P bit for bit.
    sign(H) = W gives P from [W₁₂; W₂₂ + I] P = −[W₁₁ + I; W₂₁] (Roberts 1971; Byers 1987 for the
    scaling). The result passes the same checks as :func:`riccati` (finite, closed loop Hurwitz)
    or :meth:`step` raises VblError.
    """

    def __init__(self, A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, *,
                 tol: float = 1e-12, max_iter: int = 60) -> None:
        self.A, self.B, self.Q, self.R = A, B, Q, R
        self._n = A.shape[0]
        self._Z: np.ndarray | None = None  # built by the first step
        self._tol = tol
        self._max_iter = max_iter
        self.iterations = 0  # Newton steps taken
        self._scale = True
        self._last_change = math.inf
        self._converged = False  # the iteration is done; the next steps recover P, then check it
        self._P_unchecked: np.ndarray | None = None
        self._done = False
        self.P: np.ndarray | None = None

    def step(self) -> bool:
        """One piece of the solve: a Newton step of the sign iteration (the first builds H), or,
        once it has converged, P and its checks. True when P is ready."""
        if self._done:
            return True
        if self._converged:
            if self._P_unchecked is None:
                self._P_unchecked = self._recover_P()
                return False
            self._check(self._P_unchecked)
            return True
        Z = self._Z
        if Z is None:
            A = self.A
            G = self.B @ gesv.solve(self.R, self.B.T)
            Z = self._Z = np.block([[A, -G], [-self.Q, -A.T]])
        try:
            Zi = gesv.inv(Z)
        except np.linalg.LinAlgError:
            raise VblError("riccati: the Hamiltonian has eigenvalues on the imaginary axis (needs a "
                           "stabilisable, detectable (A, B, Q))") from None
        if self._scale:
            det = abs(float(np.linalg.det(Z)))
            c = det ** (-1.0 / (2 * self._n)) if det > 0.0 and math.isfinite(det) else 1.0
        else:
            c = 1.0
        Zn = 0.5 * (c * Z + Zi / c)
        self.iterations += 1
        change = float(np.abs(Zn - Z).sum(axis=0).max()) / max(float(np.abs(Zn).sum(axis=0).max()), 1e-300)
        self._Z = Zn
        if change < 1e-2:
            self._scale = False  # scaling only speeds up the early steps; near sign(H) it would stall
        # Converged, or (quadratic convergence stalled at rounding level) no longer improving.
        stalled = not self._scale and change < 1e-6 and change >= self._last_change
        self._last_change = change
        if change <= self._tol or stalled:
            self._converged = True
            return False
        if not np.all(np.isfinite(Zn)) or self.iterations >= self._max_iter:
            raise VblError(f"riccati: sign iteration did not converge in {self.iterations} steps "
                           f"(last relative change {change:.2g})")
        return False

    def _recover_P(self) -> np.ndarray:
        n, W = self._n, self._Z
        assert W is not None
        eye = np.eye(n)
        M = np.vstack([W[:n, n:], W[n:, n:] + eye])
        N = -np.vstack([W[:n, :n] + eye, W[n:, :n]])
        P = np.linalg.lstsq(M, N, rcond=None)[0]
        if not np.all(np.isfinite(P)):
            raise VblError("riccati: P is not finite (needs a stabilisable (A, B))")
        return 0.5 * (P + P.T)

    def _check(self, P: np.ndarray) -> None:
        K = gesv.solve(self.R, self.B.T @ P)
        max_re = float(np.max(np.linalg.eigvals(self.A - self.B @ K).real))
        if not max_re < 0.0:
            raise VblError(f"riccati: closed loop max Re(eig) = {max_re:.3g} (needs < 0, Hurwitz)")
        self.P = P
        self._done = True

    def solve(self) -> np.ndarray:
        """All remaining steps now; returns P."""
        while not self.step():
            pass
        assert self.P is not None
        return self.P
