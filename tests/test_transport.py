"""Transports: Zenoh and CAN (python-can udp_multicast) links, frame assembly, fault injection."""

from __future__ import annotations

import json
import os
import random
import socket
import struct
import subprocess
import sys
import time
import zlib

import can
import pytest

from go2.transport import (
    CAN_ID_CMD_HEADER,
    CAN_ID_CRC,
    CAN_ID_STATE_HEADER,
    CanAssembler,
    ControllerLink,
    FaultConfig,
    FaultInjector,
    FaultyLink,
    KeyExprs,
    LinkConfig,
    SimLink,
    TransportError,
    TruthListener,
    _open_can_bus,
    config_from_json,
    config_to_json,
    join_record,
    measure_rtt,
    resolve_can_interface,
    split_records,
    udp_multicast_port,
)

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_REC = struct.Struct("<IBBBB8s")


# ---------------------------------------------------------------------------------------- helpers


def _free_port() -> int:
    rng = random.Random()
    for _ in range(200):
        port = rng.randint(17000, 27000)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        return port
    raise RuntimeError("no free TCP port in 17000-27000")


def _zenoh_cfg(**kw: object) -> LinkConfig:
    port = _free_port()
    ep = (f"tcp/127.0.0.1:{port}",)
    return LinkConfig(prefix=f"test{port}/go2", sim_listen=ep, connect=ep, **kw)  # type: ignore[arg-type]


def _can_cfg() -> LinkConfig:
    port = _free_port()
    ep = (f"tcp/127.0.0.1:{port}",)
    return LinkConfig(
        transport="can",
        prefix=f"test{port}/go2",
        sim_listen=ep,
        connect=ep,
        can_interface="udp_multicast",
        can_channel="239.74.163.2",
        can_port=random.randint(30000, 60000),
    )


def _rec(can_id: int, data: bytes) -> bytes:
    return _REC.pack(can_id, 8, 0, 0, 0, data.ljust(8, b"\0"))


def _message(header: int, body_ids: list[int], seq: int, rng: random.Random | None = None) -> bytes:
    """A WIRE-shaped message: header, body frames with random data, CRC record."""
    rng = rng or random.Random(seq)
    recs = [_rec(header, struct.pack("<II", seq, seq + 1))]
    recs += [_rec(i, rng.randbytes(8)) for i in body_ids]
    body = b"".join(recs)
    return body + _rec(CAN_ID_CRC, struct.pack("<II", zlib.crc32(body), len(recs)))


STATE_IDS = [0x200 + i for i in range(12)] + [0x300, 0x301, 0x302, 0x310]
CMD_IDS = [0x100 + i for i in range(12)]


def state_msg(seq: int) -> bytes:
    return _message(CAN_ID_STATE_HEADER, STATE_IDS, seq)


def cmd_msg(seq: int) -> bytes:
    return _message(CAN_ID_CMD_HEADER, CMD_IDS, seq)


def _frames(payload: bytes) -> list[tuple[int, bytes]]:
    return split_records(payload)


def _wait_connected(sim: SimLink, ctrl: ControllerLink) -> None:
    assert sim.wait_for_peer(10.0), "controller never subscribed lowstate"
    assert ctrl.wait_for_peer(10.0), "simulator never subscribed lowcmd"


# ---------------------------------------------------------------------------------------- config


def test_sizes_of_test_messages_match_wire() -> None:
    # WIRE.md: state = header, 12 motors, 3 IMU, foot force, CRC; command = header, 12 motors, CRC.
    assert len(state_msg(1)) == 18 * 16 == 288
    assert len(cmd_msg(1)) == 14 * 16 == 224


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"transport": "udp"}, "transport"),
        ({"prefix": "go2/*"}, "prefix"),
        ({"prefix": "/go2"}, "prefix"),
        ({"prefix": ""}, "prefix"),
        ({"zenoh_mode": "router"}, "zenoh_mode"),
        ({"connect": ()}, "connect"),
        ({"connect": ["tcp/127.0.0.1:1"]}, "connect"),
        ({"can_interface": "pcan"}, "can_interface"),
        ({"can_port": 0}, "can_port"),
        ({"can_port": 65535}, "can_port"),  # commands travel on can_port + 1
    ],
)
def test_link_config_refuses_bad_fields(kw: dict[str, object], needle: str) -> None:
    with pytest.raises(TransportError, match=needle) as info:
        LinkConfig(**kw)  # type: ignore[arg-type]
    assert "\n" not in str(info.value) and "allowed" in str(info.value)


def test_config_json_round_trip_and_keys() -> None:
    cfg = _can_cfg()
    assert config_from_json(config_to_json(cfg)) == cfg
    with pytest.raises(TransportError, match="bogus"):
        config_from_json(json.dumps({"bogus": 1}))
    k = KeyExprs.for_prefix("go2")
    assert (k.lowstate, k.lowcmd, k.truth, k.footholds) == (
        "go2/lowstate",
        "go2/lowcmd",
        "go2/sim/truth",
        "go2/terrain/footholds",
    )


def test_resolve_can_interface_auto() -> None:
    iface, ch = resolve_can_interface(LinkConfig(transport="can", can_channel="no_such_if0"))
    assert (iface, ch) == ("udp_multicast", "239.74.163.2")
    iface, ch = resolve_can_interface(LinkConfig(transport="can", can_channel="lo"))  # exists everywhere
    assert (iface, ch) == ("socketcan", "lo")
    iface, ch = resolve_can_interface(
        LinkConfig(transport="can", can_interface="udp_multicast", can_channel="239.1.2.3")
    )
    assert (iface, ch) == ("udp_multicast", "239.1.2.3")


# ---------------------------------------------------------------------------------------- records


def test_split_join_records_round_trip() -> None:
    msg = state_msg(7)
    frames = split_records(msg)
    assert len(frames) == 18
    assert frames[0][0] == CAN_ID_STATE_HEADER and frames[-1][0] == CAN_ID_CRC
    assert b"".join(join_record(i, d) for i, d in frames) == msg
    with pytest.raises(TransportError, match="multiple of 16"):
        split_records(msg[:-1])


def _feed_all(asm: CanAssembler, payloads: list[bytes]) -> list[bytes]:
    out = []
    for p in payloads:
        for can_id, data in split_records(p):
            got = asm.feed(can_id, data)
            if got is not None:
                out.append(got)
    return out


def test_assembler_ignores_other_direction() -> None:
    asm = CanAssembler(rx_header=CAN_ID_STATE_HEADER)
    got = _feed_all(asm, [cmd_msg(1), state_msg(1), cmd_msg(2), state_msg(2)])
    assert got == [state_msg(1), state_msg(2)]
    assert asm.counters["other"] == 28 and asm.counters["incomplete"] == 0
    asm = CanAssembler(rx_header=CAN_ID_CMD_HEADER)
    assert _feed_all(asm, [state_msg(1), cmd_msg(1), state_msg(2)]) == [cmd_msg(1)]


def test_assembler_interleaved_directions_share_crc_id() -> None:
    """Frames of two senders interleaved on the bus: the CRC frame count tells whose CRC it is."""
    s, c = split_records(state_msg(5)), split_records(cmd_msg(5))
    frames = []
    for i in range(max(len(s), len(c))):
        if i < len(c):
            frames.append(c[i])
        if i < len(s):
            frames.append(s[i])
    for rx, want in ((CAN_ID_STATE_HEADER, state_msg(5)), (CAN_ID_CMD_HEADER, cmd_msg(5))):
        asm = CanAssembler(rx_header=rx)
        got = [m for i, d in frames if (m := asm.feed(i, d)) is not None]
        assert got == [want]


def test_assembler_hands_over_incomplete_and_counts_orphans() -> None:
    full = state_msg(1)
    no_crc = full[:-16]
    asm = CanAssembler(rx_header=CAN_ID_STATE_HEADER)
    assert _feed_all(asm, [no_crc, state_msg(2)]) == [no_crc, state_msg(2)]
    assert asm.counters["incomplete"] == 1
    # A message whose header is lost cannot be assembled: its frames are orphans.
    asm = CanAssembler(rx_header=CAN_ID_STATE_HEADER)
    assert _feed_all(asm, [full[16:], state_msg(3)]) == [state_msg(3)]
    assert asm.counters["orphan"] == 16 and asm.counters["stray_crc"] == 1
    # Unknown ids inside a message stay in it, so the decoder sees them.
    odd = full[:32] + _rec(0x555, b"\x01") + full[32:]
    asm = CanAssembler(rx_header=CAN_ID_STATE_HEADER)
    assert _feed_all(asm, [odd]) == [odd]
    # A message stuck without its CRC is handed over once it is stale.
    asm = CanAssembler(rx_header=CAN_ID_STATE_HEADER)
    for can_id, data in split_records(no_crc):
        assert asm.feed(can_id, data, t_s=10.0) is None
    assert asm.flush_stale(10.01) is None
    assert asm.flush_stale(10.2) == no_crc
    with pytest.raises(TransportError, match="rx_header"):
        CanAssembler(rx_header=0x7F0)


# ---------------------------------------------------------------------------------------- zenoh


def test_zenoh_one_process_both_ways_truth_footholds_timeout() -> None:
    cfg = _zenoh_cfg()
    with SimLink(cfg) as sim, ControllerLink(cfg) as ctrl, TruthListener(cfg) as tl:
        _wait_connected(sim, ctrl)
        t0 = time.monotonic()
        assert ctrl.recv_state(0.2) is None
        assert 0.18 <= time.monotonic() - t0 < 0.6
        t0 = time.monotonic()
        assert sim.recv_command(0.0) is None and time.monotonic() - t0 < 0.05
        assert ctrl.latest_footholds() is None

        for k in range(20):
            sim.send_state(state_msg(k))
            assert ctrl.recv_state(2.0) == state_msg(k)
            ctrl.send_command(cmd_msg(k))
            assert sim.recv_command(2.0) == cmd_msg(k)
        for k in range(5):
            ctrl.send_command(cmd_msg(100 + k))
        deadline = time.monotonic() + 2.0
        got: list[bytes] = []
        while len(got) < 5 and time.monotonic() < deadline:
            got += sim.drain_commands()
            time.sleep(0.005)
        assert got == [cmd_msg(100 + k) for k in range(5)]
        assert ctrl.drain_states() == []

        truth = json.dumps({"seq": 1, "t": 0.002}).encode()
        for k in range(3):
            foot = json.dumps({"t": 0.1 * k, "footholds": [{"id": k}]}).encode()
            sim.publish_footholds(foot)
        sim.publish_truth(truth)
        item = tl.recv_truth(2.0)
        assert item is not None and item[1] == truth and item[0] <= time.monotonic()
        deadline = time.monotonic() + 2.0
        while ctrl.latest_footholds() != foot and time.monotonic() < deadline:
            time.sleep(0.005)
        assert ctrl.latest_footholds() == foot
        assert [p for _, p in tl.drain_footholds()][-1] == foot and tl.latest_footholds() == foot
        assert sim.can_counters == {}
    with pytest.raises(TransportError, match="closed"):
        sim.send_state(state_msg(0))
    sim.close()  # idempotent


def test_zenoh_refuses_non_bytes_and_unreachable_router() -> None:
    cfg = _zenoh_cfg()
    with SimLink(cfg) as sim:
        with pytest.raises(TransportError, match="allowed bytes"):
            sim.send_state("not bytes")  # type: ignore[arg-type]
        with pytest.raises(TransportError, match="timeout_s"):
            sim.recv_command(-1.0)
    port = _free_port()
    bad = LinkConfig(zenoh_mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    with pytest.raises(TransportError, match="client session") as info:
        ControllerLink(bad)
    assert "\n" not in str(info.value)


_CHILD_SIM = r"""
import json, sys, time
from go2.transport import SimLink, config_from_json
cfg = config_from_json(sys.argv[1])
with SimLink(cfg) as sim:
    print("ready", flush=True)
    assert sim.wait_for_peer(20.0)
    n = 0
    while True:
        cmd = sim.recv_command(10.0)
        if cmd is None or cmd == b"stop":
            break
        sim.publish_footholds(json.dumps({"t": n, "footholds": []}).encode())
        sim.publish_truth(json.dumps({"seq": n}).encode())
        sim.send_state(cmd[::-1] + cmd)
        n += 1
print("done", n, flush=True)
"""


def test_zenoh_two_processes_exchange_and_child_exits() -> None:
    cfg = _zenoh_cfg()
    env = dict(os.environ, PYTHONPATH=REPO_ROOT)
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD_SIM, config_to_json(cfg)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
        text=True,
    )
    try:
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        with ControllerLink(cfg) as ctrl, TruthListener(cfg) as tl:
            assert ctrl.wait_for_peer(20.0)
            for k in range(30):
                cmd = cmd_msg(k)
                ctrl.send_command(cmd)
                assert ctrl.recv_state(5.0) == cmd[::-1] + cmd
            deadline = time.monotonic() + 2.0
            while ctrl.latest_footholds() is None and time.monotonic() < deadline:
                time.sleep(0.005)
            assert json.loads(ctrl.latest_footholds() or b"null")["t"] >= 0
            deadline = time.monotonic() + 2.0
            truths: list[bytes] = []
            while len(truths) < 1 and time.monotonic() < deadline:
                truths += [p for _, p in tl.drain_truth()]
                time.sleep(0.005)
            assert truths and "seq" in json.loads(truths[-1])
            ctrl.send_command(b"stop")
            t_stop = time.monotonic()
        out, err = child.communicate(timeout=5.0)
        assert time.monotonic() - t_stop < 5.0
        assert child.returncode == 0, err
        assert out.strip() == "done 30"
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def test_measure_rtt_zenoh_two_processes() -> None:
    res = measure_rtt(_zenoh_cfg(), 100)
    assert res["lost"] == 0 and res["n"] == 100 and res["interface"] == "zenoh"
    assert 0.0 < res["min_us"] <= res["p50_us"] <= res["p99_us"] <= res["max_us"] < 1e6


# ---------------------------------------------------------------------------------------- can


def test_can_udp_multicast_state_and_command_cross_intact() -> None:
    cfg = _can_cfg()
    with SimLink(cfg) as sim, ControllerLink(cfg) as ctrl:
        assert sim.wait_for_peer(0.0) and ctrl.wait_for_peer(0.0)  # a bus has no discovery
        assert ctrl.recv_state(0.05) is None
        for k in range(5):
            sim.send_state(state_msg(k))
            assert ctrl.recv_state(2.0) == state_msg(k)
            ctrl.send_command(cmd_msg(k))
            assert sim.recv_command(2.0) == cmd_msg(k)
        # One port per direction: neither side reads its own frames back (as on SocketCAN).
        assert sim.drain_commands() == [] and ctrl.drain_states() == []
        cs, cc = ctrl.can_counters, sim.can_counters
        assert cs["other"] == 0 and cs["incomplete"] == 0 and cs["orphan"] == 0
        assert cc["other"] == 0 and cc["incomplete"] == 0


def test_can_udp_multicast_one_port_per_direction_as_a_sniffer_sees_it() -> None:
    cfg = _can_cfg()
    assert (udp_multicast_port(cfg, "state"), udp_multicast_port(cfg, "cmd")) == (cfg.can_port, cfg.can_port + 1)
    with SimLink(cfg) as sim, ControllerLink(cfg) as ctrl:
        sniff = {d: _open_can_bus(cfg, d) for d in ("state", "cmd")}  # type: ignore[arg-type]
        try:
            sim.send_state(state_msg(7))
            ctrl.send_command(cmd_msg(7))
            assert ctrl.recv_state(2.0) == state_msg(7) and sim.recv_command(2.0) == cmd_msg(7)
            for d, n_frames, first_id in (("state", 18, CAN_ID_STATE_HEADER), ("cmd", 14, CAN_ID_CMD_HEADER)):
                ids = []
                while (m := sniff[d].recv(0.5)) is not None:
                    ids.append(m.arbitration_id)
                assert len(ids) == n_frames and ids[0] == first_id and ids[-1] == CAN_ID_CRC, (d, ids)
        finally:
            for bus in sniff.values():
                bus.shutdown()


def test_can_sim_wait_reads_command_frames_as_they_arrive() -> None:
    # SimLink.wait lets time pass and reads the frames that come meanwhile, so the drain at the
    # next tick finds whole commands instead of reading 14 frames then.
    cfg = _can_cfg()
    with SimLink(cfg) as sim, ControllerLink(cfg) as ctrl:
        ctrl.send_command(cmd_msg(3))
        t0 = time.monotonic()
        sim.wait(0.2)
        assert time.monotonic() - t0 >= 0.2
        assert sim.can_counters["frames"] == 14  # read during the wait
        assert sim.drain_commands() == [cmd_msg(3)]
        assert sim.can_counters["frames"] == 14
        with pytest.raises(TransportError, match="timeout_s"):
            sim.wait(-1.0)


def test_zenoh_sim_wait_sleeps() -> None:
    cfg = _zenoh_cfg()
    with SimLink(cfg) as sim:
        t0 = time.monotonic()
        sim.wait(0.05)
        assert time.monotonic() - t0 >= 0.05


def test_can_foreign_frames_and_incomplete_message() -> None:
    cfg = _can_cfg()
    with ControllerLink(cfg) as ctrl:
        raw = _open_can_bus(cfg)
        try:

            def put(payload: bytes) -> None:
                for can_id, data in split_records(payload):
                    raw.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))

            full = state_msg(1)
            put(cmd_msg(9))  # the other direction: ignored
            put(full[:-16])  # state without its CRC ...
            put(state_msg(2))  # ... interrupted by the next header: handed over as it is
            put(cmd_msg(10)[:-16])  # a command without CRC (its frames are ignored)
            put(state_msg(3))
            got = [ctrl.recv_state(2.0) for _ in range(3)]
            assert got == [full[:-16], state_msg(2), state_msg(3)]
            assert ctrl.can_counters["incomplete"] == 1
            # A state message stuck without its CRC is handed over on a timeout once stale.
            put(state_msg(4)[:-16])
            got4 = ctrl.recv_state(0.02)
            if got4 is None:
                time.sleep(0.06)
                got4 = ctrl.recv_state(0.0)
            assert got4 == state_msg(4)[:-16]
        finally:
            raw.shutdown()


def test_measure_rtt_can_two_processes() -> None:
    res = measure_rtt(_can_cfg(), 40)
    assert res["lost"] == 0 and res["interface"] == "udp_multicast"
    assert 0.0 < res["p50_us"] <= res["p99_us"] < 1e6


@pytest.mark.skipif(not os.path.exists("/sys/class/net/vcan0"), reason="no vcan0 on this machine")
def test_can_socketcan_vcan0() -> None:
    cfg = LinkConfig(transport="can", can_interface="socketcan", can_channel="vcan0", **_ports())
    with SimLink(cfg) as sim, ControllerLink(cfg) as ctrl:
        sim.send_state(state_msg(1))
        assert ctrl.recv_state(2.0) == state_msg(1)
        ctrl.send_command(cmd_msg(1))
        assert sim.recv_command(2.0) == cmd_msg(1)


def _ports() -> dict[str, object]:
    port = _free_port()
    ep = (f"tcp/127.0.0.1:{port}",)
    return {"prefix": f"test{port}/go2", "sim_listen": ep, "connect": ep}


# ---------------------------------------------------------------------------------------- faults


def _run(inj: FaultInjector, payloads: list[bytes], dt_s: float = 0.002) -> list[bytes]:
    out = []
    for k, p in enumerate(payloads):
        inj.admit(p, k * dt_s)
        while (q := inj.pop_due(k * dt_s)) is not None:
            out.append(q)
    return out


def test_fault_drop_rate_matches_config() -> None:
    msgs = [state_msg(k) for k in range(2000)]
    inj = FaultInjector(FaultConfig(drop_rate=0.1, seed=3))
    out = _run(inj, msgs)
    n_drop = inj.counters["dropped"]
    assert 2000 * 0.1 - 4 * 13.4 < n_drop < 2000 * 0.1 + 4 * 13.4  # ±4σ, σ = sqrt(2000·0.1·0.9)
    assert len(out) == 2000 - n_drop and inj.counters["delivered"] == len(out)
    assert out == [m for m in msgs if m in set(out)]  # survivors intact and in order


def test_fault_corruption_flips_one_bit() -> None:
    msgs = [cmd_msg(k) for k in range(1000)]
    inj = FaultInjector(FaultConfig(corrupt_rate=0.3, seed=1))
    out = _run(inj, msgs)
    assert len(out) == 1000
    flips = []
    for a, b in zip(msgs, out, strict=True):
        diff = sum(bin(x ^ y).count("1") for x, y in zip(a, b, strict=True))
        assert diff in (0, 1)
        flips.append(diff)
    assert sum(flips) == inj.counters["corrupted"]
    assert 300 - 4 * 14.5 < sum(flips) < 300 + 4 * 14.5


def test_fault_latency_holds_messages_fifo() -> None:
    inj = FaultInjector(FaultConfig(latency_ms=5.0, jitter_ms=2.0, seed=0))
    msgs = [state_msg(k) for k in range(200)]
    releases = {}
    t = 0.0
    for k, m in enumerate(msgs):
        inj.admit(m, k * 0.002)
    for step in range(0, 1000):
        t = step * 0.0005
        while (q := inj.pop_due(t)) is not None:
            releases[msgs.index(q)] = t
    assert sorted(releases) == list(range(200)) and inj.counters["delayed"] == 200
    order = [releases[k] for k in range(200)]
    assert order == sorted(order)  # FIFO
    delays = [releases[k] - k * 0.002 for k in range(200)]
    assert min(delays) >= 0.003 - 1e-9 and max(delays) <= 0.0075 + 1e-9
    assert max(delays) - min(delays) > 0.002  # jitter spreads them


def test_fault_outage_window_drops_everything_in_it() -> None:
    inj = FaultInjector(FaultConfig(outage_at_s=1.0, outage_ms=200.0))
    out = _run(inj, [state_msg(k) for k in range(1000)])  # t = 0 .. 1.998 s
    assert inj.counters["outage_dropped"] == 100  # t in [1.0, 1.2)
    assert len(out) == 900
    assert state_msg(499) in out and state_msg(500) not in out and state_msg(599) not in out
    assert state_msg(600) in out


def test_fault_injection_is_deterministic_for_a_seed() -> None:
    cfg = FaultConfig(drop_rate=0.2, corrupt_rate=0.2, latency_ms=1.0, jitter_ms=1.0, seed=42)
    msgs = [cmd_msg(k) for k in range(500)]
    a = _run(FaultInjector(cfg), msgs)
    b = _run(FaultInjector(cfg), msgs)
    c = _run(FaultInjector(FaultConfig(**{**cfg.__dict__, "seed": 43})), msgs)
    assert a == b and a != c
    with pytest.raises(TransportError, match="drop_rate"):
        FaultConfig(drop_rate=1.5)
    with pytest.raises(TransportError, match="latency_ms"):
        FaultConfig(latency_ms=float("nan"))


def test_faulty_link_wraps_a_zenoh_link_with_a_sim_clock() -> None:
    cfg = _zenoh_cfg()
    now = [0.0]
    with SimLink(cfg) as sim, ControllerLink(cfg) as ctrl:
        _wait_connected(sim, ctrl)
        faulty = FaultyLink(sim, FaultConfig(latency_ms=4.0, drop_rate=0.0, seed=0), lambda: now[0])
        ctrl.send_command(cmd_msg(1))
        t0 = time.monotonic()
        assert faulty.recv_command(0.1) is None  # arrived, but held: simulated time has not moved
        assert 0.09 <= time.monotonic() - t0 < 0.5
        now[0] = 0.003
        assert faulty.drain_commands() == []
        now[0] = 0.004
        assert faulty.recv_command(0.5) == cmd_msg(1)
        assert faulty.counters["delayed"] == 1 and faulty.counters["delivered"] == 1
        faulty.send_state(state_msg(1))  # passes through to the wrapped link
        assert ctrl.recv_state(2.0) == state_msg(1)
        with pytest.raises(TransportError, match="recv_state"):
            faulty.recv_state(0.0)
        dropper = FaultyLink(ctrl, FaultConfig(drop_rate=1.0), time.monotonic)
        sim.send_state(state_msg(2))
        assert dropper.recv_state(0.2) is None and dropper.counters["dropped"] == 1
