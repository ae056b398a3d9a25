"""Test support: an in-memory :class:`~pzctl.hw.transport.Transport` with scripted exchanges and simulated
time, so protocol tests run without ptys, threads or sleeps.

- :class:`SimClock` is the time both the transport and the driver read (``driver.clock = clock``): a read
  that finds nothing advances it by its whole timeout, as a real wait would, so timeouts, back-off and
  deadlines behave as in real time, only instantly.
- :class:`MemoryTransport` hands every ``write`` to a *responder* (``bytes -> bytes``: what the device
  sends back) and logs the exchange; ``disappear``/``reappear`` model a device that goes away;
  ``refuse_open`` one that cannot be opened.
- :class:`BinaryFrontEnd` is a responder for the binary protocol (``docs/serial-protocol.md``): it answers
  HELLO, START, SETPOINT and STOP as the documented front-end does, with a queue of scripted misbehaviour
  for the next replies (``corrupt``, ``silent``, ``truncate``, ``error``).
- :class:`LineDevice` is a responder for text protocols: a list of ``(command, reply)`` pairs expected in
  order.
"""

from __future__ import annotations

import struct
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np
from pzctl.hw import serial_protocol as sp
from pzctl.hw.base import DriverFault
from pzctl.hw.transport import Transport

Responder = Callable[[bytes], bytes]


class SimClock:
    def __init__(self, t0: float = 1000.0):
        self.t = t0

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += max(0.0, dt)


class MemoryTransport(Transport):
    def __init__(self, responder: Responder, clock: SimClock | None = None, latency_s: float = 0.0):
        self.responder = responder
        self.sim = clock or SimClock()
        self.clock = self.sim
        self.latency_s = latency_s
        self.rx = bytearray()
        self.written: list[bytes] = []
        self._open = False
        self.gone = False
        self.refuse_open = False
        self.opens = 0
        self.closes = 0

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        if self.refuse_open or self.gone:
            raise DriverFault("memory: cannot open 'mem://device': no such device")
        self._open = True
        self.opens += 1
        self.rx.clear()

    def close(self) -> None:
        if self._open:
            self.closes += 1
        self._open = False

    def write(self, data: bytes | bytearray | memoryview) -> None:
        if self.gone or not self._open:
            raise OSError("device hung up")
        b = bytes(data)
        self.written.append(b)
        self.rx += self.responder(b)

    def read_into(self, buf: memoryview | bytearray, timeout_s: float) -> int:
        if self.gone or not self._open:
            raise OSError("device hung up")
        if not self.rx:
            self.sim.advance(timeout_s)  # a real read would have waited this long
            return 0
        self.sim.advance(self.latency_s)
        k = min(len(buf), len(self.rx))
        buf[:k] = self.rx[:k]
        del self.rx[:k]
        return k

    def reset_input(self) -> None:
        self.rx.clear()

    def disappear(self) -> None:
        self.gone = True
        self._open = False

    def reappear(self) -> None:
        self.gone = False


class BinaryFrontEnd:
    """The documented front-end's answers, frame by frame (host clock), with scripted misbehaviour."""

    def __init__(self, plant: Callable[[np.ndarray], np.ndarray], n_axes: int, *, v_min: Sequence[float],
                 v_max: Sequence[float], v_safe: Sequence[float] | None = None, name: str = "mem-frontend v1",
                 max_rate_hz: float = 20000.0, version: int = sp.PROTOCOL_VERSION):
        self.plant = plant
        self.n = n_axes
        self.ident = sp.Identity(name=name, n_axes=n_axes, max_rate_hz=max_rate_hz, v_min=tuple(v_min),
                                 v_max=tuple(v_max), v_safe=tuple(v_safe or (0.0,) * n_axes), version=version)
        self.parser = sp.FrameParser()
        self.u = np.zeros(n_axes)
        self.v_safe = np.asarray(self.ident.v_safe, float)
        self.streaming = False
        self.log: list[str] = []  # frame type names in the order they were received
        self.script: deque[str] = deque()  # misbehaviour for the next replies: corrupt|silent|truncate|error

    def __call__(self, data: bytes) -> bytes:
        self.parser.feed(data)
        out = bytearray()
        while (t := self.parser.next_frame()) >= 0:
            self.log.append(sp.TYPE_NAMES.get(t, hex(t)))
            out += self._reply(self._handle(t, self.parser.seq, bytes(self.parser.payload())))
        return bytes(out)

    def _reply(self, frame: bytes) -> bytes:
        if not frame or not self.script:
            return frame
        how = self.script.popleft()
        if how == "silent":
            return b""
        if how == "corrupt":
            return frame[:-1] + bytes([frame[-1] ^ 0xFF])
        if how == "truncate":
            return frame[: len(frame) // 2]
        if how == "error":
            return sp.encode_frame(sp.T_ERROR, 0, sp.pack_error(7, "scripted device error"))
        raise ValueError(how)

    def _handle(self, t: int, seq: int, payload: bytes) -> bytes:
        if t == sp.T_HELLO:
            return sp.encode_frame(sp.T_IDENTITY, seq, sp.pack_identity(self.ident))
        if t == sp.T_START:
            rate, clock, _wd, safe = sp.unpack_start(payload, self.n)
            if clock != sp.CLOCK_HOST or not 0 < rate <= self.ident.max_rate_hz:
                return sp.encode_frame(sp.T_ACK, seq, sp.pack_ack(t, 2))
            self.u[:] = safe
            self.v_safe = np.asarray(safe, float)
            self.streaming = True
            return sp.encode_frame(sp.T_ACK, seq, sp.pack_ack(t, 0))
        if t == sp.T_STOP:
            self.streaming = False
            self.u[:] = self.v_safe
            return sp.encode_frame(sp.T_ACK, seq, sp.pack_ack(t, 0))
        if t == sp.T_SETPOINT and self.streaming:
            v = np.asarray(struct.unpack(f"<{self.n}f", payload), float)
            self.u[:] = np.clip(v, self.ident.v_min, self.ident.v_max)
            y = np.asarray(self.plant(self.u.copy()), float)
            return sp.encode_frame(sp.T_SAMPLE, seq, sp.pack_sample(seq, 0, y, self.u))
        return b""


class LineDevice:
    """A text device that expects ``(command, reply)`` pairs in order; ``reply`` None = no answer."""

    def __init__(self, pairs: Sequence[tuple[str, str | None]], term: bytes = b"\n"):
        self.pairs = deque(pairs)
        self.term = term
        self.buf = b""
        self.seen: list[str] = []
        self.unexpected: list[str] = []

    def __call__(self, data: bytes) -> bytes:
        self.buf += data
        out = b""
        while self.term in self.buf:
            line, self.buf = self.buf.split(self.term, 1)
            cmd = line.decode()
            self.seen.append(cmd)
            if self.pairs and self.pairs[0][0] == cmd:
                reply = self.pairs.popleft()[1]
                if reply is not None:
                    out += reply.encode() + self.term
            else:
                self.unexpected.append(cmd)
        return out


class AsciiFrontEnd:
    """A text controller in the AsciiSerialDriver's default dialect (``SVA``/``POS?``/``*IDN?``/``ERR?``/``STP``)
    driving ``plant``: the in-memory counterpart of the pty emulator's ascii dialect."""

    def __init__(self, plant: Callable[[np.ndarray], np.ndarray], axis_ids: Sequence[str], term: bytes = b"\n"):
        self.plant = plant
        self.ids = list(axis_ids)
        self.u = np.zeros(len(axis_ids))
        self.term = term
        self.buf = b""
        self.seen: list[str] = []
        self.mute = 0  # answer nothing to the next this many queries

    def __call__(self, data: bytes) -> bytes:
        self.buf += data
        out = b""
        while self.term in self.buf:
            line, self.buf = self.buf.split(self.term, 1)
            cmd = line.decode().strip()
            self.seen.append(cmd)
            reply = self._handle(cmd)
            if reply is not None:
                if self.mute > 0:
                    self.mute -= 1
                else:
                    out += reply.encode() + self.term
        return out

    def _handle(self, cmd: str) -> str | None:
        head, *args = cmd.split()
        if head == "*IDN?":
            return "mem ascii controller"
        if head == "ERR?":
            return "0"
        if head == "SVA":
            self.u[self.ids.index(args[0])] = float(args[1])
            return None
        if head == "POS?":
            y = np.asarray(self.plant(self.u.copy()), float)
            return f"{y[self.ids.index(args[0])]:.9g}"
        if head == "STP":
            return None
        return "?"
