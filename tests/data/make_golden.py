"""Regenerate ``tests/data/golden_frames.json``: a few messages, their inputs, decoded values and bytes.

Run ``.venv/bin/python tests/data/make_golden.py`` only when WIRE.md changes on purpose: the
golden bytes are the contract every process's tests read, so a diff here is a wire change.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from go2.constants import HOME_Q
from go2.wire import Command, State, decode_command, decode_state, encode_command, encode_state

OUT = Path(__file__).with_name("golden_frames.json")

CMD_FIELDS = ("p_des", "v_des", "kp", "kd", "t_ff")
STATE_FIELDS = ("q", "dq", "tau", "temperature", "flags", "quat", "gyro", "acc", "foot_force")


def commands() -> list[tuple[str, Command]]:
    z = np.zeros(12)
    stand = Command(
        seq=1,
        ack=0,
        p_des=HOME_Q.copy(),
        v_des=z.copy(),
        kp=np.full(12, 40.0),
        kd=np.full(12, 1.0),
        t_ff=np.array([0.5, -1.2, 3.4] * 4),
    )
    clamped = Command(
        seq=4294967295,
        ack=4294967294,
        p_des=np.array([20.0, -20.0, 12.5, -12.5, 0.1, -0.1, 1e9, -1e9, 12.49, -12.49, 3.0, -3.0]),
        v_des=np.array([100.0, -100.0, 45.0, -45.0, 0.0, 1.0, -1.0, 44.99, -44.99, 50.0, -50.0, 7.0]),
        kp=np.array([-1.0, 0.0, 500.0, 600.0, 250.0, 1.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0]),
        kd=np.array([-1.0, 0.0, 10.0, 11.0, 5.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7]),
        t_ff=np.array([-60.0, 60.0, 50.0, -50.0, 0.0, 23.7, -23.7, 45.43, -45.43, 1.0, -1.0, 0.01]),
    )
    zero = Command(seq=0, ack=0, p_des=z.copy(), v_des=z.copy(), kp=z.copy(), kd=z.copy(), t_ff=z.copy())
    return [("command_zero", zero), ("command_stand", stand), ("command_clamped", clamped)]


def states() -> list[tuple[str, State]]:
    stand = State(
        seq=0,
        tick=0,
        q=HOME_Q.copy(),
        dq=np.zeros(12),
        tau=np.array([0.3, -2.1, 5.6] * 4),
        temperature=np.full(12, 30, dtype=np.uint8),
        flags=np.zeros(12, dtype=np.uint8),
        quat=np.array([1.0, 0.0, 0.0, 0.0]),
        gyro=np.zeros(3),
        acc=np.array([0.0, 0.0, 9.81]),
        foot_force=np.array([37.3, 37.3, 37.3, 37.3]),
    )
    half = np.sqrt(0.5)
    busy = State(
        seq=123456,
        tick=1234560,
        q=np.array([0.1, 0.8, -1.9, -0.1, 0.95, -1.7, 0.05, 1.1, -2.2, -0.05, 4.6, -0.8]),
        dq=np.array([0.5, -3.0, 12.0, -50.0, 50.0, 0.0, 1.0, -1.0, 2.0, -2.0, 44.0, -44.0]),
        tau=np.array([23.7, -23.7, 45.43, -45.43, 60.0, -60.0, 0.0, 1.5, -1.5, 10.0, -10.0, 0.25]),
        temperature=np.array([25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 255], dtype=np.uint8),
        flags=np.array([0, 1, 2, 3, 4, 5, 6, 7, 0, 1, 2, 4], dtype=np.uint8),
        quat=np.array([half, 0.0, 0.0, half]),
        gyro=np.array([0.123, -0.456, 40.0]),
        acc=np.array([-1.5, 0.25, 70.0]),
        foot_force=np.array([0.0, 120.5, -3.0, 5000.0]),
    )
    return [("state_stand", stand), ("state_busy", busy)]


def as_json(msg: Command | State, fields: tuple[str, ...]) -> dict:
    out = {"seq": int(msg.seq)}
    if isinstance(msg, Command):
        out["ack"] = int(msg.ack)
    else:
        out["tick"] = int(msg.tick)
    for f in fields:
        out[f] = np.asarray(getattr(msg, f)).tolist()
    return out


def build() -> dict:
    messages = []
    for name, cmd in commands():
        payload = encode_command(cmd)
        messages.append(
            {
                "name": name,
                "kind": "command",
                "input": as_json(cmd, CMD_FIELDS),
                "decoded": as_json(decode_command(payload), CMD_FIELDS),
                "hex": payload.hex(),
            }
        )
    for name, st in states():
        payload = encode_state(st)
        messages.append(
            {
                "name": name,
                "kind": "state",
                "input": as_json(st, STATE_FIELDS),
                "decoded": as_json(decode_state(payload), STATE_FIELDS),
                "hex": payload.hex(),
            }
        )
    return {"wire": "shared/WIRE.md", "record_size": 16, "messages": messages}


if __name__ == "__main__":
    doc = build()
    lines = [json.dumps(m) for m in doc.pop("messages")]
    head = json.dumps(doc)[:-1]
    OUT.write_text(head + ', "messages": [\n' + ",\n".join(lines) + "\n]}\n")
    print(f"wrote {OUT}")
