"""Scenario schema, loader, overrides, built-ins and the generated peg course."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from go2.constants import HIP_OFFSET, LEGS, PAIRS, THIGH_OFFSET_Y
from go2.scenario import (
    COURSE_TWO_LEG_S,
    LEG_REACH_M,
    Faults,
    Foothold,
    Gait,
    Patch,
    PegsConfig,
    Push,
    Scenario,
    ScenarioError,
    Terrain,
    apply_overrides,
    builtin_names,
    builtin_scenarios,
    friction_at,
    lifted_legs,
    load_scenario,
    resolve_footholds,
    scenario_from_dict,
    scenario_to_dict,
    step_need_time_s,
)

BUILTINS = ["balance", "flat", "grip", "pegs", "push", "slippery"]


def _nominal(leg: str) -> tuple[float, float]:
    side = 1.0 if leg.endswith("L") else -1.0
    return HIP_OFFSET[leg][0], HIP_OFFSET[leg][1] + side * THIGH_OFFSET_Y


def _legs_of(sc: Scenario, fhs: list[Foothold]) -> dict[str, list[tuple[int, Foothold]]]:
    """Footholds per leg as (step, foothold), rebuilt from the documented id order."""
    per_leg: dict[str, list[tuple[int, Foothold]]] = {leg: [(0, fhs[i])] for i, leg in enumerate(LEGS)}
    i = 4
    for k in range(1, sc.pegs.steps + 1):
        for leg in lifted_legs(k):
            per_leg[leg].append((k, fhs[i]))
            i += 1
    assert i == len(fhs)
    return per_leg


# --- built-ins ----------------------------------------------------------------------------------


def test_builtins_listed_and_load() -> None:
    assert builtin_names() == BUILTINS
    described = dict(builtin_scenarios())
    assert list(described) == BUILTINS
    for name in BUILTINS:
        sc = load_scenario(name)
        assert sc.name == name
        assert described[name] and "\n" not in described[name]
        assert sc.faults == Faults()


def test_builtin_contents() -> None:
    pegs = load_scenario("pegs")
    assert pegs.terrain.kind == "pegs" and pegs.pegs.layout == "course" and pegs.pegs.steps >= 12
    # duration covers the course: the last step's need time plus its two-leg phase and a settle
    last = step_need_time_s(pegs, pegs.pegs.steps) + COURSE_TWO_LEG_S
    assert pegs.duration_s >= last + 2.0
    assert pegs.gait.settle_s + COURSE_TWO_LEG_S == pytest.approx(14.0)

    balance = load_scenario("balance")
    assert balance.terrain.kind == "flat" and resolve_footholds(balance) == []
    g = balance.gait
    need = 2.0 + len(g.pairs) * (g.settle_s + 2.0 + 2.0 + g.hold_s)
    assert balance.duration_s >= need and g.lift_height_m == pytest.approx(0.08)

    push = load_scenario("push")
    (p,) = push.pushes
    hold_start = 2.0 + g.settle_s + 2.0 + 1.0
    assert hold_start < p.t_s and p.t_s + p.duration_s < hold_start + g.hold_s
    assert p.force_n == (0.0, 10.0, 0.0) and p.duration_s == pytest.approx(0.1)

    flat = load_scenario("flat")
    assert flat.duration_s == 10 and flat.start == "stand" and flat.pushes == ()


def test_grip_patches_lie_under_the_lifted_pair() -> None:
    sc = load_scenario("grip")
    (support,) = sc.gait.pairs
    lifted = next(p for p in PAIRS if p != support)
    for leg in LEGS:
        x, y = _nominal(leg)
        expected = 0.3 if leg in PAIRS[lifted] else sc.terrain.friction
        assert friction_at(sc, x, y) == pytest.approx(expected)


def test_friction_on_and_off_patch() -> None:
    sc = load_scenario("slippery")
    (support,) = sc.gait.pairs
    for leg in LEGS:
        x, y = _nominal(leg)
        expected = 0.3 if leg in PAIRS[support] else sc.terrain.friction
        assert friction_at(sc, x, y) == pytest.approx(expected)
    assert friction_at(sc, 5.0, 5.0) == pytest.approx(0.8)
    # the last listed patch wins where two overlap
    sc2 = scenario_from_dict(
        {"terrain": {"kind": "flat", "patches": [
            {"x": [0, 1], "y": [0, 1], "friction": 0.3}, {"x": [0.5, 2], "y": [0, 1], "friction": 0.1}]}}
    )
    assert friction_at(sc2, 0.2, 0.5) == pytest.approx(0.3)
    assert friction_at(sc2, 0.7, 0.5) == pytest.approx(0.1)
    assert friction_at(sc2, 0.7, 1.5) == pytest.approx(0.8)


# --- dict round trip, overrides, seed -------------------------------------------------------------


@pytest.mark.parametrize("name", BUILTINS)
def test_round_trip(name: str) -> None:
    sc = load_scenario(name)
    d = scenario_to_dict(sc)
    assert json.loads(json.dumps(d)) == d
    assert scenario_from_dict(d) == sc
    assert scenario_from_dict(json.loads(json.dumps(d))) == sc


def test_round_trip_via_file(tmp_path: Path) -> None:
    import yaml

    sc = load_scenario("push", ["pegs.appear=all", "faults.outage_at_s=3.5"])
    path = tmp_path / "mine.yaml"
    path.write_text(yaml.safe_dump(scenario_to_dict(sc)))
    assert load_scenario(str(path)) == sc


def test_direct_construction_validates() -> None:
    terrain = Terrain(kind="flat", patches=(Patch(x=(0, 1), y=(0, 1)),))
    sc = Scenario(terrain=terrain, pushes=(Push(1, (0, 1, 0)),))
    assert isinstance(sc.terrain.patches[0].x[0], float) and sc.pushes[0].force_n == (0.0, 1.0, 0.0)
    with pytest.raises(ScenarioError, match=r"'friction': 0 is out of range"):
        Terrain(friction=0)
    with pytest.raises(ScenarioError, match=r"'pairs\[1\]'"):
        Gait(pairs=("lfrh", "lf"))
    with pytest.raises(ScenarioError, match=r"'terrain.kind'"):
        Scenario(terrain={"kind": "ice"})  # type: ignore[arg-type]


def test_overrides_nested_lists_and_pushes() -> None:
    sc = load_scenario(
        "pegs",
        [
            "terrain.friction=0.5",
            "pegs.steps=14",
            "pegs.appear_delay_s=[1.0, 2.0]",
            "payload_pos_m.2=0.1",
            "gait.pairs=[lfrh]",
            "pushes=[{t_s: 30, force_n: [0, 25, 0], duration_s: 0.1}]",
            "pushes[0].t_s=31.5",
            "pushes.0.force_n.1=20",
            "faults.latency_ms=1e-3",
            "description=edited here",
        ],
    )
    assert sc.terrain.friction == 0.5 and sc.pegs.steps == 14 and sc.pegs.appear_delay_s == (1.0, 2.0)
    assert sc.payload_pos_m == (0.0, 0.0, 0.1) and sc.gait.pairs == ("lfrh",)
    assert sc.pushes == (Push(t_s=31.5, force_n=(0.0, 20.0, 0.0), duration_s=0.1),)
    assert sc.faults.latency_ms == pytest.approx(1e-3) and sc.description == "edited here"
    # apply_overrides works on raw dicts, leaves its input alone and fills missing sections
    raw = {"name": "x"}
    out = apply_overrides(raw, ["terrain.kind=flat", "payload_pos_m[0]=0.01"])
    assert raw == {"name": "x"}
    assert out == {"name": "x", "terrain": {"kind": "flat"}, "payload_pos_m": [0.01, 0.0, 0.08]}


def test_seed_override() -> None:
    assert load_scenario("pegs").seed == 0
    assert load_scenario("pegs", ["seed=5"]).seed == 5
    assert load_scenario("pegs", ["seed=5"], seed=7).seed == 7
    assert load_scenario("pegs", seed=3) == load_scenario("pegs", ["seed=3"])


# --- bad inputs -------------------------------------------------------------------------------------


BAD_OVERRIDES = [
    # (overrides, field named in the message, fragment of the allowed text)
    (["terrain.frictoin=0.5"], "terrain.frictoin", "kind, friction, patches"),
    (["colour=red"], "colour", "name, description, seed"),
    (["terrain.friction=-0.2"], "terrain.friction", "a number in (0, 2]"),
    (["terrain.friction=abc"], "terrain.friction", "a number in (0, 2]"),
    (["start=sit"], "start", "stand, lying"),
    (["terrain.kind=ice"], "terrain.kind", "flat, pegs"),
    (["sensor_noise=loud"], "sensor_noise", "none, default"),
    (["payload_pos_m=[0, 0]"], "payload_pos_m", "a list of 3 numbers"),
    (["pushes=[{t_s: 30, force_n: [0, 25], duration_s: 0.1}]"], "pushes[0].force_n", "a list of 3 numbers"),
    (["pushes=[{t_s: 30, force_n: 25}]"], "pushes[0].force_n", "a list of 3 numbers"),
    (["pushes=[{t_s: 1, force_n: [0, 1, 0], dur: 1}]"], "pushes[0].dur", "t_s, force_n, duration_s"),
    (["pushes=[{force_n: [0, 1, 0]}]"], "pushes[0].t_s", "a number >= 0"),
    (["seed=1.5"], "seed", "an integer >= 0"),
    (["seed=-1"], "seed", "an integer >= 0"),
    (["pegs.steps=true"], "pegs.steps", "an integer in [0, 200]"),
    (["pegs.appear=later"], "pegs.appear", "all, sequential"),
    (["pegs.appear_delay_s=[3, 1]"], "pegs.appear_delay_s", "a <= b"),
    (["pegs.step_length_m=0.125"], "pegs.step_length_m", "2*(step_length_m + jitter_m) <= 0.26"),
    (["faults.drop_rate=1.5"], "faults.drop_rate", "a number in [0, 1]"),
    (["faults.outage_at_s=-1"], "faults.outage_at_s", "null or a number >= 0"),
    (["gait.pairs=[lfrh, xx]"], "gait.pairs[1]", "lfrh, rflh"),
    (["gait.pairs=[]"], "gait.pairs", "a non-empty list of lfrh, rflh"),
    (["terrain.patches=[{x: [1, 0], y: [0, 1]}]"], "terrain.patches[0].x", "with a < b"),
    (["terrain=3"], "terrain", "a mapping with keys kind, friction, patches"),
    (["pegs.layout=list"], "pegs.list", "at least one entry"),
    (["description=[a, b]"], "description", "one line of text"),
    (["duration_s=0"], "duration_s", "a number in (0, 86400]"),
    (["payload_kg=.nan"], "payload_kg", "a number in [0, 20]"),
    # malformed overrides
    (["terrain.friction"], "terrain.friction", "dotted.key=value"),
    (["=0.3"], "=0.3", "dotted.key=value"),
    (["terrain..friction=0.3"], "terrain..friction=0.3", "dotted.key=value"),
    (["pushes=[{t_s: 1"], "pushes=[{t_s: 1", "dotted.key=<YAML value>"),
    (["pushes.0.t_s=3"], "pushes[0]", "no index"),
    (["payload_pos_m.3=0"], "payload_pos_m[3]", "an index in 0..2"),
    (["seed.x=1"], "seed", "seed=value"),
]


@pytest.mark.parametrize(("overrides", "field_name", "allowed"), BAD_OVERRIDES)
def test_bad_inputs_one_line(overrides: list[str], field_name: str, allowed: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("pegs", overrides)
    message = str(info.value)
    assert "\n" not in message
    assert f"'{field_name}'" in message
    assert "allowed: " in message and allowed in message.split("allowed: ", 1)[1]


def test_description_newline_rejected() -> None:
    with pytest.raises(ScenarioError, match=r"'description'.*one line of text"):
        scenario_from_dict({"description": "two\nlines"})


def test_missing_file_and_unknown_name(tmp_path: Path) -> None:
    for name in ["nope", str(tmp_path / "missing.yaml")]:
        with pytest.raises(ScenarioError) as info:
            load_scenario(name)
        message = str(info.value)
        assert "\n" not in message and repr(name) in message
        assert "allowed: balance, flat, grip, pegs, push, slippery or a path to a YAML file" in message


@pytest.mark.parametrize(
    ("text", "line", "problem"),
    [
        ("name: a\nterrain:\n  kind: flat\n   friction: 0.3\n", 4, "mapping values are not allowed"),
        ("name: a\npushes: [1, 2\nseed: 3\n", 3, "expected ',' or ']'"),
        ("name: a\nseed: 1\nseed: 2\n", 3, "duplicate key 'seed'"),
        ("- 1\n- 2\n", None, "top level is list"),
    ],
)
def test_yaml_errors_name_file_and_line(tmp_path: Path, text: str, line: int | None, problem: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    message = str(info.value)
    assert "\n" not in message and str(path) in message and problem in message
    assert "allowed: a YAML mapping of fields" in message
    if line is not None:
        assert f"line {line}:" in message


def test_file_defaults_name_to_stem(tmp_path: Path) -> None:
    path = tmp_path / "my_course.yaml"
    path.write_text("terrain: {kind: flat}\n")
    sc = load_scenario(str(path))
    assert sc.name == "my_course" and sc.terrain.kind == "flat" and sc.terrain.friction == 0.8
    empty = tmp_path / "empty.yml"
    empty.write_text("")
    assert load_scenario(str(empty)) == Scenario(name="empty")


# --- the course ---------------------------------------------------------------------------------------


def _check_course(sc: Scenario, fhs: list[Foothold]) -> None:
    pg = sc.pegs
    assert len(fhs) == 4 + 2 * pg.steps
    assert [f.id for f in fhs] == list(range(len(fhs)))
    per_leg = _legs_of(sc, fhs)
    for leg, seq in per_leg.items():
        x0, y0 = _nominal(leg)
        start = seq[0][1]
        assert (start.x, start.y, start.t_appear) == pytest.approx((x0, y0, 0.0))
        for k, f in seq:
            assert f.z == pg.height_m and f.radius == pg.radius_m
            off = math.hypot(f.x - (x0 + k * pg.step_length_m), f.y - y0)
            assert off <= pg.jitter_m + 1e-12
            assert f.t_appear >= 0.0
            if k:
                assert f.t_appear <= step_need_time_s(sc, k) + 1e-12
                if pg.appear == "sequential":
                    assert f.t_appear >= step_need_time_s(sc, k) - pg.appear_delay_s[1] - 1e-12
                else:
                    assert f.t_appear == 0.0
        for (_, a), (_, b) in zip(seq, seq[1:], strict=False):
            assert math.dist((a.x, a.y, a.z), (b.x, b.y, b.z)) <= LEG_REACH_M


def test_course_default() -> None:
    sc = load_scenario("pegs")
    fhs = resolve_footholds(sc)
    assert sc.pegs.steps >= 12
    _check_course(sc, fhs)
    # at least 1 m of progress for every leg
    per_leg = _legs_of(sc, fhs)
    for seq in per_leg.values():
        assert seq[-1][1].x - seq[0][1].x >= 1.0
    # odd steps lift the legs rflh does not stand on, even steps those of lfrh
    assert set(lifted_legs(1)) == set(LEGS) - set(PAIRS["rflh"]) == {"FL", "RR"}
    assert set(lifted_legs(2)) == set(LEGS) - set(PAIRS["lfrh"]) == {"FR", "RL"}
    # sequential: later steps' pegs appear later, and not all at once
    assert fhs[-1].t_appear > 100.0
    assert len({f.t_appear for f in fhs[4:]}) == 2 * sc.pegs.steps


def test_course_seeded() -> None:
    a = resolve_footholds(load_scenario("pegs"))
    assert a == resolve_footholds(load_scenario("pegs"))
    b = resolve_footholds(load_scenario("pegs", seed=1))
    assert a[:4] == b[:4]
    assert all((p.x, p.y, p.t_appear) != (q.x, q.y, q.t_appear) for p, q in zip(a[4:], b[4:], strict=True))
    # the geometry does not depend on the appear mode
    c = resolve_footholds(load_scenario("pegs", ["pegs.appear=all"]))
    assert [(f.x, f.y) for f in c] == [(f.x, f.y) for f in a]
    assert all(f.t_appear == 0.0 for f in c)


def test_course_flat_and_list() -> None:
    assert resolve_footholds(load_scenario("pegs", ["terrain.kind=flat"])) == []
    sc = load_scenario(
        "flat",
        [
            "pegs.layout=list",
            "pegs.list=[{x: 0.3, y: 0.1}, {x: 0.5, y: -0.1, z: 0.05, radius: 0.03, t_appear: 4}]",
        ],
    )
    assert resolve_footholds(sc) == [
        Foothold(0, 0.3, 0.1, 0.0, 0.04, 0.0),
        Foothold(1, 0.5, -0.1, 0.05, 0.03, 4.0),
    ]


def test_course_reach_guard() -> None:
    # the construction-time bound is what keeps every generated course reachable
    PegsConfig(step_length_m=0.12, jitter_m=0.01)
    PegsConfig(step_length_m=0.10, jitter_m=0.03)  # issue 4's jitter variant of the default course
    with pytest.raises(ScenarioError, match="step_length_m"):
        PegsConfig(step_length_m=0.125, jitter_m=0.01)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    friction=st.floats(0.01, 2.0),
    step=st.floats(0.0, 0.115),
    jitter=st.floats(0.0, 0.01),
    steps=st.integers(0, 30),
    height=st.floats(0.0, 0.3),
    seed=st.integers(0, 2**32),
    delay=st.tuples(st.floats(0.0, 10.0), st.floats(0.0, 10.0)).map(sorted),
    appear=st.sampled_from(["all", "sequential"]),
)
def test_course_property(
    friction: float, step: float, jitter: float, steps: int, height: float, seed: int,
    delay: list[float], appear: str,
) -> None:
    sc = load_scenario(
        "pegs",
        [
            f"terrain.friction={friction!r}",
            f"pegs.step_length_m={step!r}",
            f"pegs.jitter_m={jitter!r}",
            f"pegs.steps={steps}",
            f"pegs.height_m={height!r}",
            f"pegs.appear_delay_s=[{delay[0]!r}, {delay[1]!r}]",
            f"pegs.appear={appear}",
        ],
        seed=seed,
    )
    assert sc.terrain.friction == friction and sc.pegs.steps == steps and sc.seed == seed
    _check_course(sc, resolve_footholds(sc))


def test_unknown_field_with_a_newline_in_its_name_is_one_line(tmp_path: Path) -> None:
    # A quoted YAML key may hold a newline (found by tests/test_fuzz_loaders.py): the message shows
    # it escaped, the error's field keeps it as it is.
    path = tmp_path / "s.yaml"
    path.write_text('"seed\\nx": 1\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(path))
    msg = str(info.value)
    assert "\n" not in msg and "'seed\\nx'" in msg and "unknown field" in msg
    assert info.value.field == "seed\nx"
