"""Small dense solves of the control tick: LAPACK's gesv called directly.

``numpy.linalg.solve`` and ``numpy.linalg.inv`` run LAPACK's gesv (LU with partial pivoting)
inside a Python wrapper (type checks, an ``errstate`` context) that costs 8-25 µs a call, far more
than the solve itself for the 3 × 3 to 24 × 24 systems the controller and the estimator solve
every tick. These functions call the same routine through ``scipy.linalg.lapack`` (~2 µs): same
algorithm, the same values to rounding (numpy and scipy each load their own OpenBLAS; where their
kernels for the CPU agree, bit for bit), and ``numpy.linalg.LinAlgError`` for a singular matrix as
numpy raises. Results are fresh arrays; the inputs are not changed (gesv works on copies).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack

#: Identity right-hand sides by size, for inv (gesv copies its right-hand side: overwrite_b=0).
_EYE: dict[int, np.ndarray] = {}


def solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with A x = b: A (n, n), b (n,) or (n, k); x has b's shape (numpy.linalg.solve's result)."""
    _, _, x, info = lapack.dgesv(A, b)
    if info != 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return x


def inv(A: np.ndarray) -> np.ndarray:
    """A⁻¹ (n, n) (numpy.linalg.inv's values), returned in Fortran order."""
    n = A.shape[0]
    eye = _EYE.get(n)
    if eye is None:
        eye = _EYE[n] = np.eye(n)
        eye.flags.writeable = False  # shared between calls
    _, _, A_inv, info = lapack.dgesv(A, eye)
    if info != 0:
        raise np.linalg.LinAlgError("Singular matrix")
    return A_inv


__all__ = ["inv", "solve"]
