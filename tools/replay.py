"""``ultraslow replay``: feed a log's state messages through a controller offline.

The controller log (``run.mcap``) holds every accepted state message as its raw bytes and
every command sent, also raw, plus the footholds the controller had seen. Replaying the
states through a fresh :class:`controller.core.Controller` of the same configuration must
reproduce the logged commands exactly (the controller is deterministic); with another
``--policy`` it shows what that policy would have commanded.
"""

from __future__ import annotations

import base64
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from go2 import wire
from go2.mcaplog import LogError, read_messages, read_metadata
from go2.scenario import ScenarioError, scenario_from_dict

FIELDS = ("p_des", "v_des", "kp", "kd", "t_ff")


@dataclass
class ReplayResult:
    ticks: int
    policy: str
    logged_policy: str
    max_abs_diff: dict[str, float]  # per command field, over all ticks and motors
    identical_commands: int  # ticks whose command fields equal the logged ones bit for bit

    def to_dict(self) -> dict:
        return {
            "ticks": self.ticks,
            "policy": self.policy,
            "logged_policy": self.logged_policy,
            "max_abs_diff": self.max_abs_diff,
            "identical_commands": self.identical_commands,
            "zero_difference": all(v == 0.0 for v in self.max_abs_diff.values()),
        }


def replay(log_path: str | Path, policy: str | None = None, max_ticks: int | None = None) -> ReplayResult:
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
    ctrl = Controller(ControllerConfig.for_scenario(sc, use))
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
            st = wire.decode_state(base64.b64decode(msg["raw"]))
            jc, _info = ctrl.step(st, footholds)
            pending = wire.quantise_command(
                wire.Command(seq=0, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
            )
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
        ticks=ticks, policy=use, logged_policy=logged_policy, max_abs_diff=diffs, identical_commands=identical
    )
