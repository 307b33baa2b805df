"""Sweeps over many runs: ``ultraslow sweep-push`` and ``ultraslow sweep-gait``.

``sweep-push`` finds, per push direction, the largest push [N] (of a fixed duration [s]) that a
policy survives during a two-leg hold of the ``balance`` schedule: one lockstep run per trial
force, searched by bisection (:func:`bisect_max_force`, a pure function of a trial callable).
A trial survives when the simulator's ground truth says the robot did not fall *and* the pushed
pair's two-leg hold ran to its end (a fallback to four legs, i.e. an early lowering, is not
surviving the push on two legs).

``sweep-gait`` runs a matrix of ``pegs`` course runs (variants x policies) and tabulates the
course metrics against the project's targets (:data:`GAIT_TARGETS`).

Every run keeps its own folder (logs, report.json) under the sweep's folder, and the sweep
writes ``sweep.json`` there (rewritten after each run, so an interrupted sweep keeps what it
measured). Units: forces [N], times [s], lengths [m].
"""

from __future__ import annotations

import json
import math
import re
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: push directions: unit force vectors, world frame (x forward, y left).
DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "lateral": (0.0, 1.0, 0.0),
    "forward": (1.0, 0.0, 0.0),
}
HOLD_FRACTION = 0.9  #: a trial's two-leg hold must last this share of gait.hold_s
TAIL_S = 3.0  #: simulated time after the planned hold end (lowering and a settle) [s]


class SweepError(ValueError):
    """Bad sweep input or a failed run (one line: option, value, what is allowed)."""


# ---------------------------------------------------------------------------------------------
# The search (pure)


def bisection_trials(max_force: float, tol: float) -> int:
    """The most trials :func:`bisect_max_force` runs: the check at ``max_force`` and the halvings."""
    if max_force <= tol:
        return 1
    return 1 + math.ceil(math.log2(max_force / tol))


def bisect_max_force(
    trial: Callable[[float], Mapping[str, Any]], max_force: float, tol: float
) -> dict[str, Any]:
    """Largest force that survives, by bisection on [0, max_force] down to ``tol``.

    ``trial(force)`` runs one trial and returns a mapping with a bool ``survived`` (kept as it
    is in the returned ``trials``). ``max_force`` is tried first; if it survives the bound is
    ``>= max_force`` and the search stops. Else 0 N is taken as survived (not run) and the
    interval [survived, failed] is halved until it is at most ``tol`` wide.

    Returns ``largest_survived_n`` (``None`` when no trial survived), ``smallest_failed_n``
    (``None`` when none failed), ``at_least_max`` (max_force survived), ``bracket_n``
    ([survived, failed] at the end) and ``trials`` (in the order run). Bisection assumes that a
    trial that survives a force survives every smaller one (its own trials cannot show otherwise:
    each lies inside the current bracket).
    """
    if not (math.isfinite(max_force) and max_force > 0):
        raise SweepError(f"--max-force: {max_force!r} is not allowed; allowed: a number > 0 N")
    if not (math.isfinite(tol) and tol > 0):
        raise SweepError(f"--tol: {tol!r} is not allowed; allowed: a number > 0 N")
    trials: list[dict[str, Any]] = []

    def run(force: float) -> bool:
        res = dict(trial(force))
        res.setdefault("force_n", force)
        trials.append(res)
        return bool(res["survived"])

    lo, hi = 0.0, float(max_force)
    at_least_max = run(hi)
    if at_least_max:
        lo = hi
    else:
        while hi - lo > tol:
            mid = 0.5 * (lo + hi)
            if run(mid):
                lo = mid
            else:
                hi = mid
    ok = [float(t["force_n"]) for t in trials if t["survived"]]
    bad = [float(t["force_n"]) for t in trials if not t["survived"]]
    return {
        "largest_survived_n": max(ok) if ok else None,
        "smallest_failed_n": min(bad) if bad else None,
        "at_least_max": at_least_max,
        "bracket_n": [lo, None if at_least_max else hi],
        "trials": trials,
    }


# ---------------------------------------------------------------------------------------------
# sweep-push


def parse_directions(text: str) -> tuple[str, ...]:
    """``lateral``, ``forward`` or ``both`` (both: lateral, then forward)."""
    if text == "both":
        return ("lateral", "forward")
    if text in DIRECTIONS:
        return (text,)
    raise SweepError(f"--direction: {text!r} is not allowed; allowed: lateral, forward, both")


@dataclass(frozen=True)
class PushSweepConfig:
    """One push sweep: policy, pair, push shape, search bounds, balance schedule, folder."""

    policy: str = "vbl"
    directions: tuple[str, ...] = ("lateral", "forward")
    pair: str = "rflh"
    push_duration_s: float = 0.1
    push_at_s: float = 2.0  #: push start after the hold starts [s]
    max_force_n: float = 100.0
    tol_n: float = 1.0
    settle_s: float = 2.0
    hold_s: float = 6.0
    sets: tuple[str, ...] = ()  #: further scenario overrides (dotted.key=value)
    out_dir: Path = field(default_factory=lambda: Path("runs") / f"sweep-push-{time.strftime('%Y%m%d-%H%M%S')}")

    def __post_init__(self) -> None:
        from controller.core import POLICIES
        from go2.constants import PAIRS

        if self.policy not in POLICIES or self.policy == "stand":
            allowed = ", ".join(p for p in POLICIES if p != "stand")
            raise SweepError(f"--policy: {self.policy!r} is not allowed; allowed: {allowed}")
        if self.pair not in PAIRS:
            raise SweepError(f"--pair: {self.pair!r} is not allowed; allowed: {', '.join(PAIRS)}")
        for d in self.directions:
            if d not in DIRECTIONS:
                raise SweepError(f"--direction: {d!r} is not allowed; allowed: lateral, forward, both")
        _positive("--max-force", self.max_force_n, "N")
        _positive("--tol", self.tol_n, "N")
        _positive("--push-duration", self.push_duration_s, "s")
        _positive("--settle", self.settle_s, "s")
        _positive("--hold", self.hold_s, "s")
        if not (math.isfinite(self.push_at_s) and self.push_at_s >= 0):
            raise SweepError(f"--push-at: {self.push_at_s!r} is not allowed; allowed: a number >= 0 s")
        if self.push_at_s + self.push_duration_s > HOLD_FRACTION * self.hold_s:
            raise SweepError(
                f"--push-at: {self.push_at_s:g} s + --push-duration {self.push_duration_s:g} s is not allowed; "
                f"allowed: the push ends inside the first {HOLD_FRACTION:g} of --hold ({self.hold_s:g} s)"
            )


def _positive(name: str, v: float, unit: str) -> None:
    if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
        raise SweepError(f"{name}: {v!r} is not allowed; allowed: a number > 0 {unit}")


def push_timing(cfg: PushSweepConfig) -> dict[str, float]:
    """Planned hold start/end, push start and run duration [s] of a push trial.

    The balance schedule (``controller.schedule``): stand-up, settle, shift, unload, lift, then
    the hold; the run ends ``TAIL_S`` after the planned hold end (lowering and a settle).
    """
    from controller.schedule import ScheduleConfig

    sc = ScheduleConfig(pairs=(cfg.pair,), settle_s=cfg.settle_s, hold_s=cfg.hold_s)
    hold_start = sc.stand_s + sc.settle_s + sc.shift_s + sc.unload_s + sc.lift_s
    hold_end = hold_start + cfg.hold_s
    return {
        "hold_start_s": hold_start,
        "hold_end_s": hold_end,
        "push_t_s": hold_start + cfg.push_at_s,
        "duration_s": hold_end + TAIL_S,
    }


def push_overrides(cfg: PushSweepConfig, direction: str, force_n: float) -> list[str]:
    """The ``--set`` overrides of one trial (after the sweep's own ``cfg.sets``)."""
    timing = push_timing(cfg)
    f = [round(force_n * c, 6) + 0.0 for c in DIRECTIONS[direction]]
    push = {"t_s": round(timing["push_t_s"], 6), "force_n": f, "duration_s": cfg.push_duration_s}
    return [
        *cfg.sets,
        f"gait.pairs=[{cfg.pair}]",
        f"gait.settle_s={cfg.settle_s!r}",
        f"gait.hold_s={cfg.hold_s!r}",
        f"pushes={json.dumps([push])}",
    ]


def push_scenario(cfg: PushSweepConfig, direction: str, force_n: float) -> Any:
    from go2.scenario import ScenarioError, load_scenario

    try:
        return load_scenario("balance", push_overrides(cfg, direction, force_n))
    except ScenarioError as exc:
        raise SweepError(str(exc)) from None


def hold_phase(run_dir: Path, pair: str) -> dict[str, Any]:
    """The pair's first HOLD phase as the controller logged it (``/mode``): start, length, and
    whether it ended by the planned lowering (``None`` values when it was never reached)."""
    from go2.mcaplog import read_messages

    mode = f"TWO_LEG_{pair}"
    start: float | None = None
    end: float | None = None
    next_state: tuple[str, str] | None = None
    for _topic, t, m in read_messages(run_dir / "run.mcap", ["/mode"]):
        in_hold = m.get("mode") == mode and m.get("phase") == "hold"
        if start is None:
            if in_hold:
                start = float(t)
        elif not in_hold:
            end, next_state = float(t), (str(m.get("mode")), str(m.get("phase")))
            break
    return {
        "hold_start_s": start,
        "hold_end_s": end,
        "hold_phase_s": None if start is None or end is None else end - start,
        "hold_next": None if next_state is None else f"{next_state[0]}/{next_state[1]}",
    }


def run_push_trial(cfg: PushSweepConfig, direction: str, force_n: float) -> dict[str, Any]:
    """One lockstep balance run with one push; the trial's verdict and facts."""
    from tools.run import RunOptions, launch

    timing = push_timing(cfg)
    sc = push_scenario(cfg, direction, force_n)
    run_dir = Path(cfg.out_dir) / f"{direction}-{force_n:07.3f}N"
    report, rc = launch(
        RunOptions(scenario=sc, policy=cfg.policy, clock="lockstep", duration_s=timing["duration_s"], out_dir=run_dir)
    )
    if rc == 130:
        raise KeyboardInterrupt
    if rc != 0:
        procs = report.get("processes", {})
        why = ", ".join(f"{k} {v.get('exit')}" for k, v in procs.items()) or f"exit code {rc}"
        raise SweepError(
            f"trial {direction} {force_n:g} N: the run failed ({why}); see {run_dir}/sim.log, controller.log"
        )
    return push_verdict(cfg, direction, force_n, report, hold_phase(run_dir, cfg.pair), run_dir)


def push_verdict(
    cfg: PushSweepConfig,
    direction: str,
    force_n: float,
    report: Mapping[str, Any],
    phase: Mapping[str, Any],
    run_dir: Path | str,
) -> dict[str, Any]:
    """A trial's record from its report and logged hold phase (pure).

    survived = not fell, and the two-leg hold of the pushed pair held: the report's
    ``two_leg_hold_s[pair]`` >= HOLD_FRACTION * hold_s and the logged HOLD phase lasted that
    long too and ended in the planned lowering (an early lowering is the four-leg fallback).
    """
    timing = push_timing(cfg)
    fell = bool(report.get("fell", True))
    hold = float((report.get("two_leg_hold_s") or {}).get(cfg.pair, 0.0))
    need = HOLD_FRACTION * cfg.hold_s
    hold_phase_s = phase.get("hold_phase_s")
    hold_completed = (
        hold >= need
        and hold_phase_s is not None
        and hold_phase_s >= need
        and phase.get("hold_next") == f"TWO_LEG_{cfg.pair}/lower"
    )
    t_push = timing["push_t_s"]
    hs, he = phase.get("hold_start_s"), phase.get("hold_end_s")
    # The push lands inside the logged hold (a push after an early end is still "in" the plan).
    push_in_hold = hs is not None and hs <= t_push and t_push + cfg.push_duration_s <= hs + cfg.hold_s
    return {
        "direction": direction,
        "force_n": float(force_n),
        "force_vec_n": [force_n * c + 0.0 for c in DIRECTIONS[direction]],
        "push_t_s": t_push,
        "push_duration_s": cfg.push_duration_s,
        "fell": fell,
        "fell_at_s": report.get("fell_at_s"),
        "hold_s": hold,
        "hold_phase_s": hold_phase_s,
        "hold_next": phase.get("hold_next"),
        "hold_completed": bool(hold_completed),
        "survived": (not fell) and bool(hold_completed),
        "push_in_hold": bool(push_in_hold),
        "logged_hold_start_s": hs,
        "logged_hold_end_s": he,
        "support_slip_max_m": report.get("support_slip_max_m"),
        "com_max_hold_m": report.get("com_max_hold_m"),
        "wall_s": report.get("wall_s"),
        "run_dir": str(run_dir),
    }


def sweep_push(
    cfg: PushSweepConfig,
    trial: Callable[[PushSweepConfig, str, float], dict[str, Any]] = run_push_trial,
    on_start: Callable[[str, float], None] | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """The push sweep over ``cfg.directions``; writes ``cfg.out_dir/sweep.json`` after each trial."""
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "command": "sweep-push",
        "policy": cfg.policy,
        "pair": cfg.pair,
        "push_duration_s": cfg.push_duration_s,
        "push_at_s": cfg.push_at_s,
        "max_force_n": cfg.max_force_n,
        "tol_n": cfg.tol_n,
        "settle_s": cfg.settle_s,
        "hold_s": cfg.hold_s,
        "sets": list(cfg.sets),
        "survive_rule": f"not fell and two-leg hold of {cfg.pair} >= {HOLD_FRACTION:g} * hold_s, ending in the "
        "planned lowering",
        "timing": push_timing(cfg),
        "out_dir": str(out),
        "complete": False,
        "directions": {},
    }
    def save() -> None:
        (out / "sweep.json").write_text(json.dumps(result, indent=2))

    for direction in cfg.directions:
        done: list[dict[str, Any]] = []
        result["directions"][direction] = {"trials": done}

        def one(force: float, direction: str = direction, done: list[dict[str, Any]] = done) -> dict[str, Any]:
            if on_start:
                on_start(direction, force)
            rec = trial(cfg, direction, force)
            done.append(rec)
            save()
            if on_done:
                on_done(rec)
            return rec

        res = bisect_max_force(one, cfg.max_force_n, cfg.tol_n)
        res["push_in_hold_all"] = all(t.get("push_in_hold", True) for t in res["trials"])
        result["directions"][direction] = res
        save()
    result["complete"] = True
    save()
    return result


def _f(v: Any, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def format_push_result(res: Mapping[str, Any]) -> str:
    """Markdown: a summary table (one row per direction) and each direction's trials."""
    lines = [
        f"sweep-push: policy {res['policy']}, pair {res['pair']}, push {res['push_duration_s']:g} s at "
        f"t = {res['timing']['push_t_s']:g} s ({res['push_at_s']:g} s into the hold), max {res['max_force_n']:g} N, "
        f"tol {res['tol_n']:g} N",
        "",
        "| direction | largest survived [N] | smallest failed [N] | trials |",
        "|---|---|---|---|",
    ]
    for d, r in res["directions"].items():
        if "largest_survived_n" not in r:
            continue
        best = _f(r["largest_survived_n"])
        if r["at_least_max"]:
            best = f">= {_f(r['largest_survived_n'])} (max)"
        lines.append(f"| {d} | {best} | {_f(r['smallest_failed_n'])} | {len(r['trials'])} |")
    for d, r in res["directions"].items():
        lines += [
            "",
            f"{d}:",
            "",
            "| force [N] | fell | two-leg hold [s] | hold phase [s] | survived | run dir |",
            "|---|---|---|---|---|---|",
        ]
        for t in r["trials"]:
            lines.append(
                f"| {_f(float(t['force_n']))} | {_f(t['fell'])} | {_f(t['hold_s'])} | {_f(t.get('hold_phase_s'))} | "
                f"{_f(t['survived'])} | {t.get('run_dir', '-')} |"
            )
        if r.get("push_in_hold_all") is False:
            lines.append("warning: in some trials the push did not land inside the logged hold (see sweep.json)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# sweep-gait

#: (key, comparison, bound); deadline_miss_rate only with the realtime clock.
GAIT_TARGETS: tuple[tuple[str, str, Any], ...] = (
    ("fell", "==", False),
    ("com_rmse_m", "<=", 0.024),
    ("com_mae_m", "<=", 0.021),
    ("com_success_rate", ">=", 0.975),
    ("switch_error_max_m", "<=", 0.065),
    ("support_slip_max_m", "<=", 0.005),
    ("foot_placement_error_mean_m", "<=", 0.02),
    ("distance_m", ">=", 1.0),
    ("deadline_miss_rate", "<=", 0.01),
)
REALTIME_ONLY = ("deadline_miss_rate",)
GAIT_COLUMNS: tuple[str, ...] = (
    "fell",
    "steps",
    "distance_m",
    "com_rmse_m",
    "com_mae_m",
    "com_success_rate",
    "switch_error_max_m",
    "support_slip_max_m",
    "foot_placement_error_mean_m",
    "deadline_miss_rate",
    "realtime_factor",
    "wall_s",
)


@dataclass(frozen=True)
class Variant:
    """A named list of scenario overrides (``dotted.key=value``; ``seed=N`` sets the seed)."""

    name: str
    sets: tuple[str, ...]


DEFAULT_VARIANTS: tuple[Variant, ...] = (
    Variant("seed=0", ("seed=0",)),
    Variant("seed=1", ("seed=1",)),
    Variant("seed=2", ("seed=2",)),
    Variant("pegs.jitter_m=0.03", ("pegs.jitter_m=0.03",)),
    Variant("terrain.friction=0.5", ("terrain.friction=0.5",)),
    Variant("payload_kg=1.0", ("payload_kg=1.0",)),
    Variant("pegs.height_m=0.03", ("pegs.height_m=0.03",)),
)


def split_top_level(text: str, sep: str = ",") -> list[str]:
    """Split at ``sep`` outside brackets/braces and quotes (YAML values may hold commas)."""
    parts: list[str] = []
    cur: list[str] = []
    depth, quote = 0, ""
    for ch in text:
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == sep and depth == 0:
            parts.append("".join(cur))
            cur = []
            continue
        cur.append(ch)
    if quote or depth != 0:
        raise SweepError(f"--variant: {text!r} has unbalanced brackets or quotes; allowed: 'name:key=value,key=value'")
    parts.append("".join(cur))
    return parts


def parse_variant(text: str) -> Variant:
    """``'name:key=value,key=value'`` or ``'key=value,...'`` (then the text is the name)."""
    text = text.strip()
    if not text:
        raise SweepError("--variant: '' is empty; allowed: 'name:key=value,key=value'")
    name, body = text, text
    head, colon, rest = text.partition(":")
    if colon and "=" not in head:
        name, body = head.strip(), rest.strip()
        if not name:
            raise SweepError(f"--variant: {text!r} has an empty name; allowed: 'name:key=value,key=value'")
    sets: list[str] = []
    if body:
        for item in split_top_level(body):
            item = item.strip()
            key, eq, _value = item.partition("=")
            if not eq or not key.strip():
                raise SweepError(
                    f"--variant: {item!r} in {text!r} is not key=value; allowed: 'name:key=value,key=value'"
                )
            sets.append(item)
    return Variant(name, tuple(sets))


def parse_variants(texts: Sequence[str] | None) -> tuple[Variant, ...]:
    """Variants from ``--variant`` options (none: :data:`DEFAULT_VARIANTS`); names must differ."""
    if not texts:
        return DEFAULT_VARIANTS
    out = tuple(parse_variant(t) for t in texts)
    seen: set[str] = set()
    for v in out:
        if v.name in seen:
            raise SweepError(f"--variant: name {v.name!r} is used twice; allowed: distinct names")
        seen.add(v.name)
    return out


def parse_policies(text: str) -> tuple[str, ...]:
    from controller.core import POLICIES

    items = tuple(p.strip() for p in text.split(",") if p.strip())
    if not items:
        raise SweepError(f"--policies: {text!r} names no policy; allowed: a comma list of {', '.join(POLICIES)}")
    for p in items:
        if p not in POLICIES:
            raise SweepError(f"--policies: {p!r} is not allowed; allowed: a comma list of {', '.join(POLICIES)}")
    if len(set(items)) != len(items):
        raise SweepError(f"--policies: {text!r} names a policy twice; allowed: distinct policies")
    return items


def check_targets(report: Mapping[str, Any], clock: str) -> list[str]:
    """The target keys a run's report misses (a missing or non-finite metric fails)."""
    failed = []
    for key, op, bound in GAIT_TARGETS:
        if key in REALTIME_ONLY and clock != "realtime":
            continue
        v = report.get(key)
        if op == "==":
            ok = v is bound or v == bound
        elif not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
            ok = False
        else:
            ok = v <= bound if op == "<=" else v >= bound
        if not ok:
            failed.append(key)
    return failed


def slug(name: str) -> str:
    """A folder name for a variant name."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("_.")
    return s or "variant"


@dataclass(frozen=True)
class GaitSweepConfig:
    variants: tuple[Variant, ...] = DEFAULT_VARIANTS
    policies: tuple[str, ...] = ("nn", "vbl")
    scenario: str = "pegs"
    clock: str = "lockstep"
    duration_s: float | None = None
    jobs: int = 1
    out_dir: Path = field(default_factory=lambda: Path("runs") / f"sweep-gait-{time.strftime('%Y%m%d-%H%M%S')}")

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise SweepError(f"--clock: {self.clock!r} is not allowed; allowed: lockstep, realtime")
        if self.duration_s is not None:
            _positive("--duration", self.duration_s, "s")
        if not isinstance(self.jobs, int) or self.jobs < 1:
            raise SweepError(f"--jobs: {self.jobs!r} is not allowed; allowed: an integer >= 1")
        if not self.variants:
            raise SweepError("--variant: no variants; allowed: one or more")


def gait_scenarios(cfg: GaitSweepConfig) -> list[tuple[Variant, str, Any]]:
    """(variant, policy, scenario) of each run, validated before any run starts."""
    from go2.scenario import ScenarioError, load_scenario

    out = []
    for v in cfg.variants:
        try:
            sc = load_scenario(cfg.scenario, v.sets)
        except ScenarioError as exc:
            raise SweepError(f"--variant {v.name!r}: {exc}") from None
        for p in cfg.policies:
            out.append((v, p, sc))
    return out


def gait_row(variant: Variant, policy: str, report: Mapping[str, Any], rc: int, run_dir: Path | str,
             clock: str) -> dict[str, Any]:
    """One table row from a run's report (pure)."""
    row: dict[str, Any] = {"variant": variant.name, "policy": policy, "sets": list(variant.sets)}
    for k in GAIT_COLUMNS:
        row[k] = report.get(k)
    failed = check_targets(report, clock)
    if rc != 0:
        failed = ["run_failed", *failed]
    row["failed"] = failed
    row["pass"] = not failed
    row["rc"] = rc
    row["run_dir"] = str(run_dir)
    return row


def sweep_gait(
    cfg: GaitSweepConfig,
    on_start: Callable[[str, str], None] | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run the matrix (``cfg.jobs`` at a time); writes sweep.json and table.md under ``cfg.out_dir``."""
    from tools.run import RunOptions, launch

    runs = gait_scenarios(cfg)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any] | None] = [None] * len(runs)
    result: dict[str, Any] = {
        "command": "sweep-gait",
        "scenario": cfg.scenario,
        "clock": cfg.clock,
        "duration_s": cfg.duration_s,
        "policies": list(cfg.policies),
        "variants": [{"name": v.name, "sets": list(v.sets)} for v in cfg.variants],
        "targets": [
            {"key": k, "op": op, "bound": b, "realtime_only": k in REALTIME_ONLY} for k, op, b in GAIT_TARGETS
        ],
        "out_dir": str(out),
        "complete": False,
        "rows": [],
    }

    def save() -> None:
        done = [r for r in rows if r is not None]
        result["rows"] = done
        (out / "sweep.json").write_text(json.dumps(result, indent=2))
        (out / "table.md").write_text(format_gait_table(done) + "\n")

    def one(i: int) -> dict[str, Any]:
        v, p, sc = runs[i]
        if on_start:
            on_start(v.name, p)
        run_dir = out / f"{slug(v.name)}-{p}"
        report, rc = launch(
            RunOptions(scenario=sc, policy=p, clock=cfg.clock, duration_s=cfg.duration_s, out_dir=run_dir)
        )
        if rc == 130:
            raise KeyboardInterrupt
        return gait_row(v, p, report, rc, run_dir, cfg.clock)

    def finish(i: int, row: dict[str, Any]) -> None:
        rows[i] = row
        save()
        if on_done:
            on_done(row)

    if cfg.jobs == 1:
        for i in range(len(runs)):
            finish(i, one(i))
    else:
        with ThreadPoolExecutor(max_workers=cfg.jobs) as pool:
            futures = {pool.submit(one, i): i for i in range(len(runs))}
            for fut, i in futures.items():
                finish(i, fut.result())
    result["complete"] = True
    save()
    result["table_md"] = format_gait_table([r for r in rows if r is not None])
    return result


#: number format of each table column (lengths to 0.1 mm, rates to 0.1 %, wall time to 1 s)
_CELL_FORMAT = {
    "distance_m": ".3f",
    "com_rmse_m": ".4f",
    "com_mae_m": ".4f",
    "com_success_rate": ".3f",
    "switch_error_max_m": ".4f",
    "support_slip_max_m": ".4f",
    "foot_placement_error_mean_m": ".4f",
    "deadline_miss_rate": ".4f",
    "realtime_factor": ".2f",
    "wall_s": ".0f",
}


def _cell(v: Any, key: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        if not math.isfinite(v):
            return str(v)
        return format(v, _CELL_FORMAT.get(key, "g"))
    return str(v)


def format_gait_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown table: variant, policy, :data:`GAIT_COLUMNS`, pass (or the failed keys)."""
    head = ["variant", "policy", *GAIT_COLUMNS, "pass"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        verdict = "pass" if r.get("pass") else "FAIL: " + ", ".join(r.get("failed", []))
        cells = [str(r["variant"]).replace("|", "\\|"), str(r["policy"])]
        cells += [_cell(r.get(k), k) for k in GAIT_COLUMNS]
        cells.append(verdict)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
