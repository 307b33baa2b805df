"""`ultraslow collect`: the teacher's imitation dataset (controller.collect, trainer.dataset contract)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from controller.balance import BalanceConfig, BalanceMemory, BodyEstimate
from controller.collect import CollectConfig, CollectError, Collector, draw_target
from controller.core import ControllerConfig, ControllerError
from controller.force_qp import ForceQP
from controller.schedule import Mode, Phase, PhasePlan, ScheduleConfig, support_legs, support_mask
from controller.vbl import lqr_weights, reference_forces, riccati, vbl_matrices
from go2.constants import CONTROL_DT, GRAVITY
from go2.mcaplog import read_messages, read_metadata
from go2.scenario import load_scenario
from trainer.dataset import load_dataset

REPO = Path(__file__).resolve().parents[1]

# ---------------------------------------------------------------------------------------------
# Pure parts


def test_config_counts_and_schedule() -> None:
    cc = CollectConfig(pair="lfrh")
    assert (cc.n_samples, cc.ticks_per_segment, cc.n_segments) == (90_000, 1500, 60)
    sched = cc.schedule(ScheduleConfig())
    assert sched.pairs == ("lfrh",)
    # HOLD lasts exactly n_samples + n_return ticks of 2 ms (dt < hold_s).
    ticks = sum(1 for k in range(cc.n_samples + cc.n_return + 5) if k * CONTROL_DT < sched.hold_s)
    assert ticks == cc.n_samples + cc.n_return
    assert cc.run_duration_s(ScheduleConfig()) > sched.hold_s + 10.0
    short = CollectConfig(pair="rflh", duration_s=7.0, segment_s=3.0)
    assert (short.n_samples, short.n_segments) == (3500, 3)  # the last segment is shorter


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"pair": "lflh"}, "collect.pair"),
        ({"pair": "lfrh", "duration_s": 0.0}, "collect.duration_s"),
        ({"pair": "lfrh", "displacement_m": 0.5}, "collect.displacement_m"),
        ({"pair": "lfrh", "segment_s": 1.0, "ramp_s": 1.0}, "collect.ramp_s"),
        ({"pair": "lfrh", "seed": -1}, "collect.seed"),
    ],
)
def test_config_refuses_bad_values(kwargs: dict, field: str) -> None:
    with pytest.raises(CollectError) as exc:
        CollectConfig(**kwargs)
    msg = str(exc.value)
    assert field in msg and "allowed" in msg and "\n" not in msg


def test_collect_needs_the_teacher() -> None:
    with pytest.raises(ControllerError, match="allowed: vbl"):
        ControllerConfig(policy="stand", collect=CollectConfig(pair="lfrh"))
    cfg = ControllerConfig.for_collect(load_scenario("balance"), CollectConfig(pair="rflh", duration_s=4.0))
    assert cfg.policy == "vbl" and cfg.schedule.pairs == ("rflh",) and cfg.collect is not None


def test_targets_stay_on_the_support_segment() -> None:
    cc = CollectConfig(pair="lfrh")
    pa, pb = np.array([0.19, 0.14]), np.array([-0.19, -0.14])
    length = float(np.linalg.norm(pb - pa))
    rng = np.random.default_rng(3)
    for w, v in [(0.0, -1.0), (1.0, 1.0), *rng.uniform([0, -1], [1, 1], (200, 2))]:
        for frac0 in (0.4, 0.5, 0.58):
            t = draw_target(cc, w, v, frac0, pa, pb)
            along = t.line_frac * length
            assert cc.foot_margin_m - 1e-9 <= along <= length - cc.foot_margin_m + 1e-9
            assert np.linalg.norm(t.offset_world) <= cc.displacement_m + 1e-9
            assert abs(t.dz_m) <= cc.height_m + 1e-12
            # On the line: the xy offset is parallel to the support line.
            u = (pb - pa) / length
            assert abs(u[0] * t.offset_world[1] - u[1] * t.offset_world[0]) < 1e-12
            assert t.line_frac == pytest.approx(frac0 + t.d_m / length)
    with pytest.raises(CollectError, match="support line"):
        draw_target(cc, 0.5, 0.0, 0.5, pa, pa + np.array([0.1, 0.0]))
    # Consecutive targets differ by at most max_step_m along the line.
    d_prev = 0.0
    for w, v in rng.uniform([0, -1], [1, 1], (300, 2)):
        t = draw_target(cc, w, v, 0.55, pa, pb, d_prev)
        assert abs(t.d_m - d_prev) <= cc.max_step_m + 1e-12
        d_prev = t.d_m


def _plan(phase: Phase, t_phase: float, pair: str = "lfrh") -> PhasePlan:
    sup = support_mask(pair)
    return PhasePlan(
        phase=phase, mode=Mode.TWO_LEG_LFRH, pair=pair, t_phase=t_phase, support=sup, load=sup.astype(float),
        com_anchor_xy=np.zeros(2), com_blend=1.0, com_blend_rate=0.0, line_legs=support_legs(pair),
        line_frac=0.55, swing=(), payload_window=False,
    )


@pytest.mark.parametrize("ramp_s", [0.0, 0.5])
def test_collector_segments_hold_the_model_and_log_each_tick(ramp_s: float) -> None:
    cc = CollectConfig(pair="lfrh", duration_s=2.5, segment_s=1.0, ramp_s=ramp_s, return_s=0.2, seed=1)
    col = Collector(cc, BalanceConfig())
    feet = np.array([[0.19, -0.14, 0.0], [0.19, 0.14, 0.0], [-0.19, -0.14, 0.0], [-0.19, 0.14, 0.0]])
    ms = SimpleNamespace(p_contact_world=feet)
    body = BodyEstimate(
        p_com_world=np.array([0.02, 0.01, 0.28]), v_com_world=np.zeros(3), mass_kg=15.2,
        I_com_world=np.diag([0.1, 0.25, 0.3]), R_world_base=np.eye(3), w_base=np.zeros(3),
    )
    mem = BalanceMemory(z_d=0.28, yaw_d=0.0)
    models, samples, helds = [], [], []
    n_hold = cc.n_samples + cc.n_return
    for k in range(n_hold + 3):
        plan = _plan(Phase.HOLD if k < n_hold else Phase.LOWER, k * CONTROL_DT)
        info: dict[str, dict] = {}
        new, held = col.before_tick(plan, ms, body, mem, info)
        if k >= n_hold:
            assert held is None and new is plan
        else:
            helds.append(held)
            if ramp_s > 0.0 and k in (500, 1000):  # a segment's first tick: the ramp starts at the old target
                assert new.com_blend == 0.0
        if "/dataset/model" in info:
            models.append((k, info["/dataset/model"]))
        out = SimpleNamespace(
            source="qp", e=np.full(12, 0.01), delta_f=np.ones((4, 3)), f_world=np.tile([0.0, 0.0, 70.0], (4, 1))
        )
        col.after_tick(new, out, info)
        if "/dataset/sample" in info:
            samples.append(info["/dataset/sample"])
    assert [(k, m["segment"]) for k, m in models] == [(0, 0), (500, 1), (1000, 2)]
    assert len(samples) == cc.n_samples == 1250
    assert [sum(1 for s in samples if s["segment"] == j) for j in range(3)] == [500, 500, 250]
    assert all(len(s["du"]) == 6 and len(s["e"]) == 12 for s in samples)
    # The held model is one object per segment (u_d, B, P constant), the return has its own.
    same = [all(getattr(helds[k], f) is getattr(helds[k - 1], f) for f in ("u_d", "B", "P")) for k in range(1, n_hold)]
    assert [k for k, s in enumerate(same, start=1) if not s] == [500, 1000, 1250]
    assert {h.z_d for h in helds[760:1000]} == {helds[999].z_d}  # height ramp (if any) done after 0.5 s
    summ = col.summary()
    assert summ["complete"] and summ["segments"] == 3 and summ["samples"] == 1250
    assert summ["saturated_ticks"] == 0
    assert models[0][1]["target_offset_m"] == [0.0, 0.0, 0.0]
    assert np.linalg.norm(models[1][1]["target_offset_m"]) > 0.0


# ---------------------------------------------------------------------------------------------
# End to end: `ultraslow collect` (two processes), 6 s of samples in 2 segments


@pytest.fixture(scope="module")
def short_collect(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, subprocess.CompletedProcess[str]]:
    out = tmp_path_factory.mktemp("collect") / "lfrh"
    cmd = [
        sys.executable, "-m", "tools.cli", "collect", "--pair", "lfrh", "--duration", "6", "--segment", "3",
        "--seed", "4", "--out", str(out), "--set", "gait.settle_s=2.0", "--json",
    ]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=240)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out, json.loads(res.stdout), res


def _dataset_messages(path: Path) -> tuple[list[dict], list[dict]]:
    models, samples = [], []
    for topic, _t, msg in read_messages(path, ("/dataset/model", "/dataset/sample")):
        (models if topic == "/dataset/model" else samples).append(msg)
    return models, samples


def test_short_collect_writes_a_loadable_dataset(short_collect: tuple[Path, dict, object]) -> None:
    out, result, _ = short_collect
    assert result["fell"] is False and result["complete"] is True
    assert result["samples"] == 3000 and result["segments"] == 2
    assert [s["samples"] for s in result["per_segment"]] == [1500, 1500]
    rep = json.loads((out / "report.json").read_text())
    assert rep["fell"] is False
    assert read_metadata(out / "run.mcap")["collect_pair"] == "lfrh"

    ds = load_dataset([out / "run.mcap"], "lfrh")
    assert ds.counts["samples"] == 3000 and ds.counts["segments"] == 2
    assert ds.counts["samples_other_pair"] == 0
    assert len(ds.e_train) + len(ds.e_val) == 3000
    for a in (ds.e_train, ds.du_train, ds.e_val, ds.du_val):
        assert np.all(np.isfinite(a))
    assert ds.nominal.segment == 0 and np.allclose(ds.nominal.target_offset_m, 0.0)

    models, samples = _dataset_messages(out / "run.mcap")
    assert [m["segment"] for m in models] == [0, 1]  # one model (r, u_d held) per segment
    assert [sum(1 for s in samples if s["segment"] == k) for k in (0, 1)] == [1500, 1500]
    segs = [s["segment"] for s in samples]
    assert segs == sorted(segs)  # contiguous segments
    off = np.asarray(models[1]["target_offset_m"])
    assert 0.0 < np.linalg.norm(off) <= 0.2 + 1e-9
    # A step to the new target is a large initial error, tracked down within the segment.
    e1 = np.array([s["e"] for s in samples if s["segment"] == 1])
    assert np.linalg.norm(e1[0, :3]) == pytest.approx(np.linalg.norm(off), abs=0.01)
    assert np.linalg.norm(e1[-100:, :3], axis=1).max() < 0.01


def test_logged_model_is_the_vbl_model_and_the_teacher_used_it(short_collect: tuple[Path, dict, object]) -> None:
    out, _, _ = short_collect
    models, samples = _dataset_messages(out / "run.mcap")
    support = support_mask("lfrh")
    bc = BalanceConfig()
    Q, R = lqr_weights(2, np.asarray(bc.q_diag), bc.r_weight)
    for m in models:
        r = np.reshape(m["r"], (2, 3))
        u_d = np.reshape(m["u_d"], (2, 3))
        R_d = np.reshape(m["R_d"], (3, 3))
        inertia = np.reshape(m["inertia"], (3, 3))
        A, B = vbl_matrices(m["mass"], inertia, R_d, r, u_d)
        np.testing.assert_allclose(np.reshape(m["A"], (12, 12)), A, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.reshape(m["B"], (12, 6)), B, rtol=1e-12, atol=1e-12)
        # u_d: vertical, carries m g, moments balanced about the target CoM (lever rule).
        assert np.allclose(u_d[:, :2], 0.0) and u_d[:, 2].sum() == pytest.approx(m["mass"] * GRAVITY)
        p_d = np.asarray(m["p_com_d"])
        np.testing.assert_allclose(reference_forces(m["mass"], p_d, r + p_d), u_d, atol=1e-9)
        # The teacher's δu is the QP of this held model: re-solve it for a few ticks of the segment.
        P = riccati(A, B, Q, R)
        qp = ForceQP(bc.qp_config())
        seg = [s for s in samples if s["segment"] == m["segment"]]
        for k in (1, 2, 3, 200, 700, 1499):
            prev = np.zeros((4, 3))
            prev[support] = np.reshape(seg[k - 1]["du"], (2, 3))
            res = qp.solve(np.asarray(seg[k]["e"]), P, B, u_d, support, prev)
            assert res.ok
            np.testing.assert_allclose(res.delta_f[support].ravel(), seg[k]["du"], atol=0.05)


def test_collect_refuses_bad_options(tmp_path: Path) -> None:
    for args, field in (
        (["--pair", "lflh"], "--pair"),
        (["--pair", "lfrh", "--displacement", "0.9"], "collect.displacement_m"),
        (["--pair", "lfrh", "--clock", "fast"], "--clock"),
    ):
        res = subprocess.run(
            [sys.executable, "-m", "tools.cli", "collect", *args, "--out", str(tmp_path / "x")],
            cwd=REPO, capture_output=True, text=True, timeout=60,
        )
        assert res.returncode == 2 and field in res.stderr and len(res.stderr.strip().splitlines()) == 1, res.stderr
