"""The selector's safety rule: the Table I box, the certified region, the per-phase latch."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.balance import BalanceConfig, BalanceController
from controller.robot_model import RobotModel
from controller.selector import (
    CertifiedFamily,
    CertifiedRegion,
    LyapunovWatch,
    NominalPlant,
    SelectorError,
    WatchConfig,
    network_may_act,
    outside_box,
    plant_mismatch,
    stance_change,
)
from go2.constants import CONTROL_DT, N_E, SAFETY_BOX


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


# ---- the Lyapunov watch, the certified family ------------------------------------------------


def _region(sigma: float | None = 0.5, scale: float = 0.05) -> CertifiedRegion:
    cert = {"feasible": True, "P": np.diag(np.full(N_E, 1.0 / scale**2)).tolist(), "sigma_cert_per_s": sigma}
    region = CertifiedRegion.from_certificate(cert, SAFETY_BOX.copy())
    assert region is not None
    return region


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 1.0), st.one_of(st.none(), st.floats(0.0, 5.0)),
       st.lists(st.tuples(st.floats(0.0, 1.0), st.floats(-1.0, 1.0)), min_size=1, max_size=400))
def test_watch_never_fires_on_a_certified_sequence_within_the_noise(s0, sigma, steps) -> None:
    """√V of the true state shrinking at least as certified, seen through noise of P-norm ≤ ν: no alarm."""
    region = _region(sigma)
    watch = LyapunovWatch(region, WatchConfig())
    root_beta = math.exp(-(sigma or 0.0) * CONTROL_DT)  # √β per tick
    s = s0
    for shrink, noise in steps:
        s_hat = max(s + noise * watch.nu, 0.0)
        assert watch.step(s_hat**2) == ""
        s *= shrink * root_beta


def test_watch_fires_on_growth_well_before_the_region_edge() -> None:
    region = _region(sigma=0.85)
    watch = LyapunovWatch(region, WatchConfig())
    s, why, k = 0.02, "", 0
    while not why:
        why = watch.step(s**2)
        s *= math.exp(3.0 * CONTROL_DT)  # a mode growing e-fold in 0.33 s (an uncontrolled diagonal)
        k += 1
        assert s < 1.0, "the watch did not fire before the region's edge"
    assert why.startswith("V grew beyond its certificate")
    assert s < 0.3 and k * CONTROL_DT < 1.2  # most of the way from 0.02 to the edge left for the teacher


def test_watch_ignores_a_single_noise_spike_but_not_a_persistent_rise() -> None:
    watch = LyapunovWatch(_region(), WatchConfig(persist_ticks=5))
    for _ in range(300):
        assert watch.step(0.01**2) == ""
    assert watch.step(0.9**2) == ""  # one spike
    assert all(watch.step(0.01**2) == "" for _ in range(10))
    whys = [watch.step(0.5**2) for _ in range(5)]
    assert whys[:4] == [""] * 4 and whys[4].startswith("V grew beyond its certificate")


def test_certificate_fields_are_checked() -> None:
    P = np.eye(N_E)
    assert _region(None).sigma_per_s is None and _region(0.25).sigma_per_s == 0.25
    for bad, field in (({"P": (-P).tolist()}, "positive definite"), ({"sigma_cert_per_s": -1.0}, "sigma_cert_per_s"),
                       ({"sigma_cert_per_s": "fast"}, "sigma_cert_per_s")):
        with pytest.raises(SelectorError, match=field):
            CertifiedRegion.from_certificate({"feasible": True, "P": P.tolist(), **bad}, SAFETY_BOX)
    with pytest.raises(SelectorError, match="window_ticks"):
        WatchConfig(window_ticks=0)


def test_selector_hands_over_when_v_grows_inside_the_region() -> None:
    region = _region(sigma=0.85)
    ctl = BalanceController(BalanceConfig(), RobotModel(), networks={}, regions={"rflh": region})
    feet, R, mass = np.array([[0.2, -0.15, 0.0], [-0.2, 0.15, 0.0]]), np.eye(3), 15.2
    e, why, k = np.zeros(N_E), "", 0
    e[0] = 1e-3 * SAFETY_BOX[0]  # x = 1e-3: √V = 0.02
    while not why and k < 2000:
        why = ctl._select("rflh", e, feet, R, mass)
        e *= math.exp(3.0 * CONTROL_DT)
        k += 1
    assert why.startswith("teacher for the rest of this two-leg phase: V grew beyond its certificate")
    assert region.level(e) < 1.0  # still inside the region: the watch, not the region, handed over
    ctl._reset_selector(None)
    assert ctl.mem.selector_watch is None
    ctl._select("rflh", np.zeros(N_E), feet, R, mass)
    assert ctl.mem.selector_watch is not None and ctl.mem.selector_why == ""  # a fresh watch per phase


FAMILY = {"support_line_offset_m": 0.10, "added_mass_kg": [0.0, 2.0], "com_offset_m": 0.05}


def test_certified_family_replaces_the_nominal_tolerance() -> None:
    r = np.array([[0.207, -0.152, -0.249], [-0.181, 0.132, -0.249]])
    plant = NominalPlant.from_meta({"nominal_model": {"r_feet_world": r.tolist(), "mass": 15.2}})
    fam = CertifiedFamily.from_meta({"certified_family": FAMILY})
    assert fam == CertifiedFamily(0.10, (0.0, 2.0), 0.05) and CertifiedFamily.from_meta({}) is None
    R = np.eye(3)
    far = r.copy()
    far[1, 0] -= 0.08  # 8 cm: outside the nominal 5 cm, inside the family's 10 cm
    assert "the nominal tolerance" in plant_mismatch(plant, far, R, 15.2, 0.05, 0.03)
    assert plant_mismatch(plant, far, R, 15.2, 0.05, 0.03).startswith("support line 80 mm")
    assert plant_mismatch(plant, far, R, 16.2, 0.05, 0.03, fam, np.zeros(2)) == ""  # +1 kg, 8 cm: in the family
    farther = r.copy()
    farther[1, 0] -= 0.12
    assert "the certified family" in plant_mismatch(plant, farther, R, 15.2, 0.05, 0.03, fam)
    assert "outside the certified family" in plant_mismatch(plant, r, R, 17.6, 0.05, 0.03, fam)  # +2.4 kg
    assert plant_mismatch(plant, r, R, 15.0, 0.05, 0.03, fam) == ""  # −0.2 kg: the estimate's own error
    # 2 kg at 5 cm moves the CoM by 2 × 0.05 / 17.2 = 5.8 mm; 12 mm is beyond the family.
    assert plant_mismatch(plant, r, R, 17.2, 0.05, 0.03, fam, np.array([0.0058, 0.0])) == ""
    assert "CoM offset" in plant_mismatch(plant, r, R, 17.2, 0.05, 0.03, fam, np.array([0.012, 0.0]))
    assert "CoM offset" in plant_mismatch(plant, r, R, 15.2, 0.05, 0.03, fam, np.array([0.0, 0.006]))  # no payload
    for bad in ({"support_line_offset_m": 0.1}, {**FAMILY, "added_mass_kg": [2.0, 0.0]}, [1, 2]):
        with pytest.raises(SelectorError, match="certified_family"):
            CertifiedFamily.from_meta({"certified_family": bad})


def test_load_log_says_which_plant_rule_is_in_force() -> None:
    from controller.core import _selector_checks

    plant = NominalPlant(line=np.array([-0.4, 0.3]), mass_kg=15.2)
    fam = CertifiedFamily(0.10, (0.0, 2.0), 0.05)
    with_family = _selector_checks(_region(0.85), plant, fam)
    assert "plant rule: the certified family (support line within 100 mm" in with_family
    assert "its Lyapunov decrease" in with_family and "σ = 0.85 1/s" in with_family
    nominal = _selector_checks(None, plant, None)
    assert "plant rule: the nominal tolerance" in nominal and "no certified region" in nominal
