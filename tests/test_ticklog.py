"""The controller's log off the control thread: tick frames rebuilt by the writer process give the
same records as the in-process log, and the log survives a ``kill -9`` of either process."""

from __future__ import annotations

import base64
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import orjson

from controller.core import Controller, ControllerConfig
from controller.main import SHIPPED_MODELS_DIR
from controller.ticklog import TickPacker, lowstate_record, unpack
from go2 import wire
from go2.logwriter import LogWriter
from go2.mcaplog import encode_message, log_array, read_messages, read_metadata
from go2.scenario import load_scenario
from sim_server.sim import Go2Sim

REPO = Path(__file__).resolve().parents[1]


def _tick_records(
    msg: wire.State, payload: bytes, seq: int, cmd_payload: bytes, jc, lat_us: float, cpu_us: float,  # noqa: ANN001
    faults: list[dict], footholds: bytes | None, records: dict,
) -> list[tuple[str, object]]:
    """The reference layout of one tick's records, built from the values in process: /fault
    decisions, new footholds, the state and the command (decoded values and raw wire bytes), the
    tick's timing, then the controller's own records (the costly ones as functions)."""
    out: list[tuple[str, object]] = [("/fault", rec) for rec in faults]
    if footholds is not None:
        out.append(("/footholds", {"raw": footholds.decode()}))
    out.append(("/lowstate", lowstate_record(msg, payload)))
    out.append(("/lowcmd", {
        "seq": seq, "ack": msg.seq, "raw": base64.b64encode(cmd_payload).decode(),
        "p_des": log_array(jc.p_des), "v_des": log_array(jc.v_des), "kp": log_array(jc.kp),
        "kd": log_array(jc.kd), "t_ff": log_array(jc.t_ff),
    }))
    out.append(("/timing", {"recv_to_send_us": lat_us, "cpu_us": cpu_us, "state_seq": msg.seq}))
    out.extend(records.items())
    return out


def _built(records: list) -> list[tuple[str, bytes]]:
    return [(topic, encode_message(obj() if callable(obj) else obj)) for topic, obj in records]


def test_frames_rebuild_the_in_process_records_byte_for_byte() -> None:
    sc = load_scenario("balance", ["gait.settle_s=0.6", "gait.hold_s=0.2", "gait.pairs=[lfrh]"])
    sim = Go2Sim(sc)
    ctrl = Controller(ControllerConfig.for_scenario(sc, "nn", models_dir=SHIPPED_MODELS_DIR))
    packer = TickPacker()
    topics: set[str] = set()
    modes: set[str] = set()
    for k in range(2400):
        payload = wire.encode_state(sim.state())
        st = wire.decode_state(payload)
        jc = ctrl.step_command(st)
        cmd = wire.Command(seq=k, ack=st.seq, p_des=jc.p_des, v_des=jc.v_des, kp=jc.kp, kd=jc.kd, t_ff=jc.t_ff)
        cmd_payload = wire.encode_command(cmd)
        ctrl.after_command()
        records = ctrl.take_log_later()
        faults = [{"t": ctrl.t, "rule": "hold", "why": "test"}] if k % 500 == 0 else []
        footholds = b'{"t": 0.0, "footholds": []}' if k % 700 == 0 else None
        lat, cpu = 123.456 + k, 78.9 + k / 7
        old = _built(_tick_records(st, payload, k, cmd_payload, jc, lat, cpu, faults, footholds, records))
        frame = packer.pack(ctrl.t, st, payload, k, cmd_payload, jc, lat, cpu, faults, footholds, records)
        assert int.from_bytes(frame[:4], "little") == len(frame) - 4
        t, rebuilt = unpack(frame[4:])
        assert t == ctrl.t
        new = [(topic, encode_message(obj)) for topic, obj in rebuilt]
        assert new == old, k
        topics.update(tp for tp, _ in old)
        modes.add(ctrl.mem.mode.value)
        sim.apply_command(wire.decode_command(cmd_payload))
        sim.step_tick(answered_seq=st.seq)
        sim.next_state_seq()
    assert {"/estimate", "/reference", "/e", "/du", "/u", "/qp", "/mode", "/com_model", "/fault"} <= topics
    assert {"STAND", "FOUR_LEG"} <= modes and any(m.startswith("TWO_LEG") for m in modes)


def _frames(n: int) -> list[bytes]:
    """n small tick frames (a standing state, a zero command, a /mode record), 2 ms apart."""
    sim = Go2Sim(load_scenario("flat"))
    packer = TickPacker()
    st0 = sim.state()
    z = np.zeros(12)
    out = []
    for k in range(n):
        payload = wire.encode_state(st0)
        st = wire.decode_state(payload)
        jc = wire.Command(seq=k, ack=st.seq, p_des=st.q, v_des=z, kp=z, kd=z, t_ff=z)
        cmd_payload = wire.encode_command(jc)
        out.append(packer.pack(0.002 * k, st, payload, k, cmd_payload, jc, 1.0, 1.0, [], None, {"/mode": {"k": k}}))
    return out


def test_writer_killed_leaves_a_readable_log_and_control_goes_on(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    w = LogWriter(path, {"policy": "stand"}, unpack="controller.ticklog:unpack")
    frames = _frames(1500)
    for f in frames[:1000]:
        w.send(f)
    # Wait (no fixed time: the host may be loaded) until the writer has flushed some ticks.
    seen, deadline = 0, time.monotonic() + 120
    while seen < 500 and time.monotonic() < deadline:
        time.sleep(0.2)
        try:
            seen = sum(1 for _ in read_messages(path, ["/mode"]))
        except Exception:  # noqa: BLE001 (a header not yet on disk)
            seen = 0
    assert seen >= 500, seen
    os.kill(w.proc.pid, signal.SIGKILL)
    time.sleep(0.3)  # gone: its pipe has no reader any more
    for f in frames[1000:]:  # never raises: frames after the writer's death are counted as lost
        w.send(f)
    info = w.close()
    assert info["exit_code"] == -signal.SIGKILL and info["frames_lost"] >= 1 and "stopped" in info["error"]
    ks = [m["k"] for _tp, _t, m in read_messages(path, ["/mode"])]
    assert read_metadata(path)["policy"] == "stand"
    # Readable to its last flush, at least what was readable before the kill, in order.
    assert ks == list(range(len(ks))) and len(ks) >= seen, (len(ks), seen)


_CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from test_ticklog import _frames
from go2.logwriter import LogWriter
w = LogWriter({path!r}, {{"policy": "stand"}}, unpack="controller.ticklog:unpack")
for f in _frames(700):
    w.send(f)
print(w.proc.pid, flush=True)
time.sleep(60)
"""


def test_controller_killed_leaves_every_sent_tick_in_a_finished_log(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD.format(tests=str(REPO / "tests"), path=str(path))],
        cwd=REPO, stdout=subprocess.PIPE, text=True,
    )
    try:
        writer_pid = int(child.stdout.readline())
        child.kill()  # kill -9 of the "controller": the pipe closes, the writer finishes the file
        child.wait(timeout=10)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                os.kill(writer_pid, 0)
            except ProcessLookupError:
                break
            time.sleep(0.05)
        else:
            raise AssertionError("the log writer did not end after its controller died")
    finally:
        if child.poll() is None:
            child.kill()
    ks = [m["k"] for _tp, _t, m in read_messages(path, ["/mode"])]
    assert ks == list(range(700))
    assert orjson.loads(orjson.dumps(read_metadata(path))) == {"policy": "stand"}
