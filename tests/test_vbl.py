"""VBL model: reference forces, A and B against a Newton–Euler rigid body, Riccati closed loop."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.so3 import exp_so3, hat, rot_error, yaw_rot
from controller.vbl import (
    Reference,
    RigidBodyState,
    SignRiccati,
    VblError,
    error_state,
    lqr_weights,
    reference_forces,
    riccati,
    vbl_matrices,
)
from go2.constants import CONTROL_DT, E_P, E_R, E_V, E_W, GRAVITY, LEGS, PAIRS, leg_index

MASS = 15.2  # [kg]
INERTIA_BODY = np.diag([0.07, 0.26, 0.28])  # [kg·m²] about the CoM
#: Home-pose feet relative to the CoM [m], interface order FR, FL, RR, RL.
FEET_REL = np.array(
    [[0.19, -0.142, -0.27], [0.19, 0.142, -0.27], [-0.19, -0.142, -0.27], [-0.19, 0.142, -0.27]]
)
CASES = {"four": tuple(LEGS), "lfrh": PAIRS["lfrh"], "rflh": PAIRS["rflh"]}


def _feet(legs: tuple[str, ...]) -> np.ndarray:
    return FEET_REL[[leg_index(leg) for leg in legs]]


def _check_balance(f_ref: np.ndarray, r: np.ndarray, weight: float) -> None:
    np.testing.assert_allclose(f_ref.sum(axis=0), [0.0, 0.0, weight], atol=1e-9)
    np.testing.assert_allclose(f_ref[:, :2], 0.0, atol=0)
    np.testing.assert_allclose(np.cross(r, f_ref).sum(axis=0), 0.0, atol=1e-9)


# --- reference forces -------------------------------------------------------------------------


def test_reference_forces_four_feet_symmetric() -> None:
    f = reference_forces(MASS, np.zeros(3), FEET_REL)
    np.testing.assert_allclose(f[:, 2], MASS * GRAVITY / 4, rtol=1e-12)
    _check_balance(f, FEET_REL, MASS * GRAVITY)


def test_reference_forces_four_feet_off_centre_is_min_norm() -> None:
    com = np.array([0.04, -0.03, 0.0])
    f = reference_forces(MASS, com, FEET_REL)
    r = FEET_REL - com
    _check_balance(f, r, MASS * GRAVITY)
    assert f[0, 2] > f[3, 2]  # the CoM moved toward FR, away from RL
    # Any balanced split differs by a null-space vector of [1; x; y]; the min-norm one has none.
    M = np.vstack([np.ones(4), r[:, 0], r[:, 1]])
    null = scipy.linalg.null_space(M)[:, 0]
    assert abs(float(null @ f[:, 2])) < 1e-9


def test_reference_forces_two_feet_midpoint() -> None:
    for legs in (PAIRS["lfrh"], PAIRS["rflh"]):
        r = _feet(legs)
        f = reference_forces(MASS, np.zeros(3), r)
        np.testing.assert_allclose(f[:, 2], MASS * GRAVITY / 2, rtol=1e-12)
        _check_balance(f, r, MASS * GRAVITY)


def test_reference_forces_two_feet_lever_rule_and_projection() -> None:
    p_feet = _feet(PAIRS["lfrh"])  # FL (+x, +y), RR (−x, −y)
    d = p_feet[1] - p_feet[0]
    com_on_line = p_feet[0] + 0.3 * d
    com_on_line[2] = 0.0
    f = reference_forces(MASS, com_on_line, p_feet)
    np.testing.assert_allclose(f[:, 2], [0.7 * MASS * GRAVITY, 0.3 * MASS * GRAVITY], rtol=1e-12)
    _check_balance(f, p_feet - com_on_line, MASS * GRAVITY)
    # Off the line: only the projection matters.
    normal = np.array([-d[1], d[0], 0.0]) / np.linalg.norm(d[:2])
    f_off = reference_forces(MASS, com_on_line + 0.01 * normal, p_feet)
    np.testing.assert_allclose(f_off, f, atol=1e-9)


def test_reference_forces_three_feet() -> None:
    r = FEET_REL[:3]
    com = np.array([0.05, -0.02, 0.0])
    f = reference_forces(MASS, com, r)
    _check_balance(f, r - com, MASS * GRAVITY)


@pytest.mark.parametrize(
    "legs, com",
    [
        (tuple(LEGS), np.array([0.25, 0.0, 0.0])),
        (PAIRS["lfrh"], np.array([0.25, 0.2, 0.0])),
        (PAIRS["rflh"], np.array([-0.3, 0.2, 0.0])),
    ],
)
def test_reference_forces_outside_support(legs: tuple[str, ...], com: np.ndarray) -> None:
    with pytest.raises(VblError, match="outside the support"):
        reference_forces(MASS, com, _feet(legs))


def test_reference_forces_bad_inputs() -> None:
    with pytest.raises(VblError, match="p_feet_world"):
        reference_forces(MASS, np.zeros(3), FEET_REL[:1])
    with pytest.raises(VblError, match="collinear"):
        reference_forces(MASS, np.zeros(3), np.array([[0.1, 0, 0], [0.0, 0, 0], [-0.1, 0, 0]]))
    with pytest.raises(VblError, match="mass"):
        reference_forces(0.0, np.zeros(3), FEET_REL)


# --- error state --------------------------------------------------------------------------------


def test_error_state_layout() -> None:
    R_d = yaw_rot(0.3)
    R = R_d @ exp_so3(np.array([0.01, -0.02, 0.005]))
    w_world = np.array([0.0, 0.0, 0.1])
    x = RigidBodyState(np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3]), R, np.array([0.5, 0.6, 0.7]))
    ref = Reference(np.array([0.9, 2.0, 3.1]), np.array([0.0, 0.2, 0.0]), R_d, w_world)
    e = error_state(x, ref)
    np.testing.assert_allclose(e[E_P], [0.1, 0.0, -0.1], atol=1e-12)
    np.testing.assert_allclose(e[E_V], [0.1, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(e[E_R], rot_error(R, R_d), atol=0)
    np.testing.assert_allclose(e[E_W], x.w_base - R.T @ R_d @ (R_d.T @ w_world), atol=1e-12)


# --- rigid body ---------------------------------------------------------------------------------


def _model(legs: tuple[str, ...], R_d: np.ndarray, com_offset: np.ndarray | None = None):
    """(p_feet_world, f_ref, A, B, inertia_world) about a reference CoM at the origin."""
    p_feet = _feet(legs)
    f_ref = reference_forces(MASS, np.zeros(3) if com_offset is None else com_offset, p_feet)
    inertia_world = R_d @ INERTIA_BODY @ R_d.T
    A, B = vbl_matrices(MASS, inertia_world, R_d, p_feet, f_ref)
    return p_feet, f_ref, A, B


def _state_rate(p, v, R, w, p_feet, f_world):
    """Newton–Euler of one rigid body with point contacts fixed in the world."""
    p_dot = v
    v_dot = f_world.sum(axis=0) / MASS - np.array([0.0, 0.0, GRAVITY])
    tau_world = np.cross(p_feet - p, f_world).sum(axis=0)
    w_dot = np.linalg.solve(INERTIA_BODY, R.T @ tau_world - np.cross(w, INERTIA_BODY @ w))
    R_dot = R @ hat(w)
    return p_dot, v_dot, R_dot, w_dot


def _state_from_error(e: np.ndarray, R_d: np.ndarray):
    return e[E_P].copy(), e[E_V].copy(), R_d @ exp_so3(e[E_R]), e[E_W].copy()


def _error_from_state(p, v, R, w, R_d) -> np.ndarray:
    return np.concatenate([p, v, rot_error(R, R_d), w])


def _error_rate(e, du, R_d, p_feet, f_ref) -> np.ndarray:
    """ė of the nonlinear body (exact: ė_R = ½(Eω^ + ω^Eᵀ)^∨, E = R_dᵀR)."""
    p, v, R, w = _state_from_error(e, R_d)
    p_dot, v_dot, _, w_dot = _state_rate(p, v, R, w, p_feet, f_ref + du.reshape(-1, 3))
    E = R_d.T @ R
    M = E @ hat(w) + hat(w) @ E.T  # = Ė − Ėᵀ, skew
    eR_dot = 0.5 * np.array([M[2, 1], M[0, 2], M[1, 0]])
    return np.concatenate([p_dot, v_dot, eR_dot, w_dot])


def _simulate(e0, du, R_d, p_feet, f_ref, t_end: float, n_steps: int) -> np.ndarray:
    """RK4 of the rigid body for t_end [s]; returns the final error state."""
    p, v, R, w = _state_from_error(e0, R_d)
    f = f_ref + du.reshape(-1, 3)
    h = t_end / n_steps
    for _ in range(n_steps):
        k1 = _state_rate(p, v, R, w, p_feet, f)
        s2 = [x + 0.5 * h * k for x, k in zip((p, v, R, w), k1, strict=True)]
        k2 = _state_rate(*s2, p_feet, f)
        s3 = [x + 0.5 * h * k for x, k in zip((p, v, R, w), k2, strict=True)]
        k3 = _state_rate(*s3, p_feet, f)
        s4 = [x + h * k for x, k in zip((p, v, R, w), k3, strict=True)]
        k4 = _state_rate(*s4, p_feet, f)
        p, v, R, w = (
            x + h / 6.0 * (a + 2 * b + 2 * c + d)
            for x, a, b, c, d in zip((p, v, R, w), k1, k2, k3, k4, strict=True)
        )
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
    return _error_from_state(p, v, R, w, R_d)


@pytest.mark.parametrize("case", list(CASES))
def test_vbl_shapes_and_structure(case: str) -> None:
    legs = CASES[case]
    _, _, A, B = _model(legs, yaw_rot(0.4))
    n = len(legs)
    assert A.shape == (12, 12) and B.shape == (12, 3 * n)
    np.testing.assert_array_equal(A[E_P, E_V], np.eye(3))
    np.testing.assert_array_equal(A[E_R, E_W], np.eye(3))
    np.testing.assert_allclose(A[E_W, E_R], 0.0, atol=1e-12)  # moment balance
    np.testing.assert_allclose(B[E_V], np.tile(np.eye(3) / MASS, n), atol=0)
    assert not B[E_P].any() and not B[E_R].any()


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("unbalanced", [False, True])
def test_vbl_matches_vector_field_jacobian(case: str, unbalanced: bool) -> None:
    """A, B equal the central-difference Jacobian of the nonlinear error dynamics at e = 0,
    including A[ω,R] when the reference forces leave a moment (unbalanced)."""
    R_d = yaw_rot(0.4) @ exp_so3(np.array([0.05, -0.03, 0.0]))
    legs = CASES[case]
    p_feet, f_ref, A, B = _model(legs, R_d)
    if unbalanced:  # the split of a different CoM: τ_d ≠ 0 about the actual CoM
        f_ref = reference_forces(MASS, np.array([0.03, 0.01, 0.0]), p_feet)
        A, B = vbl_matrices(MASS, R_d @ INERTIA_BODY @ R_d.T, R_d, p_feet, f_ref)
        assert np.abs(A[E_W, E_R]).max() > 1.0
    n_u = 3 * len(legs)
    eps = 1e-6
    e0, du0 = np.zeros(12), np.zeros(n_u)
    args = (R_d, p_feet, f_ref)
    A_fd = np.empty((12, 12))
    for j in range(12):
        d = np.zeros(12)
        d[j] = eps
        A_fd[:, j] = _error_rate(e0 + d, du0, *args) - _error_rate(e0 - d, du0, *args)
    A_fd /= 2 * eps
    B_fd = np.empty((12, n_u))
    for k in range(n_u):
        d = np.zeros(n_u)
        d[k] = eps
        B_fd[:, k] = _error_rate(e0, du0 + d, *args) - _error_rate(e0, du0 - d, *args)
    B_fd /= 2 * eps
    np.testing.assert_allclose(A_fd, A, atol=1e-5 * np.abs(A).max())
    np.testing.assert_allclose(B_fd, B, atol=1e-6 * np.abs(B).max())


@pytest.mark.parametrize("case", list(CASES))
def test_vbl_matches_short_simulation(case: str) -> None:
    """e(T) of the integrated rigid body from ±ε perturbations matches expm of the model."""
    R_d = yaw_rot(-0.2)
    legs = CASES[case]
    p_feet, f_ref, A, B = _model(legs, R_d)
    n_u = 3 * len(legs)
    t_end, eps = 0.05, 1e-4
    M = np.zeros((12 + n_u, 12 + n_u))
    M[:12, :12], M[:12, 12:] = A, B
    Phi = scipy.linalg.expm(M * t_end)
    Ad, Bd = Phi[:12, :12], Phi[:12, 12:]
    rng = np.random.default_rng(1)
    e_dir = rng.standard_normal(12) * np.array([0.01] * 3 + [0.1] * 3 + [0.02] * 3 + [0.2] * 3)
    u_dir = rng.standard_normal(n_u) * 5.0
    zero_u = np.zeros(n_u)
    # at the reference the body stays put (equilibrium)
    rest = _simulate(np.zeros(12), zero_u, R_d, p_feet, f_ref, t_end, 20)
    np.testing.assert_allclose(rest, 0.0, atol=1e-12)
    for e0, du in ((e_dir, zero_u), (np.zeros(12), u_dir), (e_dir, u_dir)):
        plus = _simulate(eps * e0, eps * du, R_d, p_feet, f_ref, t_end, 20)
        minus = _simulate(-eps * e0, -eps * du, R_d, p_feet, f_ref, t_end, 20)
        fd = (plus - minus) / (2 * eps)
        lin = Ad @ e0 + Bd @ du
        np.testing.assert_allclose(fd, lin, atol=1e-6 * np.abs(lin).max() + 1e-12)
        # and the one-sided response is linear to first order
        np.testing.assert_allclose(plus / eps, lin, atol=1e-3 * np.abs(lin).max())


def test_vbl_bad_shapes() -> None:
    with pytest.raises(VblError, match="r_feet_world"):
        vbl_matrices(MASS, INERTIA_BODY, np.eye(3), FEET_REL, np.zeros((2, 3)))
    with pytest.raises(VblError, match="inertia"):
        vbl_matrices(MASS, np.zeros((3, 3)), np.eye(3), FEET_REL, np.zeros((4, 3)))


# --- LQR ----------------------------------------------------------------------------------------


def test_lqr_weights_defaults() -> None:
    Q, R = lqr_weights(2)
    np.testing.assert_array_equal(np.diag(Q)[[0, 2, 3, 6, 9]], [2e4, 5e4, 2e3, 3e4, 3e3])
    np.testing.assert_array_equal(R, np.eye(6))
    with pytest.raises(VblError, match="q_diag"):
        lqr_weights(4, q_diag=np.ones(3))
    with pytest.raises(VblError, match="r_per_force"):
        lqr_weights(4, r_per_force=0.0)


@pytest.mark.parametrize("case", list(CASES))
def test_riccati_closed_loop_hurwitz_and_decays(case: str) -> None:
    legs = CASES[case]
    _, _, A, B = _model(legs, yaw_rot(0.1))
    Q, R = lqr_weights(len(legs))
    P = riccati(A, B, Q, R)
    np.testing.assert_allclose(P, P.T, atol=0)
    assert np.linalg.eigvalsh(P).min() > 0.0
    np.testing.assert_allclose(A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q, 0.0,
                               atol=1e-7 * np.abs(Q).max())
    K = np.linalg.solve(R, B.T @ P)
    max_re = np.linalg.eigvals(A - B @ K).real.max()
    assert max_re < 0.0
    print(f"{case}: closed-loop max Re(eig) = {max_re:.3f} 1/s")
    # Discrete (ZOH, 2 ms) loop of ė = Ae + Bδu with δu = −R⁻¹BᵀPe held per tick.
    n_u = B.shape[1]
    M = np.zeros((12 + n_u, 12 + n_u))
    M[:12, :12], M[:12, 12:] = A, B
    Phi = scipy.linalg.expm(M * CONTROL_DT)
    Ad, Bd = Phi[:12, :12], Phi[:12, 12:]
    e = np.array([0.02, -0.02, 0.01, 0.05, 0.05, -0.05, 0.05, -0.05, 0.05, 0.2, -0.2, 0.2])
    V0 = e @ P @ e
    V_prev = V0
    for _ in range(2500):  # 5 s
        e = Ad @ e - Bd @ (K @ e)
        V = e @ P @ e
        assert V < V_prev
        V_prev = V
    assert V < 1e-6 * V0


def test_riccati_rejects_unstabilisable() -> None:
    A = np.zeros((12, 12))
    B = np.zeros((12, 3))
    B[3:6] = np.eye(3)  # only the velocity is actuated, attitude is a pure integrator of nothing
    A[E_P, E_V] = np.eye(3)
    A[E_W, E_W] = np.eye(3)  # unstable and unactuated
    Q, R = lqr_weights(1)
    with pytest.raises(VblError, match="riccati"):
        riccati(A, B, Q, R)


@pytest.mark.parametrize("case", list(CASES))
def test_sign_riccati_equals_scipy_on_the_go2_models(case: str) -> None:
    """The controller's stepwise sign-function solve gives scipy's CARE solution."""
    legs = CASES[case]
    _, _, A, B = _model(legs, yaw_rot(0.3))
    Q, R = lqr_weights(len(legs))
    P_ref = scipy.linalg.solve_continuous_are(A, B, Q, R)
    job = SignRiccati(A, B, Q, R)
    steps = 0
    while not job.step():
        steps += 1
    assert 4 <= steps <= 20  # a few ticks' work, not one
    assert job.P is not None
    np.testing.assert_allclose(job.P, P_ref, rtol=1e-9, atol=1e-9 * np.abs(P_ref).max())
    np.testing.assert_allclose(SignRiccati(A, B, Q, R).solve(), job.P, rtol=0, atol=0)  # deterministic


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 8), m=st.integers(1, 4), q_exp=st.floats(0.0, 5.0))
def test_sign_riccati_matches_scipy_on_random_controllable_systems(seed: int, n: int, m: int, q_exp: float) -> None:
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 1.0, (n, n))
    B = rng.normal(0.0, 1.0, (n, m))
    if np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(A, k) @ B for k in range(n)])) < n:
        return  # not controllable: no unique stabilising solution to compare
    Q = np.diag(10.0 ** rng.uniform(-1.0, q_exp, n))
    R = np.diag(10.0 ** rng.uniform(-1.0, 1.0, m))
    try:
        P_ref = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError):
        return
    P = SignRiccati(A, B, Q, R).solve()
    res = A.T @ P + P @ A - P @ B @ np.linalg.solve(R, B.T @ P) + Q
    assert np.abs(res).max() <= 1e-6 * max(np.abs(Q).max(), 1.0) * max(1.0, np.abs(P).max())
    np.testing.assert_allclose(P, P_ref, rtol=1e-6, atol=1e-8 * np.abs(P_ref).max())


def test_sign_riccati_rejects_unstabilisable() -> None:
    A = np.zeros((12, 12))
    B = np.zeros((12, 3))
    B[3:6] = np.eye(3)
    A[E_P, E_V] = np.eye(3)
    A[E_W, E_W] = np.eye(3)  # unstable and unactuated
    Q, R = lqr_weights(1)
    with pytest.raises(VblError, match="riccati"):
        SignRiccati(A, B, Q, R).solve()


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 4))
def test_vbl_matrices_moment_block_is_np_cross_bit_for_bit(seed: int, n: int) -> None:
    # vbl_matrices sums r_i × f_i by components, not with np.cross: the same arithmetic, the same bits.
    rng = np.random.default_rng(seed)
    r = rng.normal(0.0, 0.3, (n, 3))
    f = rng.normal(0.0, 40.0, (n, 3))
    R_d = exp_so3(rng.normal(0.0, 0.5, 3))
    inertia = np.diag(rng.uniform(0.05, 0.5, 3))
    A, _ = vbl_matrices(12.0, inertia, R_d, r, f)
    J_inv = np.linalg.inv(R_d.T @ inertia @ R_d)
    ref = J_inv @ hat(R_d.T @ np.cross(r, f).sum(axis=0))
    np.testing.assert_array_equal(A[E_W, E_R], ref)
