"""SO(3) helpers for the VBL-QP teacher: hat/vee, exp/log, quaternions, attitude error.

Conventions: rotation matrices map body to world (``R_world_base``); quaternions are
``(w, x, y, z)`` with ``w >= 0`` on output; rotation vectors are axis·angle [rad].
All functions are pure and allocate only their (small) results.
"""

from __future__ import annotations

import math

import numpy as np

_SMALL_ANGLE = 1e-6  # [rad] below this the Taylor series replaces the closed forms


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix [v]^ (3, 3) such that ``hat(v) @ w == cross(v, w)``."""
    x, y, z = float(v[0]), float(v[1]), float(v[2])
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def vee(M: np.ndarray) -> np.ndarray:
    """Inverse of :func:`hat`: (3,) from the skew part of a 3×3 matrix."""
    return np.array([M[2, 1], M[0, 2], M[1, 0]], dtype=float)


def quat_to_rot(q_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a quaternion (w, x, y, z); the quaternion is normalised first."""
    w, x, y, z = (float(c) for c in q_wxyz)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 1e-12:
        raise ValueError(f"q_wxyz: norm {n:.3g} is not a rotation (needs a non-zero, finite quaternion)")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
            [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
            [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method)."""
    m00, m11, m22 = float(R[0, 0]), float(R[1, 1]), float(R[2, 2])
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = (0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        q = ((R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
        q = ((R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
        q = ((R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s)
    out = np.array(q, dtype=float)
    out /= np.linalg.norm(out)
    if out[0] < 0.0:
        out = -out
    return out


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation matrix exp([w]^) of a rotation vector w [rad] (Rodrigues)."""
    theta = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
    K = hat(w)
    if theta < _SMALL_ANGLE:
        a, b = 1.0 - theta * theta / 6.0, 0.5 - theta * theta / 24.0
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / (theta * theta)
    return np.eye(3) + a * K + b * (K @ K)


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad], |·| <= π, with ``exp_so3(log_so3(R)) == R``.

    θ comes from ``atan2(sin θ, cos θ)`` with both parts read off R, not from ``acos`` of the
    trace alone: near π, θ/(2 sin θ) amplifies an error in θ by ~1/sin²θ, and acos's rounding
    there (1e-12 at θ = π − 1e-3) became a 3e-9 error in the result.
    """
    cos_t = 0.5 * (float(R[0, 0] + R[1, 1] + R[2, 2]) - 1.0)
    skew = vee(R - R.T)  # = 2 sin(θ) axis
    two_sin = math.sqrt(float(skew @ skew))
    theta = math.atan2(0.5 * two_sin, cos_t)
    if theta < _SMALL_ANGLE:
        return 0.5 * (1.0 + theta * theta / 6.0) * skew
    if theta < math.pi - 1e-3:
        return (theta / two_sin) * skew
    # Near π sin θ vanishes: take the axis from the symmetric part, its sign from the skew part.
    q = rot_to_quat(R)
    axis = q[1:]
    n = np.linalg.norm(axis)
    axis = axis / n
    theta = 2.0 * math.atan2(n, q[0])
    return theta * axis


def rot_error(R: np.ndarray, R_d: np.ndarray) -> np.ndarray:
    """Attitude error e_R = ½ (R_dᵀR − RᵀR_d)^∨ (3,), ≈ log(R_dᵀR) for small errors [rad]."""
    E = R_d.T @ R
    return 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])


def yaw_rot(yaw: float) -> np.ndarray:
    """Rotation (3, 3) about world z by ``yaw`` [rad]."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
