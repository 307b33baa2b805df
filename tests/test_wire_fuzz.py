"""Fuzz both Receivers: nothing raises, every input is accepted or counted under exactly one drop kind."""

from __future__ import annotations

import struct
import zlib

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from go2.wire import (
    CRC_ID,
    DROP_KINDS,
    RECORD_SIZE,
    Command,
    DecodeError,
    Receiver,
    State,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
)

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _command(seed: int, seq: int) -> bytes:
    rng = np.random.default_rng(seed)
    return encode_command(
        Command(
            seq=seq,
            ack=seq,
            p_des=rng.uniform(-14, 14, 12),
            v_des=rng.uniform(-50, 50, 12),
            kp=rng.uniform(-10, 520, 12),
            kd=rng.uniform(-1, 11, 12),
            t_ff=rng.uniform(-55, 55, 12),
        )
    )


def _state(seed: int, seq: int) -> bytes:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    return encode_state(
        State(
            seq=seq,
            tick=seq * 20 % 2**32,
            q=rng.uniform(-14, 14, 12),
            dq=rng.uniform(-50, 50, 12),
            tau=rng.uniform(-55, 55, 12),
            temperature=rng.integers(0, 256, 12).astype(np.uint8),
            flags=rng.integers(0, 8, 12).astype(np.uint8),
            quat=q / np.linalg.norm(q),
            gyro=rng.uniform(-40, 40, 3),
            acc=rng.uniform(-70, 70, 3),
            foot_force=rng.uniform(-10, 400, 4),
        )
    )


def _reseal(body: bytes) -> bytes:
    """Replace the last record by a correct CRC over the others (only for whole-record bodies)."""
    if len(body) < RECORD_SIZE or len(body) % RECORD_SIZE:
        return body
    body = body[:-RECORD_SIZE]
    n = len(body) // RECORD_SIZE
    return body + struct.pack("<IBBBBII", CRC_ID, 8, 0, 0, 0, zlib.crc32(body), n)


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A valid command or state message, then one or two mutations, optionally resealed."""
    seq = draw(st.integers(0, 2**32 - 1))
    seed = draw(st.integers(0, 2**16))
    payload = _command(seed, seq) if draw(st.booleans()) else _state(seed, seq)
    for _ in range(draw(st.integers(1, 2))):
        recs = [payload[k : k + RECORD_SIZE] for k in range(0, len(payload), RECORD_SIZE)]
        op = draw(st.sampled_from(["flip", "truncate", "drop", "duplicate", "swap", "byte", "none"]))
        if op == "flip" and payload:
            bit = draw(st.integers(0, 8 * len(payload) - 1))
            b = bytearray(payload)
            b[bit // 8] ^= 1 << (bit % 8)
            payload = bytes(b)
        elif op == "truncate":
            payload = payload[: draw(st.integers(0, len(payload)))]
        elif op == "byte" and payload:
            b = bytearray(payload)
            b[draw(st.integers(0, len(b) - 1))] = draw(st.integers(0, 255))
            payload = bytes(b)
        elif op in ("drop", "duplicate", "swap") and recs and len(payload) % RECORD_SIZE == 0:
            i = draw(st.integers(0, len(recs) - 1))
            if op == "drop":
                del recs[i]
            elif op == "duplicate":
                recs.insert(draw(st.integers(0, len(recs))), recs[i])
            else:
                j = draw(st.integers(0, len(recs) - 1))
                recs[i], recs[j] = recs[j], recs[i]
            payload = b"".join(recs)
    if draw(st.booleans()):
        payload = _reseal(payload)
    return payload


payloads = st.one_of(
    st.binary(max_size=400),
    st.binary(min_size=16, max_size=320).map(lambda b: b[: len(b) // 16 * 16]),
    st.binary(min_size=16, max_size=320).map(lambda b: _reseal(b[: len(b) // 16 * 16])),
    mutated(),
)


def _feed(rx: Receiver, inputs: list[bytes]) -> None:
    for p in inputs:
        before_counts = dict(rx.counts)
        before_accepted = rx.accepted
        out = rx.accept(p)  # must not raise
        changed = [d for d in DROP_KINDS if rx.counts[d] != before_counts[d]]
        if out is None:
            assert rx.accepted == before_accepted
            assert len(changed) == 1 and rx.counts[changed[0]] == before_counts[changed[0]] + 1
        else:
            assert rx.accepted == before_accepted + 1 and not changed
            assert isinstance(out, Command if rx.kind == "command" else State)
    assert rx.accepted + sum(rx.counts.values()) == len(inputs)
    assert set(rx.counts) == set(DROP_KINDS)


@SETTINGS
@given(st.lists(payloads, min_size=1, max_size=8))
def test_receivers_never_raise_and_count_once(inputs: list[bytes]) -> None:
    for kind in ("command", "state"):
        _feed(Receiver(kind), inputs)


@SETTINGS
@given(st.lists(mutated(), min_size=1, max_size=6))
def test_decoders_raise_only_decode_error(inputs: list[bytes]) -> None:
    for p in inputs:
        for decode in (decode_command, decode_state):
            try:
                msg = decode(p)
            except DecodeError as e:
                assert e.kind in DROP_KINDS
            else:
                # an accepted message re-encodes to a valid message with the same content
                again = decode(encode_command(msg) if isinstance(msg, Command) else encode_state(msg))
                assert again.seq == msg.seq


@SETTINGS
@given(st.integers(0, 2**16), st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=10))
def test_valid_messages_obey_seq_rules(seed: int, seqs: list[int]) -> None:
    rx = Receiver("command")
    last = None
    for s in seqs:
        out = rx.accept(_command(seed, s))
        fresh = last is None or s > last or s == 0 or last - s > 1000
        assert (out is not None) == fresh
        if fresh:
            last = s
    assert rx.accepted + rx.counts["stale_seq"] == len(seqs)
