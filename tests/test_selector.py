"""The selector's safety rule: the Table I box, the certified region, the per-phase latch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.balance import BalanceConfig, BalanceController
from controller.robot_model import RobotModel
from controller.selector import CertifiedRegion, NominalPlant, network_may_act, outside_box, stance_change
from go2.constants import N_E, SAFETY_BOX


@settings(max_examples=80, deadline=None)
@given(st.lists(st.floats(-2.0, 2.0), min_size=N_E, max_size=N_E))
def test_box_rule_is_the_table_i_box(frac: list[float]) -> None:
    e = np.asarray(frac) * SAFETY_BOX
    inside = bool(np.all(np.abs(e) <= SAFETY_BOX))
    assert (outside_box(e) == "") == inside
    assert (network_may_act(e, None) == "") == inside


def test_box_reason_names_the_part_and_the_bound() -> None:
    e = np.zeros(N_E)
    e[7] = -1.2  # orientation, y
    assert outside_box(e) == "orientation error -1.200 rad outside the Table I box ±1"
    e[7], e[4] = 0.0, np.nan
    assert outside_box(e) == "velocity error +nan m/s outside the Table I box ±4"


def test_certified_region_is_the_ellipsoid_in_scaled_coordinates() -> None:
    scale = SAFETY_BOX.copy()
    P = np.diag(np.full(N_E, 400.0))  # radius 0.05 in x = e / e_scale
    region = CertifiedRegion.from_certificate({"feasible": True, "P": P.tolist()}, scale)
    assert region is not None
    e = np.zeros(N_E)
    e[0] = 0.04 * scale[0]
    assert network_may_act(e, region) == ""
    e[0] = 0.06 * scale[0]
    assert "certified region" in network_may_act(e, region)
    # The same from Q1 = P^-1, and nothing from an infeasible certificate.
    q1 = CertifiedRegion.from_certificate({"feasible": True, "Q1": np.linalg.inv(P).tolist()}, scale)
    assert q1 is not None and q1.level(e) == pytest.approx(region.level(e))
    assert CertifiedRegion.from_certificate({"feasible": False, "P": P.tolist()}, scale) is None
    assert CertifiedRegion.from_certificate({"feasible": True}, scale) is None


def test_teacher_takes_over_for_the_rest_of_the_two_leg_phase() -> None:
    ctl = BalanceController(BalanceConfig(), RobotModel(), networks={}, regions={"rflh": None})
    inside, outside = np.zeros(N_E), np.zeros(N_E)
    feet, R, mass = np.array([[0.2, -0.15, 0.0], [-0.2, 0.15, 0.0]]), np.eye(3), 15.2  # no plant stored: not checked
    outside[10] = 6.0  # body rate beyond ±5 rad/s
    assert ctl._select("rflh", inside, feet, R, mass) == "" and ctl.mem.selector_why == ""
    why = ctl._select("rflh", outside, feet, R, mass)
    assert why.startswith("teacher for the rest of this two-leg phase: body rate error")
    # Back inside: still the teacher in this phase, and the decision is not repeated.
    assert ctl._select("rflh", inside, feet, R, mass) == "" and ctl.mem.selector_why != ""
    # A new two-leg phase (the other pair) lets the network act again.
    assert ctl._select("lfrh", inside, feet, R, mass) == "" and ctl.mem.selector_why == ""


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@settings(max_examples=60, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0), st.floats(-0.1, 0.1), st.floats(-0.1, 0.1))
def test_stance_change_is_the_line_difference_wherever_the_robot_stands(yaw, x, y, dx, dy) -> None:
    r = np.array([[0.207, -0.152, -0.249], [-0.181, 0.132, -0.249]])  # the shipped rflh's nominal feet
    line = NominalPlant.from_meta({"nominal_model": {"r_feet_world": r.tolist()}}).line
    assert line is not None and np.allclose(line, r[1, :2] - r[0, :2])
    feet = r.copy()
    feet[1, :2] += (dx, dy)  # foot b moved: the line changes by exactly (dx, dy)
    R = _rot_z(yaw)
    world = feet @ R.T + np.array([x, y, 0.3])  # the same stance, turned and moved
    assert stance_change(world, R, line) == pytest.approx(np.hypot(dx, dy), abs=1e-9)


def test_network_keeps_out_of_a_phase_whose_plant_is_not_its_own() -> None:
    r = np.array([[0.207, -0.152, -0.249], [-0.181, 0.132, -0.249]])
    plant = NominalPlant.from_meta({"nominal_model": {"r_feet_world": r.tolist(), "mass": 15.2}})
    assert NominalPlant.from_meta({"nominal_model": {}}) == NominalPlant(line=None, mass_kg=None)
    ctl = BalanceController(BalanceConfig(), RobotModel(), networks={}, regions={"rflh": None}, plants={"rflh": plant})
    e, R = np.zeros(N_E), np.eye(3)
    near = r.copy()
    near[1, 0] -= 0.04  # 4 cm longer: within the default 5 cm
    assert ctl._select("rflh", e, near, R, 15.5) == "" and ctl.mem.selector_why == ""  # +2 %: within 3 %
    ctl._reset_selector(None)  # four legs between the phases
    far = r.copy()
    far[1, 0] -= 0.07  # a peg 7 cm off the nominal step
    why = ctl._select("rflh", e, far, R, 15.2)
    assert why.startswith("teacher for this two-leg phase: support line 70 mm from the network's nominal stance")
    assert ctl._select("rflh", e, far, R, 15.2) == "" and ctl.mem.selector_why != ""  # for the whole phase
    ctl._reset_selector(None)
    why = ctl._select("rflh", e, r, R, 16.2)  # an unknown 1 kg payload, as the payload estimate finds it
    assert why.startswith("teacher for this two-leg phase: estimated mass 16.20 kg, +6.6% from the network's 15.20 kg")
    # A pair without a stored plant is not checked.
    assert ctl._select("lfrh", e, far, R, 16.2) == "" and ctl.mem.selector_why == ""
    for bad in ({"max_stance_change_m": 0.0}, {"max_mass_change": -0.1}):
        with pytest.raises(Exception, match=next(iter(bad))):
            BalanceConfig(**bad)
