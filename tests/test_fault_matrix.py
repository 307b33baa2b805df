"""The fault matrix: a short two-leg balance (``ultraslow run --scenario balance --policy vbl``,
lockstep) under each link fault, injected on both receive sides from the scenario's ``faults``.

Schedule of every row: stand up 2 s, settle 1 s, shift 1.5 s, unload 0.5 s, lift 1 s, then the
two-leg hold (rflh) from 6 s to 10 s; the run stops at ``DURATION_S`` = 8 s, on two legs. The
drop, corruption and latency faults act all along; the outages start at ``OUTAGE_AT_S`` = 7 s,
inside the hold. Each row records: fell (report.json), the controller's ``/fault`` decisions
and modes (controller_summary.json), frames dropped by kind (report ``frames_dropped``) and the
faults injected on each side, and both exit codes. Every row asserts that nothing crashed and
that the controller's decisions are the ones it logged on ``/fault``; the corruption row that
corrupted messages are dropped and counted (as ``crc``, or the kind the flipped bit makes);
the two-leg balance must survive drop 5 % and an outage of 50 ms.

Process faults (a controller killed with kill -9, the sim's watchdog, a restarted controller
reattaching, ``run``'s exit code) are covered by ``tests/test_process_faults.py``
(``test_killed_controller_is_damped_by_watchdog_and_a_restart_reattaches``,
``test_run_reports_a_killed_controller_and_exits_nonzero``).

The short rows (drop 5 %, outage 50 ms) run by default; the others are ``slow``. Run
``PYTHONPATH=. .venv/bin/python tests/test_fault_matrix.py [out_dir [row ...]]`` to run every
row (or the rows named) and print the matrix as a markdown table.

In lockstep the simulator injects both directions' faults (``sim --state-faults``, the
controller ``--no-receive-faults``), so a lost or delayed message costs simulated time only:
the rows run with the default ``--lockstep-timeout`` and record how many ticks ran it out
(``lockstep_timeouts``, from a slow host, never from a fault).
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from go2.mcaplog import read_messages

REPO = Path(__file__).resolve().parents[1]
PY = [sys.executable, "-m", "tools.cli"]

DURATION_S = 8.0  # [s] simulated: the hold is 6..10 s
OUTAGE_AT_S = 7.0  # [s] simulated, inside the hold
LOCKSTEP_TIMEOUT_S = 0.25  # [s wall] the default
BASE_SETS = ("gait.settle_s=1", "gait.hold_s=4", "gait.pairs=[rflh]")


@dataclass(frozen=True)
class Row:
    name: str
    label: str
    sets: tuple[str, ...]
    lockstep_timeout_s: float = LOCKSTEP_TIMEOUT_S


ROWS = {
    r.name: r
    for r in (
        Row("drop_1", "drop 1 %", ("faults.drop_rate=0.01",)),
        Row("drop_5", "drop 5 %", ("faults.drop_rate=0.05",)),
        Row("drop_20", "drop 20 %", ("faults.drop_rate=0.2",)),
        Row("corrupt_1", "corruption 1 %", ("faults.corrupt_rate=0.01",)),
        Row("latency_5_2", "latency 5 ms ± 2 ms", ("faults.latency_ms=5", "faults.jitter_ms=2")),
        Row("outage_50", "outage 50 ms", ("faults.outage_ms=50", f"faults.outage_at_s={OUTAGE_AT_S}")),
        Row("outage_500", "outage 500 ms", ("faults.outage_ms=500", f"faults.outage_at_s={OUTAGE_AT_S}")),
    )
}


def run_row(row: Row, out: Path, timeout_s: float = 600.0) -> dict:
    """Run one row into ``out``; returns its record (and leaves the run's files there)."""
    cmd = PY + ["run", "--scenario", "balance", "--policy", "vbl", "--duration", str(DURATION_S)]
    for s in BASE_SETS + row.sets:
        cmd += ["--set", s]
    cmd += ["--lockstep-timeout", str(row.lockstep_timeout_s), "--out", str(out), "--json"]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s)
    rep = json.loads((out / "report.json").read_text())
    ctl = json.loads((out / "controller_summary.json").read_text())
    sim = json.loads((out / "sim_summary.json").read_text())
    fault_msgs = [m for _tp, _t, m in read_messages(out / "run.mcap", ["/fault"])]
    return {
        "row": row.name,
        "label": row.label,
        "run_rc": p.returncode,
        "run_output": (p.stdout + p.stderr)[-2000:],
        "returncodes": {k: v["returncode"] for k, v in rep["processes"].items()},
        "fell": rep["fell"],
        "fell_reason": rep["fell_reason"],
        "fell_at_s": rep["fell_at_s"],
        "duration_s": rep["duration_s"],
        "watchdog_events": rep["watchdog_events"],
        "frames_dropped": {k: v for k, v in rep["frames_dropped"].items() if v},
        "frames_dropped_by_direction": {
            d: {k: v for k, v in kinds.items() if v} for d, kinds in rep["frames_dropped_by_direction"].items()
        },
        # Lockstep runs inject the states' faults at the simulator (sim --state-faults), before sending.
        "injected": rep["faults_injected_by_direction"],
        "fault_rules": ctl["fault_rules"],
        "fault_log": ctl["fault_log"],
        "fault_msgs": fault_msgs,
        "modes": ctl["modes"],
        "lockstep_timeouts": sim["counters"]["lockstep_timeouts"],
    }


def _check_common(rec: dict) -> None:
    assert rec["run_rc"] == 0, rec["run_output"]
    assert rec["returncodes"] == {"sim": 0, "controller": 0}, rec["returncodes"]
    assert rec["duration_s"] == pytest.approx(DURATION_S, abs=0.01)
    # The decisions counted in the summary are the ones logged on /fault.
    counted = rec["fault_rules"]["decisions"]
    logged = {k: sum(1 for m in rec["fault_msgs"] if m["rule"] == k) for k in counted}
    assert logged == counted
    for m in rec["fault_msgs"]:
        assert {"t", "rule", "why", "gap_ms"} <= set(m) and m["why"]


def _lost(rec: dict, side: str) -> int:
    inj = rec["injected"][side]
    return inj.get("dropped", 0) + inj.get("outage_dropped", 0)


def _run(name: str, tmp_path: Path) -> dict:
    rec = run_row(ROWS[name], tmp_path / name)
    _check_common(rec)
    return rec


def test_drop_5_percent_two_leg_balance_survives(tmp_path: Path) -> None:
    rec = _run("drop_5", tmp_path)
    assert _lost(rec, "to_controller") > 50 and _lost(rec, "to_sim") > 50, rec["injected"]
    assert rec["fault_rules"]["decisions"]["hold"] > 0  # lost states are seen as gaps, and held through
    # every dropped state is seen as a gap (but one lost after the last state the controller saw)
    assert rec["fault_rules"]["states_lost"] >= rec["injected"]["to_controller"]["dropped"] - 1
    assert rec["fell"] is False, rec["fell_reason"]
    assert rec["modes"][-1]["mode"] == "TWO_LEG_rflh", rec["modes"]


def test_outage_50ms_in_the_hold_is_held_through_and_survived(tmp_path: Path) -> None:
    rec = _run("outage_50", tmp_path)
    assert rec["injected"]["to_controller"]["outage_dropped"] >= 24
    assert rec["fault_rules"]["max_gap_ms"] >= 50.0
    gaps = [m for m in rec["fault_msgs"] if m["gap_ms"] >= 50.0]
    assert gaps and all(m["rule"] == "hold" for m in gaps), gaps
    assert OUTAGE_AT_S <= gaps[0]["t"] <= OUTAGE_AT_S + 0.1
    assert rec["fell"] is False, rec["fell_reason"]
    assert rec["modes"][-1]["mode"] == "TWO_LEG_rflh", rec["modes"]


@pytest.mark.slow
def test_outage_500ms_in_the_hold_goes_to_four_legs_or_damps(tmp_path: Path) -> None:
    rec = _run("outage_500", tmp_path)
    assert rec["fault_rules"]["max_gap_ms"] >= 500.0
    rules = [m["rule"] for m in rec["fault_msgs"] if m["gap_ms"] >= 500.0 or m["rule"] != "hold"]
    assert set(rules) & {"four_leg", "damp"}, rec["fault_msgs"]


@pytest.mark.slow
def test_corruption_1_percent_is_counted_as_dropped_frames(tmp_path: Path) -> None:
    rec = _run("corrupt_1", tmp_path)
    for side in ("to_sim", "to_controller"):
        corrupted = rec["injected"][side]["corrupted"]
        dropped = sum(rec["frames_dropped_by_direction"][side].values())
        assert corrupted > 10, rec["injected"]
        # Every flipped bit the CRC covers makes a dropped message (a flip in the CRC record's
        # own padding is harmless); most of them are counted as crc (2/3 at seed 0).
        assert 0.9 * corrupted <= dropped <= corrupted, (side, corrupted, rec["frames_dropped_by_direction"])
        assert rec["frames_dropped_by_direction"][side].get("crc", 0) >= 0.4 * corrupted
    assert rec["fault_rules"]["decisions"]["hold"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["drop_1", "drop_20", "latency_5_2"])
def test_other_rows_do_not_crash(name: str, tmp_path: Path) -> None:
    rec = _run(name, tmp_path)
    if name == "drop_1":
        assert rec["fell"] is False, rec["fell_reason"]
    if name == "latency_5_2":
        assert rec["injected"]["to_controller"]["delayed"] > 1000


def markdown(records: list[dict]) -> str:
    """The matrix as a markdown table."""
    lines = [
        "| fault | fell | controller decisions (/fault) | modes | frames dropped by kind (to sim / to controller) "
        "| injected (to sim / to controller) | exit codes (sim, controller) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in records:
        fr = r["fault_rules"]
        dec = ", ".join(f"{k} {v}" for k, v in fr["decisions"].items() if v) or "none"
        dec += f"; states lost {fr['states_lost']}, max gap {fr['max_gap_ms']:g} ms"
        special = [f"{m['rule']} @ {m['t']:.3f} s ({m['why']})" for m in r["fault_log"][:3]]
        if special:
            dec += "; " + "; ".join(special)
        modes = " → ".join(f"{m['mode']}@{m['t']:g}" for m in r["modes"])

        def kinds(d: dict) -> str:
            return ", ".join(f"{k} {v}" for k, v in d.items()) or "0"

        def inj(d: dict) -> str:
            keys = ("dropped", "outage_dropped", "corrupted", "delayed")
            return ", ".join(f"{k} {d[k]}" for k in keys if d.get(k)) or "0"

        by = r["frames_dropped_by_direction"]
        fell = "yes" if r["fell"] else "no"
        if r["fell"]:
            fell += f" ({r['fell_reason']}, {r['fell_at_s']} s)"
        lines.append(
            f"| {r['label']} | {fell} | {dec} | {modes} | {kinds(by['to_sim'])} / {kinds(by['to_controller'])} "
            f"| {inj(r['injected']['to_sim'])} / {inj(r['injected']['to_controller'])} "
            f"| {r['returncodes']['sim']}, {r['returncodes']['controller']} (run {r['run_rc']}) |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    base = Path(sys.argv[1] if len(sys.argv) > 1 else "runs/fault_matrix")
    names = sys.argv[2:] or list(ROWS)
    recs = []
    for n in names:
        rec = run_row(ROWS[n], base / n)
        (base / n / "matrix_row.json").write_text(json.dumps({k: v for k, v in rec.items() if k != "fault_msgs"}))
        recs.append(rec)
        print(f"{n}: fell={rec['fell']} rc={rec['returncodes']} {rec['fault_rules']['decisions']}", flush=True)
    print(markdown(recs))
