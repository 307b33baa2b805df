"""`ultraslow sweep-push` / `sweep-gait`: the search, the parsing, the table, and one real trial each (slow)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tools.sweep import (
    DEFAULT_VARIANTS,
    GAIT_COLUMNS,
    PushSweepConfig,
    SweepError,
    Variant,
    bisect_max_force,
    bisection_trials,
    check_targets,
    format_gait_table,
    format_push_result,
    gait_row,
    parse_directions,
    parse_policies,
    parse_variant,
    parse_variants,
    push_overrides,
    push_scenario,
    push_timing,
    push_verdict,
    slug,
    split_top_level,
    sweep_push,
)

REPO = Path(__file__).resolve().parents[1]


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout
    )


# ---- the search ---------------------------------------------------------------------------


def _threshold(limit: float, calls: list[float] | None = None):  # type: ignore[no-untyped-def]
    def trial(f: float) -> dict:
        if calls is not None:
            calls.append(f)
        return {"survived": f <= limit}

    return trial


@pytest.mark.parametrize("limit", [0.3, 1.7, 19.2, 27.9, 49.99, 50.0, 73.4, 99.5])
def test_bisection_brackets_the_threshold(limit: float) -> None:
    calls: list[float] = []
    res = bisect_max_force(_threshold(limit, calls), 100.0, 1.0)
    assert calls[0] == 100.0
    lo, hi = res["bracket_n"]
    assert lo <= limit < hi and hi - lo <= 1.0
    assert res["smallest_failed_n"] == hi
    assert res["largest_survived_n"] == (lo if lo > 0 else None)
    assert not res["at_least_max"]
    assert len(res["trials"]) == len(calls) <= bisection_trials(100.0, 1.0) == 8
    assert [t["force_n"] for t in res["trials"]] == calls


def test_bisection_stops_when_max_survives() -> None:
    calls: list[float] = []
    res = bisect_max_force(_threshold(500.0, calls), 100.0, 1.0)
    assert calls == [100.0]
    assert res["at_least_max"] and res["largest_survived_n"] == 100.0 and res["smallest_failed_n"] is None
    assert res["bracket_n"] == [100.0, None]


def test_bisection_nothing_survives() -> None:
    res = bisect_max_force(_threshold(-1.0), 10.0, 0.5)
    assert res["largest_survived_n"] is None
    assert res["smallest_failed_n"] <= 0.5
    assert bisection_trials(10.0, 0.5) == 1 + math.ceil(math.log2(20)) == len(res["trials"])


def test_bisection_with_tol_above_max_runs_one_trial() -> None:
    res = bisect_max_force(_threshold(1.0), 5.0, 10.0)
    assert len(res["trials"]) == 1 == bisection_trials(5.0, 10.0)
    assert res["bracket_n"] == [0.0, 5.0] and res["largest_survived_n"] is None


def test_bisection_keeps_the_trial_records() -> None:
    res = bisect_max_force(lambda f: {"survived": f < 30, "fell": f >= 30, "extra": 1}, 100.0, 10.0)
    assert all(t["extra"] == 1 and "force_n" in t for t in res["trials"])


@pytest.mark.parametrize("mx,tol", [(0.0, 1.0), (-5.0, 1.0), (100.0, 0.0), (math.nan, 1.0), (100.0, math.inf)])
def test_bisection_rejects_bad_bounds(mx: float, tol: float) -> None:
    with pytest.raises(SweepError):
        bisect_max_force(_threshold(1.0), mx, tol)


# ---- sweep-push pieces (no processes) ------------------------------------------------------


def test_push_timing_follows_the_schedule() -> None:
    t = push_timing(PushSweepConfig(out_dir=Path("/nonexistent")))
    # stand-up 2 + settle 2 + shift 1.5 + unload 0.5 + lift 1 = 7 s (checked against a run's /mode log)
    assert t == {"hold_start_s": 7.0, "hold_end_s": 13.0, "push_t_s": 9.0, "duration_s": 16.0}


def test_push_scenario_has_one_push_in_the_direction() -> None:
    cfg = PushSweepConfig(out_dir=Path("/nonexistent"), sets=("terrain.friction=0.7",))
    for direction, vec in (("lateral", (0.0, 12.5, 0.0)), ("forward", (12.5, 0.0, 0.0))):
        sc = push_scenario(cfg, direction, 12.5)
        assert len(sc.pushes) == 1
        p = sc.pushes[0]
        assert tuple(p.force_n) == vec and p.t_s == 9.0 and p.duration_s == 0.1
        assert tuple(sc.gait.pairs) == ("rflh",) and sc.gait.hold_s == 6.0 and sc.gait.settle_s == 2.0
        assert sc.terrain.friction == 0.7
    assert push_overrides(cfg, "lateral", 1.0)[0] == "terrain.friction=0.7"


def test_push_config_errors_are_one_line() -> None:
    bad = [
        {"policy": "stand"},
        {"policy": "foo"},
        {"pair": "xx"},
        {"directions": ("up",)},
        {"max_force_n": 0.0},
        {"tol_n": -1.0},
        {"push_duration_s": 0.0},
        {"hold_s": math.nan},
        {"push_at_s": 5.5},  # ends past 0.9 of the hold
        {"push_at_s": -1.0},
    ]
    for kw in bad:
        with pytest.raises(SweepError) as ei:
            PushSweepConfig(out_dir=Path("/nonexistent"), **kw)
        assert "\n" not in str(ei.value) and "allowed" in str(ei.value), kw
    with pytest.raises(SweepError, match="--direction"):
        parse_directions("sideways")
    assert parse_directions("both") == ("lateral", "forward")
    assert parse_directions("forward") == ("forward",)


def _phase(start: float | None = 7.0, length: float | None = 6.0, nxt: str | None = "TWO_LEG_rflh/lower") -> dict:
    end = None if start is None or length is None else start + length
    return {"hold_start_s": start, "hold_end_s": end, "hold_phase_s": length, "hold_next": nxt}


def test_push_verdict_rules() -> None:
    cfg = PushSweepConfig(out_dir=Path("/nonexistent"))
    ok = {"fell": False, "two_leg_hold_s": {"rflh": 8.7, "lfrh": 0.0}}
    v = push_verdict(cfg, "lateral", 20.0, ok, _phase(), "d")
    assert v["survived"] and v["hold_completed"] and v["push_in_hold"] and v["force_vec_n"] == [0.0, 20.0, 0.0]
    # fell
    fell = {"fell": True, "two_leg_hold_s": {"rflh": 0.0}}
    v = push_verdict(cfg, "lateral", 20.0, fell, _phase(7.0, 2.2, "DAMP/hold"), "d")
    assert not v["survived"] and v["fell"] and not v["hold_completed"]
    # did not fall, but fell back to four legs (early lowering)
    v = push_verdict(cfg, "forward", 20.0, {"fell": False, "two_leg_hold_s": {"rflh": 4.6}},
                     _phase(7.0, 2.3, "TWO_LEG_rflh/lower"), "d")
    assert not v["survived"] and not v["fell"] and not v["hold_completed"]
    # a long two-leg interval in the report is not enough if the logged hold was cut short
    v = push_verdict(cfg, "forward", 20.0, ok, _phase(7.0, 5.0), "d")
    assert not v["survived"]
    # the hold never started
    v = push_verdict(cfg, "forward", 20.0, {"fell": False, "two_leg_hold_s": {"rflh": 0.0}}, _phase(None, None, None),
                     "d")
    assert not v["survived"] and not v["push_in_hold"]


def test_push_verdict_network_rule_counts_a_hand_over_as_the_teachers_survival() -> None:
    ok = {"fell": False, "two_leg_hold_s": {"rflh": 8.7}}
    handed = dict(ok, selector_handoffs=[
        {"t": 9.014, "pair": "rflh", "event": "teacher", "why": "error outside the certified region"},
        {"t": 9.5, "pair": "lfrh", "event": "teacher", "why": "another pair's phase"},
        {"t": 20.0, "pair": "rflh", "event": "teacher", "why": "after the hold"},
    ])
    robot = PushSweepConfig(out_dir=Path("/nonexistent"), policy="nn")
    net = PushSweepConfig(out_dir=Path("/nonexistent"), policy="nn", rule="network")
    v = push_verdict(robot, "lateral", 20.0, handed, _phase(), "d")
    assert v["survived"] and v["robot_survived"] and not v["network_held"]
    assert [h["t"] for h in v["handoffs"]] == [9.014]  # this pair's, inside the hold
    v = push_verdict(net, "lateral", 20.0, handed, _phase(), "d")
    assert not v["survived"] and v["robot_survived"]
    v = push_verdict(net, "lateral", 20.0, ok, _phase(), "d")
    assert v["survived"] and v["network_held"]
    with pytest.raises(SweepError, match="--survive network: needs --policy nn"):
        PushSweepConfig(out_dir=Path("/nonexistent"), rule="network")
    with pytest.raises(SweepError, match="allowed: robot, network"):
        PushSweepConfig(out_dir=Path("/nonexistent"), policy="nn", rule="teacher")


def test_sweep_push_with_a_fake_trial_writes_sweep_json(tmp_path: Path) -> None:
    cfg = PushSweepConfig(out_dir=tmp_path, max_force_n=100.0, tol_n=1.0)
    limits = {"lateral": 19.0, "forward": 28.0}
    seen: list[tuple[str, float]] = []

    def trial(c: PushSweepConfig, d: str, f: float) -> dict:
        held = f <= limits[d]
        report = {"fell": not held, "two_leg_hold_s": {"rflh": 8.7 if held else 0.0}}
        return push_verdict(c, d, f, report, _phase(7.0, 6.0 if held else 2.1), tmp_path / f"{d}-{f}")

    res = sweep_push(cfg, trial=trial, on_start=lambda d, f: seen.append((d, f)))
    saved = json.loads((tmp_path / "sweep.json").read_text())
    assert saved["complete"] and saved == json.loads(json.dumps(res))
    for d, lim in limits.items():
        r = res["directions"][d]
        assert r["largest_survived_n"] <= lim < r["smallest_failed_n"]
        assert r["smallest_failed_n"] - r["largest_survived_n"] <= 1.0
        assert all(t["direction"] == d for t in r["trials"])
    assert len(seen) == sum(len(r["trials"]) for r in res["directions"].values())
    text = format_push_result(res)
    assert "| lateral | 18.75 | 19.53 |" in text and "| forward |" in text
    assert text.count("| 100.00 | yes |") == 2  # fell at the max force, in both directions


def test_format_push_result_at_least_max() -> None:
    res = {
        "policy": "vbl", "pair": "rflh", "push_duration_s": 0.1, "push_at_s": 2.0, "max_force_n": 5.0, "tol_n": 1.0,
        "timing": {"push_t_s": 9.0},
        "directions": {"lateral": {**bisect_max_force(lambda f: {"survived": True, "fell": False, "hold_s": 8.7},
                                                      5.0, 1.0), "push_in_hold_all": True}},
    }
    assert "| lateral | >= 5.00 (max) | - | 1 |" in format_push_result(res)


# ---- sweep-gait pieces -------------------------------------------------------------------


def test_parse_variant_forms() -> None:
    assert parse_variant("seed=1") == Variant("seed=1", ("seed=1",))
    assert parse_variant("slip:terrain.friction=0.5,payload_kg=1") == Variant(
        "slip", ("terrain.friction=0.5", "payload_kg=1")
    )
    assert parse_variant(" base: ") == Variant("base", ())
    # commas and colons inside YAML values
    v = parse_variant("push:pushes=[{t_s: 9, force_n: [0, 10, 0], duration_s: 0.1}],seed=3")
    assert v.name == "push" and v.sets == ("pushes=[{t_s: 9, force_n: [0, 10, 0], duration_s: 0.1}]", "seed=3")
    v = parse_variant("pushes=[{t_s: 9, force_n: [0, 10, 0], duration_s: 0.1}]")
    assert v.sets == (v.name,)
    assert split_top_level("a=[1,2],b='x,y',c={d: 1, e: 2}") == ["a=[1,2]", "b='x,y'", "c={d: 1, e: 2}"]


@pytest.mark.parametrize(
    "text,match",
    [
        ("", "empty"),
        (":seed=1", "empty name"),
        ("name:seed", "not key=value"),
        ("name:seed=1,,x=2", "not key=value"),
        ("name:=3", "not key=value"),
        ("a=[1,2", "unbalanced"),
        ("justaname", "not key=value"),
    ],
)
def test_parse_variant_errors(text: str, match: str) -> None:
    with pytest.raises(SweepError, match=match) as ei:
        parse_variant(text)
    assert "\n" not in str(ei.value) and str(ei.value).startswith("--variant")


def test_parse_variants_defaults_and_duplicates() -> None:
    assert parse_variants(None) == DEFAULT_VARIANTS == parse_variants([])
    assert [v.name for v in parse_variants(["a:seed=1", "b:seed=2"])] == ["a", "b"]
    with pytest.raises(SweepError, match="twice"):
        parse_variants(["a:seed=1", "a:seed=2"])


def test_default_variants_are_valid_scenarios() -> None:
    from go2.scenario import load_scenario

    names = [v.name for v in DEFAULT_VARIANTS]
    assert names[:3] == ["seed=0", "seed=1", "seed=2"] and len(set(names)) == len(names) == 7
    for v in DEFAULT_VARIANTS:
        load_scenario("pegs", v.sets)
    assert len({slug(v.name) for v in DEFAULT_VARIANTS}) == len(DEFAULT_VARIANTS)


def test_parse_policies() -> None:
    assert parse_policies("nn,vbl") == ("nn", "vbl")
    assert parse_policies(" vbl ") == ("vbl",)
    for bad in ("", ",", "nn,foo", "nn,nn"):
        with pytest.raises(SweepError, match="--policies"):
            parse_policies(bad)


GOOD = {
    "fell": False, "steps": 12, "distance_m": 1.2, "com_rmse_m": 0.01, "com_mae_m": 0.008, "com_success_rate": 0.99,
    "switch_error_max_m": 0.03, "support_slip_max_m": 0.001, "foot_placement_error_mean_m": 0.01,
    "deadline_miss_rate": 0.05, "realtime_factor": 0.9, "wall_s": 200.0,
}


def test_check_targets() -> None:
    assert check_targets(GOOD, "lockstep") == []  # deadline misses only count in realtime
    assert check_targets(GOOD, "realtime") == ["deadline_miss_rate"]
    bad = {**GOOD, "fell": True, "com_rmse_m": 0.03, "distance_m": 0.5, "com_success_rate": math.nan}
    del bad["foot_placement_error_mean_m"]
    assert check_targets(bad, "lockstep") == [
        "fell", "com_rmse_m", "com_success_rate", "foot_placement_error_mean_m", "distance_m",
    ]
    edge = {**GOOD, "com_rmse_m": 0.024, "com_success_rate": 0.975, "distance_m": 1.0}
    assert check_targets(edge, "lockstep") == []


def test_gait_table_formatting() -> None:
    rows = [
        gait_row(Variant("seed=0", ("seed=0",)), "nn", GOOD, 0, "runs/x/seed_0-nn", "lockstep"),
        gait_row(Variant("a|b", ()), "vbl", {**GOOD, "fell": True, "com_mae_m": 0.05}, 0, "d", "lockstep"),
        gait_row(Variant("c", ()), "vbl", {}, 1, "d", "realtime"),
    ]
    table = format_gait_table(rows)
    lines = table.splitlines()
    assert lines[0] == "| variant | policy | " + " | ".join(GAIT_COLUMNS) + " | pass |"
    assert lines[1] == "|" + "---|" * (len(GAIT_COLUMNS) + 3)
    assert lines[2] == ("| seed=0 | nn | false | 12 | 1.200 | 0.0100 | 0.0080 | 0.990 | 0.0300 | 0.0010 | 0.0100 "
                        "| 0.0500 | 0.90 | 200 | pass |")
    assert lines[3].startswith("| a\\|b | vbl | true |") and lines[3].endswith("| FAIL: fell, com_mae_m |")
    assert lines[4].startswith("| c | vbl | - |") and "FAIL: run_failed, fell," in lines[4]
    assert all(line.count(" | ") == lines[0].count(" | ") for line in lines[2:3])
    assert rows[0]["pass"] and not rows[1]["pass"] and rows[2]["rc"] == 1


def test_slug() -> None:
    assert slug("seed=0") == "seed_0"
    assert slug("pegs.jitter_m=0.03") == "pegs.jitter_m_0.03"
    assert slug("///") == "variant"


# ---- command-line errors (one line, exit 2, no runs) -----------------------------------


@pytest.mark.parametrize(
    "args,match",
    [
        (["sweep-push", "--direction", "up"], "--direction"),
        (["sweep-push", "--policy", "foo"], "--policy"),
        (["sweep-push", "--max-force", "-1"], "--max-force"),
        (["sweep-push", "--tol", "0"], "--tol"),
        (["sweep-push", "--set", "foo.bar=1"], "foo"),
        (["sweep-gait", "--variant", "x:seed"], "--variant"),
        (["sweep-gait", "--variant", "x:foo.bar=1"], "--variant 'x'"),
        (["sweep-gait", "--policies", "nn,bogus"], "--policies"),
        (["sweep-gait", "--clock", "slow"], "--clock"),
        (["sweep-gait", "--duration", "0"], "--duration"),
        (["sweep-gait", "--jobs", "0"], "--jobs"),
        (["sweep-gait", "--policies", "stand", "--engine", "spark"], "--engine"),
        (["sweep-gait", "--policies", "stand", "--address", "h:6379"], "--address"),
        (["sweep-push", "--retries", "-1"], "--retries"),
        (["sweep-map", "--x", "push_n=0,10", "--y", "payload_kg"], "--y"),
        (["sweep-map", "--x", "push_n=0,10", "--y", "push_n=1,2"], "--y"),
        (["sweep-map", "--x", "push_n=0,10", "--y", "payload_kg=0,1", "--metric", "speed"], "--metric"),
        (["sweep-map", "--x", "push_n=0,10", "--y", "payload_kg=-1,1"], "payload_kg"),
        (["collect-many", "--pair", "lfrh", "--variant", "a:foo.bar=1"], "--variant 'a'"),
        (["collect-many", "--pair", "xx", "--variant", "a:seed=1"], "--pair"),
    ],
)
def test_cli_bad_input(tmp_path: Path, args: list[str], match: str) -> None:
    from typer.testing import CliRunner

    from tools.cli import app

    res = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "o")])
    assert res.exit_code == 2, res.stdout + res.stderr
    err = res.stderr.strip()
    assert err.startswith("error: ") and match in err and "\n" not in err, err
    assert not (tmp_path / "o").exists()


# ---- real runs (slow) -----------------------------------------------------------------


@pytest.mark.slow
def test_sweep_push_one_real_trial(tmp_path: Path) -> None:
    out = tmp_path / "push"
    res = _cli("sweep-push", "--direction", "lateral", "--max-force", "5", "--tol", "5", "--out", str(out), "--json",
               timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads(res.stdout)
    r = rep["directions"]["lateral"]
    assert r["at_least_max"] and len(r["trials"]) == 1
    t = r["trials"][0]
    assert t["survived"] and not t["fell"] and t["hold_completed"] and t["push_in_hold"]
    assert t["logged_hold_start_s"] == pytest.approx(rep["timing"]["hold_start_s"], abs=0.01)
    assert (Path(t["run_dir"]) / "report.json").is_file()
    assert json.loads((out / "sweep.json").read_text())["complete"]


@pytest.mark.slow
def test_sweep_gait_one_real_short_run(tmp_path: Path) -> None:
    out = tmp_path / "gait"
    res = _cli("sweep-gait", "--policies", "vbl", "--variant", "s1:seed=1", "--duration", "6", "--out", str(out),
               timeout=300)
    assert res.returncode == 1, res.stdout + res.stderr  # the run ran (rc 0) but missed the targets
    assert "| s1 | vbl | false |" in res.stdout
    assert "FAIL:" in res.stdout and "distance_m" in res.stdout  # 6 s is too short for the course
    saved = json.loads((out / "sweep.json").read_text())
    assert saved["complete"] and len(saved["rows"]) == 1 and saved["rows"][0]["rc"] == 0
    assert (out / "table.md").read_text().startswith("| variant | policy |")
    (run_dir,) = (out / "runs").glob("s1-vbl-*")
    assert (run_dir / "report.json").is_file() and (run_dir / "result.json").is_file()
    again = _cli("sweep-gait", "--policies", "vbl", "--variant", "s1:seed=1", "--duration", "6", "--out", str(out),
                 timeout=120)
    assert again.returncode == 1 and "ran 0," in again.stderr and "reused 1" in again.stderr, again.stderr


def test_sweep_gait_runs_jobs_in_parallel_threads(tmp_path: Path) -> None:
    """--jobs 2 launches runs from worker threads (no signal handler may be set there)."""
    out = tmp_path / "jobs"
    res = _cli("sweep-gait", "--policies", "stand", "--variant", "a:seed=1", "--variant", "b:seed=2",
               "--duration", "0.5", "--jobs", "2", "--out", str(out), timeout=300)
    # Both runs ran (rc 0) but 0.5 s of standing misses the course's targets: the sweep exits 1.
    assert res.returncode == 1, res.stdout + res.stderr
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert sorted(r["variant"] for r in rows) == ["a", "b"] and all(r["rc"] == 0 for r in rows)
