"""The force QP's compiled kernels (its q, l, u and the clipping) equal the Python loops they replace."""

from __future__ import annotations

import math

import numpy as np

from controller.force_qp import _INF, _N_ROWS, _N_X, _ROWS_PER_FOOT, _k_clip, _k_qp_vectors


def _py_vectors(g, prev, fr, stance, c, two_s, f_min, f_max):  # the former loop of ForceQP.solve
    g, prev, fr = g.tolist(), prev.tolist(), fr.tolist()
    q, lo, up, f_ref = [0.0] * _N_X, [0.0] * _N_ROWS, [0.0] * _N_ROWS, [0.0] * _N_X
    j = 0
    for leg, s in enumerate(stance.tolist()):
        if not s:
            continue
        r0, x0 = _ROWS_PER_FOOT * leg, 3 * leg
        fx, fy, fz = fr[j]
        f_ref[x0], f_ref[x0 + 1], f_ref[x0 + 2] = fx, fy, fz
        for k in range(3):
            q[x0 + k] = 2.0 * g[3 * j + k] - two_s * prev[x0 + k]
        lo[r0], up[r0] = -_INF, c * fz - fx
        lo[r0 + 1], up[r0 + 1] = -fx - c * fz, _INF
        lo[r0 + 2], up[r0 + 2] = -_INF, c * fz - fy
        lo[r0 + 3], up[r0 + 3] = -fy - c * fz, _INF
        lo[r0 + 4], up[r0 + 4] = f_min - fz, f_max - fz
        j += 1
    return [np.array(v) for v in (q, lo, up, f_ref)]


def _py_clip(f_world, delta, f_ref, stance, c, f_lo, f_hi):  # the former clipping loop
    correction = 0.0
    for leg in range(4):
        if not stance[leg]:
            continue
        fx, fy, fz = f_world[leg].tolist()
        gz = min(max(fz, f_lo), f_hi)
        lim = c * gz
        gx = min(max(fx, -lim), lim)
        gy = min(max(fy, -lim), lim)
        if gx != fx or gy != fy or gz != fz:
            correction = max(correction, abs(gx - fx), abs(gy - fy), abs(gz - fz))
            f_world[leg] = (gx, gy, gz)
            delta[leg] = f_world[leg] - f_ref[leg]
    return correction


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()  # bit for bit, signed zeros included


def test_qp_vectors_and_clipping_equal_the_python_loops() -> None:
    rng = np.random.default_rng(0)
    c = 0.6 / math.sqrt(2.0)
    for k in range(3000):
        stance = rng.random(4) < 0.7
        n = int(stance.sum())
        g = rng.normal(0, 50, 3 * n)
        prev = rng.normal(0, 5, 12)
        fr = rng.normal(0, 40, (n, 3))
        fr[:, 2] = np.abs(fr[:, 2]) * 3
        if k % 7 == 0 and n:
            fr[0] = (-0.0, 0.0, 0.0)
        q, lo, up, f_ref = (np.empty(_N_X), np.empty(_N_ROWS), np.empty(_N_ROWS), np.empty(_N_X))
        _k_qp_vectors(g, prev, fr, stance, c, 2e-3, 10.0, 250.0, _INF, q, lo, up, f_ref)
        ref = _py_vectors(g, prev, fr, stance, c, 2e-3, 10.0, 250.0)
        assert all(_same(a, b) for a, b in zip((q, lo, up, f_ref), ref, strict=True)), k

        f_ref4 = f_ref.reshape(4, 3)
        delta = rng.normal(0, 60, (4, 3))
        delta[~stance] = 0.0
        if k % 5 == 0:
            delta[0] = (-0.0, 0.0, -f_ref4[0, 2])  # lands on a bound exactly
        f_a, d_a = f_ref4 + delta, delta.copy()
        f_b, d_b = f_a.copy(), d_a.copy()
        corr_a = _k_clip(f_a, d_a, f_ref4.copy(), stance, c, 10.0, 250.0)
        corr_b = _py_clip(f_b, d_b, f_ref4.copy(), stance, c, 10.0, 250.0)
        assert corr_a == corr_b and _same(f_a, f_b) and _same(d_a, d_b), k
