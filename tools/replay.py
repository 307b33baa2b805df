"""``ultraslow replay``: feed a log's state messages through a controller offline.

The controller log (``run.mcap``) holds every accepted state message as its raw bytes and
every command sent, also raw, plus the footholds the controller had seen. Replaying the
states through a fresh :class:`controller.core.Controller` of the same configuration must
reproduce the logged commands exactly (the controller is deterministic); with another
``--policy`` it shows what that policy would have commanded.
"""

from __future__ import annotations

import base64
import gc
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from go2 import wire
from go2.mcaplog import LogError, read_messages, read_metadata
from go2.procinfo import quiet_gc
from go2.scenario import ScenarioError, scenario_from_dict

FIELDS = ("p_des", "v_des", "kp", "kd", "t_ff")


@dataclass
class ReplayResult:
    ticks: int
    policy: str
    logged_policy: str
    max_abs_diff: dict[str, float]  # per command field, over all ticks and motors
    identical_commands: int  # ticks whose command fields equal the logged ones bit for bit
    step_us: np.ndarray | None = None  # per tick: state bytes decoded -> controller step -> command encoded
    step_cpu_us: np.ndarray | None = None  # the same span's CPU time of this thread, per tick [µs]
    modes: list[str] | None = None  # the controller's mode after each tick (STAND, FOUR_LEG, TWO_LEG_<pair>, DAMP)

    def to_dict(self) -> dict:
        return {
            "ticks": self.ticks,
            "policy": self.policy,
            "logged_policy": self.logged_policy,
            "max_abs_diff": self.max_abs_diff,
            "identical_commands": self.identical_commands,
            "zero_difference": all(v == 0.0 for v in self.max_abs_diff.values()),
            **self.timing(),
        }

    def timing(self) -> dict:
        """Per-tick time of the controller's state-to-command path in process (no transport, no
        log): the median, 99th percentile and largest of decode state -> ``Controller.step_command``
        -> encode command [µs]. The work after the command (``after_command``, ``take_log``) is
        done as the controller process does it, untimed."""
        if self.step_us is None or len(self.step_us) == 0:
            return {}
        x = self.step_us
        return {
            "step_us_p50": float(np.percentile(x, 50)),
            "step_us_p99": float(np.percentile(x, 99)),
            "step_us_max": float(x.max()),
        }

    def cpu_by_mode(self) -> dict[str, np.ndarray]:
        """Per-tick CPU time [µs] of the state-to-command path, grouped as ``four_leg`` (FOUR_LEG
        ticks) and ``two_leg`` (TWO_LEG_* ticks); STAND and DAMP ticks are left out."""
        if self.step_cpu_us is None or self.modes is None:
            return {}
        groups: dict[str, list[float]] = {"four_leg": [], "two_leg": []}
        for us, mode in zip(self.step_cpu_us.tolist(), self.modes, strict=True):
            if mode == "FOUR_LEG":
                groups["four_leg"].append(us)
            elif mode.startswith("TWO_LEG"):
                groups["two_leg"].append(us)
        return {k: np.asarray(v) for k, v in groups.items() if v}


def replay(
    log_path: str | Path, policy: str | None = None, max_ticks: int | None = None, models_dir: Path | None = None
) -> ReplayResult:
    """Replay ``log_path``'s states through a fresh controller (``policy``: the logged one by
    default; ``nn`` takes ``models_dir`` or the shipped networks) and compare the commands."""
    from controller.core import Controller, ControllerConfig

    meta = read_metadata(log_path)
    if "scenario" not in meta or "policy" not in meta:
        raise LogError(f"log {str(log_path)!r}: no controller metadata (is it a run.mcap from `ultraslow run`?)")
    try:
        sc = scenario_from_dict(json.loads(meta["scenario"]))
    except (ValueError, ScenarioError) as exc:
        raise LogError(f"log {str(log_path)!r}: its scenario metadata is invalid: {exc}") from None
    logged_policy = meta["policy"]
    use = policy or logged_policy
    from controller.main import SHIPPED_MODELS_DIR

    ctrl = Controller(ControllerConfig.for_scenario(sc, use, models_dir=models_dir or SHIPPED_MODELS_DIR))
    # The garbage collector as the controller process sets it before its loop (go2.procinfo.quiet_gc),
    # for this replay only: the timing is that of the controller's own path.
    gc_threshold = gc.get_threshold()
    quiet_gc()
    try:
        return _replay_loop(ctrl, log_path, use, logged_policy, max_ticks)
    finally:
        gc.unfreeze()
        gc.set_threshold(*gc_threshold)


def _replay_loop(ctrl, log_path: str | Path, use: str, logged_policy: str, max_ticks: int | None) -> ReplayResult:  # type: ignore[no-untyped-def]
    step_s: list[float] = []
    cpu_ns: list[int] = []
    modes: list[str] = []
    footholds: bytes | None = None
    pending: wire.Command | None = None
    diffs = {f: 0.0 for f in FIELDS}
    ticks = identical = 0
    for topic, _t, msg in read_messages(log_path, ["/lowstate", "/lowcmd", "/footholds"]):
        if topic == "/footholds":
            footholds = msg["raw"].encode()
        elif topic == "/lowstate":
            if max_ticks is not None and ticks >= max_ticks:
                break
            raw = base64.b64decode(msg["raw"])
            c0 = time.thread_time_ns()
            t0 = time.perf_counter()
            st = wire.decode_state(raw)
            jc = ctrl.step_command(st, footholds)
            cmd = wire.Command(seq=0, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
            wire.encode_command(cmd)
            t1 = time.perf_counter()
            cpu_ns.append(time.thread_time_ns() - c0)
            step_s.append(t1 - t0)
            modes.append(ctrl.mem.mode.value)
            # As the controller process does once the command is out (not timed: off that path).
            ctrl.after_command()
            ctrl.take_log()
            pending = wire.quantise_command(cmd)
        elif topic == "/lowcmd" and pending is not None:
            logged = wire.decode_command(base64.b64decode(msg["raw"]))
            same = True
            for f in FIELDS:
                d = float(np.max(np.abs(getattr(logged, f) - getattr(pending, f))))
                diffs[f] = max(diffs[f], d)
                same = same and d == 0.0
            identical += int(same)
            ticks += 1
            pending = None
    if ticks == 0:
        raise LogError(f"log {str(log_path)!r}: no state/command pairs to replay")
    return ReplayResult(
        ticks=ticks,
        policy=use,
        logged_policy=logged_policy,
        max_abs_diff=diffs,
        identical_commands=identical,
        step_us=np.asarray(step_s) * 1e6,
        step_cpu_us=np.asarray(cpu_ns, dtype=float) * 1e-3,
        modes=modes,
    )
