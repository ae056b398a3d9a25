"""SerialDriver: a microcontroller ADC/DAC front-end over (USB) serial, pzctl binary streaming protocol.

Options (``driver.options``)::

    port: /dev/ttyACM0          # device path or pyserial URL (required)
    baudrate: 2000000           # ignored by USB CDC and ptys
    clock: host | device        # device: the front-end's sample clock paces the loop (paced = True)
    timeout_s: 0.02             # how long read() waits for a SAMPLE before the tick counts as an error
    max_consecutive_errors: 10  # errors in a row (timeouts, CRC-lost samples) before a fault
    watchdog_ms: 100            # device outputs go safe after this long without a setpoint
    handshake_timeout_s: 1.0    # HELLO/START/STOP replies
    reconnect: {attempts: 0, interval_s: 0.5}   # after the device disappears; 0 = fault at once

Tick protocol (see docs/serial-protocol.md): ``write`` sends a SETPOINT frame; with ``clock: host`` the
device answers each SETPOINT with one SAMPLE, which the next ``read`` receives; with ``clock: device`` the
device sends a SAMPLE at each tick of its own clock, ``read`` blocks until one arrives (and keeps the newest
if several are queued, counting the skipped ones as missed samples).
"""

from __future__ import annotations

import struct
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from pzctl.hw import serial_protocol as sp
from pzctl.hw.base import (
    DeviceInfo,
    Driver,
    DriverError,
    DriverFault,
    DriverSpec,
    ErrorBudget,
    Reconnect,
    ReconnectOptions,
)
from pzctl.hw.transport import SerialTransport, Transport

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN

_KNOWN = ("port", "baudrate", "clock", "timeout_s", "max_consecutive_errors", "watchdog_ms",
          "handshake_timeout_s", "reconnect")


@dataclass(frozen=True)
class SerialOptions:
    """``driver.options`` of the serial driver, parsed once (the defaults live here only)."""

    port: str
    baudrate: int = 2_000_000
    clock: str = "host"  # host | device
    timeout_s: float = 0.02
    max_consecutive_errors: int = 10
    watchdog_ms: int = 100
    handshake_timeout_s: float = 1.0
    reconnect: ReconnectOptions = ReconnectOptions(attempts=0)  # noqa: RUF009 - frozen, so sharing is safe


class SerialDriver(Driver):
    """The binary streaming serial driver (entry point ``serial``).

    The protocol runs over a :class:`~pzctl.hw.transport.Transport`; ``make_transport`` opens the
    configured port, and tests give an in-memory one instead.
    """

    options: SerialOptions

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> SerialOptions:
        v = PLAIN
        o = v.mapping(options, path, _KNOWN, none_is_empty=False)
        D = SerialOptions
        if not 1 <= n_axes <= sp.MAX_AXES:
            raise ConfigError(f"{path}", n_axes, f"1..{sp.MAX_AXES} axes for the serial protocol")
        return SerialOptions(
            port=v.string(o, "port", path),
            baudrate=v.integer(o, "baudrate", path, D.baudrate, lo=300),
            clock=v.string(o, "clock", path, D.clock, choices=("host", "device")),
            timeout_s=v.num(o, "timeout_s", path, D.timeout_s, lo=0, lo_open=True, hi=60),
            max_consecutive_errors=v.integer(o, "max_consecutive_errors", path, D.max_consecutive_errors, lo=1),
            watchdog_ms=v.integer(o, "watchdog_ms", path, D.watchdog_ms, lo=0, hi=65535),
            handshake_timeout_s=v.num(o, "handshake_timeout_s", path, D.handshake_timeout_s, lo=0, lo_open=True,
                                      hi=60),
            reconnect=ReconnectOptions.parse(o, path, D.reconnect.attempts, v),
        )

    # ---- lifecycle -------------------------------------------------------------------------------
    def make_transport(self, o: SerialOptions) -> Transport:
        return SerialTransport(o.port, o.baudrate, label="serial", require_fd=True)

    def on_configure(self, spec: DriverSpec, options: SerialOptions) -> None:
        o = options
        self.port = o.port
        self.clock_mode = sp.CLOCK_DEVICE if o.clock == "device" else sp.CLOCK_HOST
        self._device_clock = self.clock_mode == sp.CLOCK_DEVICE
        self.timeout_s = o.timeout_s
        self.handshake_timeout_s = o.handshake_timeout_s
        n = spec.n_axes
        self._n = n
        self._enc = sp.SetpointEncoder(n)
        self._parser = sp.FrameParser()
        self._sample_vals = struct.Struct(f"<{2 * n}f")
        self._sample_size = sp.sample_payload_size(n)
        self._last_volts = np.array(spec.safe_volts, dtype=np.float64)
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self._tr = self.make_transport(o)
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.n_reads = 0
        self.n_writes = 0
        self.timeouts = 0
        self.lost_samples = 0  # samples the host never got (CRC/truncation), host clock
        self.missed_samples = 0  # device clock: samples skipped because the host was late
        self.stale_setpoints = 0  # device clock: the device applied no new setpoint at its tick
        self.watchdog_flags = 0
        self.clamped = 0
        self.device_errors = 0
        self.budget = ErrorBudget(self.options.max_consecutive_errors, "serial", self.port)
        self.link = Reconnect(self.options.reconnect, "serial", f"device at {self.port}", self.clock)
        self._tx_seq = 0
        self._last_sample_seq = -1
        self._awaiting = False

    def on_activate(self) -> DeviceInfo:
        self._open()
        ident = self._handshake()
        return DeviceInfo(identity=ident.name, axes=self._spec().axes, paced=self._device_clock,
                          rate_hz=self._spec().rate_hz, v_min=ident.v_min, v_max=ident.v_max,
                          extra={"port": self.port, "protocol_version": ident.version,
                                 "clock": "device" if self._device_clock else "host",
                                 "max_rate_hz": ident.max_rate_hz, "device_safe_volts": ident.v_safe})

    def _spec(self) -> DriverSpec:
        assert self.spec is not None
        return self.spec

    def on_deactivate(self) -> None:
        """Outputs to the safe value: a safe SETPOINT, then STOP (the device answers with an ACK)."""
        if not self._tr.is_open:
            return
        try:
            self._send(self._enc.encode(self._next_seq(), self._safe))
            self._request(sp.T_STOP, b"", sp.T_ACK, timeout=min(self.handshake_timeout_s, 0.5))
        except (DriverError, OSError):
            pass
        self._awaiting = False

    def on_shutdown(self) -> None:
        if hasattr(self, "_tr"):
            self._tr.close()

    def stats(self) -> dict[str, Any]:
        p = self._parser
        return {
            "reads": self.n_reads, "writes": self.n_writes, "timeouts": self.timeouts,
            "crc_errors": p.crc_errors, "bad_length": p.bad_length, "discarded_bytes": p.discarded_bytes,
            "frames": p.frames, "lost_samples": self.lost_samples, "missed_samples": self.missed_samples,
            "stale_setpoints": self.stale_setpoints, "watchdog_flags": self.watchdog_flags,
            "clamped": self.clamped, "device_errors": self.device_errors,
            **self.link.stats(), **self.budget.stats(),
        }

    # ---- transport -------------------------------------------------------------------------------
    def _open(self) -> None:
        self._tr.open()
        self._parser.reset()

    def _next_seq(self) -> int:
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        return self._tx_seq

    def _send(self, data: bytes | bytearray | memoryview) -> None:
        try:
            self._tr.write(data)
        except BlockingIOError:
            raise DriverError(f"serial: output queue to {self.port} full (device not reading)") from None

    def _fill(self, timeout_s: float) -> int:
        """Wait up to timeout for bytes and read what is there into the parser. Returns bytes read; raises
        OSError when the device is gone."""
        k = self._tr.read_into(self._parser.writable(), timeout_s)
        if k:
            self._parser.commit(k)
        return k

    def _request(self, t: int, payload: bytes, want: int, timeout: float) -> bytes:
        seq = self._next_seq()
        self._send(sp.encode_frame(t, seq, payload))
        deadline = self.clock() + timeout
        p = self._parser
        while True:
            while (ft := p.next_frame()) >= 0:
                if ft == want and p.seq == seq:
                    return bytes(p.payload())
                if ft == sp.T_ERROR:
                    pl = bytes(p.payload())
                    raise DriverFault(f"serial: device at {self.port} reports error {pl[:1].hex()}: "
                                      f"{pl[1:].decode('utf-8', 'replace')}")
            left = deadline - self.clock()
            if left <= 0:
                raise DriverError(f"serial: no {sp.TYPE_NAMES[want]} reply to {sp.TYPE_NAMES[t]} from "
                                  f"{self.port} within {timeout:g} s")
            self._fill(left)

    def _handshake(self) -> sp.Identity:
        spec = self._spec()
        ident = None
        for _ in range(3):  # the device may still be flushing a previous session
            try:
                reply = self._request(sp.T_HELLO, b"", sp.T_IDENTITY, self.handshake_timeout_s)
                ident = sp.unpack_identity(reply)
                break
            except DriverError as exc:
                if isinstance(exc, DriverFault):
                    raise
                self._parser.reset()
        if ident is None:
            raise DriverFault(f"serial: no device answers the pzctl protocol on {self.port} (no IDENTITY "
                              f"reply to HELLO within {self.handshake_timeout_s:g} s, 3 tries)")
        if ident.version != sp.PROTOCOL_VERSION:
            raise DriverFault(f"serial: device protocol version {ident.version}, driver speaks "
                              f"{sp.PROTOCOL_VERSION}")
        if ident.n_axes != spec.n_axes:
            raise DriverFault(f"serial: device {ident.name!r} has {ident.n_axes} axes, the loop has "
                              f"{spec.n_axes} ({', '.join(spec.axes)})")
        for i, ax in enumerate(spec.axes):
            if ident.v_min[i] > spec.v_min[i] + 1e-6 or ident.v_max[i] < spec.v_max[i] - 1e-6:
                raise DriverFault(
                    f"serial: axis {ax}: device output range [{ident.v_min[i]:g}, {ident.v_max[i]:g}] V is "
                    f"narrower than the loop's limits [{spec.v_min[i]:g}, {spec.v_max[i]:g}] V")
        if spec.rate_hz > ident.max_rate_hz:
            raise DriverFault(f"serial: loop rate {spec.rate_hz:g} Hz above the device maximum "
                              f"{ident.max_rate_hz:g} Hz")
        if self._device_clock and not ident.capabilities & sp.CAP_DEVICE_CLOCK:
            raise DriverFault("serial: clock: device requested but the device has no sample clock")
        ack = self._request(sp.T_START, sp.pack_start(spec.rate_hz, self.clock_mode, self.options.watchdog_ms,
                                                      spec.safe_volts), sp.T_ACK, self.handshake_timeout_s)
        acked, status = sp.unpack_ack(ack)
        if acked != sp.T_START or status != 0:
            raise DriverFault(f"serial: device refused START (rate {spec.rate_hz:g} Hz, status {status})")
        self._last_volts[:] = self._safe
        self._last_sample_seq = -1
        self.budget.ok()
        if not self._device_clock:  # host clock: one SETPOINT in flight, so the first read() has its SAMPLE
            self._send(self._enc.encode(self._next_seq(), self._safe))
            self._awaiting = True
        return ident

    # ---- errors ----------------------------------------------------------------------------------
    def _gone(self, exc: BaseException) -> None:
        """The device vanished (pty closed, USB unplugged)."""
        if not self.link.down:
            self._tr.close()
        self.link.lost(exc)

    def _reconnect(self) -> None:
        try:
            self._open()
            self._handshake()
        except DriverError:
            self._tr.close()
            raise

    # ---- real time -------------------------------------------------------------------------------
    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        if self.link.down:
            self.link.attempt(self._reconnect)
            raise DriverError(f"serial: reconnected to {self.port}; outputs restart from the safe value")
        try:
            if not self._device_clock and not self._awaiting:  # the previous tick lost its SAMPLE: poll again
                self._send(self._enc.encode(self._next_seq(), self._last_volts))
                self._awaiting = True
            got = self._receive(out)
        except OSError as exc:
            self._gone(exc)
            return
        if got <= 0:
            self._awaiting = False
            if got == 0:
                self.timeouts += 1
                self.budget.fail(f"no SAMPLE within {self.timeout_s:g} s")
            self.budget.fail("SAMPLE lost (CRC error)")
        self.budget.ok()

    def _receive(self, out: np.ndarray) -> int:
        """1: a sample is in ``out``; 0: timed out; -1: the answer arrived damaged."""
        p = self._parser
        deadline = 0.0
        found = 0
        crc0 = p.crc_errors
        while True:
            while (t := p.next_frame()) >= 0:
                if t == sp.T_SAMPLE and p.payload_len == self._sample_size:
                    if not self._device_clock and p.seq != self._tx_seq:
                        continue  # a late answer to an earlier setpoint
                    self._take_sample(out)
                    found += 1
                elif t == sp.T_ERROR:
                    self.device_errors += 1
            if found:
                if self._device_clock:  # anything else complete already? keep the newest
                    if self._fill(0):
                        continue
                    self.missed_samples += found - 1  # samples the loop was too late to use
                else:
                    self._awaiting = False
                return 1
            if not self._device_clock and p.crc_errors != crc0 and p.pending() < sp.OVERHEAD:
                self.lost_samples += 1
                return -1  # the answer was damaged: nothing more is coming for this setpoint
            now = self.clock()
            if deadline == 0.0:
                deadline = now + self.timeout_s
            elif now >= deadline:
                return 0
            self._fill(deadline - now)

    def _take_sample(self, out: np.ndarray) -> None:
        p = self._parser
        base = p.payload_start
        buf = p.buf
        flags = buf[base + 2] | (buf[base + 3] << 8)
        vals = self._sample_vals.unpack_from(buf, base + 4)
        n = self._n
        for i in range(n):
            out[i] = vals[i]
        if self._device_clock:
            seq = p.seq
            if self._last_sample_seq >= 0:
                gap = (seq - self._last_sample_seq) & 0xFFFF
                if gap > 1:
                    self.missed_samples += gap - 1
            self._last_sample_seq = seq
            if flags & sp.F_STALE_SETPOINT:
                self.stale_setpoints += 1
        if flags & sp.F_WATCHDOG:
            self.watchdog_flags += 1
        if flags & sp.F_CLAMPED:
            self.clamped += 1

    def write(self, volts: np.ndarray) -> None:
        self.n_writes += 1
        if self.link.down:
            return  # read() reports the disconnect; the device watchdog holds the safe value
        self._last_volts[:] = volts
        try:
            self._send(self._enc.encode(self._next_seq(), volts))
        except OSError as exc:
            self._gone(exc)
        self._awaiting = True
