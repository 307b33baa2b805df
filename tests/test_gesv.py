"""go2.gesv: LAPACK's gesv called directly gives numpy.linalg's values (to rounding: numpy and
scipy each load their own OpenBLAS, whose kernels for a CPU may differ in the last bits)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from go2 import gesv

sizes = st.sampled_from([3, 6, 12, 24])


@settings(max_examples=80, deadline=None)
@given(sizes, st.integers(0, 2**32 - 1), st.integers(0, 3))
def test_solve_and_inv_are_numpys_to_rounding(n: int, seed: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n)) * 10.0 ** rng.uniform(-3, 3)
    b = rng.standard_normal(n) if k == 0 else rng.standard_normal((n, k))
    tol = 1e-13 * np.linalg.cond(A)  # two LU factorisations differ by at most ~cond(A)·eps
    x, x_np = gesv.solve(A, b), np.linalg.solve(A, b)
    assert np.max(np.abs(x - x_np)) <= tol * np.max(np.abs(x_np))
    Ai, Ai_np = gesv.inv(A), np.linalg.inv(A)
    assert np.max(np.abs(Ai - Ai_np)) <= tol * np.max(np.abs(Ai_np))
    assert np.max(np.abs(A @ x - b)) <= 1e-12 * np.linalg.norm(A, np.inf) * np.max(np.abs(x)) * n
    assert gesv.solve(A, b).shape == b.shape


def test_inputs_are_left_alone_and_singular_matrices_raise() -> None:
    rng = np.random.default_rng(0)
    A, b = rng.standard_normal((3, 3)), rng.standard_normal(3)
    A0, b0 = A.copy(), b.copy()
    gesv.solve(A, b)
    gesv.inv(A)
    np.testing.assert_array_equal(A, A0)
    np.testing.assert_array_equal(b, b0)
    for f in (gesv.inv, lambda M: gesv.solve(M, np.ones(3))):
        with pytest.raises(np.linalg.LinAlgError):
            f(np.zeros((3, 3)))
