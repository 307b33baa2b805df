"""trainer.network on small synthetic problems (LQR teacher on double integrators); ADMM is in test_roa.py."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from go2.constants import CONTROL_DT, SAFETY_BOX
from trainer.certificate import zoh
from trainer.network import (
    PretrainConfig,
    TanhNet,
    TrainError,
    mse,
    output_scale,
    pretrain,
    scale_dataset,
    single_threaded_torch,
)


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


