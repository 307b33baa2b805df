"""trainer.roa: the decay-margin certificate, layer-tied sectors, force rows, and ADMM on it."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from test_network import _chain, _data  # the double-integrator chain and its LQR data

from go2.constants import CONTROL_DT
from trainer.admm import AdmmConfig, admm_train
from trainer.certificate import loop_transform, operator_form, sample_ellipsoid, stack_operator
from trainer.network import PretrainConfig, pretrain, tied_operator_torch
from trainer.roa import (
    LmiSpec,
    NnProblem,
    Plant,
    RoaConfig,
    certify_linear,
    certify_network,
    decay_factor,
    force_set,
    linear_force_rows,
    quiet,
    sectors,
    sigma_from_beta,
    solve_nn_at,
)

CFG = RoaConfig(force_rows=False, n_verify=2000)


def _problem(n_pairs: int = 1, epochs: int = 300, flip: bool = False):
    Ad, Bd, K, box = _chain(n_pairs)
    x, y, du_scale = _data(K, box, 2000, seed=0)
    W, _ = pretrain(x, y, PretrainConfig(epochs=epochs, lr=5e-3, patience=20, seed=0))
    if flip:  # a network that pushes the wrong way: destabilising
        W = (W[0], W[1], -W[2])
    plant = Plant(Ad, Bd, np.zeros(Bd.shape[1]))
    return NnProblem(W, box, du_scale, box, (plant,), CFG), (x, y), K


def test_tied_operator_torch_matches_numpy_and_differentiates() -> None:
    rng = np.random.default_rng(1)
    W = (rng.normal(size=(5, 4)), rng.normal(size=(5, 5)), rng.normal(size=(2, 5)))
    x_box = np.array([1.0, 2.0, 0.5, 1.0])
    s1, s2 = 0.3, 0.1
    sec = sectors(W, x_box, s1, s2)
    Nt_np = stack_operator(loop_transform(operator_form(*W), sec.alpha))
    params = [torch.tensor(w, requires_grad=True) for w in W]
    Nt_t = tied_operator_torch(*params, torch.from_numpy(x_box), s1, s2)
    np.testing.assert_allclose(Nt_t.detach().numpy(), Nt_np, rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(lambda a, b, c: tied_operator_torch(a, b, c, torch.from_numpy(x_box), s1, s2),
                                    tuple(params))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), s1=st.floats(0.05, 1.0), s2=st.floats(0.05, 1.0))
def test_layer_tied_bounds_hold_on_every_ellipsoid_that_meets_the_rows(seed: int, s1: float, s2: float) -> None:
    """Any ellipsoid with r Q1 rᵀ <= 1 for the sector rows has |v1| <= v̄1 and |v2| <= v̄2 inside."""
    rng = np.random.default_rng(seed)
    W = (rng.normal(size=(6, 4)), rng.normal(size=(5, 6)), rng.normal(size=(2, 5)))
    x_box = rng.uniform(0.5, 2.0, size=4)
    sec = sectors(W, x_box, s1, s2)
    M = rng.normal(size=(4, 4))
    Q1 = M @ M.T + 0.1 * np.eye(4)
    Q1 /= np.max(np.einsum("ij,jk,ik->i", sec.rows, Q1, sec.rows))  # the largest such scaling
    x = sample_ellipsoid(Q1, 3000, rng)
    v1 = x @ W[0].T
    v2 = np.tanh(v1) @ W[1].T
    assert np.all(np.abs(v1) <= sec.v_bar[:6] * (1 + 1e-9))
    assert np.all(np.abs(v2) <= sec.v_bar[6:] * (1 + 1e-9))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_certified_decay_is_coordinate_free(seed: int) -> None:
    """σ_cert from (P, A) is the same after any change of state coordinates x̃ = T x."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(4, 4))
    A *= 0.95 / np.max(np.abs(np.linalg.eigvals(A)))
    P = scipy.linalg.solve_discrete_lyapunov(A.T, np.eye(4))
    spec = LmiSpec(((A, None),), None, np.zeros((0, 4)), 1.0, 0.0)
    beta = decay_factor(spec, P, None)
    T = rng.normal(size=(4, 4)) + 3 * np.eye(4)
    Ti = np.linalg.inv(T)
    spec_t = LmiSpec(((T @ A @ Ti, None),), None, np.zeros((0, 4)), 1.0, 0.0)
    beta_t = decay_factor(spec_t, Ti.T @ P @ Ti, None)
    assert beta == pytest.approx(beta_t, rel=1e-8)
    # the recovered rate is what V actually does on the worst direction
    x = rng.normal(size=(2000, 4))
    ratio = np.einsum("ij,jk,ik->i", x @ A.T, P, x @ A.T) / np.einsum("ij,jk,ik->i", x, P, x)
    assert ratio.max() <= beta * (1 + 1e-9)
    assert sigma_from_beta(beta, CONTROL_DT) > 0


def test_golden_feasible_network_certificate_with_margin() -> None:
    prob, _, _ = _problem()
    cert, _ = quiet(solve_nn_at, prob, 0.3, 0.3)
    assert cert.feasible, cert.reason
    # the decay is real: recovered from (P, Λ) alone, at least half of what the LMI built in
    assert cert.sigma_cert >= 0.5 * CFG.sigma
    assert cert.verify["fraction"] == 1.0 and cert.verify["max_V_ratio"] < 1.0
    assert cert.to_dict()["sigma_cert_per_s"] == cert.sigma_cert


def test_golden_infeasible_network_is_reported_infeasible() -> None:
    prob, _, _ = _problem(flip=True)
    cert = quiet(certify_network, prob, [(0.3, 0.3)], False)
    assert not cert.feasible
    assert "spectral radius" in cert.reason or "decay" in cert.reason or "status" in cert.reason
    assert cert.P is None or cert.sigma_cert < 0.5 * CFG.sigma


def test_linear_teacher_force_rows_keep_the_forces_in_the_set() -> None:
    """The force-limited teacher: every state of its ellipsoid gives u_d − K e inside the force set."""
    Ad, Bd, K, box = _chain(3)  # three inputs: one 'foot' [f_x, f_y, f_z]
    u_d = np.array([0.0, 0.0, 60.0])
    cfg = RoaConfig(n_verify=3000)
    cert = quiet(certify_linear, [Plant(Ad, Bd, u_d)], K, box, box, cfg)
    assert cert.feasible, cert.reason
    C, d = force_set(1, cfg.mu, cfg.f_min, cfg.f_max)
    x = sample_ellipsoid(cert.Q1, 4000, np.random.default_rng(0))
    f = u_d - (x * box) @ K.T
    assert np.all(f @ C.T <= d + 1e-9)
    # without the rows the same teacher's ellipsoid is larger and leaves the force set
    free = quiet(certify_linear, [Plant(Ad, Bd, u_d)], K, box, box, RoaConfig(force_rows=False))
    assert free.logdet_Q1 > cert.logdet_Q1
    rows, why = linear_force_rows(K * box[None, :], u_d, C, d)
    assert rows is not None and not why


def test_admm_reduces_the_frobenius_term_and_ends_certified() -> None:
    prob, (x, y), _ = _problem(n_pairs=1, epochs=150)
    n_val = 400
    cfg = AdmmConfig(epochs=200, max_iter=4, min_iter=4, scales=(1.0, 1.0), roa=CFG, rho=50.0, eta_roa=1.0)
    res = quiet(admm_train, list(prob.plants), x[n_val:], y[n_val:], x[:n_val], y[:n_val], prob.W, cfg,
                e_scale=prob.e_scale, du_scale=prob.du_scale, box=prob.box)
    frob = [res.init["frobenius"]] + [e["frobenius"] for e in res.log]
    assert frob[-1] < frob[0], frob
    assert res.certificate is not None and res.certificate.feasible, res.certificate.reason
    assert not res.certificate.search["widened"]
    assert res.log[-1]["mse_val"] < max(3.0 * res.init_mse_val, 0.02)
