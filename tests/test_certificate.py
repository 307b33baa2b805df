"""trainer.certificate: operator form, loop transformation, sectors, ZOH, and certificates."""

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
    _nn_spec,
    _solve_conditioned,
    _solve_in,
    ellipsoid_bounds,
    equilibrated_min_eig,
    force_bound_check,
    ibp_bounds,
    lmi_matrix,
    loop_transform,
    lqr_certificate,
    lyapunov_conditioning,
    operator_form,
    recentred_conditioning,
    sample_ellipsoid,
    scale_system,
    sector_alpha,
    sector_vertex_radius,
    single_threaded_blas,
    solve_certificate,
    spectral_radius,
    stack_operator,
    vbar_from_scale,
    zoh,
)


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
    v_bar = vbar_from_scale(W[0], W[1], np.ones(12), 0.5)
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


def test_bounds_contain_samples() -> None:
    rng = np.random.default_rng(2)
    W = _net(rng)
    x_box = rng.uniform(0.5, 2.0, size=12)
    v1b, v2b = ibp_bounds(W[0], W[1], x_box)
    x = rng.uniform(-1, 1, size=(5000, 12)) * x_box
    v1 = x @ W[0].T
    v2 = np.tanh(v1) @ W[1].T
    assert np.all(np.abs(v1) <= v1b) and np.all(np.abs(v2) <= v2b)
    A = rng.normal(size=(12, 12))
    Q1 = A @ A.T / 12 + 0.1 * np.eye(12)
    e1, e2 = ellipsoid_bounds(W[0], W[1], Q1)
    xs = sample_ellipsoid(Q1, 5000, rng)
    assert np.all(np.einsum("ij,jk,ik->i", xs, np.linalg.inv(Q1), xs) <= 1 + 1e-9)
    v1 = xs @ W[0].T
    assert np.all(np.abs(v1) <= e1 * (1 + 1e-9))
    assert np.all(np.abs(np.tanh(v1) @ W[1].T) <= e2 * (1 + 1e-9))
    # exactness of the first layer: the boundary sample along Q1 W1_iᵀ attains the bound
    i = 3
    xi = Q1 @ W[0][i] / e1[i]
    assert abs(W[0][i] @ xi - e1[i]) < 1e-12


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


# --- a pendulum-size problem ---------------------------------------------------------------

H_BOX = np.array([1.0, 4.0])  # |θ| <= 1 rad, |θ̇| <= 4 rad/s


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


def test_pendulum_certified_and_verified() -> None:
    Ad, Bd, K = _pendulum()
    pol = _imitating_policy(K)
    np.testing.assert_allclose(pol.W3 @ pol.W2 @ pol.W1, -K * H_BOX, atol=1e-10)
    cert = solve_certificate(Ad, Bd, pol, h=H_BOX, n_verify=3000)
    assert cert.feasible, cert.reason
    assert cert.status == "optimal" and cert.solver in ("CLARABEL", "SCS")
    assert cert.verified and cert.verify_fraction == 1.0
    assert cert.lmi_min_eig > 0
    assert np.all(np.linalg.eigvalsh(cert.P) > 0)
    assert np.all(cert.lam > 0)
    assert np.all(cert.extent <= H_BOX * (1 + 1e-6))  # inside the safety box (physical units)
    assert cert.semi_axes.shape == (2,) and cert.semi_axes[0] >= cert.semi_axes[1] > 0
    rep = cert.verify(2000, seed=5)
    assert rep.fraction == 1.0 and rep.max_decrease_ratio < 1.0
    d = cert.to_dict()
    assert d["feasible"] and len(d["P"]) == 2
    # Physical P and the scaled one describe the same set.
    Q_e = np.linalg.inv(cert.P_error())
    e = Q_e[:, 0] / np.sqrt(Q_e[0, 0])  # the ellipsoid point furthest along e_0
    assert e @ cert.P_error() @ e == pytest.approx(1.0, rel=1e-9)
    assert e[0] == pytest.approx(cert.extent[0], rel=1e-9)


def test_pendulum_wrong_sign_infeasible() -> None:
    Ad, Bd, K = _pendulum()
    cert = solve_certificate(Ad, Bd, _imitating_policy(K, sign=-1.0), h=H_BOX, scales=(1.0, 0.25, 0.0625))
    assert not cert.feasible
    assert cert.reason


def test_fixed_vbar_and_bad_input() -> None:
    Ad, Bd, K = _pendulum()
    pol = _imitating_policy(K)
    cert = solve_certificate(Ad, Bd, pol, h=H_BOX, v_bar=np.full(4, 0.3))
    assert cert.feasible, cert.reason
    np.testing.assert_allclose(cert.v_bar[:4], 0.3)
    assert np.all(np.einsum("ij,jk,ik->i", pol.W1, cert.Q1, pol.W1) <= 0.3**2 * (1 + 1e-6))
    with pytest.raises(CertificateError, match="v_bar"):
        solve_certificate(Ad, Bd, pol, h=H_BOX, v_bar=np.ones(3))
    with pytest.raises(CertificateError, match="h: None"):
        solve_certificate(Ad, Bd, pol)


def test_lqr_certificate() -> None:
    Ad, Bd, K = _pendulum()
    cert = lqr_certificate(Ad, Bd, K, H_BOX)
    assert cert.feasible, cert.reason
    assert cert.lmi_min_eig > 0 and cert.verified
    assert np.all(cert.extent <= H_BOX * (1 + 1e-6))
    # Without feedback the upright pendulum has no invariant ellipsoid.
    bad = lqr_certificate(Ad, Bd, np.zeros_like(K), H_BOX)
    assert not bad.feasible and bad.reason


def test_force_bound_check() -> None:
    Ad, Bd, K = _pendulum()
    cert = lqr_certificate(Ad, Bd, K, H_BOX)
    rng = np.random.default_rng(3)
    pol = TanhPolicy(*_net(rng, 2, 4, 4, 3), e_scale=H_BOX, du_scale=np.array([1.0, 1.0, 5.0]))
    u_d = np.array([0.0, 0.0, 60.0])
    ok = force_bound_check(cert, pol, u_d, mu=0.8, f_min=5.0, f_max=300.0, n_samples=500)
    assert ok.ok and ok.worst_violation_n <= 0 and ok.fraction_ok == 1.0
    bad = force_bound_check(cert, pol, u_d, mu=0.8, f_min=5.0, f_max=55.0, n_samples=500)
    assert not bad.ok and bad.worst_violation_n >= 5.0 - 1e-9
    # the worst sample is reproduced by evaluating the policy there
    f = u_d + pol(bad.worst_e)
    assert f[2] - 55.0 == pytest.approx(bad.worst_violation_n, rel=1e-9)
    assert bad.n_samples == 504  # 500 samples + 2 × 2 semi-axis ends


# --- conditioning: a congruence that leaves the certificate unchanged ---------------------------


def _random_conditioning(rng: np.random.Generator, n_x: int, n_phi: int) -> Conditioning:
    U, _ = np.linalg.qr(rng.normal(size=(n_x, n_x)))
    T = U @ np.diag(np.exp(rng.uniform(-3, 3, size=n_x))) @ U.T + 0.3 * rng.normal(size=(n_x, n_x))
    return Conditioning(T, np.exp(rng.uniform(-3, 3, size=n_phi)), "test")


def test_conditioning_is_a_congruence() -> None:
    """blkdiag(T, D, T, D) · LMI(Q1, q2) · blkdiag(T, D, T, D)ᵀ = LMI of the transformed data at
    (T Q1 Tᵀ, d² q2); safety rows, sector ties and log det map as documented."""
    rng = np.random.default_rng(7)
    n_x, n_u = 5, 2
    W = _net(rng, n_x, 4, 3, n_u)
    A = np.eye(n_x) + 0.05 * rng.normal(size=(n_x, n_x))
    B = 0.1 * rng.normal(size=(n_x, n_u))
    h = rng.uniform(0.5, 2.0, size=n_x)
    sysx = scale_system(A, B, np.ones(n_x), np.ones(n_u), None, h)
    v_bar = vbar_from_scale(W[0], W[1], sysx.x_box, 0.3)
    spec = _nn_spec(sysx, W, v_bar)
    cond = _random_conditioning(rng, n_x, 7)
    G = rng.normal(size=(n_x, n_x))
    Q1 = G @ G.T + 0.1 * np.eye(n_x)
    q2 = rng.uniform(0.1, 3.0, size=7)
    Qt, qt = cond.T @ Q1 @ cond.T.T, cond.d**2 * q2
    C = scipy.linalg.block_diag(cond.T, np.diag(cond.d), cond.T, np.diag(cond.d))
    # the original LMI assembled independently of the conditioning code
    L = stack_operator(loop_transform(operator_form(*W), sector_alpha(v_bar))) @ scipy.linalg.block_diag(
        Q1, np.diag(q2))
    M = lmi_matrix(sysx.A_x, sysx.B_x, Q1, q2, L)
    np.testing.assert_allclose(spec.lmi(Q1, q2), M, rtol=1e-12, atol=1e-12)
    Mt = spec.conditioned(cond).lmi(Qt, qt)
    np.testing.assert_allclose(Mt, C @ M @ C.T, rtol=1e-9, atol=1e-9 * np.abs(Mt).max())
    # round trip, linear rows, log det
    Q1b, q2b = cond.to_original(Qt, qt)
    np.testing.assert_allclose(Q1b, Q1, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(q2b, q2, rtol=1e-12)
    rows, rows_t = spec.rows(), spec.conditioned(cond).rows()
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", rows_t, Qt, rows_t),
                               np.einsum("ij,jk,ik->i", rows, Q1, rows), rtol=1e-9)
    assert np.linalg.slogdet(Qt)[1] - 2 * np.linalg.slogdet(cond.T)[1] == pytest.approx(
        np.linalg.slogdet(Q1)[1], abs=1e-9)
    # recentring maps the point to (I, 1)
    rc = recentred_conditioning(Q1, q2)
    np.testing.assert_allclose(rc.T @ Q1 @ rc.T.T, np.eye(n_x), atol=1e-10)
    np.testing.assert_allclose(rc.d**2 * q2, 1.0, rtol=1e-12)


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


def test_pendulum_optimum_is_coordinate_free() -> None:
    """The same certificate SDP solved in identity, Lyapunov and random coordinates: the same
    optimum (log det Q1), and each solution, mapped back, satisfies the original LMI (min eig > 0)."""
    Ad, Bd, K = _pendulum()
    pol = _imitating_policy(K)
    sysx = scale_system(Ad, Bd, pol.e_scale, pol.du_scale, None, H_BOX)
    W = (pol.W1, pol.W2, pol.W3)
    v_bar = vbar_from_scale(pol.W1, pol.W2, sysx.x_box, 0.25)
    spec = _nn_spec(sysx, W, v_bar)
    A_lin = sysx.A_x + sysx.B_x @ pol.W3 @ pol.W2 @ pol.W1
    conds = [Conditioning(np.eye(2), np.ones(8), "identity"),
             lyapunov_conditioning(A_lin, spec.rows(), 1.0 / v_bar),
             _random_conditioning(np.random.default_rng(9), 2, 8)]
    lds = []
    for cond in conds:
        res = _solve_in(spec, cond, "logdet", 1e-7, ("CLARABEL",))
        assert res["status"] == "optimal", (cond.kind, res["attempts"])
        Q1, q2 = res["Q1"], res["q2"]
        L = stack_operator(loop_transform(operator_form(*W), sector_alpha(v_bar))) @ scipy.linalg.block_diag(
            Q1, np.diag(q2))
        M = lmi_matrix(sysx.A_x, sysx.B_x, Q1, q2, L)
        assert np.linalg.eigvalsh(M)[0] > 0 and equilibrated_min_eig(M) > 0, cond.kind
        assert np.all(np.einsum("ij,jk,ik->i", spec.rows(), Q1, spec.rows()) <= 1 + 1e-6)
        lds.append(res["logdet"])
    np.testing.assert_allclose(lds, lds[0], atol=1e-3)


# --- the Go2 two-leg model (12 states), the problem the pipeline certifies ---------------------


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


def test_go2_lqr_certificate() -> None:
    _, _, K, Ad, Bd, box = _go2()
    cert = lqr_certificate(Ad, Bd, K)
    assert cert.feasible, cert.reason
    assert cert.status == "optimal" and cert.solver == "CLARABEL"
    assert cert.lmi_min_eig > 0 and cert.lmi_min_eig_raw > 0 and cert.verified
    assert cert.spectral_radius < 1 and np.all(cert.extent <= box * (1 + 1e-6))
    d = cert.to_dict()
    assert d["transform"]["kind"] and len(d["transform"]["T"]) == 12 and d["condition_number"]["T"] >= 1
    print(f"\nGo2 LQR: log det P {cert.logdet_P:.3f} (x = e / box), semi-axes {np.round(cert.semi_axes, 4)}, "
          f"{cert.seconds:.2f} s, lmi_min_eig {cert.lmi_min_eig:.2e} (raw {cert.lmi_min_eig_raw:.2e})")


def _check_go2_network_certificate(cert, pol: TanhPolicy, Ad: np.ndarray, Bd: np.ndarray, box: np.ndarray) -> None:
    assert cert.feasible, cert.reason
    assert cert.status == "optimal" and cert.solver == "CLARABEL"
    assert cert.verified and cert.verify_fraction == 1.0
    assert cert.lmi_min_eig > 0 and cert.lmi_min_eig_raw > 0 and cert.lmi_min_eig_conditioned > 0
    assert cert.spectral_radius < 1
    # the certificate holds in the original coordinates: LMI re-assembled here, independently
    W = (pol.W1, pol.W2, pol.W3)
    sysx = scale_system(Ad, Bd, pol.e_scale, pol.du_scale)
    L = stack_operator(loop_transform(operator_form(*W), cert.alpha)) @ scipy.linalg.block_diag(
        cert.Q1, np.diag(1.0 / cert.lam))
    M = lmi_matrix(sysx.A_x, sysx.B_x, cert.Q1, 1.0 / cert.lam, L)
    assert np.linalg.eigvalsh(M)[0] > 0
    np.testing.assert_allclose(cert.P @ cert.Q1, np.eye(12), atol=1e-6)
    assert np.all(np.einsum("ij,jk,ik->i", pol.W1, cert.Q1, pol.W1) <= cert.v_bar[:10] ** 2 * (1 + 1e-6))
    assert np.all(cert.extent <= box * (1 + 1e-6))
    rep = cert.verify(4000, seed=3)
    assert rep.fraction == 1.0 and rep.max_decrease_ratio < 1.0


def test_go2_network_fit_is_pipeline_quality() -> None:
    _, _, K, _, _, box = _go2()
    pol = _go2_policy(K, box)
    x = np.random.default_rng(1).uniform(-0.02, 0.02, size=(2000, 12))
    y = -(x * box) @ K.T / pol.du_scale
    rel = np.mean((pol.batch(x * box) / pol.du_scale - y) ** 2) / np.mean(y**2)
    assert rel < 1e-3  # as good as the pipeline's pre-training (relative MSE 5e-4 reported there)


def test_go2_network_certificate_one_scale() -> None:
    """One SDP of the grid (s = 1/4) from the Lyapunov start: Clarabel optimal, verified."""
    _, _, K, Ad, Bd, box = _go2()
    pol = _go2_policy(K, box)
    cert = solve_certificate(Ad, Bd, pol, scales=(0.25,), solvers=("CLARABEL",), n_verify=4000)
    _check_go2_network_certificate(cert, pol, Ad, Bd, box)
    assert cert.vbar_scale == 0.25


@pytest.mark.slow
def test_go2_network_certificate_search() -> None:
    """The default search (as ``trainer.pipeline.certify`` without stored scales); prints the figures."""
    _, _, K, Ad, Bd, box = _go2()
    pol = _go2_policy(K, box)
    cert = solve_certificate(Ad, Bd, pol, n_verify=4000)
    _check_go2_network_certificate(cert, pol, Ad, Bd, box)
    one = solve_certificate(Ad, Bd, pol, scales=(0.25,), solvers=("CLARABEL",), n_verify=500)
    assert cert.logdet_Q1 >= one.logdet_Q1 - 1e-6  # the search keeps the best scale
    lqr = lqr_certificate(Ad, Bd, K)
    print(f"\nGo2 NN: log det P {cert.logdet_P:.3f} vs teacher LQR {lqr.logdet_P:.3f} (x = e / box), "
          f"s = {cert.vbar_scale:.4g}, semi-axes {np.round(cert.semi_axes, 4)}, {cert.seconds:.1f} s, "
          f"cond Q1 {cert.condition_number['Q1']:.3g} -> {cert.condition_number['Q1_conditioned']:.3g}")


def test_go2_infeasible_sector_and_unstable_network_are_reported() -> None:
    _, _, K, Ad, Bd, box = _go2()
    pol = _go2_policy(K, box)
    # the full IBP bounds (s = 1) give sectors too wide for ~0.6 % contraction per step: phase 1
    # finds no strictly feasible point
    r1, _ = ibp_bounds(pol.W1, pol.W2, box / box)
    cert = solve_certificate(Ad, Bd, pol, v_bar=r1, solvers=("CLARABEL",), n_verify=200)
    assert not cert.feasible
    assert cert.reason.startswith("LMI infeasible: phase-1"), cert.reason
    assert cert.phase1_t is not None and cert.phase1_t <= cert.margin
    # a network whose linearisation destabilises the plant: said so, no SDP solved
    bad = TanhPolicy(pol.W1, pol.W2, -pol.W3, e_scale=pol.e_scale, du_scale=pol.du_scale)
    cert = solve_certificate(Ad, Bd, bad)
    assert not cert.feasible and cert.spectral_radius > 1
    assert "spectral radius" in cert.reason and cert.attempts == []


def _direct_ql(sysx, W, v_bar, Y, cfg):
    """The (Q, L) SDP of trainer.admm written directly in the scaled coordinates (pendulum sizes):
    (optimal value, objective function of (Q1, q2, L), the linear rows)."""
    import cvxpy as cp

    Nt = stack_operator(loop_transform(operator_form(*W), sector_alpha(v_bar)))
    Q1 = cp.Variable((2, 2), symmetric=True)
    q2 = cp.Variable(8)
    L = cp.Variable(Nt.shape)
    Q = cp.bmat([[Q1, np.zeros((2, 8))], [np.zeros((8, 2)), cp.diag(q2)]])
    R = Nt @ Q - L
    M = cp.bmat([[Q1, np.zeros((2, 8)), (sysx.A_x @ Q1 + sysx.B_x @ L[:1, :2]).T, L[1:, :2].T],
                 [np.zeros((8, 2)), cp.diag(q2), (sysx.B_x @ L[:1, 2:]).T, L[1:, 2:].T],
                 [sysx.A_x @ Q1 + sysx.B_x @ L[:1, :2], sysx.B_x @ L[:1, 2:], Q1, np.zeros((2, 8))],
                 [L[1:, :2], L[1:, 2:], np.zeros((8, 2)), cp.diag(q2)]])
    rows = np.vstack([sysx.H_x, W[0] / v_bar[:4, None]])
    obj = cfg.eta_roa * cp.log_det(Q1) - cp.sum(cp.multiply(Y, R)) - cfg.rho / 2 * cp.sum_squares(R)
    prob = cp.Problem(cp.Maximize(obj), [0.5 * (M + M.T) >> cfg.margin * np.eye(20),
                                         cp.sum(cp.multiply(rows @ Q1, rows), axis=1) <= 1])
    prob.solve(solver="CLARABEL")
    assert prob.status == "optimal"

    def objective(Q1v, q2v, Lv):
        Rv = Nt @ scipy.linalg.block_diag(Q1v, np.diag(q2v)) - Lv
        return cfg.eta_roa * np.linalg.slogdet(Q1v)[1] - np.sum(Y * Rv) - cfg.rho / 2 * np.sum(Rv**2)

    return prob.value, Q1.value, objective, rows


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_admm_ql_step_conditioning_keeps_the_optimum(sign: float) -> None:
    """trainer.admm.ql_step solves in conditioned coordinates, with the residual R̃ = Ñ_c Q̃ − L̃ as
    its variable; its optimum equals the one of the SDP written directly in the scaled coordinates
    (same objective, same constraints). sign = -1: a network whose linearisation destabilises the
    pendulum, so no Lyapunov start exists and the step starts from the identity via the capped
    presolve (the path the Go2 bench's first step takes)."""
    from trainer.admm import PRESOLVE_ITERS, AdmmConfig, ql_step

    Ad, Bd, K = _pendulum()
    pol = _imitating_policy(K, sign)
    sysx = scale_system(Ad, Bd, pol.e_scale, pol.du_scale, None, H_BOX)
    W = (pol.W1, pol.W2, pol.W3)
    v_bar = vbar_from_scale(pol.W1, pol.W2, sysx.x_box, 0.25)
    Y = 0.01 * np.random.default_rng(4).normal(size=(9, 10))
    cfg = AdmmConfig(rho=10.0, eta_roa=1.0, solvers=("CLARABEL",))
    ql = ql_step(sysx, W, v_bar, Y, cfg)
    assert not isinstance(ql, dict), ql
    assert ql.status == "optimal" and ql.solver == "CLARABEL"
    value, Q1_direct, objective, rows = _direct_ql(sysx, W, v_bar, Y, cfg)
    # the same optimum; for sign = -1 the direct solve (unconditioned, also "optimal") stops 8e-4
    # below the feasible point ql_step returns, which two solves reproduce to 1e-9
    assert value - 1e-4 <= objective(ql.Q1, ql.q2, ql.L) <= value + 2e-3
    assert ql.logdet_Q1 == pytest.approx(np.linalg.slogdet(Q1_direct)[1], abs=1e-2)
    assert np.all(np.einsum("ij,jk,ik->i", rows, ql.Q1, rows) <= 1 + 1e-6)
    assert equilibrated_min_eig(lmi_matrix(sysx.A_x, sysx.B_x, ql.Q1, ql.q2, ql.L)) > 0  # feasible as mapped back
    pre = [a for a in ql.attempts if a.get("purpose", "").startswith("coordinates")]
    if sign < 0:  # the capped presolve ran, is recorded, and only gave the coordinates
        assert spectral_radius(sysx.A_x + sysx.B_x @ pol.W3 @ pol.W2 @ pol.W1) >= 1
        assert len(pre) == 1 and pre[0]["iterations"] <= PRESOLVE_ITERS and pre[0]["transform"] == "identity"
        assert ql.attempts[-1]["transform"] == "presolve" and "purpose" not in ql.attempts[-1]
    # again from the answer recentred (the later macro-iterations): one solve, the same optimum
    again = ql_step(sysx, W, v_bar, Y, cfg, prev=ql)
    assert not isinstance(again, dict) and again.status == "optimal" and len(again.attempts) == 1
    assert objective(again.Q1, again.q2, again.L) == pytest.approx(objective(ql.Q1, ql.q2, ql.L), abs=1e-6)


def test_phase1_first_keeps_the_optimum_and_skips_infeasible_logdet() -> None:
    """_solve_conditioned(phase1_first=True), the order solve_certificate uses from a Lyapunov
    start where a sector-vertex loop is unstable: on feasible v̄ scales the same log det Q1 as the
    log-det-first order; where phase 1 finds t* <= 0 (no point with LMI ≻ 0) the log-det SDP is not
    solved and the answer says infeasible, as the log-det-first order concludes after its failed
    solve."""
    Ad, Bd, K = _pendulum()
    pol = _imitating_policy(K)
    sysx = scale_system(Ad, Bd, pol.e_scale, pol.du_scale, None, H_BOX)
    W = (pol.W1, pol.W2, pol.W3)
    A_lin = sysx.A_x + sysx.B_x @ pol.W3 @ pol.W2 @ pol.W1
    for s in (0.25, 1.0):
        v_bar = vbar_from_scale(pol.W1, pol.W2, sysx.x_box, s)
        spec = _nn_spec(sysx, W, v_bar)
        lyap = lyapunov_conditioning(A_lin, spec.rows(), 1.0 / v_bar)
        old = _solve_conditioned(spec, 1e-6, ("CLARABEL",), lyap)
        new = _solve_conditioned(spec, 1e-6, ("CLARABEL",), lyap, phase1_first=True)
        assert old["status"] == new["status"] == "optimal", (s, old["attempts"], new["attempts"])
        assert new["attempts"][0]["objective"] == "margin" and new["phase1_t"] > 1e-6
        assert new["logdet"] == pytest.approx(old["logdet"], abs=1e-3)
        # a certified v̄ has every sector-vertex loop stable (V decreases along each of them)
        assert sector_vertex_radius(sysx.A_x, sysx.B_x, W, v_bar) < 1.0
    v_bar = vbar_from_scale(pol.W1, pol.W2, sysx.x_box, 4.0)  # sectors too wide
    assert sector_vertex_radius(sysx.A_x, sysx.B_x, W, v_bar) >= 1.0  # what makes solve_certificate go phase 1 first
    spec = _nn_spec(sysx, W, v_bar)
    lyap = lyapunov_conditioning(A_lin, spec.rows(), 1.0 / v_bar)
    old = _solve_conditioned(spec, 1e-6, ("CLARABEL",), lyap)
    new = _solve_conditioned(spec, 1e-6, ("CLARABEL",), lyap, phase1_first=True)
    assert old["status"] != "optimal" and old["phase1_t"] <= 0
    assert new["status"] == "infeasible" and "Q1" not in new and new["logdet_solved"] is False
    assert [a["objective"] for a in new["attempts"]] == ["margin"] and new["phase1_t"] == old["phase1_t"]
    cert = solve_certificate(Ad, Bd, pol, h=H_BOX, scales=(4.0,), n_verify=200)
    assert not cert.feasible and cert.status == "infeasible" and cert.Q1 is None
    assert cert.reason.startswith("LMI infeasible: phase-1") and "log-det SDP not solved" in cert.reason
