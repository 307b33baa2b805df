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
import threading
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
    #: what survived means: "robot" (not fell, hold completed) or "network" (that, and the network
    #: held the pushed hold to its end: no hand-over to the teacher; --policy nn only)
    rule: str = "robot"

    def __post_init__(self) -> None:
        from controller.core import POLICIES
        from go2.constants import PAIRS

        if self.rule not in ("robot", "network"):
            raise SweepError(f"--survive: {self.rule!r} is not allowed; allowed: robot, network")
        if self.rule == "network" and self.policy != "nn":
            raise SweepError(f"--survive network: needs --policy nn (got {self.policy!r})")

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


def run_campaign(campaign: Any, specs: Sequence[Any], own_engine: bool = False,
                 on_submit: Callable[[Any], None] | None = None) -> list[dict[str, Any]]:
    """Every run of ``specs`` through ``campaign``: their records, in order; the campaign's engine
    is closed at the end when ``own_engine`` (the sweep made it).

    A sweep needs every run: when one did not finish (Ctrl-C, or its processes stopped by a signal)
    this raises :class:`tools.campaign.CampaignInterrupted`; the finished runs are kept, and the
    sweep started again runs only the others."""
    from tools.campaign import CampaignInterrupted

    try:
        recs = campaign.run_all(specs, on_submit=on_submit)
        if any(r.get("status") == "interrupted" for r in recs):
            raise CampaignInterrupted(campaign.summary())
        return recs
    finally:
        if own_engine:
            campaign.engine.close()


def push_spec(cfg: PushSweepConfig, direction: str, force_n: float) -> Any:
    """The campaign run of one trial (a lockstep balance run with one push; its hold phase read back)."""
    from go2.scenario import scenario_to_dict
    from tools.campaign import RunSpec

    return RunSpec(
        label=f"{direction}-{force_n:07.3f}N", scenario=scenario_to_dict(push_scenario(cfg, direction, force_n)),
        policy=cfg.policy, clock="lockstep", duration_s=push_timing(cfg)["duration_s"],
        facts=(f"hold_phase:{cfg.pair}",), params={"direction": direction, "force_n": float(force_n)},
    )


def trial_from_record(cfg: PushSweepConfig, direction: str, force_n: float, rec: Mapping[str, Any]) -> dict[str, Any]:
    """A trial's verdict from its campaign record; a run that did not finish raises (the search cannot go on)."""
    if rec.get("status") == "interrupted":
        raise KeyboardInterrupt
    run_dir = Path(rec.get("run_dir", ""))
    if rec.get("status") != "ok":
        raise SweepError(
            f"trial {direction} {force_n:g} N: the run failed ({rec.get('reason')}); see {run_dir}/sim.log, "
            "controller.log"
        )
    out = push_verdict(cfg, direction, force_n, rec["report"], rec["facts"]["hold_phase"], run_dir)
    out["reused"] = bool(rec.get("reused"))
    out["attempts"] = len(rec.get("attempts", [])) or 1
    return out


def run_push_trial(cfg: PushSweepConfig, direction: str, force_n: float, campaign: Any = None) -> dict[str, Any]:
    """One trial through ``campaign`` (default: a one-run local campaign in ``cfg.out_dir``)."""
    from tools.campaign import Campaign, LocalEngine

    own = campaign is None
    if own:
        campaign = Campaign(Path(cfg.out_dir), LocalEngine(jobs=1), name="sweep-push")
    try:
        rec = campaign.submit(push_spec(cfg, direction, force_n)).result()
    finally:
        if own:
            campaign.engine.close()
    return trial_from_record(cfg, direction, force_n, rec)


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
    # The selector's hand-overs in the pushed hold: with the networks, a trial survived with a
    # hand-over is the teacher's survival, not the network's.
    t0, t1 = timing["hold_start_s"], timing["hold_end_s"]
    handoffs = [h for h in report.get("selector_handoffs") or [] if h.get("pair") == cfg.pair
                and t0 - 1e-9 <= float(h.get("t", -1.0)) <= t1 + 1e-9]
    survived = (not fell) and bool(hold_completed)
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
        "survived": survived if cfg.rule == "robot" else survived and not handoffs,
        "robot_survived": survived,
        "handoffs": handoffs,
        "network_held": cfg.policy == "nn" and not handoffs,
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
    trial: Callable[[PushSweepConfig, str, float], dict[str, Any]] | None = None,
    on_start: Callable[[str, float], None] | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    engine: Any = None,
) -> dict[str, Any]:
    """The push sweep over ``cfg.directions`` (each direction's search in its own thread, trials
    through one campaign on ``engine``, default a local pool of one); writes ``cfg.out_dir/sweep.json``
    after each trial. ``trial`` replaces the campaign (tests)."""
    from tools.campaign import Campaign, CampaignInterrupted, LocalEngine

    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    campaign = None
    own_engine = False
    if trial is None:
        own_engine = engine is None
        engine = engine if engine is not None else LocalEngine(jobs=1)
        campaign = Campaign(out, engine, name="sweep-push")

        def trial(c: PushSweepConfig, d: str, f: float) -> dict[str, Any]:
            return run_push_trial(c, d, f, campaign)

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
        "planned lowering" + (", with no hand-over from the network to the teacher in the hold"
                              if cfg.rule == "network" else ""),
        "rule": cfg.rule,
        "timing": push_timing(cfg),
        "out_dir": str(out),
        "complete": False,
        "directions": {d: {"trials": []} for d in cfg.directions},
    }
    lock = threading.Lock()

    def save() -> None:
        with lock:
            if campaign is not None:
                result["campaign"] = campaign.summary()
            (out / "sweep.json").write_text(json.dumps(result, indent=2))

    def search(direction: str) -> None:
        done: list[dict[str, Any]] = result["directions"][direction]["trials"]

        def one(force: float) -> dict[str, Any]:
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

    # Ctrl-C (or a trial that did not finish) stops the campaign: its runs stop, none is kept as finished
    try:
        if len(cfg.directions) == 1 or campaign is None:
            for d in cfg.directions:
                search(d)
        else:
            pool = ThreadPoolExecutor(max_workers=len(cfg.directions))
            try:
                for fut in [pool.submit(search, d) for d in cfg.directions]:
                    fut.result()
            except KeyboardInterrupt:
                campaign.interrupt()  # before the pool is left (it waits for both searches): their runs stop
            finally:
                pool.shutdown(wait=True)
    except CampaignInterrupted:
        raise
    except KeyboardInterrupt:
        if campaign is None:
            raise
        campaign.interrupt()
    finally:
        if own_engine and engine is not None:
            engine.close()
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
            "| force [N] | fell | two-leg hold [s] | hold phase [s] | hand-overs to the teacher | survived | run dir |",
            "|---|---|---|---|---|---|---|",
        ]
        for t in r["trials"]:
            hand = "; ".join(f"t = {h['t']:g} s: {h.get('why', '')}" for h in t.get("handoffs") or []) or "none"
            lines.append(
                f"| {_f(float(t['force_n']))} | {_f(t['fell'])} | {_f(t['hold_s'])} | {_f(t.get('hold_phase_s'))} | "
                f"{hand.replace('|', '/')} | {_f(t['survived'])} | {t.get('run_dir', '-')} |"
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


def gait_specs(cfg: GaitSweepConfig) -> list[Any]:
    """The campaign's runs (variant x policy), validated before any run starts."""
    from go2.scenario import scenario_to_dict
    from tools.campaign import RunSpec

    return [
        RunSpec(label=f"{v.name}-{p}", scenario=scenario_to_dict(sc), policy=p, clock=cfg.clock,
                duration_s=cfg.duration_s, params={"variant": v.name, "policy": p, "sets": list(v.sets)})
        for v, p, sc in gait_scenarios(cfg)
    ]


def gait_row_from_record(cfg: GaitSweepConfig, rec: Mapping[str, Any]) -> dict[str, Any]:
    prm = rec.get("params", {})
    v = Variant(str(prm.get("variant")), tuple(prm.get("sets", ())))
    rc = rec.get("rc")
    rc = 0 if rec.get("status") == "ok" else (rc if isinstance(rc, int) and rc != 0 else 1)
    row = gait_row(v, str(prm.get("policy")), rec.get("report") or {}, rc, rec.get("run_dir", ""), cfg.clock)
    row["reused"] = bool(rec.get("reused"))
    row["attempts"] = len(rec.get("attempts", [])) or 1
    if rec.get("status") != "ok":
        row["reason"] = rec.get("reason")
    return row


def sweep_gait(
    cfg: GaitSweepConfig,
    on_start: Callable[[str, str], None] | None = None,
    on_done: Callable[[dict[str, Any]], None] | None = None,
    engine: Any = None,
) -> dict[str, Any]:
    """Run the matrix as one campaign on ``engine`` (default: a local pool of ``cfg.jobs``); finished
    runs of an earlier sweep in ``cfg.out_dir`` are reused. Writes sweep.json and table.md there."""
    from tools.campaign import Campaign, LocalEngine

    specs = gait_specs(cfg)
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    index = {s.digest(): i for i, s in enumerate(specs)}
    rows: list[dict[str, Any] | None] = [None] * len(specs)
    lock = threading.Lock()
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
        with lock:
            done = [r for r in rows if r is not None]
            result["rows"] = done
            result["campaign"] = campaign.summary()
            (out / "sweep.json").write_text(json.dumps(result, indent=2))
            (out / "table.md").write_text(format_gait_table(done) + "\n")

    def verdict(spec: Any, rec: Mapping[str, Any]) -> tuple[bool, list[str]]:
        row = gait_row_from_record(cfg, rec)
        return row["pass"], row["failed"]

    def finished(spec: Any, rec: dict[str, Any]) -> None:
        row = gait_row_from_record(cfg, rec)
        rows[index[rec["hash"]]] = row
        save()
        if on_done:
            on_done(row)

    campaign = Campaign(out, engine if engine is not None else LocalEngine(jobs=cfg.jobs), verdict=verdict,
                        on_done=finished, name="sweep-gait")
    run_campaign(campaign, specs, own_engine=engine is None,
                 on_submit=(lambda spec: on_start(spec.params["variant"], spec.policy)) if on_start else None)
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


# ---------------------------------------------------------------------------------------------
# sweep-map: a two-parameter campaign of balance push trials, read as a robustness map

#: axis key that sets the push force [N] (in the map's push direction); any other key is a scenario
#: override (``dotted.key``), e.g. ``payload_kg`` or ``terrain.friction``.
PUSH_AXIS = "push_n"


@dataclass(frozen=True)
class Axis:
    key: str
    values: tuple[float, ...]


def parse_axis(option: str, text: str) -> Axis:
    """``key=v1,v2,...`` (numbers, at least two, distinct)."""
    key, eq, body = text.partition("=")
    key = key.strip()
    if not eq or not key:
        raise SweepError(f"{option}: {text!r} is not key=v1,v2,...; allowed: e.g. payload_kg=0,0.5,1,1.5")
    vals: list[float] = []
    for item in body.split(","):
        try:
            v = float(item)
        except ValueError:
            raise SweepError(
                f"{option}: {item.strip()!r} in {text!r} is not a number; allowed: key=v1,v2,..."
            ) from None
        if not math.isfinite(v):
            raise SweepError(f"{option}: {item.strip()!r} in {text!r} is not finite; allowed: finite numbers")
        vals.append(v)
    if len(vals) < 2 or len(set(vals)) != len(vals):
        raise SweepError(f"{option}: {text!r} is not allowed; allowed: at least two distinct values")
    if key == PUSH_AXIS and min(vals) < 0:
        raise SweepError(f"{option}: {text!r} is not allowed; allowed: push forces >= 0 N")
    return Axis(key, tuple(vals))


#: metrics a map may show: the trial record's and the report's numbers
MAP_METRICS = ("com_max_hold_m", "support_slip_max_m", "hold_s", "com_rmse_m", "fell_at_s", "base_height_final_m")


@dataclass(frozen=True)
class MapConfig:
    """A grid of lockstep balance trials: x values x y values, a push per trial, one metric shown."""

    x: Axis
    y: Axis
    policy: str = "vbl"
    pair: str = "rflh"
    direction: str = "lateral"
    push_n: float = 0.0  #: push force when neither axis is push_n [N] (0: no push)
    push_duration_s: float = 0.1
    push_at_s: float = 0.5
    settle_s: float = 1.0
    hold_s: float = 2.0
    metric: str = "com_max_hold_m"
    sets: tuple[str, ...] = ()
    out_dir: Path = field(default_factory=lambda: Path("runs") / f"sweep-map-{time.strftime('%Y%m%d-%H%M%S')}")

    def __post_init__(self) -> None:
        if self.x.key == self.y.key:
            raise SweepError(f"--y: {self.y.key!r} is the --x key too; allowed: two different keys")
        if self.direction not in DIRECTIONS:
            raise SweepError(f"--direction: {self.direction!r} is not allowed; allowed: {', '.join(DIRECTIONS)}")
        if self.metric not in MAP_METRICS:
            raise SweepError(f"--metric: {self.metric!r} is not allowed; allowed: {', '.join(MAP_METRICS)}")
        if not (math.isfinite(self.push_n) and self.push_n >= 0):
            raise SweepError(f"--push: {self.push_n!r} is not allowed; allowed: a number >= 0 N")
        self.push_config()  # policy, pair, timing

    def push_config(self, extra: Sequence[str] = ()) -> PushSweepConfig:
        return PushSweepConfig(
            policy=self.policy, directions=(self.direction,), pair=self.pair, push_duration_s=self.push_duration_s,
            push_at_s=self.push_at_s, settle_s=self.settle_s, hold_s=self.hold_s, sets=(*self.sets, *extra),
            out_dir=self.out_dir,
        )


def _axis_set(axis: Axis, v: float) -> list[str]:
    return [] if axis.key == PUSH_AXIS else [f"{axis.key}={v!r}"]


def map_cells(cfg: MapConfig) -> list[tuple[float, float, PushSweepConfig, float]]:
    """(x, y, trial config, push force) of each cell, rows of y then x."""
    out = []
    for yv in cfg.y.values:
        for xv in cfg.x.values:
            force = xv if cfg.x.key == PUSH_AXIS else yv if cfg.y.key == PUSH_AXIS else cfg.push_n
            out.append((xv, yv, cfg.push_config([*_axis_set(cfg.x, xv), *_axis_set(cfg.y, yv)]), force))
    return out


def map_spec(cfg: MapConfig, xv: float, yv: float, pcfg: PushSweepConfig, force: float) -> Any:
    from go2.scenario import ScenarioError, load_scenario, scenario_to_dict
    from tools.campaign import RunSpec

    sets = push_overrides(pcfg, cfg.direction, force)
    if force <= 0:
        sets = [s for s in sets if not s.startswith("pushes=")]
    try:
        sc = load_scenario("balance", sets)
    except ScenarioError as exc:
        raise SweepError(f"cell {cfg.x.key}={xv:g}, {cfg.y.key}={yv:g}: {exc}") from None
    return RunSpec(
        label=f"{slug(cfg.x.key)}={xv:g}_{slug(cfg.y.key)}={yv:g}", scenario=scenario_to_dict(sc), policy=cfg.policy,
        clock="lockstep", duration_s=push_timing(pcfg)["duration_s"], facts=(f"hold_phase:{cfg.pair}",),
        params={"x": xv, "y": yv, "force_n": force}, plots=False,
    )


def map_cell(cfg: MapConfig, pcfg: PushSweepConfig, rec: Mapping[str, Any]) -> dict[str, Any]:
    """A cell from its record: pass = the trial survived (sweep-push's rule); the metric's value."""
    prm = rec.get("params", {})
    cell: dict[str, Any] = {"x": prm.get("x"), "y": prm.get("y"), "force_n": prm.get("force_n"),
                            "run_dir": rec.get("run_dir"), "status": rec.get("status")}
    if rec.get("status") != "ok":
        cell.update(passed=False, reason=rec.get("reason"), value=None, why=["run_failed"])
        return cell
    t = push_verdict(pcfg, cfg.direction, float(prm.get("force_n", 0.0)), rec["report"], rec["facts"]["hold_phase"],
                     rec.get("run_dir", ""))
    v = t.get(cfg.metric, rec["report"].get(cfg.metric))
    why = (["fell"] if t["fell"] else []) + ([] if t["hold_completed"] else ["hold_not_completed"])
    cell.update(passed=bool(t["survived"]), value=v if isinstance(v, int | float) else None, why=why,
                fell=t["fell"], hold_s=t["hold_s"])
    return cell


def sweep_map(cfg: MapConfig, engine: Any = None, on_done: Callable[[dict[str, Any]], None] | None = None
              ) -> dict[str, Any]:
    """The grid as one campaign; writes map.json, map.md (table) and map.png under ``cfg.out_dir``."""
    from tools.campaign import Campaign, LocalEngine

    cells = map_cells(cfg)
    specs = [map_spec(cfg, *c) for c in cells]  # every cell validated before any run
    pcfgs = {s.digest(): c[2] for s, c in zip(specs, cells, strict=True)}
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def verdict(spec: Any, rec: Mapping[str, Any]) -> tuple[bool, list[str]]:
        c = map_cell(cfg, pcfgs[spec.digest()], rec)
        return c["passed"], c["why"]

    def finished(spec: Any, rec: dict[str, Any]) -> None:
        if on_done:
            on_done(map_cell(cfg, pcfgs[spec.digest()], rec))

    campaign = Campaign(out, engine if engine is not None else LocalEngine(jobs=1), verdict=verdict,
                        on_done=finished, name="sweep-map")
    recs = run_campaign(campaign, specs, own_engine=engine is None)
    res = {
        "command": "sweep-map",
        "x": {"key": cfg.x.key, "values": list(cfg.x.values)},
        "y": {"key": cfg.y.key, "values": list(cfg.y.values)},
        "policy": cfg.policy, "pair": cfg.pair, "direction": cfg.direction, "push_n": cfg.push_n,
        "push_duration_s": cfg.push_duration_s, "push_at_s": cfg.push_at_s, "settle_s": cfg.settle_s,
        "hold_s": cfg.hold_s, "metric": cfg.metric, "sets": list(cfg.sets),
        "pass_rule": f"not fell and two-leg hold of {cfg.pair} >= {HOLD_FRACTION:g} * hold_s, ending in the planned "
        "lowering",
        "cells": [map_cell(cfg, pcfgs[s.digest()], r) for s, r in zip(specs, recs, strict=True)],
        "campaign": campaign.summary(),
        "out_dir": str(out),
    }
    (out / "map.json").write_text(json.dumps(res, indent=2))
    plot_map(res, out / "map.png")
    return res


def _axis_label(key: str) -> str:
    return "push force [N]" if key == PUSH_AXIS else key


def plot_map(res: Mapping[str, Any], path: Path) -> None:
    """Two heat maps side by side: pass/fail, and the metric (failed cells hatched)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import ListedColormap

    xs, ys = res["x"]["values"], res["y"]["values"]
    ok = np.full((len(ys), len(xs)), np.nan)
    val = np.full((len(ys), len(xs)), np.nan)
    for c in res["cells"]:
        i, j = ys.index(c["y"]), xs.index(c["x"])
        ok[i, j] = 1.0 if c["passed"] else 0.0
        if c.get("value") is not None:
            val[i, j] = c["value"]
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.8), dpi=80)
    axes[0].imshow(ok, origin="lower", cmap=ListedColormap(["#d62728", "#2ca02c"]), vmin=0, vmax=1, aspect="auto")
    axes[0].set_title(f"pass (green) / fail (red), {res['policy']}, pair {res['pair']}", fontsize=9)
    im = axes[1].imshow(val, origin="lower", cmap="viridis", aspect="auto")
    axes[1].set_title(res["metric"], fontsize=9)
    fig.colorbar(im, ax=axes[1], shrink=0.85)
    for ax in axes:
        ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        ax.set_xlabel(_axis_label(res["x"]["key"]))
        ax.set_ylabel(_axis_label(res["y"]["key"]))
    for i in range(len(ys)):
        for j in range(len(xs)):
            if ok[i, j] == 0.0:
                axes[1].text(j, i, "x", ha="center", va="center", color="white", fontsize=11)
            if np.isfinite(val[i, j]):
                axes[0].text(j, i, f"{val[i, j]:.3g}", ha="center", va="center", color="white", fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def format_map_table(res: Mapping[str, Any]) -> str:
    """Markdown: rows y, columns x; a cell is ``pass``/``FAIL (why)`` and the metric's value."""
    xs, ys = res["x"]["values"], res["y"]["values"]
    by = {(c["x"], c["y"]): c for c in res["cells"]}
    head = f"{_axis_label(res['y']['key'])} \\ {_axis_label(res['x']['key'])}"
    lines = ["| " + " | ".join([head, *[f"{v:g}" for v in xs]]) + " |", "|" + "---|" * (len(xs) + 1)]
    for yv in reversed(ys):
        cells = [f"{yv:g}"]
        for xv in xs:
            c = by.get((xv, yv))
            if c is None:
                cells.append("-")
                continue
            v = "-" if c.get("value") is None else f"{c['value']:.4g}"
            cells.append(f"pass {v}" if c["passed"] else f"FAIL ({', '.join(c.get('why', []))}) {v}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_map_doc(res: Mapping[str, Any], command: str, commit: str, date: str, png: str) -> str:
    """The map's markdown: headed by the command that made it, the commit and the date."""
    s = res["campaign"]
    return "\n".join([
        f"# Robustness map: {_axis_label(res['x']['key'])} x {_axis_label(res['y']['key'])}",
        "",
        f"Command: `{command}` · commit {commit} · {date}",
        "",
        f"Policy {res['policy']}, pair {res['pair']} held {res['hold_s']:g} s after a "
        f"{res['settle_s']:g} s settle; push {res['direction']} {res['push_duration_s']:g} s long, "
        f"{res['push_at_s']:g} s into the hold. Lockstep runs.",
        "",
        f"A cell passes when {res['pass_rule']}. Each cell also shows `{res['metric']}`.",
        "",
        f"![robustness map]({png})",
        "",
        format_map_table(res),
        "",
        f"Campaign: {s['runs']} runs (ran {s['ran']}, reused {s['reused']}, retried {s['retried']}, "
        f"failed {s['failed']}), engine {s['engine']}."
        + (f" The {s['reused']} reused cells are results kept in the --out folder from an earlier start of this "
           "command over the same run specifications (same hashes)." if s["reused"] else ""),
        "",
    ])


# ---------------------------------------------------------------------------------------------
# collect-many: teacher data over a family of plants


def collect_spec(variant: Variant, pair: str, duration: float, segment: float, displacement: float, ramp: float,
                 clock: str, plots: bool) -> Any:
    """One ``ultraslow collect`` run (balance scenario, one pair, the collect controller arguments) as a spec."""
    import dataclasses

    from controller.collect import CollectConfig, CollectError
    from controller.schedule import ScheduleConfig
    from go2.constants import PAIRS
    from go2.scenario import ScenarioError, load_scenario, scenario_to_dict
    from tools.campaign import RunSpec

    if pair not in PAIRS:
        raise SweepError(f"--pair: {pair!r} is not allowed; allowed: {', '.join(PAIRS)}")
    try:
        sc = load_scenario("balance", list(variant.sets))
        cc = CollectConfig(pair=pair, duration_s=duration, segment_s=segment, displacement_m=displacement,
                           ramp_s=ramp, seed=sc.seed)
        if sc.terrain.kind != "flat":
            raise SweepError(f"--variant {variant.name!r}: terrain.kind {sc.terrain.kind!r} is not allowed for "
                             "collect; allowed: flat")
        total = cc.run_duration_s(ScheduleConfig.from_gait(sc.gait))
        sc = dataclasses.replace(
            sc, name=f"collect-{pair}",
            description=f"Teacher data collection on {pair}: {cc.n_samples} two-leg samples in {cc.n_segments} "
            f"segments of {segment:g} s, CoM targets within {displacement:g} m",
            duration_s=total, gait=dataclasses.replace(sc.gait, pairs=(pair,)),
        )
    except (ScenarioError, CollectError) as exc:
        raise SweepError(f"--variant {variant.name!r}: {exc}") from None
    args = ("--collect", pair, "--collect-duration", repr(duration), "--collect-segment", repr(segment),
            "--collect-displacement", repr(displacement), "--collect-ramp", repr(ramp))
    return RunSpec(label=f"{variant.name}-{pair}", scenario=scenario_to_dict(sc), policy="vbl", clock=clock,
                   duration_s=total, controller_args=args, plots=plots,
                   params={"variant": variant.name, "sets": list(variant.sets), "pair": pair,
                           "samples_expected": cc.n_samples})


def collect_row(rec: Mapping[str, Any]) -> dict[str, Any]:
    """A collect run's row: its dataset log, samples, whether it is complete (read from the run folder)."""
    prm = rec.get("params", {})
    run_dir = Path(rec.get("run_dir", ""))
    col: dict[str, Any] = {}
    try:
        col = json.loads((run_dir / "controller_summary.json").read_text()).get("collect") or {}
    except (OSError, ValueError):
        col = {}
    rep = rec.get("report") or {}
    fell = bool(rep.get("fell", True))
    complete = bool(col.get("complete"))
    ok = rec.get("status") == "ok" and complete and not fell
    why = [] if ok else (["run_failed"] if rec.get("status") != "ok" else []) + (["fell"] if fell else []) + (
        [] if complete else ["incomplete"])
    return {"variant": prm.get("variant"), "pair": prm.get("pair"), "log": str(run_dir / "run.mcap"),
            "samples": col.get("samples", 0), "samples_expected": prm.get("samples_expected"),
            "segments": col.get("segments", 0), "fell": fell, "complete": complete, "pass": ok, "failed": why,
            "reason": rec.get("reason"), "reused": bool(rec.get("reused")), "wall_s": rep.get("wall_s")}


def collect_many(specs: Sequence[Any], out_dir: Path, engine: Any = None,
                 on_done: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """The collect runs as one campaign; writes collect.json under ``out_dir``."""
    from tools.campaign import Campaign, LocalEngine

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    def verdict(spec: Any, rec: Mapping[str, Any]) -> tuple[bool, list[str]]:
        row = collect_row(rec)
        return row["pass"], row["failed"]

    campaign = Campaign(out, engine if engine is not None else LocalEngine(jobs=1), verdict=verdict,
                        name="collect-many", on_done=(lambda s, r: on_done(collect_row(r))) if on_done else None)
    recs = run_campaign(campaign, specs, own_engine=engine is None)
    res = {"command": "collect-many", "rows": [collect_row(r) for r in recs], "campaign": campaign.summary(),
           "out_dir": str(out)}
    (out / "collect.json").write_text(json.dumps(res, indent=2))
    return res
