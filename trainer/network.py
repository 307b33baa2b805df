"""The 12-10-10-6 bias-free tanh network in torch (float64), MSE pre-training, and the torch
version of the loop-transformed operator Ñ(W) that the ADMM weight step differentiates.

Coordinates are those of ``controller.nn_policy``: inputs x = e / e_scale, targets
y = δu / du_scale. ``output_scale`` is the one place that decides du_scale.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from controller.nn_policy import N_HIDDEN, TanhPolicy
from go2.constants import N_DU, N_E
from trainer.certificate import V_BAR_MIN

Weights = tuple[np.ndarray, np.ndarray, np.ndarray]
DU_SCALE_FLOOR_N = 1.0


class TrainError(Exception):
    """Bad training input or configuration (one line: field, value, what is allowed)."""


class TanhNet(nn.Module):
    """u = W3 tanh(W2 tanh(W1 x)), bias-free, float64."""

    def __init__(self, n_x: int = N_E, n1: int = N_HIDDEN, n2: int = N_HIDDEN, n_u: int = N_DU) -> None:
        super().__init__()
        self.l1 = nn.Linear(n_x, n1, bias=False, dtype=torch.float64)
        self.l2 = nn.Linear(n1, n2, bias=False, dtype=torch.float64)
        self.l3 = nn.Linear(n2, n_u, bias=False, dtype=torch.float64)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.l3(torch.tanh(self.l2(torch.tanh(self.l1(x)))))

    @classmethod
    def from_weights(cls, weights: Weights) -> TanhNet:
        W1, W2, W3 = (np.asarray(w, dtype=np.float64) for w in weights)
        net = cls(W1.shape[1], W1.shape[0], W2.shape[0], W3.shape[0])
        net.set_weights((W1, W2, W3))
        return net

    def set_weights(self, weights: Weights) -> None:
        with torch.no_grad():
            for layer, w in zip((self.l1, self.l2, self.l3), weights, strict=True):
                w = np.asarray(w, dtype=np.float64)
                if tuple(layer.weight.shape) != w.shape:
                    raise TrainError(f"weights: shape {w.shape}, expected {tuple(layer.weight.shape)}")
                layer.weight.copy_(torch.from_numpy(w.copy()))

    def weights(self) -> Weights:
        """(W1, W2, W3) as float64 numpy copies."""
        return tuple(layer.weight.detach().cpu().numpy().astype(np.float64).copy()  # type: ignore[return-value]
                     for layer in (self.l1, self.l2, self.l3))

    def to_policy(self, e_scale: np.ndarray | None = None, du_scale: np.ndarray | None = None) -> TanhPolicy:
        return TanhPolicy(*self.weights(), e_scale=e_scale, du_scale=du_scale)


def output_scale(du: np.ndarray) -> np.ndarray:
    """du_scale [N]: per-component RMS of the teacher's δu (N, n_u), floored at 1 N."""
    du = np.asarray(du, dtype=np.float64)
    if du.ndim != 2 or len(du) == 0:
        raise TrainError(f"du: shape {du.shape}, expected (N, n_u) with N > 0")
    return np.maximum(np.sqrt(np.mean(du**2, axis=0)), DU_SCALE_FLOOR_N)


def scale_dataset(
    e: np.ndarray, du: np.ndarray, e_scale: np.ndarray, du_scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Physical (e, δu) -> network coordinates (x = e / e_scale, y = δu / du_scale)."""
    return np.asarray(e, dtype=np.float64) / e_scale, np.asarray(du, dtype=np.float64) / du_scale


@dataclass(frozen=True)
class PretrainConfig:
    """MSE pre-training. epochs: max passes; patience: epochs without held-out improvement."""

    epochs: int = 2000
    lr: float = 1e-3
    batch_size: int = 512
    val_fraction: float = 0.1
    patience: int = 50
    min_delta: float = 0.0
    seed: int = 0
    progress: bool = False

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise TrainError(f"epochs: {self.epochs}, expected >= 1")
        if not self.lr > 0:
            raise TrainError(f"lr: {self.lr}, expected > 0")
        if self.batch_size < 1:
            raise TrainError(f"batch_size: {self.batch_size}, expected >= 1")
        if not 0.0 < self.val_fraction < 1.0:
            raise TrainError(f"val_fraction: {self.val_fraction}, expected in (0, 1)")
        if self.patience < 1:
            raise TrainError(f"patience: {self.patience}, expected >= 1")


def _check_xy(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y) or len(x) < 2:
        raise TrainError(f"x, y: shapes {x.shape}, {y.shape}, expected (N, n_x), (N, n_u) with N >= 2")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise TrainError("x, y: hold NaN or inf, expected finite values")
    return x, y


def _progress(enabled: bool, total: int, description: str):
    if not enabled:
        return None
    from rich.progress import Progress

    prog = Progress()
    prog.start()
    return prog, prog.add_task(description, total=total)


@contextlib.contextmanager
def single_threaded_torch() -> Iterator[None]:
    """torch on one intra-op thread inside the block, its previous count restored after.

    Why, around the Adam loops (``pretrain``, ``trainer.admm.admm_train``): their tensors are
    512-sample batches through 10-wide layers, too small for a second thread to help, and with the
    other core of the 2-core bench host busy each of torch's parallel BLAS calls waits for a
    descheduled thread: 10 ADMM epochs over 2000 samples took a median 2.0–3.3 s (up to 16 s) on
    two threads and 0.075 s on one. The weights come out bit-identical.
    """
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@single_threaded_torch()
def pretrain(
    x: np.ndarray,
    y: np.ndarray,
    cfg: PretrainConfig,
    init: Weights | None = None,
) -> tuple[Weights, list[dict]]:
    """Adam on the MSE of net(x) vs y (network coordinates), early stopping on a held-out split.

    Returns the best-on-held-out weights and the history [{"epoch", "train_mse", "val_mse", "seconds"}].
    """
    x, y = _check_xy(x, y)
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    net = TanhNet(x.shape[1], N_HIDDEN, N_HIDDEN, y.shape[1]) if init is None else TanhNet.from_weights(init)
    n_val = max(1, int(round(cfg.val_fraction * len(x))))
    perm = torch.randperm(len(x), generator=gen)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    x_val, y_val = xt[perm[:n_val]], yt[perm[:n_val]]
    x_tr, y_tr = xt[perm[n_val:]], yt[perm[n_val:]]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    best_val, best_w, since = math.inf, net.weights(), 0
    history: list[dict] = []
    bar = _progress(cfg.progress, cfg.epochs, "pre-training")
    t0 = time.perf_counter()
    try:
        for epoch in range(cfg.epochs):
            order = torch.randperm(len(x_tr), generator=gen)
            total = 0.0
            for i in range(0, len(order), cfg.batch_size):
                idx = order[i : i + cfg.batch_size]
                opt.zero_grad()
                loss = torch.mean((net(x_tr[idx]) - y_tr[idx]) ** 2)
                loss.backward()
                opt.step()
                total += float(loss.detach()) * len(idx)
            with torch.no_grad():
                val = float(torch.mean((net(x_val) - y_val) ** 2))
            history.append(
                {
                    "epoch": epoch,
                    "train_mse": total / len(x_tr),
                    "val_mse": val,
                    "seconds": time.perf_counter() - t0,
                }
            )
            if bar is not None:
                bar[0].update(bar[1], advance=1, description=f"pre-training val {val:.3e}")
            if val < best_val - cfg.min_delta:
                best_val, best_w, since = val, net.weights(), 0
            else:
                since += 1
                if since >= cfg.patience:
                    break
    finally:
        if bar is not None:
            bar[0].stop()
    return best_w, history


def mse(weights: Weights, x: np.ndarray, y: np.ndarray) -> float:
    """Mean squared error of the network with ``weights`` on (x, y) (numpy)."""
    W1, W2, W3 = weights
    pred = np.tanh(np.tanh(np.asarray(x) @ W1.T) @ W2.T) @ W3.T
    return float(np.mean((pred - np.asarray(y)) ** 2))


def tied_operator_torch(
    W1: torch.Tensor, W2: torch.Tensor, W3: torch.Tensor, x_box: torch.Tensor, s1: float, s2: float
) -> torch.Tensor:
    """Ñ(W) with the layer-tied sector bounds of ``trainer.roa.sectors`` (differentiable): v̄1 =
    s1·|W1| x_box, g = W2 C1 W1, v̄2 = s2·|g| x_box + |W2| (r1 ⊙ v̄1), α = tanh(v̄)/v̄; then the
    loop transformation of ``trainer.certificate.loop_transform``. Same maths as the numpy path
    (``tests/test_roa.py`` compares them)."""

    def alpha_of(v: torch.Tensor) -> torch.Tensor:
        small = v < 1e-4
        safe = torch.where(small, torch.ones_like(v), v)
        return torch.where(small, 1.0 - v**2 / 3.0 + 2.0 * v**4 / 15.0, torch.tanh(safe) / safe)

    n1, n_x = W1.shape
    n2 = W2.shape[0]
    n_u = W3.shape[0]
    n_phi = n1 + n2
    dt = W1.dtype
    v1 = torch.clamp(s1 * (W1.abs() @ x_box), min=V_BAR_MIN)
    a1 = alpha_of(v1)
    g = W2 @ (((1.0 + a1) / 2.0)[:, None] * W1)
    v2 = torch.clamp(s2 * (g.abs() @ x_box), min=V_BAR_MIN) + W2.abs() @ (((1.0 - a1) / 2.0) * v1)
    alpha = torch.cat([a1, alpha_of(v2)])
    sp = (alpha + 1.0) / 2.0
    sm = (1.0 - alpha) / 2.0
    N_vx = torch.cat([W1, torch.zeros((n2, n_x), dtype=dt)], dim=0)
    top = torch.zeros((n1, n_phi), dtype=dt)
    bottom = torch.cat([W2, torch.zeros((n2, n2), dtype=dt)], dim=1)
    N_vw = torch.cat([top, bottom], dim=0)
    N_uw = torch.cat([torch.zeros((n_u, n1), dtype=dt), W3], dim=1)
    M = torch.eye(n_phi, dtype=dt) - N_vw * sp[None, :]
    Nt_vx = torch.linalg.solve(M, N_vx)
    Nt_vw = torch.linalg.solve(M, N_vw * sm[None, :])
    Nt_ux = (N_uw * sp[None, :]) @ Nt_vx
    Nt_uw = N_uw * sm[None, :] + (N_uw * sp[None, :]) @ Nt_vw
    return torch.cat([torch.cat([Nt_ux, Nt_uw], dim=1), torch.cat([Nt_vx, Nt_vw], dim=1)], dim=0)
