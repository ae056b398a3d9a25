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

import io
import os
import select
import struct
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from pzctl.hw import _options as opt
from pzctl.hw import serial_protocol as sp
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec

_KNOWN = ("port", "baudrate", "clock", "timeout_s", "max_consecutive_errors", "watchdog_ms",
          "handshake_timeout_s", "reconnect")


class SerialDriver(Driver):
    """The binary streaming serial driver (entry point ``serial``)."""

    paced = False

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> None:
        o = opt.mapping(options, path)
        opt.no_unknown(o, path, _KNOWN)
        opt.get_str(o, "port", path)
        opt.get_num(o, "baudrate", path, 2_000_000, lo=300, integer=True)
        opt.get_str(o, "clock", path, "host", choices=("host", "device"))
        opt.get_num(o, "timeout_s", path, 0.02, lo=0, lo_open=True, hi=60)
        opt.get_num(o, "max_consecutive_errors", path, 10, lo=1, integer=True)
        opt.get_num(o, "watchdog_ms", path, 100, lo=0, hi=65535, integer=True)
        opt.get_num(o, "handshake_timeout_s", path, 1.0, lo=0, lo_open=True, hi=60)
        rc = opt.mapping(o.get("reconnect", {}), f"{path}.reconnect")
        opt.no_unknown(rc, f"{path}.reconnect", ("attempts", "interval_s"))
        opt.get_num(rc, "attempts", f"{path}.reconnect", 0, lo=0, integer=True)
        opt.get_num(rc, "interval_s", f"{path}.reconnect", 0.5, lo=0, hi=3600)
        if not 1 <= n_axes <= sp.MAX_AXES:
            raise opt.ConfigError(f"{path}", n_axes, f"1..{sp.MAX_AXES} axes for the serial protocol")

    # ---- lifecycle -------------------------------------------------------------------------------
    def on_configure(self, spec: DriverSpec) -> None:
        o = spec.options
        rc = o.get("reconnect", {})
        self.port = o["port"]
        self.baudrate = int(o.get("baudrate", 2_000_000))
        self.clock = sp.CLOCK_DEVICE if o.get("clock", "host") == "device" else sp.CLOCK_HOST
        self.paced = self.clock == sp.CLOCK_DEVICE
        self.timeout_s = float(o.get("timeout_s", 0.02))
        self.max_errors = int(o.get("max_consecutive_errors", 10))
        self.watchdog_ms = int(o.get("watchdog_ms", 100))
        self.handshake_timeout_s = float(o.get("handshake_timeout_s", 1.0))
        self.reconnect_attempts = int(rc.get("attempts", 0))
        self.reconnect_interval_s = float(rc.get("interval_s", 0.5))
        n = spec.n_axes
        self._n = n
        self._enc = sp.SetpointEncoder(n)
        self._parser = sp.FrameParser()
        self._sample_vals = struct.Struct(f"<{2 * n}f")
        self._sample_size = sp.sample_payload_size(n)
        self._last_volts = np.array(spec.safe_volts, dtype=np.float64)
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self._ser = None
        self._fd = -1
        self._fio: io.FileIO | None = None
        self._poll = select.poll()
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
        self.disconnects = 0
        self.reconnects = 0
        self.device_errors = 0
        self.consecutive_errors = 0
        self._tx_seq = 0
        self._last_sample_seq = -1
        self._awaiting = False
        self._disconnected_at: float | None = None
        self._reconnect_tries = 0

    def on_activate(self) -> DeviceInfo:
        self._open()
        ident = self._handshake()
        return DeviceInfo(identity=ident.name, axes=self.spec.axes if self.spec else (), paced=self.paced,
                          rate_hz=self._rate(), v_min=ident.v_min, v_max=ident.v_max,
                          extra={"port": self.port, "protocol_version": ident.version,
                                 "clock": "device" if self.paced else "host",
                                 "max_rate_hz": ident.max_rate_hz, "device_safe_volts": ident.v_safe})

    def _rate(self) -> float:
        return self._spec().rate_hz

    def _spec(self) -> DriverSpec:
        assert self.spec is not None
        return self.spec

    def on_deactivate(self) -> None:
        """Outputs to the safe value: a safe SETPOINT, then STOP (the device answers with an ACK)."""
        if self._fd < 0:
            return
        try:
            self._send(self._enc.encode(self._next_seq(), self._safe))
            self._request(sp.T_STOP, b"", sp.T_ACK, timeout=min(self.handshake_timeout_s, 0.5))
        except (DriverError, OSError):
            pass
        self._awaiting = False

    def on_shutdown(self) -> None:
        self._close()

    def stats(self) -> dict[str, Any]:
        p = self._parser
        return {
            "reads": self.n_reads, "writes": self.n_writes, "timeouts": self.timeouts,
            "crc_errors": p.crc_errors, "bad_length": p.bad_length, "discarded_bytes": p.discarded_bytes,
            "frames": p.frames, "lost_samples": self.lost_samples, "missed_samples": self.missed_samples,
            "stale_setpoints": self.stale_setpoints, "watchdog_flags": self.watchdog_flags,
            "clamped": self.clamped, "disconnects": self.disconnects, "reconnects": self.reconnects,
            "device_errors": self.device_errors, "consecutive_errors": self.consecutive_errors,
        }

    # ---- transport -------------------------------------------------------------------------------
    def _open(self) -> None:
        import serial  # pyserial: the 'serial' extra

        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=0, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverFault(f"serial: cannot open {self.port!r}: {exc}") from exc
        try:
            self._fd = self._ser.fileno()
            self._fio = io.FileIO(self._fd, "rb", closefd=False)
            self._poll = select.poll()
            self._poll.register(self._fd, select.POLLIN | select.POLLERR | select.POLLHUP)
        except (AttributeError, OSError, io.UnsupportedOperation) as exc:
            self._close()
            raise DriverFault(f"serial: {self.port!r} is not a file-descriptor serial port ({exc})") from exc
        self._ser.reset_input_buffer()
        self._parser.reset()

    def _close(self) -> None:
        if self._ser is not None:
            try:
                if self._fd >= 0:
                    self._poll.unregister(self._fd)
            except (KeyError, ValueError, OSError):
                pass
            try:
                self._ser.close()
            except Exception:
                pass
        self._ser = None
        self._fio = None
        self._fd = -1

    def _next_seq(self) -> int:
        self._tx_seq = (self._tx_seq + 1) & 0xFFFF
        return self._tx_seq

    def _send(self, data) -> None:
        n = len(data)
        try:
            sent = os.write(self._fd, data)
            while sent < n:  # a full output queue: rare, bounded by the kernel buffer
                sent += os.write(self._fd, data[sent:])
        except BlockingIOError:
            raise DriverError(f"serial: output queue to {self.port} full (device not reading)") from None

    def _fill(self, timeout_s: float) -> int:
        """Wait up to timeout for bytes and read what is there into the parser. Returns bytes read; raises
        OSError when the device is gone."""
        events = self._poll.poll(max(0, int(timeout_s * 1000 + 0.999)))
        if not events:
            return 0
        if events[0][1] & (select.POLLHUP | select.POLLERR) and not events[0][1] & select.POLLIN:
            raise OSError("device hung up")
        w = self._parser.writable()
        k = self._fio.readinto(w)
        if k is None:
            return 0
        if k == 0:
            raise OSError("device reports readiness to read but returned no data (disconnected)")
        self._parser.commit(k)
        return k

    def _request(self, t: int, payload: bytes, want: int, timeout: float) -> bytes:
        seq = self._next_seq()
        self._send(sp.encode_frame(t, seq, payload))
        deadline = time.monotonic() + timeout
        p = self._parser
        while True:
            while (ft := p.next_frame()) >= 0:
                if ft == want and p.seq == seq:
                    return bytes(p.payload())
                if ft == sp.T_ERROR:
                    pl = bytes(p.payload())
                    raise DriverFault(f"serial: device at {self.port} reports error {pl[:1].hex()}: "
                                      f"{pl[1:].decode('utf-8', 'replace')}")
            left = deadline - time.monotonic()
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
        if self.paced and not ident.capabilities & sp.CAP_DEVICE_CLOCK:
            raise DriverFault("serial: clock: device requested but the device has no sample clock")
        ack = self._request(sp.T_START, sp.pack_start(spec.rate_hz, self.clock, self.watchdog_ms,
                                                      spec.safe_volts), sp.T_ACK, self.handshake_timeout_s)
        acked, status = sp.unpack_ack(ack)
        if acked != sp.T_START or status != 0:
            raise DriverFault(f"serial: device refused START (rate {spec.rate_hz:g} Hz, status {status})")
        self._last_volts[:] = self._safe
        self._last_sample_seq = -1
        self.consecutive_errors = 0
        if not self.paced:  # host clock: one SETPOINT in flight, so the first read() has its SAMPLE
            self._send(self._enc.encode(self._next_seq(), self._safe))
            self._awaiting = True
        return ident

    # ---- errors ----------------------------------------------------------------------------------
    def _tick_error(self, msg: str) -> None:
        self.consecutive_errors += 1
        if self.consecutive_errors >= self.max_errors:
            raise DriverFault(f"serial: {self.consecutive_errors} ticks in a row without a good sample from "
                              f"{self.port} (last: {msg})")
        raise DriverError(f"serial: {msg}")

    def _gone(self, exc: BaseException) -> None:
        """The device vanished (pty closed, USB unplugged)."""
        if self._disconnected_at is None:
            self.disconnects += 1
            self._disconnected_at = time.monotonic()
            self._reconnect_tries = 0
            self._close()
        if self.reconnect_attempts <= 0:
            raise DriverFault(f"serial: device at {self.port} disappeared ({exc}); reconnect disabled")
        raise DriverError(f"serial: device at {self.port} disappeared ({exc}); reconnecting")

    def _try_reconnect(self) -> None:
        """Called from read() while disconnected; at most one attempt per interval."""
        now = time.monotonic()
        if now - self._disconnected_at < self.reconnect_interval_s * max(1, self._reconnect_tries):
            raise DriverError(f"serial: device at {self.port} disconnected; waiting to reconnect")
        self._reconnect_tries += 1
        try:
            self._open()
            self._handshake()
        except DriverError as exc:
            self._close()
            if self._reconnect_tries >= self.reconnect_attempts:
                raise DriverFault(f"serial: device at {self.port} gone; {self._reconnect_tries} reconnect "
                                  f"attempts failed (last: {exc})") from None
            raise DriverError(f"serial: reconnect attempt {self._reconnect_tries} failed: {exc}") from None
        self._disconnected_at = None
        self.reconnects += 1
        raise DriverError(f"serial: reconnected to {self.port}; outputs restart from the safe value")

    # ---- real time -------------------------------------------------------------------------------
    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        if self._disconnected_at is not None:
            self._try_reconnect()
        try:
            if not self.paced and not self._awaiting:  # the previous tick lost its SAMPLE: poll again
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
                self._tick_error(f"no SAMPLE within {self.timeout_s:g} s")
            self._tick_error("SAMPLE lost (CRC error)")
        self.consecutive_errors = 0

    def _receive(self, out: np.ndarray) -> int:
        """1: a sample is in ``out``; 0: timed out; -1: the answer arrived damaged."""
        p = self._parser
        deadline = 0.0
        found = 0
        crc0 = p.crc_errors
        while True:
            while (t := p.next_frame()) >= 0:
                if t == sp.T_SAMPLE and p.payload_len == self._sample_size:
                    if not self.paced and p.seq != self._tx_seq:
                        continue  # a late answer to an earlier setpoint
                    self._take_sample(out)
                    found += 1
                elif t == sp.T_ERROR:
                    self.device_errors += 1
            if found:
                if self.paced:  # anything else complete already? keep the newest
                    if self._fill(0):
                        continue
                    self.missed_samples += found - 1  # samples the loop was too late to use
                else:
                    self._awaiting = False
                return 1
            if not self.paced and p.crc_errors != crc0 and p.pending() < sp.OVERHEAD:
                self.lost_samples += 1
                return -1  # the answer was damaged: nothing more is coming for this setpoint
            now = time.monotonic()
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
        if self.paced:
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
        if self._disconnected_at is not None:
            return  # read() reports the disconnect; the device watchdog holds the safe value
        self._last_volts[:] = volts
        try:
            self._send(self._enc.encode(self._next_seq(), volts))
        except OSError as exc:
            self._gone(exc)
        self._awaiting = True
