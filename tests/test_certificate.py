"""trainer.certificate: operator form, loop transformation, sectors, ZOH, and certificates."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.nn_policy import TanhPolicy
from trainer.certificate import (
    CertificateError,
    ellipsoid_bounds,
    force_bound_check,
    ibp_bounds,
    loop_transform,
    lqr_certificate,
    operator_form,
    sample_ellipsoid,
    sector_alpha,
    solve_certificate,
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
