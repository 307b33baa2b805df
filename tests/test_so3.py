"""Properties of controller.so3 on random rotations (group axioms, inverses, first-order checks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.so3 import exp_so3, hat, log_so3, quat_to_rot, rot_error, rot_to_quat, vee, yaw_rot

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)


@st.composite
def rotvec(draw: st.DrawFn, max_angle: float = math.pi - 1e-3) -> np.ndarray:
    """Rotation vector with angle in [0, max_angle]."""
    axis = np.array(draw(st.tuples(finite, finite, finite)))
    n = np.linalg.norm(axis)
    if n < 1e-3:
        axis, n = np.array([0.0, 0.0, 1.0]), 1.0
    angle = draw(st.floats(0.0, max_angle))
    return axis / n * angle


@st.composite
def rotation(draw: st.DrawFn) -> np.ndarray:
    q = np.array(draw(st.tuples(finite, finite, finite, finite)))
    if np.linalg.norm(q) < 1e-2:
        q = np.array([1.0, 0.0, 0.0, 0.0])
    return quat_to_rot(q)


def _is_rotation(R: np.ndarray, tol: float = 1e-12) -> bool:
    return bool(np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1.0) < tol)


@settings(max_examples=60, deadline=None)
@given(vec3, vec3)
def test_hat_vee_inverse_and_cross(v: np.ndarray, w: np.ndarray) -> None:
    np.testing.assert_allclose(vee(hat(v)), v, atol=0)
    np.testing.assert_allclose(hat(v) @ w, np.cross(v, w), atol=1e-15)
    np.testing.assert_allclose(hat(v), -hat(v).T, atol=0)


@settings(max_examples=60, deadline=None)
@given(rotvec())
def test_exp_log_inverse(w: np.ndarray) -> None:
    R = exp_so3(w)
    assert _is_rotation(R)
    np.testing.assert_allclose(log_so3(R), w, atol=1e-9)
    np.testing.assert_allclose(exp_so3(log_so3(R)), R, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(rotation())
def test_log_exp_inverse_on_rotations(R: np.ndarray) -> None:
    w = log_so3(R)
    assert np.linalg.norm(w) <= math.pi + 1e-12
    np.testing.assert_allclose(exp_so3(w), R, atol=1e-9)


def test_log_near_pi_and_identity() -> None:
    for axis in (np.array([1.0, 0.0, 0.0]), np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25)):
        for angle in (math.pi, math.pi - 1e-5, 1e-9, 0.0):
            R = exp_so3(axis * angle)
            np.testing.assert_allclose(exp_so3(log_so3(R)), R, atol=1e-9)
            assert abs(np.linalg.norm(log_so3(R)) - angle) < 1e-6


def test_log_is_accurate_on_both_sides_of_the_near_pi_branch() -> None:
    # Regression: θ from acos alone gave a 2.8e-9 error at θ = π − 1e-3 (hypothesis found it).
    rng = np.random.default_rng(0)
    for angle in (math.pi - 2e-3, math.pi - 1e-3 - 1e-12, math.pi - 1e-3, math.pi - 1e-3 + 1e-12):
        for _ in range(2000):
            axis = rng.uniform(-1.0, 1.0, 3)
            w = axis / np.linalg.norm(axis) * angle
            np.testing.assert_allclose(log_so3(exp_so3(w)), w, rtol=0, atol=1e-11)


@settings(max_examples=60, deadline=None)
@given(rotation())
def test_quat_rot_round_trip(R: np.ndarray) -> None:
    assert _is_rotation(R)
    q = rot_to_quat(R)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[0] >= 0.0
    np.testing.assert_allclose(quat_to_rot(q), R, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(rotvec())
def test_quat_matches_axis_angle(w: np.ndarray) -> None:
    theta = np.linalg.norm(w)
    q = np.concatenate([[math.cos(theta / 2)], math.sin(theta / 2) * (w / theta if theta > 0 else w)])
    np.testing.assert_allclose(quat_to_rot(q), exp_so3(w), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(rotation(), rotvec(max_angle=0.05))
def test_rot_error_matches_log_for_small_angles(R_d: np.ndarray, w: np.ndarray) -> None:
    R = R_d @ exp_so3(w)
    e_R = rot_error(R, R_d)
    # ½(E − Eᵀ)^∨ = sin θ · axis: agrees with log to third order in the angle.
    np.testing.assert_allclose(e_R, log_so3(R_d.T @ R), atol=np.linalg.norm(w) ** 3 / 6 + 1e-12)
    theta = np.linalg.norm(w)
    np.testing.assert_allclose(e_R, math.sin(theta) * w / max(theta, 1e-300), atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(rotation(), vec3)
def test_rot_error_first_order(R_d: np.ndarray, d: np.ndarray) -> None:
    """e_R(R_d exp(ε d)) = ε d + O(ε²): central difference gives d."""
    eps = 1e-6
    deriv = (rot_error(R_d @ exp_so3(eps * d), R_d) - rot_error(R_d @ exp_so3(-eps * d), R_d)) / (2 * eps)
    np.testing.assert_allclose(deriv, d, atol=1e-8)
    np.testing.assert_allclose(rot_error(R_d, R_d), np.zeros(3), atol=1e-15)


def test_yaw_rot() -> None:
    R = yaw_rot(0.7)
    assert _is_rotation(R)
    np.testing.assert_allclose(R, exp_so3(np.array([0.0, 0.0, 0.7])), atol=1e-15)
    np.testing.assert_allclose(R @ np.array([1.0, 0.0, 0.0]), [math.cos(0.7), math.sin(0.7), 0.0])


def test_quat_to_rot_rejects_zero() -> None:
    with pytest.raises(ValueError, match="q_wxyz"):
        quat_to_rot(np.zeros(4))
