"""Campaigns (tools/campaign.py): spec hashes, reuse and resume, retries and failures, the local
pool and Ray engines (a local Ray cluster on loopback), the robustness map's table and plot."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import psutil
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tools.campaign as C
from tools.campaign import Campaign, CampaignError, LocalEngine, RunSpec, host_independent, make_engine, make_spec
from tools.sweep import Axis, MapConfig, SweepError, format_map_doc, format_map_table, map_cells, parse_axis, plot_map

ROOT = Path(__file__).resolve().parents[1]
SHORT = ["gait.pairs=[rflh]", "gait.settle_s=1.0", "gait.hold_s=2.0"]


def _spec(label: str = "a", sets: tuple[str, ...] = (), **kw: Any) -> RunSpec:
    return make_spec(label, "balance", [*SHORT, *sets], kw.pop("policy", "vbl"), duration_s=kw.pop("dur", 2.0), **kw)


# ---- spec identity ------------------------------------------------------------------------


def test_digest_ignores_label_and_params_but_not_the_run() -> None:
    a = _spec("a", params={"x": 1})
    assert a.digest() == _spec("renamed", params={"x": 2}).digest()
    assert a.digest() != _spec("a", ("seed=1",)).digest()
    assert a.digest() != _spec("a", policy="nn").digest()
    assert a.digest() != _spec("a", dur=3.0).digest()
    assert RunSpec.from_json(json.loads(json.dumps(a.to_json()))).digest() == a.digest()


@settings(max_examples=25, deadline=None)
@given(st.floats(0.0, 3.0, allow_nan=False), st.floats(0.0, 3.0, allow_nan=False))
def test_digest_changes_exactly_when_the_resolved_scenario_does(m1: float, m2: float) -> None:
    s1, s2 = _spec("x", (f"payload_kg={m1!r}",)), _spec("x", (f"payload_kg={m2!r}",))
    assert (s1.digest() == s2.digest()) == (s1.scenario == s2.scenario)


def test_bad_spec_and_engine_inputs_are_one_line() -> None:
    with pytest.raises(CampaignError, match="run 'a'"):
        make_spec("a", "balance", ["payload_kg=-1"], "vbl")
    for kw, opt in (({"engine": "spark"}, "--engine"), ({"engine": "local", "jobs": 0}, "--jobs"),
                    ({"engine": "local", "retries": -1}, "--retries"),
                    ({"engine": "local", "address": "h:1"}, "--address")):
        with pytest.raises(CampaignError, match=opt) as e:
            make_engine(**kw)
        assert "\n" not in str(e.value) and "allowed" in str(e.value)


def test_host_independent_drops_only_host_figures() -> None:
    rep = {"fell": False, "wall_s": 3.0, "tick_cpu_us_p50": 1.0, "com_rmse_m": 0.01, "realtime_factor": 2.0}
    assert host_independent(rep) == {"fell": False, "com_rmse_m": 0.01}


def test_pack_unpack_keeps_the_spec(tmp_path: Path) -> None:
    src = tmp_path / "src"
    src.mkdir()
    (src / "report.json").write_text("{}")
    (src / "sub").mkdir()
    (src / "sub" / "f").write_text("x")
    dst = tmp_path / "dst"
    dst.mkdir()
    (dst / "spec.json").write_text("s")
    (dst / "stale.txt").write_text("old")
    C._unpack(C._pack(src), dst)
    assert sorted(p.name for p in dst.iterdir()) == ["report.json", "spec.json", "sub"]
    assert (dst / "sub" / "f").read_text() == "x"


# ---- the runner with a fake engine --------------------------------------------------------


class FakeEngine:
    """Records runs instead of launching them; ``script[label]`` is the list of statuses to return."""

    name = "fake"
    start_s = 0.0

    def __init__(self, script: dict[str, list[str]] | None = None) -> None:
        self.script = script or {}
        self.ran: list[str] = []

    def submit(self, spec: RunSpec, run_dir: Path) -> Future[dict[str, Any]]:
        self.ran.append(spec.label)
        status = (self.script.get(spec.label) or ["ok"]).pop(0)
        (run_dir / "report.json").write_text("{}")
        rec = {"status": status, "rc": 0 if status == "ok" else 1, "report": {"fell": False, "seed": 0},
               "attempts": [{"status": status}], "run_s": 1.0, "engine_s": 1.5}
        if status == "error":
            rec["reason"] = "run failed: sim exited with code 3"
        fut: Future[dict[str, Any]] = Future()
        fut.set_result(rec)
        return fut

    def close(self) -> None:
        pass


def test_a_repeated_campaign_costs_nothing(tmp_path: Path) -> None:
    specs = [_spec(f"s{i}", (f"seed={i}",)) for i in range(3)]
    eng = FakeEngine()
    c = Campaign(tmp_path, eng)
    recs = c.run_all(specs)
    assert eng.ran == ["s0", "s1", "s2"] and all(r["passed"] for r in recs)
    for r, s in zip(recs, specs, strict=True):
        kept = json.loads((Path(r["run_dir"]) / "result.json").read_text())
        assert kept["hash"] == s.digest() and Path(r["run_dir"]).name.endswith(s.digest()[:12])
    eng2 = FakeEngine()
    c2 = Campaign(tmp_path, eng2)
    c2.run_all(specs)
    s = c2.summary()
    assert eng2.ran == [] and (s["runs"], s["ran"], s["reused"]) == (3, 0, 3)
    saved = json.loads((tmp_path / "campaign.json").read_text())
    assert saved["summary"]["reused"] == 3 and len(saved["runs"]) == 3


def test_an_interrupted_campaign_reruns_only_the_unfinished_runs(tmp_path: Path) -> None:
    specs = [_spec(f"s{i}", (f"seed={i}",)) for i in range(4)]
    c = Campaign(tmp_path, FakeEngine({"s2": ["interrupted"], "s3": ["interrupted"]}))
    c.run_all(specs)
    assert c.summary()["interrupted"] == 2 and c.summary()["runs"] == 2
    assert not (Path(c.run_dir(specs[2])) / "result.json").exists()
    eng = FakeEngine()
    c2 = Campaign(tmp_path, eng)
    c2.run_all(specs)
    assert eng.ran == ["s2", "s3"]
    s = c2.summary()
    assert (s["runs"], s["ran"], s["reused"], s["passed"], s["interrupted"]) == (4, 2, 2, 4, 0)


def test_a_late_lockstep_run_is_flagged(tmp_path: Path) -> None:
    class Late(FakeEngine):
        def submit(self, spec: RunSpec, run_dir: Path) -> Future[dict[str, Any]]:
            fut = super().submit(spec, run_dir)
            fut.result()["report"].update(deadline_miss_rate=0.001 if spec.label == "late" else 0.0, scenario="b")
            return fut

    c = Campaign(tmp_path, Late())
    c.run_all([_spec("late"), _spec("ok", ("seed=1",))])
    assert c.summary()["late_lockstep"] == ["late"]
    assert "1 lockstep runs missed a lockstep deadline" in C.format_summary(c.summary())


def test_a_failed_run_is_recorded_with_its_reason(tmp_path: Path) -> None:
    specs = [_spec("good"), _spec("bad", ("seed=5",))]
    c = Campaign(tmp_path, FakeEngine({"bad": ["error"]}))
    recs = c.run_all(specs)
    s = c.summary()
    assert (s["runs"], s["passed"], s["failed"]) == (2, 1, 1)
    assert s["failed_runs"][0]["label"] == "bad" and "sim exited with code 3" in s["failed_runs"][0]["reason"]
    assert recs[1]["passed"] is False and recs[1]["failed_checks"] == ["run_failed"]
    assert "failed: bad: run failed" in C.format_summary(s)
    # a failed run is finished: it is kept (and reused), not dropped
    eng = FakeEngine()
    Campaign(tmp_path, eng).run_all(specs)
    assert eng.ran == []


def test_local_engine_retries_a_killed_run_and_counts_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: dict[str, int] = {}

    def fake_execute(spec: RunSpec, run_dir: Path, stop: threading.Event | None = None) -> dict[str, Any]:
        calls[spec.label] = calls.get(spec.label, 0) + 1
        killed = spec.label == "always" or (spec.label == "once" and calls[spec.label] == 1)
        st_ = "killed" if killed else "ok"
        return {"status": st_, "reason": "run failed: sim killed by SIGKILL" if killed else None, "rc": 0,
                "report": {"fell": False}, "run_s": 0.1}

    monkeypatch.setattr(C, "execute", fake_execute)
    eng = LocalEngine(jobs=2, retries=2)
    c = Campaign(tmp_path, eng)
    recs = {r["label"]: r for r in c.run_all([_spec("once"), _spec("always", ("seed=1",)), _spec("fine", ("seed=2",))])}
    eng.close()
    assert calls == {"once": 2, "always": 3, "fine": 1}
    assert recs["once"]["status"] == "ok" and len(recs["once"]["attempts"]) == 2
    assert recs["always"]["status"] == "error" and "killed 3 times" in recs["always"]["reason"]
    s = c.summary()
    assert (s["ran"], s["retried"], s["passed"], s["failed"]) == (3, 2, 2, 1)


def test_ctrl_c_stops_the_pool_and_keeps_only_finished_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ctrl-C while run_all waits: the run going is told to stop and records nothing, the queued one
    never starts, CampaignInterrupted counts what finished; started again, only the others run."""
    started: list[str] = []
    ctrl_c = [True]

    def fake_execute(spec: RunSpec, run_dir: Path, stop: threading.Event | None = None) -> dict[str, Any]:
        started.append(spec.label)
        if spec.label == "s2" and ctrl_c.pop():  # the run going when Ctrl-C comes: it stops when told
            while len(c.pending) < len(specs):  # Ctrl-C while run_all waits (every run submitted)
                time.sleep(0.01)
            signal.pthread_kill(threading.main_thread().ident or 0, signal.SIGINT)
            assert stop is not None and stop.wait(30)
            return {"status": "interrupted", "reason": "interrupted", "rc": 130, "report": {}}
        return {"status": "ok", "rc": 0, "report": {"fell": False}, "run_s": 0.1}

    monkeypatch.setattr(C, "execute", fake_execute)
    specs = [_spec(f"s{i}", (f"seed={i}",)) for i in range(4)]
    eng = LocalEngine(jobs=1)
    # Ctrl-C as a command-line process gets it: Python's own SIGINT handler, whatever an earlier
    # test of this session left installed.
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        c = Campaign(tmp_path, eng)
        with pytest.raises(C.CampaignInterrupted) as e:
            c.run_all(specs)
    finally:
        signal.signal(signal.SIGINT, old_int)
        eng.close()
    assert started == ["s0", "s1", "s2"]
    assert (e.value.summary["runs"], e.value.summary["interrupted"]) == (2, 2)
    assert [(c.run_dir(s) / "result.json").is_file() for s in specs] == [True, True, False, False]
    started.clear()
    eng = LocalEngine(jobs=1)
    try:
        c2 = Campaign(tmp_path, eng)
        c2.run_all(specs)
    finally:
        eng.close()
    s = c2.summary()
    assert started == ["s2", "s3"] and (s["runs"], s["reused"], s["ran"], s["interrupted"]) == (4, 2, 2, 0)


# ---- the map -----------------------------------------------------------------------------


def test_parse_axis() -> None:
    assert parse_axis("--x", "payload_kg=0,0.5,1") == Axis("payload_kg", (0.0, 0.5, 1.0))
    for bad, match in (("payload_kg", "key=v1"), ("m=1", "two distinct"), ("m=1,1", "two distinct"),
                       ("m=1,a", "'a'"), ("push_n=-1,2", ">= 0 N"), ("m=1,nan", "finite")):
        with pytest.raises(SweepError, match=match):
            parse_axis("--x", bad)


def test_map_cells_put_the_push_and_the_overrides_in_each_scenario() -> None:
    from tools.sweep import map_spec

    cfg = MapConfig(x=Axis("push_n", (0.0, 20.0)), y=Axis("payload_kg", (0.0, 1.5)))
    cells = map_cells(cfg)
    assert [(c[0], c[1], c[3]) for c in cells] == [(0, 0, 0), (20, 0, 20), (0, 1.5, 0), (20, 1.5, 20)]
    specs = [map_spec(cfg, *c) for c in cells]
    assert len({s.digest() for s in specs}) == 4
    assert specs[0].scenario["pushes"] == [] and specs[3].scenario["payload_kg"] == 1.5
    assert specs[3].scenario["pushes"][0]["force_n"] == [0.0, 20.0, 0.0]
    with pytest.raises(SweepError, match="--y"):
        MapConfig(x=Axis("payload_kg", (0.0, 1.0)), y=Axis("payload_kg", (0.0, 2.0)))
    with pytest.raises(SweepError, match="--metric"):
        MapConfig(x=Axis("push_n", (0.0, 1.0)), y=Axis("payload_kg", (0.0, 2.0)), metric="speed")


def test_map_table_and_png(tmp_path: Path) -> None:
    cells = [{"x": x, "y": y, "passed": x < 2, "value": 0.01 * (x + y), "why": [] if x < 2 else ["fell"]}
             for y in (0.0, 1.0) for x in (0.0, 1.0, 2.0)]
    res = {"x": {"key": "push_n", "values": [0.0, 1.0, 2.0]}, "y": {"key": "payload_kg", "values": [0.0, 1.0]},
           "cells": cells, "policy": "vbl", "pair": "rflh", "metric": "com_max_hold_m", "hold_s": 2.0,
           "settle_s": 1.0, "direction": "lateral", "push_duration_s": 0.1, "push_at_s": 0.5, "pass_rule": "r",
           "campaign": {"runs": 6, "ran": 6, "reused": 0, "retried": 0, "failed": 0, "engine": "local"}}
    table = format_map_table(res)
    lines = table.splitlines()
    assert lines[0] == "| payload_kg \\ push force [N] | 0 | 1 | 2 |"
    assert lines[2] == "| 1 | pass 0.01 | pass 0.02 | FAIL (fell) 0.03 |"  # largest y first
    doc = format_map_doc(res, "ultraslow sweep-map --x a", "abc123", "2026-01-01 00:00 UTC", "m.png")
    assert doc.splitlines()[2] == "Command: `ultraslow sweep-map --x a` · commit abc123 · 2026-01-01 00:00 UTC"
    plot_map(res, tmp_path / "m.png")
    assert 1000 < (tmp_path / "m.png").stat().st_size < 200_000


# ---- real runs: the local pool and a local Ray cluster on loopback -------------------------


LOG_TIMED = ("estimator_vel_rmse_m_s",)


def _canon(d: dict[str, Any]) -> str:
    return json.dumps(d, sort_keys=True)  # NaN -> NaN on both sides


def _descendants() -> list[psutil.Process]:
    return psutil.Process().children(recursive=True)


def _no_ray_left(session_dir: str | None, before: set[int]) -> None:
    deadline = time.monotonic() + 20
    while True:
        left = []
        for p in psutil.process_iter(["pid", "cmdline"]):
            try:
                cmd = " ".join(p.info["cmdline"] or [])
            except psutil.Error:
                continue
            if (session_dir and session_dir in cmd) or (p.info["pid"] in before and p.is_running()):
                if p.status() != psutil.STATUS_ZOMBIE:
                    left.append((p.info["pid"], cmd[:120]))
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    assert not left, f"Ray processes left running: {left}"


def _ray_engine(workers: int = 2, retries: int = 2) -> C.RayEngine:
    pytest.importorskip("ray")
    return C.RayEngine(workers=workers, retries=retries)


@pytest.mark.timeout(600)  # a minute on an idle 2-core host; Ray's start is slow under load
def test_ray_and_local_pool_give_the_same_results_run_by_run(tmp_path: Path) -> None:
    specs = [_spec(f"s{i}", (f"seed={i}",), dur=1.5, plots=False) for i in range(2)]
    local = LocalEngine(jobs=2)
    try:
        lrecs = Campaign(tmp_path / "local", local).run_all(specs)
    finally:
        local.close()
    eng = _ray_engine(workers=2)
    pids: set[int] = set()
    try:
        assert eng.ctx.address_info["node_ip_address"] == "127.0.0.1"
        assert eng.ctx.address_info["gcs_address"].startswith("127.0.0.1:")
        c = Campaign(tmp_path / "ray", eng)
        rrecs = c.run_all(specs)
        pids = {p.pid for p in _descendants()}
    finally:
        eng.close()
    _no_ray_left(eng.session_dir, pids)
    for lr, rr in zip(lrecs, rrecs, strict=True):
        assert lr["status"] == rr["status"] == "ok", (lr.get("reason"), rr.get("reason"))
        assert lr["hash"] == rr["hash"]
        lrep, rrep = host_independent(lr["report"]), host_independent(rr["report"])
        assert sorted(lrep) == sorted(rrep)
        # one figure differs between two runs of one spec on one engine too (~1e-6 relative): the
        # estimator's velocity RMSE; it is compared to 1e-4, every other value exactly (NaN == NaN)
        for k in LOG_TIMED:
            assert lrep.pop(k) == pytest.approx(rrep.pop(k), rel=1e-4, nan_ok=True), k
        assert _canon(lrep) == _canon(rrep)
        assert lrep["duration_s"] == pytest.approx(1.5, abs=0.01)
        # the run folder came back from the worker, and its report is the one in the record
        rdir = Path(rr["run_dir"])
        assert {"truth.mcap", "run.mcap", "report.json", "result.json", "spec.json"} <= {p.name for p in rdir.iterdir()}
        kept = host_independent(json.loads((rdir / "report.json").read_text()))
        assert _canon({k: v for k, v in kept.items() if k not in LOG_TIMED}) == _canon(rrep)
    assert lrecs[0]["endpoint"] != lrecs[1]["endpoint"]
    s = c.summary()
    assert (s["ran"], s["passed"], s["failed"], s["retried"]) == (2, 2, 0, 0) and s["overhead_s_per_run"] > 0


def _kill_one_worker(done: threading.Event, killed: list[int]) -> None:
    """SIGKILL the Ray worker (the parent of a launcher child ``-m tools.campaign``) once its run is going."""
    while not done.is_set() and not killed:
        for p in psutil.process_iter(["pid", "ppid", "cmdline"]):
            cmd = p.info["cmdline"] or []
            if "tools.campaign" in cmd and any("tools.cli" in " ".join(c.cmdline()) for c in _safe_children(p)):
                time.sleep(1.0)  # mid-run
                os.kill(p.info["ppid"], signal.SIGKILL)
                killed.append(p.info["ppid"])
                return
        time.sleep(0.2)


def _safe_children(p: psutil.Process) -> list[psutil.Process]:
    try:
        return p.children()
    except psutil.Error:
        return []


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_killing_a_ray_worker_mid_campaign_retries_its_run(tmp_path: Path) -> None:
    specs = [_spec(f"s{i}", (f"seed={i}",), dur=2.0, plots=False) for i in range(3)]
    eng = _ray_engine(workers=2)
    done, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_one_worker, args=(done, killed), daemon=True)
    pids: set[int] = set()
    try:
        killer.start()
        c = Campaign(tmp_path, eng)
        recs = c.run_all(specs)
        pids = {p.pid for p in _descendants()}
    finally:
        done.set()
        eng.close()
    _no_ray_left(eng.session_dir, pids)
    assert killed, "no worker was killed"
    assert all(r["status"] == "ok" for r in recs), [r.get("reason") for r in recs]
    retried = [r for r in recs if len(r["attempts"]) > 1]
    assert len(retried) == 1 and retried[0]["attempts"][0]["status"] == "killed"
    assert "WorkerCrashedError" in retried[0]["attempts"][0]["reason"]
    s = c.summary()
    assert (s["runs"], s["ran"], s["passed"], s["retried"], s["failed"]) == (3, 3, 3, 1, 0)
    # the killed attempt's launcher and its simulator/controller are gone, and so is its scratch folder
    for p in psutil.process_iter(["cmdline"]):
        assert C.SCRATCH_PREFIX not in " ".join(p.info["cmdline"] or []), p.info["cmdline"]
    assert not list(Path(tempfile.gettempdir()).glob(f"{C.SCRATCH_PREFIX}{killed[0]}-*"))


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_interrupting_a_sweep_and_starting_it_again_reruns_only_unfinished_runs(tmp_path: Path) -> None:
    out = tmp_path / "gait"
    args = [sys.executable, "-m", "tools.cli", "sweep-gait", "--policies", "stand", "--duration", "1",
            "--out", str(out)] + [a for i in range(4) for a in ("--variant", f"v{i}:seed={i}")]
    p = subprocess.Popen(args, cwd=ROOT, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.monotonic() + 240
    while len(list(out.glob("runs/*/result.json"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    os.killpg(p.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    finished = {f.parent.name for f in out.glob("runs/*/result.json")}
    assert 2 <= len(finished) < 4
    assert f"sweep-gait: interrupted: {len(finished)} runs finished" in err, err
    mtimes = {n: (out / "runs" / n / "result.json").stat().st_mtime for n in finished}
    res = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, timeout=240)
    # every run ran to its end (exit 1 only says that the stand policy misses the course's targets)
    assert res.returncode in (0, 1), res.stderr
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    assert len(rows) == 4 and all(r["rc"] == 0 for r in rows), res.stderr
    s = json.loads((out / "campaign.json").read_text())["summary"]
    assert (s["runs"], s["reused"], s["ran"], s["failed"]) == (4, len(finished), 4 - len(finished), 0)
    assert f"reused {len(finished)}" in res.stderr
    assert all((out / "runs" / n / "result.json").stat().st_mtime == m for n, m in mtimes.items())


# ---- docker compose: the Ray services ------------------------------------------------------


def test_compose_ray_services_use_real_ray_start_options() -> None:
    import re

    import yaml

    pytest.importorskip("ray")
    services = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]
    for name in ("ray-head", "ray-worker", "campaign"):
        svc = services[name]
        assert svc["profiles"] == ["cluster"] and svc["build"]["target"] == "cluster", name
        assert svc["environment"]["RAY_AUTH_MODE"] == "token", name
    ray_cli = Path(sys.executable).with_name("ray")
    help_text = subprocess.run([str(ray_cli), "start", "--help"], capture_output=True, text=True, timeout=120).stdout
    for name in ("ray-head", "ray-worker"):
        cmd = services[name]["command"]
        assert cmd[:2] == ["ray", "start"] and "--block" in cmd, name
        for flag in (a.split("=", 1)[0] for a in cmd[2:]):
            assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", help_text), f"{name}: {flag}"
    assert services["ray-worker"]["command"][3].endswith(":6379")
    assert services["campaign"]["command"][:4] == ["ultraslow", "sweep-gait", "--engine", "ray"]


@pytest.mark.parametrize(
    ("returncodes", "fell", "status"),
    [((0, 0), True, "ok"), ((0, 0), False, "ok"), ((0, 2), False, "error"), ((-9, 0), False, "killed")],
)
def test_a_run_that_ended_with_a_fall_is_a_finished_run(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, returncodes: tuple[int, int], fell: bool, status: str
) -> None:
    """``run`` exits 1 when the robot fell, but both processes ran to the end: for a campaign that
    is a result (a push trial the policy did not survive), never a failed run that stops a search."""
    import tools.run as R

    def fake_launch(opts: Any, *a: Any, **k: Any) -> tuple[dict, int]:
        procs = {n: {"pid": 1, "returncode": rc, "exit": f"exit {rc}"} for n, rc in zip(("sim", "controller"),
                                                                                      returncodes, strict=True)}
        rep = {"fell": fell, "processes": procs}
        return rep, R.exit_code(rep)

    monkeypatch.setattr(R, "launch", fake_launch)
    monkeypatch.setattr(C, "_facts", lambda spec, run_dir: {})
    rec = C.execute(make_spec("t", "balance", [], "stand", duration_s=0.1), tmp_path / "r")
    assert rec["status"] == status, rec
    assert rec["rc"] == (0 if status == "ok" and not fell else 1)
