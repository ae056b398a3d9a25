"""The binary streaming protocol codec (pure functions, no I/O)."""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pzctl.hw import serial_protocol as sp


def frames_of(parser: sp.FrameParser) -> list[tuple[int, int, bytes]]:
    out = []
    while (t := parser.next_frame()) >= 0:
        out.append((t, parser.seq, bytes(parser.payload())))
    return out


def test_crc_is_ccitt_false():
    assert sp.crc16(b"123456789") == 0x29B1  # the catalogued check value of CRC-16/CCITT-FALSE
    assert sp.crc16(b"") == 0xFFFF


def test_frame_layout_is_as_documented():
    f = sp.encode_frame(sp.T_SETPOINT, 0x1234, struct.pack("<2f", 1.0, -2.5))
    assert f[:2] == b"\xa5\x5a"
    assert f[2] == sp.T_SETPOINT and f[3] == 8
    assert f[4:6] == b"\x34\x12"  # little-endian sequence number
    assert struct.unpack("<2f", f[6:14]) == (1.0, -2.5)
    assert struct.unpack("<H", f[14:16])[0] == sp.crc16(f[2:14])
    assert len(f) == sp.OVERHEAD + 8


def test_setpoint_encoder_matches_encode_frame():
    enc = sp.SetpointEncoder(3)
    got = bytes(enc.encode(70000, [0.5, 1.25, 9.75]))
    assert got == sp.encode_frame(sp.T_SETPOINT, 70000 & 0xFFFF, struct.pack("<3f", 0.5, 1.25, 9.75))


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 255), st.integers(0, 0xFFFF), st.binary(max_size=sp.MAX_PAYLOAD)),
                max_size=8),
       st.lists(st.binary(max_size=40).map(lambda b: b.replace(b"\xa5", b"")), min_size=9, max_size=9),
       st.integers(1, 64))
def test_parser_recovers_every_frame_between_garbage_in_any_chunking(msgs, junk, chunk):
    stream = b""
    for i, (t, seq, payload) in enumerate(msgs):
        stream += junk[i] + sp.encode_frame(t, seq, payload)
    stream += junk[8]
    p = sp.FrameParser(capacity=1024)
    got = []
    for k in range(0, len(stream), chunk):
        p.feed(stream[k : k + chunk])
        got += frames_of(p)
    assert got == [(t, seq & 0xFFFF, bytes(pl)) for t, seq, pl in msgs]
    assert p.crc_errors == 0


def test_corrupted_crc_is_counted_and_the_next_frame_survives():
    good = sp.encode_frame(sp.T_SAMPLE, 1, b"abc")
    bad = bytearray(sp.encode_frame(sp.T_SAMPLE, 2, b"xyz"))
    bad[-1] ^= 0xFF
    p = sp.FrameParser()
    p.feed(bytes(bad) + good)
    assert frames_of(p) == [(sp.T_SAMPLE, 1, b"abc")]
    assert p.crc_errors == 1


def test_truncated_frame_followed_by_a_full_one():
    cut = sp.encode_frame(sp.T_SAMPLE, 7, bytes(range(30)))[:12]
    full = sp.encode_frame(sp.T_SAMPLE, 8, bytes(range(30)))
    p = sp.FrameParser()
    p.feed(cut)
    assert frames_of(p) == []  # waits for the rest
    p.feed(full)
    assert frames_of(p) == [(sp.T_SAMPLE, 8, bytes(range(30)))]
    assert p.crc_errors >= 1  # the cut frame, swallowing part of the next, failed its CRC


def test_false_sync_with_a_huge_length_and_bad_length_field():
    full = sp.encode_frame(sp.T_ACK, 3, b"\x02\x00")
    p = sp.FrameParser()
    p.feed(b"\xa5\x5a\x90\xff\x00\x00" + full)  # LEN 255 > MAX_PAYLOAD
    assert frames_of(p) == [(sp.T_ACK, 3, b"\x02\x00")]
    assert p.bad_length == 1


def test_garbage_flood_does_not_overflow():
    p = sp.FrameParser(capacity=1024)
    for _ in range(50):
        w = p.writable()
        w[:200] = b"\x11" * 200
        p.commit(200)
        assert frames_of(p) == []
    p.feed(sp.encode_frame(sp.T_HELLO, 9))
    assert frames_of(p) == [(sp.T_HELLO, 9, b"")]
    assert p.discarded_bytes >= 50 * 200 - 2


def test_payload_round_trips():
    ident = sp.Identity(name="fw 1.2 µ", n_axes=3, max_rate_hz=10000.0, v_min=(-2.0, -2.0, 0.0),
                        v_max=(10.0, 10.0, 10.0), v_safe=(0.0, 0.0, 5.0))
    assert sp.unpack_identity(sp.pack_identity(ident)) == ident
    assert sp.unpack_start(sp.pack_start(2000.0, sp.CLOCK_DEVICE, 100, [0.0, 1.0, 5.0]), 3) == \
        (2000.0, sp.CLOCK_DEVICE, 100, (0.0, 1.0, 5.0))
    ack, flags, pos, volts = sp.unpack_sample(sp.pack_sample(5, sp.F_CLAMPED, [1.5, 2.5], [3.0, 4.0]), 2)
    assert (ack, flags, pos, volts) == (5, sp.F_CLAMPED, (1.5, 2.5), (3.0, 4.0))
    assert sp.unpack_ack(sp.pack_ack(sp.T_START, 0)) == (sp.T_START, 0)


@pytest.mark.parametrize("fn,payload", [
    (lambda p: sp.unpack_identity(p), b"\x01\x03"),
    (lambda p: sp.unpack_identity(p), b"\x01\x03\x00\x00" + b"\x00" * 4 + b"\x00" * 20),
    (lambda p: sp.unpack_start(p, 3), b"\x00" * 9),
    (lambda p: sp.unpack_sample(p, 3), b"\x00" * 10),
    (lambda p: sp.unpack_ack(p), b"\x00"),
])
def test_malformed_payloads_raise_protocol_error(fn, payload):
    with pytest.raises(sp.ProtocolError):
        fn(payload)


def test_oversized_payload_is_refused():
    with pytest.raises(sp.ProtocolError):
        sp.encode_frame(sp.T_ERROR, 0, b"x" * (sp.MAX_PAYLOAD + 1))
