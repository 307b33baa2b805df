"""trainer.network and trainer.admm on small synthetic problems (LQR teacher on double integrators)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.linalg
import torch

from go2.constants import CONTROL_DT, SAFETY_BOX
from trainer.admm import AdmmConfig, admm_train
from trainer.certificate import solve_certificate, transformed_operator, vbar_from_scale, zoh
from trainer.network import (
    PretrainConfig,
    TanhNet,
    TrainError,
    mse,
    output_scale,
    pretrain,
    scale_dataset,
    single_threaded_torch,
    transformed_operator_torch,
)

LOG_KEYS = {"iter", "mse_train", "mse_val", "frobenius", "rel_change", "logdet_Q1", "solver", "status", "seconds"}


def _chain(n_pairs: int, seed: int = 1):
    """n_pairs double integrators [p; v] with mixed inputs, ZOH at 500 Hz, and a DLQR teacher."""
    rng = np.random.default_rng(seed)
    n = 2 * n_pairs
    A = np.zeros((n, n))
    A[:n_pairs, n_pairs:] = np.eye(n_pairs)
    B = np.zeros((n, n_pairs))
    B[n_pairs:] = (rng.normal(size=(n_pairs, n_pairs)) + 3 * np.eye(n_pairs)) / 15.0
    Ad, Bd = zoh(A, B, CONTROL_DT)
    box = np.concatenate([np.full(n_pairs, 0.3), np.full(n_pairs, 4.0)])
    Q = np.diag(100.0 / box**2)
    R = 1e-4 * np.eye(n_pairs)
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad)
    return Ad, Bd, K, box


def _data(K: np.ndarray, box: np.ndarray, n: int, seed: int):
    rng = np.random.default_rng(seed)
    e = rng.uniform(-1, 1, size=(n, len(box))) * box * 0.3
    du = -e @ K.T
    du_scale = output_scale(du)
    x, y = scale_dataset(e, du, box, du_scale)
    return x, y, du_scale


def test_net_policy_conversion_round_trip() -> None:
    rng = np.random.default_rng(0)
    W = (rng.normal(size=(10, 12)), rng.normal(size=(10, 10)), rng.normal(size=(6, 10)))
    net = TanhNet.from_weights(W)
    for a, b in zip(W, net.weights(), strict=True):
        np.testing.assert_array_equal(a, b)
    pol = net.to_policy(du_scale=np.full(6, 3.0))
    e = rng.normal(size=12) * SAFETY_BOX
    with torch.no_grad():
        y = net(torch.from_numpy(e / SAFETY_BOX)).numpy()
    np.testing.assert_allclose(pol(e), 3.0 * y, rtol=1e-12)
    with pytest.raises(TrainError, match="shape"):
        net.set_weights((W[0][:, :5], W[1], W[2]))


def test_torch_operator_matches_numpy_and_differentiates() -> None:
    rng = np.random.default_rng(1)
    W = (rng.normal(size=(5, 4)), rng.normal(size=(5, 5)), rng.normal(size=(2, 5)))
    x_box = np.array([1.0, 2.0, 0.5, 1.0])
    s = 0.3
    Nt_np, _ = transformed_operator(W, vbar_from_scale(W[0], W[1], x_box, s))
    params = [torch.tensor(w, requires_grad=True) for w in W]
    Nt_t = transformed_operator_torch(*params, torch.from_numpy(x_box), s)
    np.testing.assert_allclose(Nt_t.detach().numpy(), Nt_np, rtol=1e-12, atol=1e-12)
    # gradients through α(W) agree with finite differences
    assert torch.autograd.gradcheck(
        lambda a, b, c: transformed_operator_torch(a, b, c, torch.from_numpy(x_box), s), tuple(params)
    )


def test_pretrain_fits_linear_teacher() -> None:
    Ad, Bd, K, box = _chain(2)
    x, y, _ = _data(K, box, 2000, seed=0)
    W, hist = pretrain(x, y, PretrainConfig(epochs=60, lr=5e-3, patience=10, seed=0))
    assert W[0].shape == (10, 4) and W[2].shape == (2, 10)
    assert hist[-1]["val_mse"] < 0.1 * hist[0]["val_mse"]
    assert {"epoch", "train_mse", "val_mse", "seconds"} <= set(hist[0])
    assert mse(W, x, y) < 0.05
    with pytest.raises(TrainError, match="epochs"):
        PretrainConfig(epochs=0)


def test_single_threaded_torch_restores_the_thread_count() -> None:
    before = torch.get_num_threads()
    with single_threaded_torch():
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    Ad, Bd, K, box = _chain(1)
    x, y, _ = _data(K, box, 200, seed=0)
    pretrain(x, y, PretrainConfig(epochs=2, seed=0))  # decorated: leaves the count as it found it
    assert torch.get_num_threads() == before


def _small_admm(n_pairs: int, n_data: int, pre_epochs: int, cfg: AdmmConfig):
    Ad, Bd, K, box = _chain(n_pairs)
    x, y, du_scale = _data(K, box, n_data, seed=0)
    n_val = n_data // 5
    init, _ = pretrain(x[n_val:], y[n_val:], PretrainConfig(epochs=pre_epochs, lr=5e-3, patience=10, seed=0))
    t0 = time.perf_counter()
    res = admm_train(Ad, Bd, x[n_val:], y[n_val:], x[:n_val], y[:n_val], init, cfg,
                     e_scale=box, du_scale=du_scale, h=box)
    return res, time.perf_counter() - t0, mse(init, x[:n_val], y[:n_val])


def test_admm_small_problem_runs() -> None:
    cfg = AdmmConfig(epochs=5, max_iter=2, min_iter=2, n_verify=2000, seed=0)
    res, seconds, init_mse = _small_admm(2, 2000, 60, cfg)
    assert res.n_iter == 2 and len(res.log) == 2
    for entry in res.log:
        assert LOG_KEYS <= set(entry)
        assert entry["status"] in ("optimal", "optimal_inaccurate")
        assert np.isfinite(entry["frobenius"]) and np.isfinite(entry["logdet_Q1"])
    assert res.init_mse_val == pytest.approx(init_mse)
    # MSE stays low: the ±10 % perturbation is recovered by Adam.
    assert res.log[-1]["mse_val"] < max(2.0 * init_mse, 0.02)
    assert 0 < res.vbar_scale <= 1
    cert = res.certificate
    assert cert is not None and cert.status  # computed; feasibility reported, not assumed
    print(
        f"\nADMM 4-state: {seconds:.1f} s total, per macro-iteration "
        f"{[round(e['seconds'], 2) for e in res.log]} s, final cert feasible={cert.feasible} "
        f"({cert.reason or 'verified'}), logdet_Q1={cert.logdet_Q1:.3f}"
    )
    if cert.feasible:
        assert cert.verified and cert.lmi_min_eig > 0


@pytest.mark.slow
def test_admm_12_state_chain() -> None:
    cfg = AdmmConfig(epochs=20, max_iter=3, min_iter=3, n_verify=4000, vbar_scale=0.25)
    res, seconds, init_mse = _small_admm(6, 4000, 100, cfg)
    assert res.n_iter == 3
    cert = res.certificate
    print(
        f"\nADMM 12-state: {seconds:.1f} s, per iteration {[round(e['seconds'], 1) for e in res.log]} s, "
        f"mse {init_mse:.2e} -> {res.log[-1]['mse_val']:.2e}, cert feasible={cert.feasible} {cert.reason}"
    )
    assert res.log[-1]["mse_val"] < max(2.0 * init_mse, 0.02)


@pytest.mark.slow
def test_certificate_12_state_timing() -> None:
    Ad, Bd, K, box = _chain(6)
    x, y, du_scale = _data(K, box, 4000, seed=0)
    W, _ = pretrain(x, y, PretrainConfig(epochs=100, lr=5e-3, patience=10, seed=0))
    pol = TanhNet.from_weights(W).to_policy(e_scale=box, du_scale=du_scale)
    t0 = time.perf_counter()
    cert = solve_certificate(Ad, Bd, pol, h=box)
    t_search = time.perf_counter() - t0
    t0 = time.perf_counter()
    one = solve_certificate(Ad, Bd, pol, h=box, scales=(cert.vbar_scale or 0.25,))
    t_one = time.perf_counter() - t0
    print(f"\n12-state certificate: search {t_search:.1f} s ({len(cert.attempts)} SDPs), one SDP {t_one:.1f} s, "
          f"feasible={cert.feasible} s={cert.vbar_scale} logdet={cert.logdet_Q1:.3f}")
    assert cert.feasible, cert.reason
    assert one.feasible == cert.feasible
