"""Campaigns: many lockstep (or realtime) runs, each named by the hash of its resolved specification.

A campaign is a list of :class:`RunSpec` (resolved scenario + policy + clock + duration +
controller arguments). Each run's folder is ``<campaign>/runs/<label>-<hash>`` and, once the run
has finished (passed or failed), holds ``result.json``; a campaign started again over the same
folder reuses every finished run and reruns only the others, so an interrupted campaign resumes
where it stopped and a repeated one costs nothing. Behind ``sweep-gait``, ``sweep-push``,
``sweep-map`` and ``collect-many``.

Engines (:func:`make_engine`):

* ``local`` (default): a pool of threads on this machine, each launching one run (two OS
  processes) at a time, ``jobs`` at a time.
* ``ray``: one Ray task per run (``pip install .[cluster]``), on an existing cluster
  (``address``) or on a local one started on loopback (127.0.0.1, no dashboard, ``workers``
  CPUs) and shut down at the end. A task runs the launcher in a child process that dies with the
  task, in a scratch folder on the worker's host; the folder comes back as a tar archive and is
  unpacked into the campaign's folder.

Ctrl-C stops a campaign: :meth:`Campaign.run_all` (in the thread that got it) tells the engine to
stop its runs (the local pool's launchers pass it on to their processes, Ray's tasks are
cancelled), waits until every submitted run has its record and raises :class:`CampaignInterrupted`
with the counts. A run cut short, whichever way it was stopped (the launcher's children also get a
terminal's Ctrl-C straight from its process group), is ``interrupted``: it gets no ``result.json``,
so it is never reused, and runs again when the campaign is started again.

Every run gets its own Zenoh endpoint (a free loopback port on the host that runs it). A run
whose worker dies (a Ray worker lost, or the simulator/controller killed by SIGKILL) is retried up
to ``retries`` times; a run that fails otherwise is recorded as failed with its reason, never
dropped. :meth:`Campaign.summary` counts runs, ran, reused, retried, passed, failed.
Units: times [s].
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NoReturn

#: bump when a run's result would change for the same spec (invalidates reuse)
SPEC_VERSION = 1
ENGINES = ("local", "ray")
#: report keys that measure the host (wall clock, CPU time), not the simulated run: two engines'
#: reports of one lockstep run agree on every other key.
HOST_KEYS = frozenset({
    "wall_s", "launcher_wall_s", "realtime_factor", "deadline_miss_rate", "tick_latency_us_p50",
    "tick_latency_us_p99", "tick_cpu_us_p50", "tick_cpu_us_p99", "sim_physics_us_p50", "sim_physics_us_p99",
})
KILL_SIGNALS = (-signal.SIGKILL,)  #: a process that died of these was killed from outside: retry


class CampaignError(ValueError):
    """Bad campaign input (one line: option, value, what is allowed)."""


class CampaignInterrupted(KeyboardInterrupt):
    """The campaign was stopped (Ctrl-C) before all its runs finished; ``summary`` counts them
    (``runs``: the finished ones, kept; ``interrupted``: the others, run again next time)."""

    def __init__(self, summary: Mapping[str, Any]) -> None:
        super().__init__(f"{summary.get('runs', 0)} runs finished, {summary.get('interrupted', 0)} interrupted")
        self.summary = dict(summary)


def interrupted_record(reason: str = "interrupted") -> dict[str, Any]:
    """The record of a run that did not finish (stopped, cancelled, or never started): not kept."""
    return {"status": "interrupted", "reason": reason, "rc": 130, "report": {}}


def host_independent(report: Mapping[str, Any]) -> dict[str, Any]:
    """The report without :data:`HOST_KEYS` and host-dependent parts (what two engines must agree on)."""
    out = {k: v for k, v in report.items() if k not in HOST_KEYS and not k.startswith("host")}
    if isinstance(out.get("processes"), dict):  # how each process ended, without its pid
        out["processes"] = {name: {k: v for k, v in p.items() if k != "pid"} if isinstance(p, dict) else p
                            for name, p in out["processes"].items()}
    return out


# ---------------------------------------------------------------------------------------------
# Run specifications


@dataclass(frozen=True)
class RunSpec:
    """One run: the resolved scenario (``scenario_to_dict``) and how to run it.

    ``label`` names the run for people (its folder starts with it) and ``params`` carries the
    campaign's own coordinates (a map's axes, a push's force); neither is hashed, so a renamed run
    is still reused. ``facts`` asks the worker for extra facts read from the run's logs
    (``hold_phase:<pair>``: the pair's logged HOLD phase).
    """

    label: str
    scenario: Mapping[str, Any]
    policy: str
    clock: str = "lockstep"
    duration_s: float | None = None
    controller_args: tuple[str, ...] = ()
    plots: bool = True
    facts: tuple[str, ...] = ()
    params: Mapping[str, Any] = field(default_factory=dict)

    def identity(self) -> dict[str, Any]:
        return {
            "version": SPEC_VERSION,
            "scenario": json.loads(json.dumps(self.scenario)),
            "policy": self.policy,
            "clock": self.clock,
            "duration_s": self.duration_s,
            "controller_args": list(self.controller_args),
            "plots": self.plots,
            "facts": list(self.facts),
        }

    def digest(self) -> str:
        """sha256 of the resolved specification (canonical JSON), hex."""
        blob = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"), allow_nan=False)
        return hashlib.sha256(blob.encode()).hexdigest()

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["controller_args"] = list(self.controller_args)
        d["facts"] = list(self.facts)
        return d

    @staticmethod
    def from_json(d: Mapping[str, Any]) -> RunSpec:
        return RunSpec(
            label=d["label"], scenario=d["scenario"], policy=d["policy"], clock=d.get("clock", "lockstep"),
            duration_s=d.get("duration_s"), controller_args=tuple(d.get("controller_args", ())),
            plots=bool(d.get("plots", True)), facts=tuple(d.get("facts", ())), params=dict(d.get("params", {})),
        )


def make_spec(
    label: str, scenario: str, sets: Sequence[str], policy: str, *, clock: str = "lockstep",
    duration_s: float | None = None, facts: Sequence[str] = (), params: Mapping[str, Any] | None = None,
    plots: bool = True,
) -> RunSpec:
    """A spec from a scenario name (or file) and ``--set`` overrides (resolved now; bad input raises)."""
    from go2.scenario import ScenarioError, load_scenario, scenario_to_dict

    try:
        sc = load_scenario(scenario, list(sets))
    except ScenarioError as exc:
        raise CampaignError(f"run {label!r}: {exc}") from None
    return RunSpec(label=label, scenario=scenario_to_dict(sc), policy=policy, clock=clock, duration_s=duration_s,
                   facts=tuple(facts), params=dict(params or {}), plots=plots)


def slug(name: str) -> str:
    s = re.sub(r"[^A-Za-z0-9._=-]+", "_", name).strip("_.")
    return s[:60] or "run"


# ---------------------------------------------------------------------------------------------
# Executing one run (on whichever host the engine picks)


def _facts(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for f in spec.facts:
        kind, _, arg = f.partition(":")
        if kind == "hold_phase":
            from tools.sweep import hold_phase

            out["hold_phase"] = hold_phase(run_dir, arg)
        else:
            raise CampaignError(f"facts: {f!r} is not allowed; allowed: hold_phase:<pair>")
    return out


def execute(spec: RunSpec, run_dir: Path, stop: threading.Event | None = None) -> dict[str, Any]:
    """Launch one run into ``run_dir`` on this host, on its own Zenoh endpoint; its record.

    ``status``: ``ok`` (both processes exited 0), ``killed`` (a process died of SIGKILL: the
    engine retries), ``interrupted`` (Ctrl-C, ``stop`` set, or the run's processes stopped by a
    signal from outside: not kept) or ``error`` (with ``reason``).
    """
    from go2.scenario import scenario_from_dict
    from tools.run import EXIT_INTERRUPTED, RunOptions, free_tcp_endpoint, launch

    t0 = time.monotonic()
    endpoint = free_tcp_endpoint()
    rec: dict[str, Any] = {"hash": spec.digest(), "label": spec.label, "params": dict(spec.params),
                           "host": socket.gethostname(), "endpoint": endpoint, "clock": spec.clock}
    try:
        sc = scenario_from_dict(dict(spec.scenario))
        report, rc = launch(RunOptions(
            scenario=sc, policy=spec.policy, clock=spec.clock, duration_s=spec.duration_s, out_dir=run_dir,
            endpoint=endpoint, extra_controller_args=tuple(spec.controller_args), plots=spec.plots,
        ), stop=stop)
    except KeyboardInterrupt:
        rec.update(status="interrupted", reason="interrupted", rc=130, report={})
        return rec
    except Exception as exc:  # a run that cannot even be reported is a failed run, with why
        rec.update(status="error", reason=f"{type(exc).__name__}: {exc}".splitlines()[0], rc=None, report={})
        rec["run_s"] = time.monotonic() - t0
        return rec
    rec["rc"] = rc
    rec["report"] = report
    procs = report.get("processes", {})
    # A run whose processes both ran to the end is a finished run, whatever became of the robot
    # (a fall is the trial's result, said by its report; ``run`` exits 1 for it all the same).
    failed = [p for p in procs.values() if p.get("returncode") != 0]
    if rc == EXIT_INTERRUPTED:
        rec.update(status="interrupted", reason="interrupted")
    elif failed or not procs:
        killed = any(p.get("returncode") in KILL_SIGNALS for p in procs.values())
        why = ", ".join(f"{k} {v.get('exit')}" for k, v in procs.items()) or f"exit code {rc}"
        rec.update(status="killed" if killed else "error", reason=f"run failed: {why}")
    else:
        try:
            rec["facts"] = _facts(spec, run_dir)
            rec["status"] = "ok"
        except Exception as exc:
            rec.update(status="error", reason=f"reading the run's logs: {type(exc).__name__}: {exc}")
    rec["run_s"] = time.monotonic() - t0  # the run's own time: launch, report, facts
    return rec


def _exec_main(spec_file: str, run_dir: str, record_file: str) -> int:
    """``python -m tools.campaign SPEC RUN_DIR RECORD``: one run, its record as JSON (a Ray task's child)."""
    parent = os.environ.get("ULTRASLOW_WORKER_PID")
    rec: dict[str, Any] = {"status": "interrupted", "reason": "interrupted", "report": {}}
    try:
        spec = RunSpec.from_json(json.loads(Path(spec_file).read_text()))
        rec = execute(spec, Path(run_dir))
    except KeyboardInterrupt:  # outside launch's own handling (imports, facts)
        pass
    finally:
        if parent and str(os.getppid()) != parent:  # the Ray worker died: nobody will read or clean up
            shutil.rmtree(Path(spec_file).parent, ignore_errors=True)
            return 130  # noqa: B012 - the record has no reader
    tmp = Path(record_file + ".tmp")
    tmp.write_text(json.dumps(rec))
    tmp.replace(record_file)
    return 130 if rec["status"] == "interrupted" else 0


# ---------------------------------------------------------------------------------------------
# Engines


class LocalEngine:
    """Threads on this machine, ``jobs`` runs at a time (each run is two processes)."""

    name = "local"

    def __init__(self, jobs: int = 1, retries: int = 2) -> None:
        if not isinstance(jobs, int) or jobs < 1:
            raise CampaignError(f"--jobs: {jobs!r} is not allowed; allowed: an integer >= 1")
        self.jobs, self.retries = jobs, retries
        self.pool = ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="campaign")
        self.start_s = 0.0
        #: set by :meth:`interrupt`: the runs going stop as on Ctrl-C, the others do not start
        self.stop = threading.Event()

    def submit(self, spec: RunSpec, run_dir: Path) -> Future[dict[str, Any]]:
        def go() -> dict[str, Any]:
            t0 = time.monotonic()
            attempts = []
            while True:
                if self.stop.is_set():  # a queued run, or a retry, after Ctrl-C: not started
                    rec = interrupted_record("not started: the campaign was interrupted")
                    break
                rec = execute(spec, run_dir, self.stop)
                attempts.append({"status": rec["status"], "reason": rec.get("reason"), "host": rec.get("host")})
                if rec["status"] != "killed" or len(attempts) > self.retries:
                    break
            if rec["status"] == "killed":
                rec["status"] = "error"
                rec["reason"] = f"killed {len(attempts)} times; last: {rec.get('reason')}"
            rec["attempts"] = attempts
            rec["engine_s"] = time.monotonic() - t0
            return rec

        return self.pool.submit(go)

    def interrupt(self) -> None:
        """Stop every run (its launcher sends its processes SIGINT, as Ctrl-C); start no other."""
        self.stop.set()

    def close(self) -> None:
        """Wait for the runs; any still going (the campaign was left early) is stopped first."""
        self.stop.set()
        self.pool.shutdown(wait=True, cancel_futures=True)


def _set_pdeathsig() -> None:  # pragma: no cover - runs in the child before exec
    """The launcher child gets SIGINT when its parent (the Ray worker) dies: it stops its run cleanly."""
    import ctypes

    libc = ctypes.CDLL("libc.so.6", use_errno=True)
    libc.prctl(1, signal.SIGINT)  # PR_SET_PDEATHSIG


def _pack(run_dir: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w") as tar:  # the MCAP logs are compressed already
        for p in sorted(run_dir.iterdir()):
            tar.add(p, arcname=p.name)
    return buf.getvalue()


def _unpack(blob: bytes, run_dir: Path) -> None:
    """The gathered run folder replaces what is in ``run_dir`` (``spec.json`` stays)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    for p in run_dir.iterdir():
        if p.name != "spec.json":
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    with tarfile.open(fileobj=io.BytesIO(blob), mode="r") as tar:
        tar.extractall(run_dir, filter="data")


SCRATCH_PREFIX = "ultraslow-campaign-"


def sweep_scratch() -> list[str]:
    """Remove the scratch folders of Ray workers that died (``ultraslow-campaign-<pid>-*``).

    Ray kills a dead worker's whole process tree, the launcher child included, so nobody else
    removes them. Returns the folders removed."""
    import psutil

    gone = []
    for d in Path(tempfile.gettempdir()).glob(f"{SCRATCH_PREFIX}*-*"):
        pid = d.name[len(SCRATCH_PREFIX):].split("-", 1)[0]
        if pid.isdigit() and not psutil.pid_exists(int(pid)):
            shutil.rmtree(d, ignore_errors=True)
            gone.append(str(d))
    return gone


def ray_task(spec_json: dict[str, Any]) -> dict[str, Any]:
    """Body of the Ray task: the launcher in a child process (dies with this worker), in a scratch
    folder; returns the record with the folder as ``archive`` (tar bytes)."""
    t_start = time.time()
    sweep_scratch()
    scratch = Path(tempfile.mkdtemp(prefix=f"{SCRATCH_PREFIX}{os.getpid()}-"))
    try:
        spec_file, run_dir, record_file = scratch / "spec.json", scratch / "run", scratch / "record.json"
        spec_file.write_text(json.dumps(spec_json))
        cmd = [sys.executable, "-m", "tools.campaign", str(spec_file), str(run_dir), str(record_file)]
        env = dict(os.environ, ULTRASLOW_WORKER_PID=str(os.getpid()))
        t0 = time.monotonic()
        child = subprocess.Popen(cmd, preexec_fn=_set_pdeathsig, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT)
        try:
            out, _ = child.communicate()
        except BaseException:  # cancelled: stop the run cleanly, then let Ray see the cancel
            child.send_signal(signal.SIGINT)
            child.wait(timeout=30)
            raise
        if not record_file.is_file():
            tail = out.decode(errors="replace").strip().splitlines()[-1:] or [""]
            return {"status": "error", "reason": f"the launcher exited {child.returncode} without a record: "
                    f"{tail[0]}", "rc": child.returncode, "report": {}, "host": socket.gethostname()}
        rec = json.loads(record_file.read_text())
        rec["launcher_s"] = time.monotonic() - t0  # the child: interpreter start, imports, the run
        rec["worker_pid"] = os.getpid()
        t1 = time.monotonic()
        rec["archive"] = _pack(run_dir) if run_dir.is_dir() else b""
        rec["pack_s"] = time.monotonic() - t1
        rec["task_started_at"] = t_start  # [s, epoch] dispatch time = this - the driver's submit time
        return rec
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


class RayEngine:
    """One Ray task per run, on ``address`` or a local cluster on 127.0.0.1 (``workers`` CPUs)."""

    name = "ray"

    def __init__(self, address: str | None = None, workers: int = 2, retries: int = 2) -> None:
        if not address:
            # Ray maps 127.0.0.1 to the host's routable address unless it runs as a one-host cluster
            # (its Windows/macOS mode): then the GCS, raylet and workers all bind to loopback.
            os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
            os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
            # Ray starts its workers at nice 15; a run's simulator and controller are the work, and
            # at nice 15 they starve behind any other load on the host (measured: minutes per run)
            os.environ["RAY_worker_niceness"] = "0"
            # on a loaded host the raylet's agents take long to start; wait instead of failing
            os.environ.setdefault("RAY_agent_register_timeout_ms", "300000")
        try:
            import ray
            from ray._private import ray_constants
        except ImportError:
            raise CampaignError(
                "--engine: 'ray' needs Ray; allowed: install the cluster extra (pip install '.[cluster]') "
                "or --engine local"
            ) from None
        if not isinstance(workers, int) or workers < 1:
            raise CampaignError(f"--workers: {workers!r} is not allowed; allowed: an integer >= 1")
        self.ray, self.retries, self.workers = ray, retries, workers
        t0 = time.monotonic()
        self.temp_dir: str | None = None
        common = {"include_dashboard": False, "configure_logging": False, "log_to_driver": False,
                  "ignore_reinit_error": False}
        if address:
            self.ctx = ray.init(address=address, **common)
            self.local_cluster = False
        else:
            ray_constants.ENABLE_RAY_CLUSTER = False  # ray imported before the variable was set
            # the cluster's logs and sockets live in a scratch folder removed at close()
            # On a loaded host the raylet may give up waiting for its metrics agent (a fixed timeout in
            # Ray): one more try before failing, the first try's folder removed.
            for attempt in (1, 2):
                self.temp_dir = tempfile.mkdtemp(prefix="ultraslow-ray-")
                try:
                    self.ctx = ray.init(num_cpus=workers, num_gpus=0, _node_ip_address="127.0.0.1",
                                        _temp_dir=self.temp_dir, object_store_memory=100 * 1024 * 1024, **common)
                    break
                except Exception as exc:
                    if ray.is_initialized():
                        ray.shutdown()
                    if attempt == 1:
                        shutil.rmtree(self.temp_dir, ignore_errors=True)
                        continue
                    raise CampaignError(
                        f"--engine ray: the local Ray cluster did not start, twice ({str(exc).splitlines()[0]}; its "
                        f"logs: {self.temp_dir}); allowed: try again on a less loaded host, --engine local, or "
                        "--address of a running cluster"
                    ) from None
            self.local_cluster = True
        self.start_s = time.monotonic() - t0
        self.session_dir = getattr(self.ctx, "address_info", {}).get("session_dir")
        self.remote = ray.remote(num_cpus=1, max_retries=0)(ray_task)
        # one thread per run in flight, each waiting on its task: a task starts when its thread does,
        # so a thread's time minus the run's own time is the engine's overhead for that run
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="campaign-ray")
        self.refs: set[Any] = set()
        self.lock = threading.Lock()
        self.stop = threading.Event()  #: set by interrupt(): no task is submitted after it

    def submit(self, spec: RunSpec, run_dir: Path) -> Future[dict[str, Any]]:
        from ray.exceptions import RayError, RayTaskError, TaskCancelledError

        def go() -> dict[str, Any]:
            t0 = time.monotonic()
            attempts: list[dict[str, Any]] = []
            while True:
                submitted_at = time.time()
                with self.lock:  # a task is either submitted before interrupt() (which cancels it) or not at all
                    if self.stop.is_set():
                        return interrupted_record("not started: the campaign was interrupted")
                    ref = self.remote.remote(spec.to_json())
                    self.refs.add(ref)
                try:
                    rec = self.ray.get(ref)
                except TaskCancelledError:
                    return interrupted_record("cancelled")
                except RayTaskError as exc:
                    rec = {"status": "error", "reason": f"task error: {str(exc).strip().splitlines()[-1]}",
                           "report": {}}
                except RayError as exc:  # the worker (or its node) was lost: retry
                    rec = {"status": "killed", "reason": f"{type(exc).__name__}: "
                           f"{str(exc).strip().splitlines()[0][:200]}", "report": {}}
                finally:
                    with self.lock:
                        self.refs.discard(ref)
                if self.stop.is_set() and rec["status"] != "ok":
                    # cut short by the interrupt (however the task ended): not a result, not retried
                    return interrupted_record(f"interrupted ({rec.get('reason')})")
                attempts.append({"status": rec["status"], "reason": rec.get("reason"), "host": rec.get("host"),
                                 "worker_pid": rec.get("worker_pid")})
                if rec["status"] != "killed" or len(attempts) > self.retries:
                    break
            if rec["status"] == "killed":
                rec["status"] = "error"
                rec["reason"] = f"killed {len(attempts)} times; last: {rec.get('reason')}"
            archive = rec.pop("archive", b"")
            t1 = time.monotonic()
            if archive:
                _unpack(archive, run_dir)
            rec["unpack_s"] = time.monotonic() - t1
            rec["archive_bytes"] = len(archive)
            if "task_started_at" in rec:
                rec["dispatch_s"] = rec["task_started_at"] - submitted_at
            rec["attempts"] = attempts
            rec["engine_s"] = time.monotonic() - t0
            rec.setdefault("hash", spec.digest())
            rec.setdefault("label", spec.label)
            rec.setdefault("params", dict(spec.params))
            return rec

        return self.pool.submit(go)

    def interrupt(self) -> None:
        """Cancel every task in flight (each stops its run as Ctrl-C does); submit no other."""
        with self.lock:
            self.stop.set()
            refs = list(self.refs)
        for ref in refs:
            try:
                self.ray.cancel(ref)
            except Exception:  # noqa: BLE001 - best effort while shutting down
                pass

    def close(self) -> None:
        self.interrupt()  # anything still in flight when the campaign is left
        self.pool.shutdown(wait=True, cancel_futures=True)
        if self.ray.is_initialized():
            self.ray.shutdown()
        if self.local_cluster:
            sweep_scratch()  # the local workers are gone now
        if self.temp_dir:
            shutil.rmtree(self.temp_dir, ignore_errors=True)


def make_engine(engine: str, *, jobs: int = 1, address: str | None = None, workers: int = 2,
                retries: int = 2) -> LocalEngine | RayEngine:
    if not isinstance(retries, int) or retries < 0:
        raise CampaignError(f"--retries: {retries!r} is not allowed; allowed: an integer >= 0")
    if engine == "local":
        if address:
            raise CampaignError(f"--address: {address!r} is not allowed with --engine local; allowed: --engine ray")
        return LocalEngine(jobs=jobs, retries=retries)
    if engine == "ray":
        return RayEngine(address=address, workers=workers, retries=retries)
    raise CampaignError(f"--engine: {engine!r} is not allowed; allowed: {', '.join(ENGINES)}")


# ---------------------------------------------------------------------------------------------
# The campaign


Verdict = Callable[[RunSpec, Mapping[str, Any]], tuple[bool, list[str]]]


def default_verdict(spec: RunSpec, rec: Mapping[str, Any]) -> tuple[bool, list[str]]:
    """Passed: the run finished and the robot did not fall."""
    rep = rec.get("report") or {}
    if rec.get("status") != "ok":
        return False, ["run_failed"]
    return (not rep.get("fell", True)), (["fell"] if rep.get("fell", True) else [])


class Campaign:
    """Submits runs to an engine, reusing finished ones from ``out_dir/runs``; keeps ``campaign.json``."""

    def __init__(self, out_dir: Path, engine: LocalEngine | RayEngine, verdict: Verdict = default_verdict,
                 on_done: Callable[[RunSpec, dict[str, Any]], None] | None = None, name: str = "campaign") -> None:
        self.out = Path(out_dir)
        self.runs_dir = self.out / "runs"
        self.runs_dir.mkdir(parents=True, exist_ok=True)
        self.engine, self.verdict, self.on_done, self.name = engine, verdict, on_done, name
        self.records: dict[str, dict[str, Any]] = {}
        self.order: list[str] = []
        self.pending: list[Future[dict[str, Any]]] = []  # submitted runs (their records to wait for)
        self.lock = threading.RLock()
        self.t0 = time.monotonic()

    def run_dir(self, spec: RunSpec) -> Path:
        return self.runs_dir / f"{slug(spec.label)}-{spec.digest()[:12]}"

    def finished(self, spec: RunSpec) -> dict[str, Any] | None:
        """The kept result of this exact spec, or None (a run folder without result.json is unfinished)."""
        h = spec.digest()
        for d in sorted(self.runs_dir.glob(f"*-{h[:12]}")):
            f = d / "result.json"
            if f.is_file():
                try:
                    rec = json.loads(f.read_text())
                except (OSError, ValueError):
                    continue
                if rec.get("hash") == h:
                    return rec
        return None

    def submit(self, spec: RunSpec) -> Future[dict[str, Any]]:
        h = spec.digest()
        kept = self.finished(spec)
        if kept is not None:
            fut: Future[dict[str, Any]] = Future()
            kept = dict(kept, reused=True, label=spec.label, params=dict(spec.params))
            self._finish(spec, kept, 0.0)
            fut.set_result(kept)
            return fut
        run_dir = self.run_dir(spec)
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "spec.json").write_text(json.dumps(spec.to_json(), indent=2))
        (run_dir / "result.json").unlink(missing_ok=True)
        t0 = time.monotonic()
        inner = self.engine.submit(spec, run_dir)
        outer: Future[dict[str, Any]] = Future()

        def done(f: Future[dict[str, Any]]) -> None:
            if f.cancelled():  # dropped from the engine's queue when it closed early: never ran
                rec = interrupted_record("not started: the campaign was interrupted")
            else:
                try:
                    rec = f.result()
                except BaseException as exc:  # noqa: BLE001 - the engine itself failed: a failed run, with why
                    rec = {"status": "error", "reason": f"engine: {type(exc).__name__}: {exc}", "report": {}}
            rec = dict(rec, hash=h, label=spec.label, params=dict(spec.params), reused=False,
                       run_dir=str(run_dir), engine=self.engine.name)
            rec["campaign_s"] = time.monotonic() - t0
            if rec["status"] != "interrupted":  # only a finished run is kept (and reused)
                tmp = run_dir / "result.json.tmp"
                tmp.write_text(json.dumps(rec, indent=2))
                tmp.replace(run_dir / "result.json")
            try:
                self._finish(spec, rec, rec["campaign_s"])
            except BaseException as exc:  # a verdict or on_done that failed: said where the record is awaited
                outer.set_exception(exc)  # (a callback's exception would be dropped, the wait never end)
                return
            outer.set_result(rec)

        inner.add_done_callback(done)
        with self.lock:
            self.pending.append(outer)
        return outer

    def _finish(self, spec: RunSpec, rec: dict[str, Any], _wall: float) -> None:
        ok, why = self.verdict(spec, rec) if rec.get("status") == "ok" else (False, ["run_failed"])
        rec["passed"], rec["failed_checks"] = ok, why
        rec.setdefault("run_dir", str(self.run_dir(spec)))
        with self.lock:
            if rec["hash"] not in self.records:
                self.order.append(rec["hash"])
            self.records[rec["hash"]] = rec
            self.save()
        if self.on_done and rec.get("status") != "interrupted":
            self.on_done(spec, rec)

    def run_all(self, specs: Iterable[RunSpec],
                on_submit: Callable[[RunSpec], None] | None = None) -> list[dict[str, Any]]:
        """Every run's record, in order (``on_submit`` is called before each is submitted).

        Ctrl-C here (KeyboardInterrupt in this thread) stops the campaign: :meth:`interrupt`.
        Runs stopped otherwise come back as ``interrupted`` records."""
        try:
            futs = []
            for s in specs:
                if on_submit is not None:
                    on_submit(s)
                futs.append(self.submit(s))
            return [f.result() for f in futs]
        except CampaignInterrupted:
            raise
        except KeyboardInterrupt:
            self.interrupt()

    def interrupt(self) -> NoReturn:
        """Stop the engine's runs (none is kept as finished), wait until each submitted run has its
        record, and raise :class:`CampaignInterrupted` with the counts."""
        stop = getattr(self.engine, "interrupt", None)
        if stop is not None:
            stop()
        with self.lock:
            pending = list(self.pending)
        wait(pending)
        raise CampaignInterrupted(self.summary())

    def summary(self) -> dict[str, Any]:
        with self.lock:
            recs = [self.records[h] for h in self.order]
        done = [r for r in recs if r.get("status") != "interrupted"]
        ran = [r for r in done if not r.get("reused")]
        overhead = [r["engine_s"] - r["run_s"] for r in ran
                    if "run_s" in r and "engine_s" in r and len(r.get("attempts", [])) == 1]
        return {
            "engine": self.engine.name,
            "runs": len(done),
            "ran": len(ran),
            "reused": sum(1 for r in done if r.get("reused")),
            "retried": sum(1 for r in ran if len(r.get("attempts", [])) > 1),
            "passed": sum(1 for r in done if r.get("passed")),
            "not_passed": sum(1 for r in done if r.get("status") == "ok" and not r.get("passed")),
            "failed": sum(1 for r in done if r.get("status") != "ok"),
            "failed_runs": [{"label": r.get("label"), "reason": r.get("reason"), "run_dir": r.get("run_dir")}
                            for r in done if r.get("status") != "ok"],
            "interrupted": len(recs) - len(done),
            # a lockstep run that missed a lockstep deadline applied a late command: its result then
            # depends on the host's load, and two engines (or two starts) may disagree on it
            "late_lockstep": [r.get("label") for r in done if (r.get("report") or {}).get("deadline_miss_rate")
                              and (r.get("report") or {}).get("scenario") is not None and r.get("clock", "lockstep")
                              == "lockstep"],
            "wall_s": time.monotonic() - self.t0,
            "engine_start_s": getattr(self.engine, "start_s", 0.0),
            "overhead_s_per_run": (sum(overhead) / len(overhead)) if overhead else None,
            "overhead_parts_s": {k: sum(r[k] for r in ran if k in r) / len(ran)
                                 for k in ("dispatch_s", "pack_s", "unpack_s") if any(k in r for r in ran)}
            | ({"launcher_start_s": sum(r["launcher_s"] - r["run_s"] for r in ran if "launcher_s" in r) / len(ran)}
               if any("launcher_s" in r for r in ran) else {}),
            "overhead_s_max": max(overhead) if overhead else None,
        }

    def save(self) -> None:
        with self.lock:
            recs = [{k: v for k, v in self.records[h].items() if k != "report"} for h in self.order]
            body = {"name": self.name, "summary": self.summary(), "runs": recs}
            tmp = self.out / "campaign.json.tmp"
            tmp.write_text(json.dumps(body, indent=2, default=str))
            tmp.replace(self.out / "campaign.json")


def format_summary(s: Mapping[str, Any]) -> str:
    """One line: the counts, the wall time and the engine's own overhead per run."""
    ov = s.get("overhead_s_per_run")
    ov_txt = "-" if ov is None else f"{ov:.2f} s (max {s['overhead_s_max']:.2f} s)"
    parts = s.get("overhead_parts_s") or {}
    if parts:
        ov_txt += " = " + ", ".join(f"{k.removesuffix('_s')} {v:.2f} s" for k, v in parts.items()) + " + rest"
    line = (
        f"campaign ({s['engine']}): {s['runs']} runs: ran {s['ran']}, passed {s['passed']}, "
        f"not passed {s['not_passed']}, failed {s['failed']}, retried {s['retried']}, reused {s['reused']}; "
        f"wall {s['wall_s']:.1f} s (engine start {s['engine_start_s']:.1f} s); engine overhead per run {ov_txt}"
    )
    if s.get("late_lockstep"):
        line += (f"\n  warning: {len(s['late_lockstep'])} lockstep runs missed a lockstep deadline (their results "
                 f"depend on the host's load): {', '.join(map(str, s['late_lockstep']))}")
    for f in s.get("failed_runs", []):
        line += f"\n  failed: {f['label']}: {f['reason']} ({f['run_dir']})"
    return line


if __name__ == "__main__":
    sys.exit(_exec_main(*sys.argv[1:4]))
