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

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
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
from pzctl.hw.modbus_map import RegisterMap, Run, decode_raw, encode_raw, load_map

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN

_KNOWN = ("transport", "host", "port", "serial_port", "baudrate", "parity", "stopbits", "bytesize",
          "device_id", "timeout_s", "max_consecutive_errors", "batch", "reconnect", "registers",
          "register_map", "library_logging")


@dataclass(frozen=True)
class ModbusOptions:
    """``driver.options`` of the Modbus driver, parsed once (the defaults live here only)."""

    map: RegisterMap
    map_path: str  # where the map came from, for messages
    transport: str = "tcp"
    host: str = "127.0.0.1"
    port: int = 502
    serial_port: str | None = None
    baudrate: int = 115200
    parity: str = "N"
    stopbits: int = 1
    bytesize: int = 8
    device_id: int = 1
    timeout_s: float = 0.05
    max_consecutive_errors: int = 10
    batch: str = "auto"
    library_logging: bool = False
    reconnect: ReconnectOptions = ReconnectOptions(attempts=5)  # noqa: RUF009 - frozen, so sharing is safe

    @property
    def where(self) -> str:
        return f"{self.host}:{self.port}" if self.transport == "tcp" else str(self.serial_port)


class ModbusDriver(Driver):
    """Modbus TCP/RTU driver (entry point ``modbus``)."""

    options: ModbusOptions

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> ModbusOptions:
        v = PLAIN
        o = v.mapping(options, path, _KNOWN, none_is_empty=False)
        D = ModbusOptions
        transport = v.string(o, "transport", path, D.transport, choices=("tcp", "rtu"))
        rtu: dict[str, Any] = {}
        if transport == "tcp":
            tcp = {"host": v.string(o, "host", path, D.host),
                   "port": v.integer(o, "port", path, D.port, lo=1, hi=65535)}
        else:
            tcp = {}
            rtu = {"serial_port": v.string(o, "serial_port", path),
                   "baudrate": v.integer(o, "baudrate", path, D.baudrate, lo=300),
                   "parity": v.string(o, "parity", path, D.parity, choices=("N", "E", "O")),
                   "stopbits": v.integer(o, "stopbits", path, D.stopbits, lo=1, hi=2),
                   "bytesize": v.integer(o, "bytesize", path, D.bytesize, lo=7, hi=8)}
        m = load_map(o, path, n_axes)
        mpath = f"{path}.registers" if "registers" in o else f"{o.get('register_map')}: registers"
        return ModbusOptions(
            map=m, map_path=mpath, transport=transport, **tcp, **rtu,
            device_id=v.integer(o, "device_id", path, D.device_id, lo=0, hi=247),
            timeout_s=v.num(o, "timeout_s", path, D.timeout_s, lo=0, lo_open=True, hi=60),
            max_consecutive_errors=v.integer(o, "max_consecutive_errors", path, D.max_consecutive_errors, lo=1),
            batch=v.string(o, "batch", path, D.batch, choices=("auto", "separate")),
            library_logging=v.boolean(o, "library_logging", path, D.library_logging),
            reconnect=ReconnectOptions.parse(o, path, D.reconnect.attempts, v),
        )

    # ---- lifecycle -------------------------------------------------------------------------------
    def on_configure(self, spec: DriverSpec, options: ModbusOptions) -> None:
        o = options
        self.map = o.map
        for i in range(spec.n_axes):
            self.map.check_range(self.map.setpoint, spec.v_min[i], spec.v_max[i], f"{o.map_path}.setpoint")
        self.transport = o.transport
        self.host = o.host
        self.port = o.port
        self.device_id = o.device_id
        self.timeout_s = o.timeout_s
        self.use_fc23 = o.batch == "auto" and self.map.fc23_possible()
        if not o.library_logging:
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
        self._client: Any = None
        self.where = o.where
        self.n_reads = self.n_writes = 0
        self.exceptions = 0  # Modbus exception responses
        self.timeouts = 0
        self.io_errors = 0
        self.requests = 0
        self.last_exception_code: int | None = None
        self.budget = ErrorBudget(o.max_consecutive_errors, "modbus", self.where)
        self.link = Reconnect(o.reconnect, "modbus", f"connection to {self.where}", self.clock)
        self._have_pos = False

    def _make_client(self) -> Any:
        from pymodbus.client import ModbusSerialClient, ModbusTcpClient

        o = self.options
        if o.transport == "tcp":
            return ModbusTcpClient(o.host, port=o.port, timeout=o.timeout_s, retries=0,
                                   reconnect_delay=0.0, reconnect_delay_max=0.0)
        return ModbusSerialClient(str(o.serial_port), baudrate=o.baudrate, parity=o.parity, stopbits=o.stopbits,
                                  bytesize=o.bytesize, timeout=o.timeout_s, retries=0,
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
        self.budget.ok()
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
                "timeouts": self.timeouts, "io_errors": self.io_errors, "fc23_batched": self.use_fc23,
                **self.link.stats(), **self.budget.stats()}

    # ---- transactions ------------------------------------------------------------------------------
    def _call(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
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
        if self._client is not None:
            self._client.close()
        self.link.lost(exc)

    def _connect(self) -> None:
        if self._client is None or not self._client.connect():
            raise DriverError(f"modbus: cannot connect to {self.where}")

    def _fill_write(self, volts: np.ndarray) -> None:
        m = self.map
        f = m.setpoint
        wo = m.word_order
        for run, regs in zip(self._wruns, self._wregs, strict=True):
            for axis, off in run.axes:
                raw = encode_raw(f.type, wo, volts[axis] * f.scale + f.offset)
                regs[off] = raw[0]
                if len(raw) == 2:
                    regs[off + 1] = raw[1]

    def _decode(self, run: Run, regs: Sequence[int], out: np.ndarray) -> None:
        f = self.map.position
        wo = self.map.word_order
        w = f.width
        for axis, off in run.axes:
            out[axis] = decode_raw(f.type, wo, regs[off : off + w]) * f.scale + f.offset

    def _write_positions_fc23(self, volts: np.ndarray) -> None:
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

    def _write_setpoints(self, volts: np.ndarray) -> None:
        self._fill_write(volts)
        c = self._client
        for run, regs in zip(self._wruns, self._wregs, strict=True):
            self._call(c.write_registers, run.start, regs, device_id=self.device_id)

    def _read_positions(self, out: np.ndarray) -> None:
        c = self._client
        fn = c.read_input_registers if self.map.position.table == "input" else c.read_holding_registers
        for run in self._rruns:
            rr = self._call(fn, run.start, count=run.count, device_id=self.device_id)
            if len(rr.registers) < run.count:
                raise DriverError(f"modbus: short read ({len(rr.registers)} of {run.count} registers)")
            self._decode(run, rr.registers, out)

    # ---- real time -------------------------------------------------------------------------------
    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        try:
            if self.link.down:
                self.link.attempt(self._connect)
            if self.use_fc23:
                if not self._have_pos:  # the previous tick's transaction failed: fetch a fresh reading
                    self._write_positions_fc23(self._last)
                out[:] = self._pos
                self._have_pos = False
            else:
                self._read_positions(out)
        except DriverError as exc:
            self.budget.fail(exc)
        self.budget.ok()

    def write(self, volts: np.ndarray) -> None:
        self.n_writes += 1
        if self.link.down:
            return  # read() reports and handles the outage
        try:
            if self.use_fc23:
                self._last[:] = volts
                self._write_positions_fc23(volts)
                self._have_pos = True
            else:
                self._write_setpoints(volts)
        except DriverError as exc:
            self.budget.fail(exc)


__all__ = ["ConfigError", "ModbusDriver"]
