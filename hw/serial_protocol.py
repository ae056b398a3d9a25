"""The pzctl binary streaming protocol for a microcontroller ADC/DAC front-end: frame codec and CRC.

Pure code, no I/O: the driver (:mod:`pzctl.hw.serial_driver`) and the emulated device
(:mod:`pzctl.sim.serial_device`) both use it. The wire format is specified in ``docs/serial-protocol.md``;
this module is its reference implementation.

Frame (all multi-byte fields little-endian)::

    offset  size  field
    0       2     SYNC   0xA5 0x5A
    2       1     TYPE   message type (below)
    3       1     LEN    payload length in bytes, 0..MAX_PAYLOAD
    4       2     SEQ    sequence number (uint16, wraps)
    6       LEN   PAYLOAD
    6+LEN   2     CRC    CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no xorout)
                         over bytes 2 .. 6+LEN-1 (TYPE, LEN, SEQ, PAYLOAD)

The real-time helpers (:class:`SetpointEncoder`, :class:`FrameParser`) work in preallocated buffers.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from collections.abc import Collection, Sequence
from dataclasses import dataclass

from pzctl.errors import PzctlError

SYNC = b"\xa5\x5a"
HEADER_SIZE = 6
CRC_SIZE = 2
OVERHEAD = HEADER_SIZE + CRC_SIZE
MAX_PAYLOAD = 240
MAX_FRAME = OVERHEAD + MAX_PAYLOAD
PROTOCOL_VERSION = 1
MAX_AXES = 8

# host -> device
T_HELLO = 0x01
T_START = 0x02
T_STOP = 0x03
T_SETPOINT = 0x10
# device -> host
T_IDENTITY = 0x81
T_ACK = 0x82
T_SAMPLE = 0x90
T_ERROR = 0xEE

TYPE_NAMES = {
    T_HELLO: "HELLO", T_START: "START", T_STOP: "STOP", T_SETPOINT: "SETPOINT",
    T_IDENTITY: "IDENTITY", T_ACK: "ACK", T_SAMPLE: "SAMPLE", T_ERROR: "ERROR",
}

CLOCK_HOST = 0
CLOCK_DEVICE = 1

# SAMPLE flags
F_STALE_SETPOINT = 0x0001  # device clock: no new setpoint arrived since the previous sample
F_CLAMPED = 0x0002  # the setpoint was outside the device limits and was clamped
F_WATCHDOG = 0x0004  # the device watchdog expired: outputs are at the safe value
F_ADC_OVERRANGE = 0x0008

# IDENTITY capability flags
CAP_DEVICE_CLOCK = 0x0001

_HDR = struct.Struct("<2sBBH")
_CRC = struct.Struct("<H")
_IDENT_HEAD = struct.Struct("<BBHf")
_START_HEAD = struct.Struct("<fBBH")
_SAMPLE_HEAD = struct.Struct("<HH")
_ACK = struct.Struct("<BB")


class ProtocolError(PzctlError, ValueError):
    """A frame or payload that does not follow the protocol."""


def crc16(data: bytes | bytearray | memoryview, init: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (check value of b"123456789" is 0x29B1)."""
    return crc_hqx(data, init)


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """One complete frame (allocates; for non-real-time messages)."""
    n = len(payload)
    if n > MAX_PAYLOAD:
        raise ProtocolError(f"payload of {n} bytes exceeds {MAX_PAYLOAD}")
    body = _HDR.pack(SYNC, msg_type & 0xFF, n, seq & 0xFFFF) + bytes(payload)
    return body + _CRC.pack(crc16(memoryview(body)[2:]))


def encode_frame_into(buf: bytearray, msg_type: int, seq: int, payload_len: int) -> int:
    """Finish a frame whose payload is already at ``buf[6:6+payload_len]``: header and CRC. Returns length."""
    _HDR.pack_into(buf, 0, SYNC, msg_type, payload_len, seq & 0xFFFF)
    end = HEADER_SIZE + payload_len
    _CRC.pack_into(buf, end, crc_hqx(memoryview(buf)[2:end], 0xFFFF))
    return end + CRC_SIZE


# ---- payloads ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Identity:
    """What the device says about itself in reply to HELLO."""

    name: str
    n_axes: int
    max_rate_hz: float
    v_min: tuple[float, ...]
    v_max: tuple[float, ...]
    v_safe: tuple[float, ...]
    capabilities: int = CAP_DEVICE_CLOCK
    version: int = PROTOCOL_VERSION


def pack_identity(ident: Identity) -> bytes:
    n = ident.n_axes
    if not 1 <= n <= MAX_AXES or not (len(ident.v_min) == len(ident.v_max) == len(ident.v_safe) == n):
        raise ProtocolError("identity: n_axes and limit tuples disagree")
    out = bytearray(_IDENT_HEAD.pack(ident.version, n, ident.capabilities, ident.max_rate_hz))
    for i in range(n):
        out += struct.pack("<fff", ident.v_min[i], ident.v_max[i], ident.v_safe[i])
    out += ident.name.encode("utf-8")[: MAX_PAYLOAD - len(out)]
    return bytes(out)


def unpack_identity(payload: bytes | memoryview) -> Identity:
    payload = bytes(payload)
    if len(payload) < _IDENT_HEAD.size:
        raise ProtocolError(f"IDENTITY payload too short ({len(payload)} bytes)")
    version, n, caps, max_rate = _IDENT_HEAD.unpack_from(payload, 0)
    need = _IDENT_HEAD.size + 12 * n
    if not 1 <= n <= MAX_AXES or len(payload) < need:
        raise ProtocolError(f"IDENTITY payload: {n} axes need {need} bytes, got {len(payload)}")
    lims = struct.unpack_from("<" + "fff" * n, payload, _IDENT_HEAD.size)
    name = payload[need:].decode("utf-8", errors="replace")
    return Identity(name=name, n_axes=n, max_rate_hz=max_rate, v_min=tuple(lims[0::3]),
                    v_max=tuple(lims[1::3]), v_safe=tuple(lims[2::3]), capabilities=caps, version=version)


def pack_start(rate_hz: float, clock: int, watchdog_ms: int, safe_volts: Sequence[float]) -> bytes:
    return _START_HEAD.pack(rate_hz, clock, 0, watchdog_ms) + struct.pack(f"<{len(safe_volts)}f", *safe_volts)


def unpack_start(payload: bytes | memoryview, n_axes: int) -> tuple[float, int, int, tuple[float, ...]]:
    if len(payload) != _START_HEAD.size + 4 * n_axes:
        need = _START_HEAD.size + 4 * n_axes
        raise ProtocolError(f"START payload of {len(payload)} bytes, expected {need}")
    rate, clock, _res, wd = _START_HEAD.unpack_from(payload, 0)
    safe = struct.unpack_from(f"<{n_axes}f", payload, _START_HEAD.size)
    return rate, clock, wd, tuple(safe)


def pack_ack(acked_type: int, status: int = 0) -> bytes:
    return _ACK.pack(acked_type, status)


def unpack_ack(payload: bytes | memoryview) -> tuple[int, int]:
    if len(payload) != _ACK.size:
        raise ProtocolError(f"ACK payload of {len(payload)} bytes, expected 2")
    return _ACK.unpack_from(payload, 0)


def sample_payload_size(n_axes: int) -> int:
    return _SAMPLE_HEAD.size + 8 * n_axes


def pack_sample(ack_seq: int, flags: int, pos_um: Collection[float], volts: Collection[float]) -> bytes:
    n = len(pos_um)
    return _SAMPLE_HEAD.pack(ack_seq & 0xFFFF, flags) + struct.pack(f"<{2 * n}f", *pos_um, *volts)


def unpack_sample(payload: bytes | memoryview,
                  n_axes: int) -> tuple[int, int, tuple[float, ...], tuple[float, ...]]:
    if len(payload) != sample_payload_size(n_axes):
        raise ProtocolError(f"SAMPLE payload of {len(payload)} bytes, expected {sample_payload_size(n_axes)}")
    ack, flags = _SAMPLE_HEAD.unpack_from(payload, 0)
    vals = struct.unpack_from(f"<{2 * n_axes}f", payload, _SAMPLE_HEAD.size)
    return ack, flags, vals[:n_axes], vals[n_axes:]


def pack_error(code: int, text: str) -> bytes:
    return bytes([code & 0xFF]) + text.encode("utf-8")[: MAX_PAYLOAD - 1]


# ---- real-time helpers -------------------------------------------------------------------------------
class SetpointEncoder:
    """Encodes SETPOINT frames for ``n_axes`` into one preallocated buffer (no allocation per frame
    apart from CPython's small temporaries)."""

    def __init__(self, n_axes: int):
        self.n_axes = n_axes
        self.payload_len = 4 * n_axes
        self.size = OVERHEAD + self.payload_len
        self.buf = bytearray(self.size)
        self.view = memoryview(self.buf)
        self._crc_view = self.view[2 : HEADER_SIZE + self.payload_len]
        self._vals = struct.Struct(f"<{n_axes}f")
        _HDR.pack_into(self.buf, 0, SYNC, T_SETPOINT, self.payload_len, 0)

    def encode(self, seq: int, volts: Collection[float]) -> memoryview:
        buf = self.buf
        struct.pack_into("<H", buf, 4, seq & 0xFFFF)
        self._vals.pack_into(buf, HEADER_SIZE, *volts)
        _CRC.pack_into(buf, HEADER_SIZE + self.payload_len, crc_hqx(self._crc_view, 0xFFFF))
        return self.view


class FrameParser:
    """Incremental frame parser with resynchronisation, over a preallocated ring-less buffer.

    Feed bytes with :meth:`feed` (or read straight into :meth:`writable` and call :meth:`commit`),
    then call :meth:`next_frame` until it returns -1. A valid frame's type is returned and its fields are
    left in ``seq``, ``payload_start``, ``payload_len`` (payload bytes are ``buf[payload_start:...]``,
    valid until the next call). Counters: ``crc_errors`` (frames with a bad CRC, which includes frames
    cut short by a following frame), ``bad_length`` (LEN > MAX_PAYLOAD), ``discarded_bytes`` (bytes
    skipped while hunting for SYNC), ``frames``.
    """

    def __init__(self, capacity: int = 8192):
        self.capacity = capacity
        self.buf = bytearray(capacity)
        self.view = memoryview(self.buf)
        self.start = self.end = 0  # the unparsed bytes: buf[start:end]
        self.seq = self.payload_start = self.payload_len = 0  # the last frame's (valid until the next call)
        self.frames = self.crc_errors = self.bad_length = self.discarded_bytes = 0  # counters
        self.overflows = 0

    def reset(self) -> None:
        self.start = self.end = 0

    def _compact(self) -> None:
        n = self.end - self.start
        if self.start:
            if n:
                self.buf[:n] = self.view[self.start : self.end]
            self.start = 0
            self.end = n

    def writable(self) -> memoryview:
        """Free space at the end of the buffer to read into (compacting first if needed)."""
        if self.capacity - self.end < MAX_FRAME:
            self._compact()
            if self.capacity - self.end < MAX_FRAME:  # buffer full of undecodable data: drop it
                self.discarded_bytes += self.end - self.start
                self.overflows += 1
                self.start = self.end = 0
        return self.view[self.end :]

    def commit(self, n: int) -> None:
        self.end += n

    def feed(self, data: bytes | bytearray | memoryview) -> None:
        pos = 0
        n = len(data)
        while pos < n:
            w = self.writable()
            k = min(len(w), n - pos)
            w[:k] = data[pos : pos + k]
            self.commit(k)
            pos += k

    def pending(self) -> int:
        return self.end - self.start

    def next_frame(self) -> int:
        buf = self.buf
        while True:
            avail = self.end - self.start
            if avail < OVERHEAD:
                return -1
            i = buf.find(SYNC, self.start, self.end)
            if i < 0:
                # keep a trailing 0xA5: it may be the first half of the next SYNC
                keep = 1 if buf[self.end - 1] == 0xA5 else 0
                self.discarded_bytes += avail - keep
                self.start = self.end - keep
                return -1
            if i > self.start:
                self.discarded_bytes += i - self.start
                self.start = i
                continue
            plen = buf[i + 3]
            if plen > MAX_PAYLOAD:
                self.bad_length += 1
                self.discarded_bytes += 1
                self.start = i + 1
                continue
            flen = OVERHEAD + plen
            if avail < flen:
                return -1
            crc_end = i + HEADER_SIZE + plen
            got = buf[crc_end] | (buf[crc_end + 1] << 8)
            if crc_hqx(self.view[i + 2 : crc_end], 0xFFFF) != got:
                self.crc_errors += 1
                self.discarded_bytes += 1
                self.start = i + 1
                continue
            self.seq = buf[i + 4] | (buf[i + 5] << 8)
            self.payload_start = i + HEADER_SIZE
            self.payload_len = plen
            self.start = i + flen
            self.frames += 1
            return buf[i + 2]

    def payload(self) -> memoryview:
        return self.view[self.payload_start : self.payload_start + self.payload_len]
