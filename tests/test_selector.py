"""The selector's safety rule: the Table I box, the certified region, the per-phase latch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.balance import BalanceConfig, BalanceController
from controller.robot_model import RobotModel
from controller.selector import CertifiedRegion, network_may_act, outside_box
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
    outside[10] = 6.0  # body rate beyond ±5 rad/s
    assert ctl._select("rflh", inside) == "" and ctl.mem.selector_why == ""
    why = ctl._select("rflh", outside)
    assert why.startswith("teacher for the rest of this two-leg phase: body rate error")
    # Back inside: still the teacher in this phase, and the decision is not repeated.
    assert ctl._select("rflh", inside) == "" and ctl.mem.selector_why != ""
    # A new two-leg phase (the other pair) lets the network act again.
    assert ctl._select("lfrh", inside) == "" and ctl.mem.selector_why == ""
