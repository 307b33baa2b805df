"""The selector in closed loop (lockstep balance runs, simulator and controller as two processes).

* A network whose last layer is zeroed (δu = 0) under a feasible certificate: the selector's
  Lyapunov watch hands over to the teacher, the robot does not fall, the report says so.
* The shipped networks with the certificates their files store: the share of two-leg ticks the
  network balanced and the share of them inside its certified region. The test reads the
  certificate from the file, so it checks the infeasible case (no region: the box alone) today and
  the certified one once the retrained networks ship.

The feasible certificate of the first test is built by ``tests/selector_models.py`` (the teacher's
LQR loop Lyapunov matrix; it certifies the teacher's linear loop, not the network).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from selector_models import SHIPPED, write_models

from controller.nn_policy import load_model
from go2.mcaplog import read_topics
from tools import metrics as M

REPO = Path(__file__).resolve().parents[1]

# 12 s of the balance scenario: stand-up, settle, shift, lift, then ~4 s on the rflh diagonal.
SHORT_S = 12.0


def _run(out: Path, duration: float, models: Path | None = None) -> dict:
    cmd = [sys.executable, "-m", "tools.cli", "run", "--scenario", "balance", "--policy", "nn", "--duration",
           str(duration), "--out", str(out), "--json"]
    if models is not None:
        cmd += ["--models", str(models)]
    # A loaded 2-core host ran lockstep at 0.06-0.12× real time.
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120 + 30 * duration)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    return json.loads((out / "report.json").read_text())


def _selector(out: Path) -> list[dict]:
    return [m for _, m in read_topics(out / "run.mcap", ["/selector"])["/selector"]]


def _sources(out: Path) -> tuple[np.ndarray, list[str], list[str]]:
    logs = read_topics(out / "run.mcap", ["/du", "/reference"])
    return (np.array([t for t, _ in logs["/du"]]), [m["source"] for _, m in logs["/du"]],
            [m["pair"] for _, m in logs["/reference"]])


def _check_zeroed_network(out: Path, rep: dict, reasons: tuple[str, ...] = ("V grew beyond its certificate",),
                          truth_min: float = 0.99) -> None:
    assert not rep["fell"], rep["fell_reason"]
    teacher = [m for m in _selector(out) if m["event"] == "teacher"]
    phases = rep["two_leg_phases"]
    assert phases >= 1 and len(teacher) == phases  # the teacher took over in every two-leg phase
    assert all(any(r in m["why"] for r in reasons) for m in teacher), teacher
    # the report lists the same hand-overs (the push sweep reads them from there)
    assert [(h["t"], h["pair"], h["why"]) for h in rep["selector_handoffs"]] == [
        (round(m["t"], 4), m["pair"], m["why"]) for m in teacher]
    assert rep["network_phases"] == 0  # no phase ran to its end under the zeroed network
    t, src, pairs = _sources(out)
    for m in teacher:  # the network acted a while first (the watch is not a blanket refusal), then never again
        mine = np.array([p == m["pair"] for p in pairs])
        nn = mine & (np.array(src) == "nn")
        assert nn.sum() >= 100, f"{m['pair']}: the network acted only {nn.sum()} ticks before the hand-over"
        assert t[nn].max() < m["t"] and not (nn & (t >= m["t"])).any()
    assert 0.0 < rep["network_tick_share_two_leg"] < 1.0
    assert rep["network_ticks_in_region_share"] == 1.0  # it left before its error left the region
    # and so did the true error, up to the estimator's error near the region's edge
    assert rep["network_ticks_in_region_share_truth"] >= truth_min


@pytest.mark.timeout(600)
def test_zeroed_last_layer_gives_way_to_the_teacher_short(tmp_path: Path) -> None:
    models = write_models(tmp_path / "models", zero_w3=True)
    out = tmp_path / "run"
    _check_zeroed_network(out, _run(out, SHORT_S, models))


@pytest.mark.timeout(600)
def test_zeroed_last_layer_under_its_real_certificate_gives_way_to_the_teacher(tmp_path: Path) -> None:
    """The shipped network's own certificate (its region and decay rate), last layer zeroed: the
    selector hands over (the error leaves the region or V grows, whichever comes first)."""
    models = write_models(tmp_path / "models", zero_w3=True, real=True)
    out = tmp_path / "run"
    # The truth share is loose here: the zeroed network drifts out of rflh's small region (17 mm
    # across the support line) within ~0.4-1 s, so most of its ticks lie near the region's edge,
    # where the estimate's error (a few mm) decides which side ground truth is on; runs whose
    # teacher phases differ by 0.2 % in P gave 0.98 and 0.41. The hand-over itself is on the
    # estimate the selector has, and it comes before the robot is lost in every case.
    _check_zeroed_network(out, _run(out, SHORT_S, models),
                          reasons=("V grew beyond its certificate", "outside the certified region"), truth_min=0.3)


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_zeroed_last_layer_gives_way_to_the_teacher_both_pairs(tmp_path: Path) -> None:
    models = write_models(tmp_path / "models", zero_w3=True)
    out = tmp_path / "run"
    rep = _run(out, 62.0, models)
    assert rep["two_leg_phases"] == 2
    _check_zeroed_network(out, rep)


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_a_balancing_network_under_the_constructed_certificate_is_not_handed_over(tmp_path: Path) -> None:
    """The control of the zeroed-network test: the same certificate, the shipped weights."""
    models = write_models(tmp_path / "models")
    out = tmp_path / "run"
    rep = _run(out, 62.0, models)
    assert not rep["fell"] and rep["two_leg_phases"] == 2
    assert [m for m in _selector(out) if m["event"] == "teacher"] == [] and rep["selector_handoffs"] == []
    assert rep["network_phases"] == 2 and rep["network_tick_share_two_leg"] > 0.95


def _check_shipped(out: Path, rep: dict) -> None:
    assert not rep["fell"], rep["fell_reason"]
    loaded = {m["pair"]: m for m in _selector(out) if m["event"] == "loaded"}
    teacher = [m for m in _selector(out) if m["event"] == "teacher"]
    run_pairs = sorted({p for p in _sources(out)[2] if p})
    certified = {}
    for pair in run_pairs:
        _, cert, _ = load_model(SHIPPED / f"{pair}.npz")
        certified[pair] = bool(cert.get("feasible")) and cert.get("P") is not None
        if certified[pair]:
            assert "its certified region" in loaded[pair]["why"] and loaded[pair]["region"] is not None
        else:  # today's files: no region, the box alone, and the log says so
            assert "no certified region" in loaded[pair]["why"] and loaded[pair]["region"] is None
    assert rep["two_leg_phases"] >= 1
    if any(certified.values()):
        # The certified networks: they balance (almost) every two-leg tick, inside their region.
        assert rep["network_tick_share_two_leg"] >= 0.95, teacher
        assert rep["network_ticks_in_region_share"] >= 0.999
        # On ground truth the share is lower: the certified regions are a few cm wide and the
        # estimator's CoM error (a few mm, drifting) moves the true error across the edge while the
        # controller's estimate stays inside. Reported beside the estimate's share, held to a floor.
        assert rep["network_ticks_in_region_share_truth"] >= 0.5
        assert rep["network_phases"] == rep["two_leg_phases"], teacher
    else:
        # No region: the box alone. On the nominal plant the error stays deep inside the box, so the
        # network acts on every two-leg tick and there is no region to be inside of.
        assert teacher == []
        assert rep["network_ticks_in_region_share"] is None and rep["network_ticks_in_region_share_truth"] is None
        # Every two-leg tick a network may act on is its own; the rest (~0.5 % of a whole schedule)
        # are the reload ticks after a touchdown, a ramping foot's: the teacher's by design.
        assert rep["network_tick_share_two_leg"] >= 0.99
        assert rep["network_phases"] == rep["two_leg_phases"]


@pytest.mark.timeout(600)
def test_shipped_networks_balance_their_two_leg_phase_short(tmp_path: Path) -> None:
    out = tmp_path / "run"
    _check_shipped(out, _run(out, SHORT_S))


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_shipped_networks_balance_both_pairs(tmp_path: Path) -> None:
    out = tmp_path / "run"
    rep = _run(out, 62.0)
    assert rep["two_leg_phases"] == 2
    _check_shipped(out, rep)
    assert rep["com_error_to_step_target_phases"] == 2 and rep["com_error_to_step_target_max_m"] < 0.024


def test_run_refuses_models_without_the_nn_policy(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "tools.cli", "run", "--policy", "vbl", "--models", str(tmp_path), "--duration", "1"]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert res.returncode != 0 and "--models" in res.stdout + res.stderr


# ---- the report's phase and region figures, on synthetic logs ---------------------------------


def test_network_phase_stats_count_the_phases_the_network_finished() -> None:
    t = np.arange(0.0, 3.0, 0.5)  # ticks at 0, 0.5, ..., 2.5
    phases = [("rflh", 0.0, 1.5), ("lfrh", 1.5, 3.0)]
    src = ["nn", "nn", "nn", "nn", "qp", "qp"]  # the teacher took over in the second phase
    eligible = np.array([True, True, False, True, True, False])  # a reload ramp at each phase's end
    got = M.network_phase_stats(phases, t, src, eligible)
    assert got == {"two_leg_phases": 2, "network_phases": 1, "network_tick_share_two_leg": 4 / 6}
    assert M.network_phase_stats([], t, src, eligible)["network_tick_share_two_leg"] is None


def test_step_target_error_is_the_true_com_at_the_phase_end() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    com = np.array([[0.0, 0.0, 0.3], [0.01, 0.0, 0.3], [0.03, 0.04, 0.3], [9.0, 9.0, 0.3]])
    err = M.step_target_errors([("rflh", 0.0, 3.0), ("lfrh", 3.0, 4.0)], t, com, [np.zeros(2), None])
    assert err.tolist() == pytest.approx([0.05])  # at t = 2 (the last tick before 3), not the next phase's
    lv = M.region_levels(np.array([[0.3] + [0.0] * 11]), np.eye(12), np.full(12, 0.3))
    assert lv.tolist() == pytest.approx([1.0])


def test_truth_errors_are_the_controllers_error_state_on_ground_truth() -> None:
    from controller.so3 import exp_so3, rot_to_quat
    from controller.vbl import Reference, RigidBodyState, error_state

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 0.02, 0.002)
    v = rng.normal(size=3) * 0.1
    com = rng.normal(size=3) + t[:, None] * v  # constant velocity: central differences are exact
    R = exp_so3(rng.normal(size=3) * 0.2)
    R_d = exp_so3(rng.normal(size=3) * 0.2)
    w = rng.normal(size=3)
    p_d, v_d = rng.normal(size=3), rng.normal(size=3) * 0.1
    quat = np.tile(rot_to_quat(R), (len(t), 1))
    got = M.truth_errors(t, com, quat, np.tile(w, (len(t), 1)), t[4:5], p_d[None], v_d[None],
                         rot_to_quat(R_d)[None])
    want = error_state(RigidBodyState(com[4], v, R, w), Reference(p_d, v_d, R_d, np.zeros(3)))
    assert got[0] == pytest.approx(want, abs=1e-9)
