"""ModbusDriver: an industrial controller over Modbus TCP or RTU (pymodbus sync client, pinned 3.16.1).

Options (``driver.options``)::

    transport: tcp              # tcp | rtu
    host: 127.0.0.1             # tcp
    port: 502                   # tcp
    serial_port: /dev/ttyUSB0   # rtu
    baudrate: 115200            # rtu (also parity: N|E|O, stopbits: 1|2, bytesize: 7|8)
    device_id: 1
    timeout_s: 0.05             # per request
    max_consecutive_errors: 10  # failed ticks in a row before a fault
    batch: auto                 # auto: one FC 23 per tick when the map allows; separate: FC 16 + FC 04/03
    library_logging: false      # false silences pymodbus's own logger (it logs inside failing requests)
    reconnect: {attempts: 5, interval_s: 0.5}
    registers: {...}            # the register map (see pzctl.hw.modbus_map), or
    register_map: map.yaml

Per tick: ``read`` issues the position reads (one request per run of the map) and ``write`` the setpoint
writes; with FC 23 batching ``write`` does the write and the read in one transaction and the next ``read``
returns that reading (taken right after the previous setpoint was applied, as the in-process simulated
driver does). Not paced: the daemon's software pacer sets the rate.

pymodbus builds request/response objects on every call, so unlike the serial driver this real-time path
allocates inside the library; no logging or locks of pzctl's own are on it.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from pzctl.hw import _options as opt
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec
from pzctl.hw.modbus_map import RegisterMap, decode_raw, encode_raw, load_map

from pzctl.errors import ConfigError

_KNOWN = ("transport", "host", "port", "serial_port", "baudrate", "parity", "stopbits", "bytesize",
          "device_id", "timeout_s", "max_consecutive_errors", "batch", "reconnect", "registers",
          "register_map", "library_logging")


class ModbusDriver(Driver):
    """Modbus TCP/RTU driver (entry point ``modbus``)."""

    paced = False

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> None:
        o = opt.mapping(options, path)
        opt.no_unknown(o, path, _KNOWN)
        transport = opt.get_str(o, "transport", path, "tcp", choices=("tcp", "rtu"))
        if transport == "tcp":
            opt.get_str(o, "host", path, "127.0.0.1")
            opt.get_num(o, "port", path, 502, lo=1, hi=65535, integer=True)
        else:
            opt.get_str(o, "serial_port", path)
            opt.get_num(o, "baudrate", path, 115200, lo=300, integer=True)
            opt.get_str(o, "parity", path, "N", choices=("N", "E", "O"))
            opt.get_num(o, "stopbits", path, 1, lo=1, hi=2, integer=True)
            opt.get_num(o, "bytesize", path, 8, lo=7, hi=8, integer=True)
        opt.get_num(o, "device_id", path, 1, lo=0, hi=247, integer=True)
        opt.get_num(o, "timeout_s", path, 0.05, lo=0, lo_open=True, hi=60)
        opt.get_num(o, "max_consecutive_errors", path, 10, lo=1, integer=True)
        opt.get_str(o, "batch", path, "auto", choices=("auto", "separate"))
        opt.get_bool(o, "library_logging", path, False)
        rc = opt.mapping(o.get("reconnect", {}), f"{path}.reconnect")
        opt.no_unknown(rc, f"{path}.reconnect", ("attempts", "interval_s"))
        opt.get_num(rc, "attempts", f"{path}.reconnect", 5, lo=0, integer=True)
        opt.get_num(rc, "interval_s", f"{path}.reconnect", 0.5, lo=0, hi=3600)
        load_map(o, path, n_axes)

    # ---- lifecycle -------------------------------------------------------------------------------
    def on_configure(self, spec: DriverSpec) -> None:
        o = spec.options
        path = spec.config_path
        self.map: RegisterMap = load_map(o, path, spec.n_axes)
        mpath = f"{path}.registers" if "registers" in o else f"{o.get('register_map')}: registers"
        for i in range(spec.n_axes):
            self.map.check_range(self.map.setpoint, spec.v_min[i], spec.v_max[i], f"{mpath}.setpoint")
        self.transport = o.get("transport", "tcp")
        self.host = o.get("host", "127.0.0.1")
        self.port = int(o.get("port", 502))
        self.device_id = int(o.get("device_id", 1))
        self.timeout_s = float(o.get("timeout_s", 0.05))
        self.max_errors = int(o.get("max_consecutive_errors", 10))
        rc = o.get("reconnect", {})
        self.reconnect_attempts = int(rc.get("attempts", 5))
        self.reconnect_interval_s = float(rc.get("interval_s", 0.5))
        self.use_fc23 = o.get("batch", "auto") == "auto" and self.map.fc23_possible()
        self._o = dict(o)
        if not o.get("library_logging", False):
            # pymodbus logs (and hex-dumps) every timeout from inside the request: keep that out of the
            # real-time tick; our counters and DriverError messages carry the same information
            import logging

            logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
        self._n = spec.n_axes
        self._wruns = self.map.write_runs()
        self._rruns = self.map.read_runs()
        self._wregs = [[0] * r.count for r in self._wruns]  # preallocated request payloads
        self._pos = np.zeros(spec.n_axes)
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self._last = self._safe.copy()
        self._client = None
        self.where = (f"{self.host}:{self.port}" if self.transport == "tcp"
                      else str(o.get("serial_port")))
        self.n_reads = self.n_writes = 0
        self.exceptions = 0  # Modbus exception responses
        self.timeouts = 0
        self.io_errors = 0
        self.disconnects = 0
        self.reconnects = 0
        self.consecutive_errors = 0
        self.requests = 0
        self.last_exception_code: int | None = None
        self._down_since: float | None = None
        self._tries = 0
        self._have_pos = False

    def _make_client(self):
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient

        if self.transport == "tcp":
            return ModbusTcpClient(self.host, port=self.port, timeout=self.timeout_s, retries=0,
                                   reconnect_delay=0.0, reconnect_delay_max=0.0)
        o = self._o
        return ModbusSerialClient(str(o["serial_port"]), baudrate=int(o.get("baudrate", 115200)),
                                  parity=o.get("parity", "N"), stopbits=int(o.get("stopbits", 1)),
                                  bytesize=int(o.get("bytesize", 8)), timeout=self.timeout_s, retries=0,
                                  reconnect_delay=0.0, reconnect_delay_max=0.0)

    def on_activate(self) -> DeviceInfo:
        self._client = self._make_client()
        if not self._client.connect():
            self._client.close()
            self._client = None
            raise DriverFault(f"modbus: cannot connect to {self.where} ({self.transport})")
        # the first transaction doubles as the identity/map check: safe setpoints out, positions in
        try:
            self._write_safe()
            self._read_positions(self._pos)
        except DriverError as exc:
            self._client.close()
            self._client = None
            raise DriverFault(f"modbus: device {self.device_id} at {self.where} does not serve the "
                              f"register map: {exc}") from None
        self._have_pos = True
        self.consecutive_errors = 0
        ident = f"modbus {self.transport} device {self.device_id} at {self.where}"
        assert self.spec is not None
        per_tick = 1 if self.use_fc23 else len(self._wruns) + len(self._rruns)
        return DeviceInfo(identity=ident, axes=self.spec.axes, paced=False, rate_hz=None,
                          extra={"fc23_batched": self.use_fc23, "requests_per_tick": per_tick})

    def on_deactivate(self) -> None:
        if self._client is None:
            return
        try:
            self._write_safe()
        except DriverError:
            pass

    def on_shutdown(self) -> None:
        if self._client is not None:
            try:
                self._client.close()
            finally:
                self._client = None

    def stats(self) -> dict[str, Any]:
        return {"reads": self.n_reads, "writes": self.n_writes, "requests": self.requests,
                "exception_responses": self.exceptions, "last_exception_code": self.last_exception_code,
                "timeouts": self.timeouts, "io_errors": self.io_errors, "disconnects": self.disconnects,
                "reconnects": self.reconnects, "consecutive_errors": self.consecutive_errors,
                "fc23_batched": self.use_fc23}

    # ---- transactions ------------------------------------------------------------------------------
    def _call(self, fn, *args, **kw):
        """One request; maps pymodbus outcomes to DriverError (counted) or a disconnect."""
        from pymodbus.exceptions import ConnectionException, ModbusIOException

        self.requests += 1
        try:
            rr = fn(*args, **kw)
        except ConnectionException as exc:
            self._lost(exc)
        except ModbusIOException as exc:
            self.timeouts += 1
            # a late answer may still arrive and would be taken for the next request's: drop the
            # connection (the next request reconnects; on loopback/LAN that costs well under a tick)
            self._client.close()
            raise DriverError(f"modbus: no valid answer from {self.where} within {self.timeout_s:g} s "
                              f"({exc})") from None
        except (OSError, ValueError) as exc:
            self.io_errors += 1
            raise DriverError(f"modbus: I/O error with {self.where}: {exc}") from None
        if rr.isError():
            self.exceptions += 1
            code = getattr(rr, "exception_code", None)
            self.last_exception_code = code
            raise DriverError(f"modbus: device {self.device_id} at {self.where} answered function "
                              f"{rr.function_code & 0x7F} with exception code {code}")
        return rr

    def _lost(self, exc: BaseException) -> None:
        if self._down_since is None:
            self.disconnects += 1
            self._down_since = time.monotonic()
            self._tries = 0
        if self._client is not None:
            self._client.close()
        if self.reconnect_attempts <= 0:
            raise DriverFault(f"modbus: connection to {self.where} lost ({exc}); reconnect disabled")
        raise DriverError(f"modbus: connection to {self.where} lost ({exc}); reconnecting")

    def _maybe_reconnect(self) -> None:
        now = time.monotonic()
        if now - self._down_since < self.reconnect_interval_s * max(1, self._tries):
            raise DriverError(f"modbus: {self.where} down; waiting to reconnect")
        self._tries += 1
        if self._client is not None and self._client.connect():
            self._down_since = None
            self.reconnects += 1
            return
        if self._tries >= self.reconnect_attempts:
            raise DriverFault(f"modbus: {self.where} unreachable; {self._tries} reconnect attempts failed")
        raise DriverError(f"modbus: reconnect attempt {self._tries} to {self.where} failed")

    def _fill_write(self, volts) -> None:
        m = self.map
        f = m.setpoint
        wo = m.word_order
        for run, regs in zip(self._wruns, self._wregs, strict=True):
            for axis, off in run.axes:
                raw = encode_raw(f.type, wo, volts[axis] * f.scale + f.offset)
                regs[off] = raw[0]
                if len(raw) == 2:
                    regs[off + 1] = raw[1]

    def _decode(self, run, regs, out) -> None:
        f = self.map.position
        wo = self.map.word_order
        w = f.width
        for axis, off in run.axes:
            out[axis] = decode_raw(f.type, wo, regs[off : off + w]) * f.scale + f.offset

    def _write_positions_fc23(self, volts) -> None:
        self._fill_write(volts)
        w, r = self._wruns[0], self._rruns[0]
        rr = self._call(self._client.readwrite_registers, read_address=r.start, read_count=r.count,
                        write_address=w.start, values=self._wregs[0], device_id=self.device_id)
        self._decode(r, rr.registers, self._pos)

    def _write_safe(self) -> None:
        if self.use_fc23:
            self._write_positions_fc23(self._safe)
        else:
            self._write_setpoints(self._safe)

    def _write_setpoints(self, volts) -> None:
        self._fill_write(volts)
        c = self._client
        for run, regs in zip(self._wruns, self._wregs, strict=True):
            self._call(c.write_registers, run.start, regs, device_id=self.device_id)

    def _read_positions(self, out) -> None:
        c = self._client
        fn = c.read_input_registers if self.map.position.table == "input" else c.read_holding_registers
        for run in self._rruns:
            rr = self._call(fn, run.start, count=run.count, device_id=self.device_id)
            if len(rr.registers) < run.count:
                raise DriverError(f"modbus: short read ({len(rr.registers)} of {run.count} registers)")
            self._decode(run, rr.registers, out)

    def _error(self, exc: DriverError):
        if isinstance(exc, DriverFault):
            raise exc
        self.consecutive_errors += 1
        if self.consecutive_errors >= self.max_errors:
            raise DriverFault(f"modbus: {self.consecutive_errors} failed ticks in a row with {self.where} "
                              f"(last: {exc})") from None
        raise exc

    # ---- real time -------------------------------------------------------------------------------
    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        try:
            if self._down_since is not None:
                self._maybe_reconnect()
            if self.use_fc23:
                if not self._have_pos:  # the previous tick's transaction failed: fetch a fresh reading
                    self._write_positions_fc23(self._last)
                out[:] = self._pos
                self._have_pos = False
            else:
                self._read_positions(out)
        except DriverError as exc:
            self._error(exc)
        self.consecutive_errors = 0

    def write(self, volts: np.ndarray) -> None:
        self.n_writes += 1
        if self._down_since is not None:
            return  # read() reports and handles the outage
        try:
            if self.use_fc23:
                self._last[:] = volts
                self._write_positions_fc23(volts)
                self._have_pos = True
            else:
                self._write_setpoints(volts)
        except DriverError as exc:
            self._error(exc)


__all__ = ["ConfigError", "ModbusDriver"]
