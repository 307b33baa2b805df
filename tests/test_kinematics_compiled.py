"""The compiled leg kinematics (go2/kinematics.py kernels) against the Python code they replace."""

from __future__ import annotations

import numpy as np
import pytest

from go2.constants import HOME_Q, JOINT_RANGE
from go2.kinematics import (
    KinematicsError,
    _feet_eval,
    _feet_eval_reference,
    _leg_ik_reference,
    feet_kinematics_base,
    leg_ik,
)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.tobytes() == b.tobytes()  # bit for bit


def test_feet_positions_and_jacobians_equal_the_python_code() -> None:
    rng = np.random.default_rng(0)
    for k in range(3000):
        if k % 3 == 0:
            q = rng.uniform(JOINT_RANGE[:, 0], JOINT_RANGE[:, 1])
        elif k % 3 == 1:
            q = HOME_Q + rng.normal(0.0, 0.05, 12)
        else:
            q = rng.normal(0.0, 10.0, 12)  # far outside the ranges: the trig still agrees
        p, J = _feet_eval(q)
        p_ref, J_ref = _feet_eval_reference(q)
        assert _same(p, p_ref) and _same(J, J_ref), k
    p, J = feet_kinematics_base(np.asarray(HOME_Q[::-1])[::-1])  # a non-contiguous view
    assert _same(p, _feet_eval_reference(HOME_Q)[0]) and _same(J, _feet_eval_reference(HOME_Q)[1])


def _ik_both(leg: int, target: np.ndarray, guess: np.ndarray | None) -> tuple[object, object]:
    out = []
    for f in (leg_ik, _leg_ik_reference):
        try:
            out.append(f(leg, target, q_guess=guess))
        except KinematicsError as exc:
            out.append(str(exc))
    return out[0], out[1]


def test_leg_ik_equals_the_python_code() -> None:
    rng = np.random.default_rng(1)
    n_solved = n_failed = 0
    for k in range(6000):
        leg = int(rng.integers(4))
        q = rng.uniform(JOINT_RANGE[3 * leg : 3 * leg + 3, 0], JOINT_RANGE[3 * leg : 3 * leg + 3, 1])
        target = _feet_eval_reference(np.tile(q, 4))[0][leg] + rng.normal(0.0, 0.05 if k % 2 else 0.0005, 3)
        if k % 17 == 0:
            target = rng.normal(0.0, 0.6, 3)  # mostly out of reach
        if k % 101 == 0:
            target[k % 3] = np.nan
        guess = None if k % 5 == 0 else q + rng.normal(0.0, 0.3, 3)
        got, ref = _ik_both(leg, target, guess)
        if isinstance(ref, str):
            assert got == ref, k
            n_failed += 1
        else:
            assert isinstance(got, np.ndarray) and _same(got, ref), k
            n_solved += 1
    assert n_solved > 4000 and n_failed > 200


def test_leg_ik_still_checks_the_leg() -> None:
    with pytest.raises(KinematicsError, match="leg"):
        leg_ik(4, np.zeros(3))
