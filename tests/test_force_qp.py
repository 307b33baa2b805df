"""Force QP: golden problems, constraint properties, warm start, stance changes, timing."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.force_qp import ForceQP, ForceQPConfig, ForceQPError
from controller.vbl import lqr_weights, reference_forces, riccati, vbl_matrices
from go2.constants import LEGS, PAIRS, SAFETY_BOX

MASS = 15.2
INERTIA = np.diag([0.07, 0.26, 0.28])
FEET_REL = np.array(
    [[0.19, -0.142, -0.27], [0.19, 0.142, -0.27], [-0.19, -0.142, -0.27], [-0.19, 0.142, -0.27]]
)
MASKS = {
    "four": np.ones(4, dtype=bool),
    "lfrh": np.isin(LEGS, PAIRS["lfrh"]),
    "rflh": np.isin(LEGS, PAIRS["rflh"]),
}


def _go2(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P, B_stance, f_ref_stance) of the Go2-like body on the stance feet of ``mask``."""
    feet = FEET_REL[mask]
    f_ref = reference_forces(MASS, np.zeros(3), feet)
    A, B = vbl_matrices(MASS, INERTIA, np.eye(3), feet, f_ref)
    Q, R = lqr_weights(int(mask.sum()))
    return riccati(A, B, Q, R), B, f_ref


GO2 = {name: _go2(mask) for name, mask in MASKS.items()}
C08 = 0.8 / math.sqrt(2.0)


def _pyramid_face_projection(t: np.ndarray, c: float, axis: int, sign: float) -> np.ndarray:
    """Euclidean projection of t onto the plane sign·f_axis − c f_z = 0."""
    n = np.zeros(3)
    n[axis], n[2] = sign, -c
    return t - (n @ t) / (n @ n) * n


def _check_feasible(f_world: np.ndarray, mask: np.ndarray, cfg: ForceQPConfig, tol: float = 1e-4) -> None:
    c = cfg.mu / math.sqrt(2.0)
    fs = f_world[mask]
    assert np.all(np.abs(fs[:, 0]) <= c * fs[:, 2] + tol)
    assert np.all(np.abs(fs[:, 1]) <= c * fs[:, 2] + tol)
    assert np.all(fs[:, 2] >= cfg.f_min - tol) and np.all(fs[:, 2] <= cfg.f_max + tol)
    np.testing.assert_array_equal(f_world[~mask], 0.0)


# --- golden problems (qpsolvers style) ----------------------------------------------------------


@dataclass
class Golden:
    name: str
    e: np.ndarray
    P: np.ndarray
    B: np.ndarray
    f_ref: np.ndarray
    stance: np.ndarray
    delta_f: np.ndarray  # known solution (4, 3)
    cfg: ForceQPConfig = field(default_factory=lambda: ForceQPConfig(smoothing=0.0))
    atol: float = 1e-4
    prev: np.ndarray | None = None  # δf_prev (4, 3)


def _goldens() -> list[Golden]:
    out = []
    # 1. e = 0: nothing to correct.
    P, B, f_ref = GO2["four"]
    zero = np.zeros((4, 3))
    out.append(Golden("zero_error", np.zeros(12), P, B, f_ref, MASKS["four"], zero, atol=1e-12))
    P2, B2, f_ref2 = GO2["lfrh"]
    out.append(Golden("zero_error_two", np.zeros(12), P2, B2, f_ref2, MASKS["lfrh"], zero, atol=1e-12))
    # 2. Interior: −R⁻¹BᵀPe, scaled so that no constraint is active.
    e = np.array([0.01, -0.01, 0.005, 0.02, 0.0, -0.02, 0.01, 0.02, -0.01, 0.05, -0.05, 0.02])
    du = -(B.T @ P @ e)
    e *= 5.0 / np.abs(du).max()
    out.append(Golden("interior", e, P, B, f_ref, MASKS["four"], (-(B.T @ P @ e)).reshape(4, 3), atol=1e-5))
    cfg_r = ForceQPConfig(smoothing=0.0, r_weight=2.5)
    du2 = -(B2.T @ P2 @ e) / 2.5
    e2 = e * 4.0 / np.abs(du2).max()
    d2 = np.zeros((4, 3))
    d2[MASKS["lfrh"]] = (-(B2.T @ P2 @ e2) / 2.5).reshape(2, 3)
    out.append(Golden("interior_two_r", e2, P2, B2, f_ref2, MASKS["lfrh"], d2, cfg=cfg_r, atol=1e-5))
    # 3.–6. With P = I, B = [I; 0] the per-foot problem is the projection of f_ref − e_i/r onto
    # the pyramid ∩ bounds, so the answers are known in closed form.
    eye4 = np.eye(12)
    fr = np.tile([0.0, 0.0, 40.0], (4, 1))
    # f_min: target f_z = 40 − 50 = −10 → 5.
    e = np.zeros(12)
    e[2] = 50.0
    d = np.zeros((4, 3))
    d[0, 2] = 5.0 - 40.0
    out.append(Golden("f_min", e, eye4, eye4, fr, MASKS["four"], d))
    # f_max: target 40 + 400 → 300.
    e = np.zeros(12)
    e[5] = -400.0
    d = np.zeros((4, 3))
    d[1, 2] = 300.0 - 40.0
    out.append(Golden("f_max", e, eye4, eye4, fr, MASKS["four"], d))
    # friction pyramid, +x face: target (60, 0, 40).
    e = np.zeros(12)
    e[6] = -60.0
    d = np.zeros((4, 3))
    d[2] = _pyramid_face_projection(np.array([60.0, 0.0, 40.0]), C08, 0, 1.0) - fr[2]
    out.append(Golden("pyramid_x", e, eye4, eye4, fr, MASKS["four"], d))
    # friction pyramid, −y face, two stance feet (FR, RL), foot RL; lower μ.
    B_two = np.zeros((12, 6))
    B_two[:6, :6] = np.eye(6)
    e = np.zeros(12)
    e[4] = 45.0  # second stance foot (RL), y
    c03 = 0.3 / math.sqrt(2.0)
    d = np.zeros((4, 3))
    d[3] = _pyramid_face_projection(np.array([0.0, -45.0, 40.0]), c03, 1, -1.0) - fr[3]
    cfg_mu = ForceQPConfig(mu=0.3, smoothing=0)
    out.append(Golden("pyramid_y_two", e, eye4, B_two, fr[:2], MASKS["rflh"], d, cfg=cfg_mu))
    # smoothing: min 2gᵀx + r|x|² + s|x − x_prev|² → x = (s x_prev − g)/(r + s), interior.
    e = np.zeros(12)
    e[:3] = (1.0, -2.0, 3.0)
    cfg_s = ForceQPConfig(smoothing=1.0)
    d = np.zeros((4, 3))
    prev = np.zeros((4, 3))
    prev[0] = (4.0, 0.0, -2.0)
    d[0] = (1.0 * prev[0] - e[:3]) / 2.0
    out.append(Golden("smoothing", e, eye4, eye4, fr, MASKS["four"], d, cfg=cfg_s, prev=prev))
    return out


GOLDENS = _goldens()


@pytest.mark.parametrize("g", GOLDENS, ids=[g.name for g in GOLDENS])
def test_golden(g: Golden) -> None:
    qp = ForceQP(g.cfg)
    res = qp.solve(g.e, g.P, g.B, g.f_ref, g.stance, g.prev)
    assert res.ok, res.status
    assert res.status == "solved"
    np.testing.assert_allclose(res.delta_f, g.delta_f, atol=g.atol)
    f_ref_all = np.zeros((4, 3))
    f_ref_all[g.stance] = g.f_ref
    np.testing.assert_allclose(res.f_world, f_ref_all + res.delta_f, atol=1e-12)
    _check_feasible(res.f_world, g.stance, g.cfg)
    assert res.iterations >= 1 and res.solve_time_s > 0.0


def test_set_mu_in_place() -> None:
    qp = ForceQP(ForceQPConfig(smoothing=0.0))
    fr = np.tile([0.0, 0.0, 40.0], (4, 1))
    e = np.zeros(12)
    e[0] = -60.0
    stance = MASKS["four"]
    r8 = qp.solve(e, np.eye(12), np.eye(12), fr, stance)
    target = np.array([60, 0, 40.0])
    np.testing.assert_allclose(r8.f_world[0], _pyramid_face_projection(target, C08, 0, 1), atol=1e-4)
    solver = qp._solver
    qp.set_mu(0.4)
    assert qp._solver is solver and qp.mu == 0.4
    r4 = qp.solve(e, np.eye(12), np.eye(12), fr, stance)
    c = 0.4 / math.sqrt(2)
    np.testing.assert_allclose(r4.f_world[0], _pyramid_face_projection(target, c, 0, 1), atol=1e-4)
    with pytest.raises(ForceQPError, match="mu"):
        qp.set_mu(0.0)


# --- properties ---------------------------------------------------------------------------------

unit = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(unit, min_size=12, max_size=12), st.sampled_from(list(MASKS)), st.floats(0.001, 1.0))
def test_random_errors_feasible(e_unit: list[float], mask_name: str, scale: float) -> None:
    cfg = ForceQPConfig()
    qp = _SHARED[mask_name]
    P, B, f_ref = GO2[mask_name]
    mask = MASKS[mask_name]
    e = np.array(e_unit) * SAFETY_BOX * scale
    res = qp.solve(e, P, B, f_ref, mask)
    assert res.ok, res.status
    _check_feasible(res.f_world, mask, cfg)
    np.testing.assert_array_equal(res.delta_f[~mask], 0.0)
    assert res.max_correction_n < 1e-3  # clipping only mops up OSQP's tolerance


_SHARED = {name: ForceQP(ForceQPConfig()) for name in MASKS}


def test_matches_independent_solver() -> None:
    """Random problems against Clarabel (via cvxpy) on the same QP."""
    cp = pytest.importorskip("cvxpy")
    rng = np.random.default_rng(3)
    cfg = ForceQPConfig(smoothing=0.01)
    c = cfg.mu / math.sqrt(2)
    for mask_name in MASKS:
        P, B, f_ref = GO2[mask_name]
        mask = MASKS[mask_name]
        n = int(mask.sum())
        qp = ForceQP(cfg)
        for _ in range(4):
            e = rng.uniform(-1, 1, 12) * SAFETY_BOX * 0.05
            prev = rng.uniform(-5, 5, (4, 3))
            prev[~mask] = 0.0
            res = qp.solve(e, P, B, f_ref, mask, prev)
            x = cp.Variable(3 * n)
            f = f_ref.reshape(-1) + x
            cons = [f[2::3] >= cfg.f_min, f[2::3] <= cfg.f_max]
            cons += [cp.abs(f[0::3]) <= c * f[2::3], cp.abs(f[1::3]) <= c * f[2::3]]
            xp = prev[mask].reshape(-1)
            obj = 2 * (B.T @ P @ e) @ x + cfg.r_weight * cp.sum_squares(x)
            obj = obj + cfg.smoothing * cp.sum_squares(x - xp)
            prob = cp.Problem(cp.Minimize(obj), cons)
            prob.solve(solver=cp.CLARABEL)
            assert prob.status == "optimal"
            np.testing.assert_allclose(res.delta_f[mask].reshape(-1), x.value, atol=2e-3)


def test_warm_start_equals_cold() -> None:
    rng = np.random.default_rng(7)
    warm = ForceQP(ForceQPConfig())
    P, B, f_ref = GO2["lfrh"]
    mask = MASKS["lfrh"]
    e = rng.uniform(-1, 1, 12) * SAFETY_BOX * 0.05
    prev = None
    for _ in range(30):
        e = 0.9 * e + rng.uniform(-1, 1, 12) * SAFETY_BOX * 0.01
        rw = warm.solve(e, P, B, f_ref, mask, prev)
        rc = ForceQP(ForceQPConfig()).solve(e, P, B, f_ref, mask, prev)
        assert rw.ok and rc.ok
        np.testing.assert_allclose(rw.delta_f, rc.delta_f, atol=1e-3)
        prev = rw.delta_f


def test_stance_change_without_rebuild() -> None:
    qp = ForceQP(ForceQPConfig())
    solver = qp._solver
    rng = np.random.default_rng(11)
    for mask_name in ("four", "lfrh", "four", "rflh", "lfrh"):
        P, B, f_ref = GO2[mask_name]
        mask = MASKS[mask_name]
        e = rng.uniform(-1, 1, 12) * SAFETY_BOX * 0.03
        res = qp.solve(e, P, B, f_ref, mask)
        ref = ForceQP(ForceQPConfig()).solve(e, P, B, f_ref, mask)
        assert res.ok, res.status
        assert qp._solver is solver
        np.testing.assert_array_equal(res.f_world[~mask], 0.0)
        np.testing.assert_allclose(res.delta_f, ref.delta_f, atol=1e-3)
        _check_feasible(res.f_world, mask, qp.cfg)


def test_direct_workspace_path_gives_the_wrappers_answers() -> None:
    """The per-tick update + solve through OSQP's extension solver (the pinned osqp) answers
    exactly as osqp.OSQP.update + solve, tick for tick, warm starts, stance changes and an
    iteration-limited failure included."""
    fast, slow = ForceQP(ForceQPConfig()), ForceQP(ForceQPConfig())
    assert fast._tick_solver.direct
    slow._tick_solver.direct = False
    rng = np.random.default_rng(23)
    prev = None
    for k in range(120):
        mask_name = ("four", "lfrh", "rflh")[(k // 40) % 3]
        P, B, f_ref = GO2[mask_name]
        e = rng.uniform(-1, 1, 12) * SAFETY_BOX * (0.4 if k == 75 else 0.02)
        a = fast.solve(e, P, B, f_ref, MASKS[mask_name], prev)
        b = slow.solve(e, P, B, f_ref, MASKS[mask_name], prev)
        assert (a.status, a.ok, a.iterations) == (b.status, b.ok, b.iterations)
        np.testing.assert_array_equal(a.f_world, b.f_world)
        np.testing.assert_array_equal(a.delta_f, b.delta_f)
        prev = a.delta_f


def test_failure_is_reported() -> None:
    qp = ForceQP(ForceQPConfig(max_iter=1))
    P, B, f_ref = GO2["four"]
    res = qp.solve(SAFETY_BOX * 0.5, P, B, f_ref, MASKS["four"])
    assert not res.ok
    assert res.status.startswith("maximum iterations reached")
    assert np.all(np.isfinite(res.f_world))


def test_bad_inputs() -> None:
    qp = ForceQP(ForceQPConfig())
    P, B, f_ref = GO2["lfrh"]
    with pytest.raises(ForceQPError, match="B_stance"):
        qp.solve(np.zeros(12), P, B, f_ref, MASKS["four"])
    with pytest.raises(ForceQPError, match="stance"):
        qp.solve(np.zeros(12), P, B, f_ref, np.ones(3, dtype=bool))
    with pytest.raises(ForceQPError, match="f_ref_stance"):
        qp.solve(np.zeros(12), P, B, f_ref[:1], MASKS["lfrh"])
    with pytest.raises(ForceQPError, match="f_min"):
        ForceQPConfig(f_min=400.0)


def test_timing() -> None:
    """2000 warm-started solves along a smooth random error trajectory (two stance feet)."""
    qp = ForceQP(ForceQPConfig())
    P, B, f_ref = GO2["rflh"]
    mask = MASKS["rflh"]
    rng = np.random.default_rng(5)
    e = np.zeros(12)
    prev = None
    times = np.empty(2000)
    for k in range(2000):
        e = 0.98 * e + rng.standard_normal(12) * SAFETY_BOX * 0.002
        t0 = time.perf_counter()
        res = qp.solve(e, P, B, f_ref, mask, prev)
        times[k] = time.perf_counter() - t0
        assert res.ok, res.status
        prev = res.delta_f
    med, p99 = np.median(times) * 1e6, np.percentile(times, 99) * 1e6
    print(f"\nForceQP.solve over 2000 calls: median {med:.1f} us, p99 {p99:.1f} us")
    assert med < 1000.0  # generous: shared CI machine; the target (≤ 100 µs) is reported
