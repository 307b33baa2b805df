"""trainer.certificate's shared pieces (operator form, sectors, ZOH, conditioning) and the
certificates of ``trainer.roa`` on a pendulum and on the Go2 two-leg model."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from test_pipeline import go2_model  # the pipeline's 12-state two-foot VBL model

from controller.nn_policy import TanhPolicy
from controller.vbl import lqr_weights, riccati
from go2.constants import CONTROL_DT, SAFETY_BOX
from trainer.certificate import (
    CertificateError,
    Conditioning,
    equilibrated_min_eig,
    loop_transform,
    lyapunov_conditioning,
    operator_form,
    recentred_conditioning,
    sample_ellipsoid,
    sector_alpha,
    single_threaded_blas,
    stack_operator,
    zoh,
)
from trainer.roa import (
    NnProblem,
    Plant,
    RoaConfig,
    certify_linear,
    certify_network,
    policy_problem,
    quiet,
    sectors,
    solve_spec,
)

H_BOX = np.array([1.0, 4.0])  # |θ| <= 1 rad, |θ̇| <= 4 rad/s


def _net(rng: np.random.Generator, n_x: int = 12, n1: int = 10, n2: int = 10, n_u: int = 6):
    return (
        rng.normal(size=(n1, n_x)) / np.sqrt(n_x),
        rng.normal(size=(n2, n1)) / np.sqrt(n1),
        rng.normal(size=(n_u, n2)),
    )


def _forward(W, x):
    W1, W2, W3 = W
    return np.tanh(np.tanh(x @ W1.T) @ W2.T) @ W3.T


def _solve_operator(opf, x: np.ndarray, n1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """v, w, u from the operator form, solving w = tanh(v) layer by layer."""
    n_phi = opf.N_vw.shape[0]
    w = np.zeros(n_phi)
    for _ in range(2):  # N_vw strictly block lower triangular: two sweeps are exact
        v = opf.N_vx @ x + opf.N_vw @ w
        w = np.tanh(v)
    u = opf.N_ux @ x + opf.N_uw @ w
    return v, w, u


def test_operator_form_reproduces_network() -> None:
    rng = np.random.default_rng(0)
    W = _net(rng)
    opf = operator_form(*W)
    assert opf.N_vx.shape == (20, 12) and opf.N_vw.shape == (20, 20)
    assert opf.N_ux.shape == (6, 12) and opf.N_uw.shape == (6, 20)
    for _ in range(20):
        x = rng.uniform(-2, 2, size=12)
        _, _, u = _solve_operator(opf, x, 10)
        np.testing.assert_allclose(u, _forward(W, x), rtol=1e-13, atol=1e-13)


def test_loop_transformation_keeps_closed_loop() -> None:
    rng = np.random.default_rng(1)
    W = _net(rng)
    opf = operator_form(*W)
    v_bar = sectors(W, np.ones(12), 0.5, 0.5).v_bar
    alpha = sector_alpha(v_bar)
    lt = loop_transform(opf, alpha)
    for _ in range(20):
        x = rng.uniform(-1, 1, size=12)
        v, w, u = _solve_operator(opf, x, 10)
        # transformed nonlinearity z = φ̃(v) with w = ((1-α)/2) z + ((1+α)/2) v
        z = (w - (1 + alpha) / 2 * v) / ((1 - alpha) / 2)
        np.testing.assert_allclose(lt.Nt_vx @ x + lt.Nt_vw @ z, v, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(lt.Nt_ux @ x + lt.Nt_uw @ z, u, rtol=1e-9, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    v_bar=st.floats(min_value=1e-3, max_value=20.0),
    frac=st.floats(min_value=-1.0, max_value=1.0),
)
def test_sector_bounds_hold_pointwise(v_bar: float, frac: float) -> None:
    alpha = float(sector_alpha(np.array([v_bar]))[0])
    assert 0.0 < alpha <= 1.0
    v = frac * v_bar
    w = np.tanh(v)
    assert (w - alpha * v) * (v - w) >= -1e-15  # tanh in the sector [α, 1]
    z = (w - (1 + alpha) / 2 * v) / ((1 - alpha) / 2)
    assert z * z <= v * v * (1 + 1e-9) + 1e-15  # transformed: sector [-1, 1]


def test_sector_alpha_limits() -> None:
    a = sector_alpha(np.array([0.0, 1e-6, 1e-3, 1.0, -1.0]))
    assert a[0] == 1.0
    np.testing.assert_allclose(a[1:], [np.tanh(1e-6) / 1e-6, np.tanh(1e-3) / 1e-3, np.tanh(1.0), np.tanh(1.0)],
                               rtol=1e-12)


def test_ellipsoid_samples_lie_inside_and_half_on_the_surface() -> None:
    rng = np.random.default_rng(2)
    A = rng.normal(size=(12, 12))
    Q1 = A @ A.T / 12 + 0.1 * np.eye(12)
    xs = sample_ellipsoid(Q1, 5000, rng)
    r = np.einsum("ij,jk,ik->i", xs, np.linalg.inv(Q1), xs)
    assert np.all(r <= 1 + 1e-9)
    np.testing.assert_allclose(r[:2500], 1.0, rtol=1e-9)
    # the support function along any direction w: max wᵀx = sqrt(wᵀ Q1 w), approached by the samples
    w = rng.normal(size=12)
    assert np.max(xs @ w) <= np.sqrt(w @ Q1 @ w) * (1 + 1e-9)


def test_zoh_scalar_closed_form() -> None:
    a, b, dt = -3.0, 2.0, 0.01
    Ad, Bd = zoh(np.array([[a]]), np.array([[b]]), dt)
    assert Ad[0, 0] == pytest.approx(np.exp(a * dt), rel=1e-14)
    assert Bd[0, 0] == pytest.approx(b * (np.exp(a * dt) - 1) / a, rel=1e-12)
    # double integrator: B_d = [dt²/2, dt]
    Ad, Bd = zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), dt)
    np.testing.assert_allclose(Ad, [[1, dt], [0, 1]], atol=1e-15)
    np.testing.assert_allclose(Bd.ravel(), [dt**2 / 2, dt], rtol=1e-12)
    with pytest.raises(CertificateError, match="dt"):
        zoh(np.eye(1), np.eye(1), 0.0)


def _random_conditioning(rng: np.random.Generator, n_x: int, n_phi: int) -> Conditioning:
    U, _ = np.linalg.qr(rng.normal(size=(n_x, n_x)))
    T = U @ np.diag(np.exp(rng.uniform(-3, 3, size=n_x))) @ U.T + 0.3 * rng.normal(size=(n_x, n_x))
    return Conditioning(T, np.exp(rng.uniform(-3, 3, size=n_phi)), "test")


def test_single_threaded_blas_restores_the_thread_counts() -> None:
    from threadpoolctl import threadpool_info

    def blas() -> list[int]:
        return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]

    before = blas()
    assert before, "no BLAS found in this process"
    with single_threaded_blas():
        assert blas() == [1] * len(before)
    assert blas() == before
    with pytest.raises(RuntimeError), single_threaded_blas():
        raise RuntimeError("inside")
    assert blas() == before


def test_equilibrated_min_eig() -> None:
    rng = np.random.default_rng(8)
    G = rng.normal(size=(6, 6))
    M = G @ G.T + 1e-3 * np.eye(6)
    D = np.diag(np.exp(rng.uniform(-12, 12, size=6)))  # entries spread over 1e10
    e = equilibrated_min_eig(M)
    assert 0 < e <= 1
    assert equilibrated_min_eig(D @ M @ D) == pytest.approx(e, rel=1e-8)
    bad = M - 1.01 * np.linalg.eigvalsh(M)[0] * np.eye(6)  # smallest eigenvalue just below 0
    assert equilibrated_min_eig(bad) < 0 and equilibrated_min_eig(D @ bad @ D) < 0


def _pendulum():
    A = np.array([[0.0, 1.0], [10.0, -0.5]])  # upright pendulum, unstable
    B = np.array([[0.0], [1.0]])
    Ad, Bd = zoh(A, B, 0.02)
    P = scipy.linalg.solve_discrete_are(Ad, Bd, np.eye(2), np.eye(1))
    K = np.linalg.solve(np.eye(1) + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    return Ad, Bd, K


def _imitating_policy(K: np.ndarray, sign: float = 1.0) -> TanhPolicy:
    """A 2-4-4-1 network whose linearisation is exactly u = -K e (in x = e / H_BOX)."""
    rng = np.random.default_rng(0)
    W1 = 0.5 * np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [1.0, -1.0]])
    W2 = 0.5 * np.eye(4) + 0.1 * rng.normal(size=(4, 4))
    Kx = K * H_BOX  # u = -K e = -(K S) x
    W3 = -Kx @ np.linalg.pinv(W2 @ W1)
    return TanhPolicy(W1, W2, sign * W3, e_scale=H_BOX, du_scale=np.ones(1))


def _go2():
    A, B, _, _ = go2_model()
    Q, R = lqr_weights(2)
    K = np.linalg.solve(R, B.T @ riccati(A, B, Q, R))
    Ad, Bd = zoh(A, B, CONTROL_DT)
    return A, B, K, Ad, Bd, SAFETY_BOX


def _go2_policy(K: np.ndarray, box: np.ndarray, seed: int = 0) -> TanhPolicy:
    """A 12-10-10-6 network fitted to the teacher δu = −K e by least squares on samples of 2 % of
    the box (as the pipeline's data): W1 spans K's row space (+ 4 small random rows), W2 random,
    W3 = lstsq(hidden features, targets); du_scale the teacher's RMS as in the trainer."""
    rng = np.random.default_rng(seed)
    e = rng.uniform(-1, 1, size=(4000, 12)) * box * 0.02
    du = -e @ K.T
    du_scale = np.maximum(np.sqrt(np.mean(du**2, axis=0)), 1.0)
    x, y = e / box, du / du_scale
    G = -(K * box) / du_scale[:, None]
    W1 = np.vstack([np.linalg.svd(G)[2][:6], 0.03 * rng.normal(size=(4, 12))])
    W2 = np.eye(10) + 0.06 * rng.normal(size=(10, 10))
    feats = np.tanh(np.tanh(x @ W1.T) @ W2.T)
    W3 = np.linalg.lstsq(feats, y, rcond=None)[0].T
    return TanhPolicy(W1, W2, W3, e_scale=box, du_scale=du_scale)


def test_go2_network_fit_is_pipeline_quality() -> None:
    _, _, K, _, _, box = _go2()
    pol = _go2_policy(K, box)
    x = np.random.default_rng(1).uniform(-0.02, 0.02, size=(2000, 12))
    y = -(x * box) @ K.T / pol.du_scale
    rel = np.mean((pol.batch(x * box) / pol.du_scale - y) ** 2) / np.mean(y**2)
    assert rel < 1e-3  # as good as the pipeline's pre-training (relative MSE 5e-4 reported there)


def _lmi_by_hand(A, B, Q1, q2, Nt, beta, eps):
    """LMI (5) with the decay blocks, assembled here independently of trainer.roa."""
    n_x, n_u = B.shape
    Q2 = np.diag(q2)
    L = Nt @ scipy.linalg.block_diag(Q1, Q2)
    L1, L2, L3, L4 = L[:n_u, :n_x], L[:n_u, n_x:], L[n_u:, :n_x], L[n_u:, n_x:]
    AQ = A @ Q1 + B @ L1
    Z = np.zeros((n_x, Q2.shape[0]))
    M = np.block([[beta * Q1, Z, AQ.T, L3.T], [Z.T, (1 - eps) * Q2, (B @ L2).T, L4.T],
                  [AQ, B @ L2, Q1, Z], [L3, L4, Z.T, Q2]])
    return 0.5 * (M + M.T)


def test_conditioning_is_a_congruence() -> None:
    """blkdiag(T, D, T, D) · LMI(Q1, q2) · blkdiag(T, D, T, D)ᵀ = LMI of the transformed data at
    (T Q1 Tᵀ, d² q2); the linear rows and log det map as documented."""
    rng = np.random.default_rng(7)
    n_x, n_u = 5, 2
    W = _net(rng, n_x, 4, 3, n_u)
    A = np.eye(n_x) + 0.05 * rng.normal(size=(n_x, n_x))
    B = 0.1 * rng.normal(size=(n_x, n_u))
    h = rng.uniform(0.5, 2.0, size=n_x)
    cfg = RoaConfig(force_rows=False)
    prob = NnProblem(W, np.ones(n_x), np.ones(n_u), h, (Plant(A, B, np.zeros(n_u)),), cfg)
    spec, sec, why = prob.spec(0.3, 0.3)
    assert spec is not None, why
    cond = _random_conditioning(rng, n_x, 7)
    G = rng.normal(size=(n_x, n_x))
    Q1 = G @ G.T + 0.1 * np.eye(n_x)
    q2 = rng.uniform(0.1, 3.0, size=7)
    Qt, qt = cond.T @ Q1 @ cond.T.T, cond.d**2 * q2
    C = scipy.linalg.block_diag(cond.T, np.diag(cond.d), cond.T, np.diag(cond.d))
    Nt = stack_operator(loop_transform(operator_form(*W), sec.alpha))
    M = _lmi_by_hand(A, B, Q1, q2, Nt, cfg.beta, cfg.eps)
    np.testing.assert_allclose(spec.lmis(Q1, q2)[0], M, rtol=1e-12, atol=1e-12)
    Mt = spec.conditioned(cond).lmis(Qt, qt)[0]
    np.testing.assert_allclose(Mt, C @ M @ C.T, rtol=1e-9, atol=1e-9 * np.abs(Mt).max())
    Q1b, q2b = cond.to_original(Qt, qt)
    np.testing.assert_allclose(Q1b, Q1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(q2b, q2, rtol=1e-12)
    rows, rows_t = spec.rows, spec.conditioned(cond).rows
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", rows_t, Qt, rows_t),
                               np.einsum("ij,jk,ik->i", rows, Q1, rows), rtol=1e-9)
    assert np.linalg.slogdet(Qt)[1] - 2 * np.linalg.slogdet(cond.T)[1] == pytest.approx(
        np.linalg.slogdet(Q1)[1], abs=1e-9)
    rc = recentred_conditioning(Q1, q2)
    np.testing.assert_allclose(rc.T @ Q1 @ rc.T.T, np.eye(n_x), atol=1e-10)
    np.testing.assert_allclose(rc.d**2 * q2, 1.0, rtol=1e-12)


def _pendulum_problem(sign: float = 1.0) -> NnProblem:
    Ad, Bd, K = _pendulum()
    pol = _imitating_policy(K, sign)
    return policy_problem(pol, [Plant(Ad, Bd, np.zeros(1))], RoaConfig(force_rows=False, dt=0.02, n_verify=3000),
                          H_BOX)


def test_pendulum_certified_with_a_real_decay_margin() -> None:
    prob = _pendulum_problem()
    cert = quiet(certify_network, prob, [(0.5, 0.5)], False)
    assert cert.feasible, cert.reason
    assert cert.status == "optimal" and cert.sigma_cert >= 0.5 * prob.cfg.sigma
    assert cert.verify["fraction"] == 1.0 and cert.verify["max_V_ratio"] < 1.0
    assert np.all(np.linalg.eigvalsh(cert.P) > 0) and np.all(cert.lam > 0)
    assert np.all(cert.extent <= H_BOX * (1 + 1e-6))
    # the LMI re-assembled here, independently, holds at the solution
    sec = sectors(prob.W, prob.x_box, 0.5, 0.5)
    Nt = stack_operator(loop_transform(operator_form(*prob.W), sec.alpha))
    A, B = prob.scaled_plants()[0]
    M = _lmi_by_hand(A, B, cert.Q1, 1.0 / cert.lam, Nt, prob.cfg.beta, prob.cfg.eps)
    assert np.linalg.eigvalsh(M)[0] > -1e-9 * np.abs(M).max()
    # the sector rows hold: |v| <= v̄ on the ellipsoid
    assert np.all(np.einsum("ij,jk,ik->i", sec.rows, cert.Q1, sec.rows) <= 1 + 1e-6)


def test_pendulum_wrong_sign_reported_infeasible() -> None:
    cert = quiet(certify_network, _pendulum_problem(sign=-1.0), [(1.0, 1.0), (0.25, 0.25)], False)
    assert not cert.feasible and cert.reason


def test_pendulum_optimum_is_coordinate_free() -> None:
    """The same SDP solved from identity, Lyapunov and random coordinates: the same optimum."""
    prob = _pendulum_problem()
    spec, sec, _ = prob.spec(0.5, 0.5)
    conds = [Conditioning(np.eye(2), np.ones(8), "identity"),
             lyapunov_conditioning(prob.linearisation(), spec.rows, 1.0 / sec.v_bar),
             _random_conditioning(np.random.default_rng(9), 2, 8)]
    lds = []
    for cond in conds:
        res = quiet(solve_spec, spec, cond, ("CLARABEL",))
        assert res["status"] == "optimal", (cond.kind, res["attempts"])
        lds.append(np.linalg.slogdet(res["Q1"])[1])
    np.testing.assert_allclose(lds, lds[0], atol=1e-3)


def test_go2_force_limited_teacher_certificate() -> None:
    A, B, K, Ad, Bd, box = _go2()
    _, _, _, f_ref = go2_model()
    cfg = RoaConfig(n_verify=3000)
    cert = quiet(certify_linear, [Plant(Ad, Bd, f_ref.ravel())], K, box, box, cfg)
    assert cert.feasible, cert.reason
    assert cert.sigma_cert >= 0.5 * cfg.sigma and cert.verify["n_fail_force"] == 0
    unlimited = quiet(certify_linear, [Plant(Ad, Bd, f_ref.ravel())], K, box, box, RoaConfig(force_rows=False))
    assert unlimited.feasible and unlimited.logdet_Q1 > cert.logdet_Q1 + 1.0  # the force set is what limits it
    print(f"\nGo2 teacher: log det Q1 {cert.logdet_Q1:.2f} with the force rows, {unlimited.logdet_Q1:.2f} without; "
          f"extent {np.round(cert.extent, 3)}")


def test_go2_network_certificate_one_scale() -> None:
    """One SDP at fixed layer scales from the Lyapunov start: accepted, with force rows, verified."""
    A, B, K, Ad, Bd, box = _go2()
    _, _, _, f_ref = go2_model()
    pol = _go2_policy(K, box)
    prob = policy_problem(pol, [Plant(Ad, Bd, f_ref.ravel())], RoaConfig(n_verify=3000), box)
    cert = quiet(certify_network, prob, [(0.05, 0.05)], False)
    assert cert.feasible, cert.reason
    assert cert.sigma_cert >= 0.005 and cert.verify["fraction"] == 1.0
    assert np.all(cert.extent <= box * (1 + 1e-6))
