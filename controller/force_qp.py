"""Per-tick force-distribution QP of the VBL-QP teacher, solved with OSQP in place.

Variables x = δf (12,) [N]: world-frame force increments of all four feet, interface leg
order FR, FL, RR, RL, always (fixed sparsity). The cost is

    2 eᵀ P B δu + δuᵀ R δu + ‖δu − δu_prev‖²_S,   R = r_weight·I, S = smoothing·I

(OSQP form ½xᵀ(2R + 2S)x + (2BᵀPe − 2Sδu_prev)ᵀx). Per foot, five constraint rows on
f = f_ref + δf:

    f_x − c f_z ≤ 0,  f_x + c f_z ≥ 0,  f_y − c f_z ≤ 0,  f_y + c f_z ≥ 0,  f_min ≤ f_z ≤ f_max

with c = μ/√2 (inscribed pyramid). A swing foot keeps the same rows with l = u = 0 on δf,
which pins δf = 0 and so f = 0 (its f_ref is zero). The stance mask therefore only moves
bounds: OSQP is set up once and updated with ``update(q, l, u)`` each tick, warm-started.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numba import njit, types

from controller.frozen import new_frozen
from controller.vbl import VblError
from go2.constants import F_MAX, F_MIN, MU_DEFAULT, N_E, N_LEGS

_ROWS_PER_FOOT = 5
_N_X = 3 * N_LEGS
_N_ROWS = _ROWS_PER_FOOT * N_LEGS
#: OSQP's infinity (its bounds are clipped to ±OSQP_INFTY: the same as ±inf to it).
_INF = float(osqp.constant("OSQP_INFTY"))


class ForceQPError(VblError):
    """Bad configuration or inputs of the force QP (solver outcomes go to QPResult instead)."""


@dataclass(frozen=True)
class ForceQPConfig:
    """mu: friction coefficient; f_min, f_max: normal force bounds [N]; r_weight: R = r·I [1/N²·…];
    smoothing: S = s·I on δu − δu_prev; max_iter, eps_abs, eps_rel, check_termination (ADMM
    iterations between OSQP's convergence checks; its default): OSQP settings."""

    mu: float = MU_DEFAULT
    f_min: float = F_MIN
    f_max: float = F_MAX
    r_weight: float = 1.0
    smoothing: float = 1e-3
    max_iter: int = 4000
    eps_abs: float = 1e-6
    eps_rel: float = 1e-6
    check_termination: int = 25

    def __post_init__(self) -> None:
        if not self.mu > 0.0:
            raise ForceQPError(f"mu: {self.mu} is not allowed (needs > 0)")
        if not 0.0 <= self.f_min < self.f_max:
            raise ForceQPError(
                f"f_min, f_max: {self.f_min}, {self.f_max} N are not allowed (need 0 <= f_min < f_max)"
            )
        if not self.r_weight > 0.0:
            raise ForceQPError(f"r_weight: {self.r_weight} is not allowed (needs > 0)")
        if not self.smoothing >= 0.0:
            raise ForceQPError(f"smoothing: {self.smoothing} is not allowed (needs >= 0)")
        if not self.max_iter >= 1:
            raise ForceQPError(f"max_iter: {self.max_iter} is not allowed (needs >= 1)")
        if not self.check_termination >= 1:
            raise ForceQPError(f"check_termination: {self.check_termination} is not allowed (needs >= 1)")
        if not (self.eps_abs > 0.0 and self.eps_rel >= 0.0):
            raise ForceQPError(
                f"eps_abs, eps_rel: {self.eps_abs}, {self.eps_rel} are not allowed (need > 0, >= 0)"
            )


@dataclass
class QPResult:
    """delta_f (4, 3) [N], zero for swing feet; f_world (4, 3) = f_ref + delta_f [N] (swing rows
    zero); status: OSQP's status text; ok: True only for "solved"; iterations: ADMM iterations;
    solve_time_s: wall time of the whole ``solve`` call (update + OSQP) [s];
    max_correction_n: largest change [N] made by clipping OSQP's answer onto the bounds and
    friction pyramid (OSQP is accurate to its tolerances only)."""

    delta_f: np.ndarray
    f_world: np.ndarray
    status: str
    ok: bool
    iterations: int
    solve_time_s: float
    max_correction_n: float = 0.0


def _constraint_matrix(mu: float) -> sp.csc_matrix:
    """A (20, 12) of the five rows per foot, fixed sparsity (CSC, 36 non-zeros)."""
    c = mu / math.sqrt(2.0)
    rows = np.zeros((_ROWS_PER_FOOT, 3))
    rows[0] = (1.0, 0.0, -c)
    rows[1] = (1.0, 0.0, c)
    rows[2] = (0.0, 1.0, -c)
    rows[3] = (0.0, 1.0, c)
    rows[4] = (0.0, 0.0, 1.0)
    A = sp.block_diag([sp.csc_matrix(rows)] * N_LEGS, format="csc")
    A.sort_indices()
    return A


#: Kernel inputs (C order, read-only or not: a plan's support mask is shared read-only between ticks).
_IN_F1 = types.Array(types.float64, 1, "C", readonly=True)
_IN_F2 = types.Array(types.float64, 2, "C", readonly=True)
_IN_B1 = types.Array(types.boolean, 1, "C", readonly=True)


@njit(
    types.void(_IN_F1, _IN_F1, _IN_F2, _IN_B1, types.float64, types.float64, types.float64, types.float64,
               types.float64, types.float64[::1], types.float64[::1], types.float64[::1], types.float64[::1]),
    cache=True, nogil=True,
)
def _k_qp_vectors(g, prev, fr, stance, c, two_s, f_min, f_max, inf, q, lo, up, f_ref):  # type: ignore[no-untyped-def]
    """q, l, u (and f_ref of all four feet, flat) of one tick's QP, compiled: the arithmetic of
    :meth:`ForceQP.solve`'s former Python loop, value for value in the same order. A swing
    foot's entries are zero (its rows pin δf = 0)."""
    q[:] = 0.0
    lo[:] = 0.0
    up[:] = 0.0
    f_ref[:] = 0.0
    j = 0
    for leg in range(4):
        if not stance[leg]:
            continue
        r0 = _ROWS_PER_FOOT * leg
        x0 = 3 * leg
        fx, fy, fz = fr[j, 0], fr[j, 1], fr[j, 2]
        f_ref[x0], f_ref[x0 + 1], f_ref[x0 + 2] = fx, fy, fz
        for k in range(3):
            q[x0 + k] = 2.0 * g[3 * j + k] - two_s * prev[x0 + k]
        # Rows on δf: (δx − cδz) ≤ c fz − fx, (δx + cδz) ≥ −fx − c fz, same for y, δz in bounds.
        lo[r0], up[r0] = -inf, c * fz - fx
        lo[r0 + 1], up[r0 + 1] = -fx - c * fz, inf
        lo[r0 + 2], up[r0 + 2] = -inf, c * fz - fy
        lo[r0 + 3], up[r0 + 3] = -fy - c * fz, inf
        lo[r0 + 4], up[r0 + 4] = f_min - fz, f_max - fz
        j += 1


@njit(
    types.float64(types.float64[:, ::1], types.float64[:, ::1], _IN_F2, _IN_B1, types.float64, types.float64,
                  types.float64),
    cache=True, nogil=True,
)
def _k_clip(f_world, delta, f_ref, stance, c, f_lo, f_hi):  # type: ignore[no-untyped-def]
    """Clip each stance foot's force onto the normal bounds and the pyramid, in place (δf with
    it); the largest change [N]. Python's ``min``/``max`` semantics (the first of equal values)."""
    correction = 0.0
    for leg in range(4):
        if not stance[leg]:
            continue
        fx, fy, fz = f_world[leg, 0], f_world[leg, 1], f_world[leg, 2]
        gz = f_lo if f_lo > fz else fz  # max(fz, f_lo)
        gz = f_hi if f_hi < gz else gz  # min(gz, f_hi)
        lim = c * gz
        nlim = -lim
        gx = nlim if nlim > fx else fx
        gx = lim if lim < gx else gx
        gy = nlim if nlim > fy else fy
        gy = lim if lim < gy else gy
        if gx != fx or gy != fy or gz != fz:
            correction = max(correction, abs(gx - fx), abs(gy - fy), abs(gz - fz))
            f_world[leg, 0], f_world[leg, 1], f_world[leg, 2] = gx, gy, gz
            for k in range(3):
                delta[leg, k] = f_world[leg, k] - f_ref[leg, k]
    return correction


@njit(
    types.Tuple((types.boolean, types.float64))(_IN_F1, _IN_B1, _IN_F2, types.float64, types.float64, types.float64,
                                                types.float64[:, ::1], types.float64[:, ::1]),
    cache=True, nogil=True,
)
def _k_qp_forces(x, stance, f_ref, c, f_lo, f_hi, delta, f_world):  # type: ignore[no-untyped-def]
    """OSQP's answer x (12,) as forces: delta (4, 3) = x with the swing rows zero (all zero when
    x is not finite), f_world = f_ref + delta, then :func:`_k_clip`. (x finite, the largest
    correction of the clipping [N])."""
    finite = True
    for i in range(12):
        if not math.isfinite(x[i]):
            finite = False
    for leg in range(4):
        for k in range(3):
            delta[leg, k] = x[3 * leg + k] if (finite and stance[leg]) else 0.0
            f_world[leg, k] = f_ref[leg, k] + delta[leg, k]
    return finite, _k_clip(f_world, delta, f_ref, stance, c, f_lo, f_hi)


class _TickSolver:
    """The per-tick ``update(q, l, u)`` + ``solve()`` of one OSQP workspace.

    Through the solver object that ``osqp.OSQP`` wraps (osqp 1.x: ``osqp.OSQP._solver``, the
    extension's ``OSQPSolver``) when it has one: the wrapper's ``update`` and ``solve`` spend
    ~60 µs a tick in Python around the C calls (an ``importlib`` lookup of OSQP_INFTY per call,
    a namespace of every info field), a tenth of a teacher tick. Same C calls, same answers
    (``tests/test_force_qp.py`` compares both paths); bounds are given within ±OSQP_INFTY, as
    the wrapper would clip them. Other osqp versions take the wrapper's path.
    """

    def __init__(self, solver: osqp.OSQP) -> None:
        self.solver = solver
        ext = getattr(solver, "_solver", None)
        self.direct = ext is not None and all(
            hasattr(ext, a) for a in ("update_data_vec", "solve", "info", "solution")
        )
        self._ext = ext

    def update_solve(self, q: np.ndarray, lo: np.ndarray, up: np.ndarray) -> tuple[np.ndarray | None, str, int]:
        """(x, status text, iterations) of the problem with these q, l, u."""
        if self.direct:
            ext = self._ext
            ext.update_data_vec(q, lo, up)  # positional: pybind11 matches keywords at ~0.7 µs a call
            ext.solve()
            info = ext.info
            return ext.solution.x, str(info.status), int(info.iter)
        self.solver.update(q=q, l=lo, u=up)
        res = self.solver.solve(raise_error=False)
        return res.x, str(res.info.status), int(res.info.iter)


class ForceQP:
    """min 2 eᵀ P B δu + δuᵀ R δu + ‖δu − δu_prev‖²_S  s.t. per stance foot |f_x|,|f_y| ≤ (μ/√2) f_z,
    f_min ≤ f_z ≤ f_max, f = f_ref + δf; swing feet δf = −f_ref (= 0 force). Always 4 feet × 3
    variables (fixed sparsity), stance mask selects the constraints; OSQP set up once, updated
    each tick, warm-started."""

    def __init__(self, cfg: ForceQPConfig) -> None:
        self.cfg = cfg
        self._mu = cfg.mu
        self._c = cfg.mu / math.sqrt(2.0)
        w = 2.0 * (cfg.r_weight + cfg.smoothing)
        self._P_qp = sp.diags(np.full(_N_X, w), format="csc")
        self._A_qp = _constraint_matrix(cfg.mu)
        self._q = np.zeros(_N_X)
        self._l = np.zeros(_N_ROWS)
        self._u = np.zeros(_N_ROWS)
        self._f_ref_all = np.zeros((N_LEGS, 3))
        self._f_ref_flat = self._f_ref_all.reshape(_N_X)  # a view
        self._zero_x = np.zeros(_N_X)
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P_qp,
            self._q,
            self._A_qp,
            self._l,
            self._u,
            verbose=False,
            warm_starting=True,
            polishing=False,
            max_iter=cfg.max_iter,
            eps_abs=cfg.eps_abs,
            eps_rel=cfg.eps_rel,
            eps_prim_inf=1e-7,
            eps_dual_inf=1e-7,
            adaptive_rho=True,
            check_termination=cfg.check_termination,
        )
        self._tick_solver = _TickSolver(self._solver)

    @property
    def mu(self) -> float:
        """Current friction coefficient."""
        return self._mu

    def set_mu(self, mu: float) -> None:
        """Change the friction coefficient in place (same sparsity, new A values)."""
        if not mu > 0.0:
            raise ForceQPError(f"mu: {mu} is not allowed (needs > 0)")
        self._mu = float(mu)
        self._c = self._mu / math.sqrt(2.0)
        self._solver.update(Ax=_constraint_matrix(self._mu).data)

    def reset_warm_start(self) -> None:
        """Forget the previous solution (warm start from zero)."""
        self._solver.warm_start(x=np.zeros(_N_X), y=np.zeros(_N_ROWS))

    def solve(
        self,
        e: np.ndarray,
        P: np.ndarray,
        B_stance: np.ndarray,
        f_ref_stance: np.ndarray,
        stance: np.ndarray,
        delta_f_prev: np.ndarray | None = None,
    ) -> QPResult:
        """Solve one tick's QP.

        e: error state (12,); P: Riccati solution (12, 12); B_stance: (12, 3n) columns of the n
        stance feet in interface leg order; f_ref_stance: (n, 3) reference forces [N] likewise;
        stance: (4,) bool, FR, FL, RR, RL; delta_f_prev: previous δf, (4, 3) or (12,) [N]
        (None: zero). Raises ForceQPError on inconsistent shapes; solver outcomes are in the
        result (``ok`` False unless OSQP says "solved").
        """
        t0 = time.perf_counter()
        stance_b = np.asarray(stance, dtype=bool)
        if stance_b.shape != (N_LEGS,):
            raise ForceQPError(f"stance: shape {stance_b.shape} is not allowed (needs ({N_LEGS},) bool)")
        n = int(np.count_nonzero(stance_b))
        if B_stance.shape != (N_E, 3 * n):
            raise ForceQPError(f"B_stance: shape {B_stance.shape} is not allowed (needs ({N_E}, {3 * n}))")
        if f_ref_stance.shape != (n, 3):
            raise ForceQPError(f"f_ref_stance: shape {f_ref_stance.shape} is not allowed (needs ({n}, 3))")

        cfg = self.cfg
        c = self._c
        g = B_stance.T @ (P @ e)  # (3n,)
        if delta_f_prev is None:
            prev = self._zero_x
        else:
            prev = (delta_f_prev.reshape(_N_X) if isinstance(delta_f_prev, np.ndarray)
                    else np.reshape(delta_f_prev, _N_X))
        f_ref = self._f_ref_all
        try:  # the every-tick case: float64 arrays in C order, as the teacher passes them
            _k_qp_vectors(g, prev, f_ref_stance, stance_b, c, 2.0 * cfg.smoothing, cfg.f_min, cfg.f_max, _INF,
                          self._q, self._l, self._u, self._f_ref_flat)
        except TypeError:
            fr = f_ref_stance if f_ref_stance.dtype == np.float64 else np.asarray(f_ref_stance, dtype=float)
            _k_qp_vectors(
                np.ascontiguousarray(g), np.ascontiguousarray(prev, dtype=float), np.ascontiguousarray(fr),
                np.ascontiguousarray(stance_b), c, 2.0 * cfg.smoothing, cfg.f_min, cfg.f_max, _INF, self._q,
                self._l, self._u, self._f_ref_flat,
            )
            stance_b = np.ascontiguousarray(stance_b)
        x, status, iterations = self._tick_solver.update_solve(self._q, self._l, self._u)
        # δf (swing rows zero; all zero for a non-finite answer), f = f_ref + δf; OSQP meets the
        # constraints to eps_abs + eps_rel·|f| (≈ 3e-4 N at 300 N): the stance forces are clipped
        # onto the bounds and the pyramid so the legs never get a force outside them (the
        # correction is reported).
        delta, f_world = np.empty((N_LEGS, 3)), np.empty((N_LEGS, 3))
        finite, correction = _k_qp_forces(self._zero_x if x is None else x, stance_b, f_ref, c, cfg.f_min,
                                          cfg.f_max, delta, f_world)
        ok = status == "solved" and x is not None and finite
        if not ok:
            self.reset_warm_start()
        if status == "maximum iterations reached":
            status = f"{status} ({cfg.max_iter})"
        return new_frozen(
            QPResult,
            delta_f=delta,
            f_world=f_world,
            status=status,
            ok=ok,
            iterations=iterations,
            solve_time_s=time.perf_counter() - t0,
            max_correction_n=correction,
        )
