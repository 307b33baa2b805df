"""Explicit link-fault rules of the controller: what to do about lost, stale or damped states.

A pure core, fed once per accepted state message by :func:`controller.main.run_controller`
(tick, motor flags, the receiver's drop counters, the controller's mode), returning at most
one :class:`Decision` per tick, which the runner logs on ``/fault`` and applies:

* ``hold``: a short gap (states missing for at most ``long_gap_ms``), an isolated damped
  state, or new receiver drops: keep commanding as usual (the estimator predicts through the
  gap).
* ``four_leg``: a long gap (> ``long_gap_ms``), repeated damping (``damping_states`` states
  with the watchdog's flag within ``damping_window_ms``) or a sustained loss (more than
  ``loss_fraction`` of the expected states missing over ``loss_window_ms``) while on two legs:
  ask the core to lower the lifted feet and stay on four legs
  (:meth:`controller.core.Controller.request_four_leg`). Asked once; later triggers hold.
* ``damp``: a very long loss (gap > ``damp_gap_ms``) in any mode but STAND-only policies'
  stand-up, or the core's own estimated fall (reported, the core already switched): DAMP,
  which stays.

Gaps are measured in simulated time from the state header's ``tick`` (units of 100 µs): the
nominal period is ``CONTROL_DT`` (one message every 2 ms), so a gap of g ms means
g/2 − 1 messages were lost (dropped, corrupted, in an outage, or late). A tick that does not
move forward (a republished first state) is no gap. Nothing here raises on any sequence of
inputs: a backward tick (a restarted simulator) restarts the tracking.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from go2.constants import CONTROL_DT, TICK_UNIT_S

DAMPING_FLAG = 0x04  # MOTOR_STATE flags bit2: the simulator's watchdog damping is active
RULES = ("hold", "four_leg", "damp")


class FaultRulesError(ValueError):
    """Bad fault-rule configuration (one line: field, value, allowed)."""


@dataclass(frozen=True)
class FaultRulesConfig:
    """Thresholds of the fault rules (module docstring).

    long_gap_ms [ms]: a gap beyond this while on two legs → four_leg (up to it: hold);
    damp_gap_ms [ms]: a gap beyond this → damp; damping_states [count] damped states within
    damping_window_ms [ms] while on two legs → four_leg; loss_fraction [0, 1] of the expected
    states missing over loss_window_ms [ms] while on two legs → four_leg.
    """

    long_gap_ms: float = 100.0
    damp_gap_ms: float = 2000.0
    damping_states: int = 10
    damping_window_ms: float = 500.0
    loss_fraction: float = 0.5
    loss_window_ms: float = 1000.0

    def __post_init__(self) -> None:
        for name in ("long_gap_ms", "damp_gap_ms", "damping_window_ms", "loss_window_ms"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise FaultRulesError(f"faults.{name}: {v!r} is not allowed; allowed: a finite number > 0 ms")
        if self.damp_gap_ms <= self.long_gap_ms:
            raise FaultRulesError(
                f"faults.damp_gap_ms: {self.damp_gap_ms!r} is not allowed; allowed: > long_gap_ms ({self.long_gap_ms})"
            )
        if not (isinstance(self.damping_states, int) and self.damping_states >= 1):
            raise FaultRulesError(
                f"faults.damping_states: {self.damping_states!r} is not allowed; allowed: an integer >= 1"
            )
        if not (isinstance(self.loss_fraction, int | float) and 0.0 < self.loss_fraction <= 1.0):
            raise FaultRulesError(f"faults.loss_fraction: {self.loss_fraction!r} is not allowed; allowed: (0, 1]")


@dataclass(frozen=True)
class Decision:
    """One rule firing: t [s], rule (hold | four_leg | damp), why, gap_ms [ms] since the
    previous accepted state, lost: messages missing in the gap, drops: new receiver drops,
    damped: motors with the damping flag in this state, mode: the controller's mode."""

    t: float
    rule: str
    why: str
    gap_ms: float
    lost: int = 0
    drops: int = 0
    damped: int = 0
    mode: str = ""

    def to_log(self) -> dict:
        return {
            "t": round(self.t, 6),
            "rule": self.rule,
            "why": self.why,
            "gap_ms": round(self.gap_ms, 3),
            "lost": self.lost,
            "drops": self.drops,
            "damped": self.damped,
            "mode": self.mode,
        }


@dataclass
class FaultRules:
    """The rules' memory; :meth:`observe` once per accepted state."""

    cfg: FaultRulesConfig = field(default_factory=FaultRulesConfig)
    last_tick: int | None = None
    last_drops: int = 0
    four_leg_asked: bool = False
    damped: bool = False
    fall_seen: bool = False
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(RULES, 0))
    max_gap_ms: float = 0.0
    lost_total: int = 0
    _damp_times: deque = field(default_factory=deque)  # [s] states with the damping flag
    _lost_log: deque = field(default_factory=deque)  # (t [s], lost) per gap

    def _count(self, d: Decision) -> Decision:
        self.counts[d.rule] = self.counts.get(d.rule, 0) + 1
        if d.rule == "four_leg":
            self.four_leg_asked = True
        elif d.rule == "damp":
            self.damped = True
        return d

    def observe(self, tick: int, flags, drops_total: int, mode: str) -> Decision | None:  # type: ignore[no-untyped-def]
        """One accepted state: header tick [100 µs], its 12 motor flags, the receiver's total
        drops so far, and the controller's mode before this tick (a ``Mode`` value)."""
        cfg = self.cfg
        t = tick * TICK_UNIT_S
        two_leg = mode.startswith("TWO_LEG")
        try:
            n_damped = sum(1 for f in flags if int(f) & DAMPING_FLAG)
        except (TypeError, ValueError):
            n_damped = 0
        new_drops = max(0, int(drops_total) - self.last_drops)
        self.last_drops = max(self.last_drops, int(drops_total))
        prev = self.last_tick
        self.last_tick = tick
        if prev is None or tick < prev:  # first state, or a restarted simulator: start over
            self._damp_times.clear()
            self._lost_log.clear()
            if n_damped:
                self._damp_times.append(t)
            return None
        gap_ms = (tick - prev) * TICK_UNIT_S * 1e3
        lost = max(0, round((tick - prev) * TICK_UNIT_S / CONTROL_DT) - 1)
        if lost:
            self.lost_total += lost
            self.max_gap_ms = max(self.max_gap_ms, gap_ms)
            self._lost_log.append((t, lost))
        while self._lost_log and self._lost_log[0][0] < t - cfg.loss_window_ms * 1e-3:
            self._lost_log.popleft()
        if n_damped:
            self._damp_times.append(t)
        while self._damp_times and self._damp_times[0] < t - cfg.damping_window_ms * 1e-3:
            self._damp_times.popleft()
        if self.damped:
            return None  # DAMP stays; nothing more to decide

        def mk(rule: str, why: str) -> Decision:
            return self._count(Decision(t, rule, why, gap_ms, lost, new_drops, n_damped, mode))

        if gap_ms > cfg.damp_gap_ms:
            return mk("damp", f"no state for {gap_ms:.0f} ms (> {cfg.damp_gap_ms:g} ms)")
        if two_leg and not self.four_leg_asked:
            if gap_ms > cfg.long_gap_ms:
                return mk("four_leg", f"no state for {gap_ms:.0f} ms on two legs (> {cfg.long_gap_ms:g} ms)")
            if len(self._damp_times) >= cfg.damping_states:
                return mk(
                    "four_leg",
                    f"{len(self._damp_times)} damped states within {cfg.damping_window_ms:g} ms on two legs",
                )
            expected = cfg.loss_window_ms * 1e-3 / CONTROL_DT
            lost_window = sum(n for _t, n in self._lost_log)
            if lost_window > cfg.loss_fraction * expected:
                return mk(
                    "four_leg",
                    f"{lost_window} of {expected:.0f} states lost in {cfg.loss_window_ms:g} ms on two legs",
                )
        if lost or n_damped or new_drops:
            parts = []
            if lost:
                parts.append(f"{lost} state(s) lost ({gap_ms:.1f} ms gap)")
            if n_damped:
                parts.append(f"watchdog damping on {n_damped} motors")
            if new_drops:
                parts.append(f"{new_drops} bad message(s) dropped")
            if self.four_leg_asked and two_leg:
                parts.append("four-leg already asked")
            return mk("hold", "; ".join(parts))
        return None

    def fall(self, t: float, why: str, mode: str) -> Decision | None:
        """The core switched to DAMP on its own (estimated fall): recorded once."""
        if self.fall_seen or self.damped:
            return None
        self.fall_seen = True
        return self._count(Decision(t, "damp", f"estimator: {why}", 0.0, mode=mode))

    def summary(self) -> dict:
        return {
            "decisions": dict(self.counts),
            "states_lost": self.lost_total,
            "max_gap_ms": round(self.max_gap_ms, 3),
            "four_leg_asked": self.four_leg_asked,
            "damped": self.damped or self.fall_seen,
        }
