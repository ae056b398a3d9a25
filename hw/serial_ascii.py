"""AsciiSerialDriver: controllers that speak text over serial, with configurable command templates.

For slower loops (each tick is a few text round trips). Options (``driver.options``)::

    port: /dev/ttyUSB0
    baudrate: 115200
    terminator: "\\n"            # appended to commands, expected at the end of replies
    axis_ids: ["1", "2", "3"]    # what {axis} expands to per loop axis (default: the axis names)
    timeout_s: 0.1               # per reply
    max_consecutive_errors: 5
    commands:
      write: "SVA {axis} {volts:.6f}"   # per axis, no reply expected ...
      write_all: null                   # ... or one command for all axes: "SVA {v0:.6f} {v1:.6f} {v2:.6f}"
      read: "POS? {axis}"               # per axis, one reply line: the position [µm] (last number on it)
      read_all: null                    # or one query answered by one line with a number per axis
      identify: "*IDN?"                 # on activation; its reply is the identity
      error_query: "ERR?"               # optional: on activation, must answer "0"
      stop: "STP"                       # optional: sent on deactivation after the safe setpoints
    reply_scale: 1.0                    # µm per reply unit

Tick: ``read`` sends the read command(s) and parses the replies; ``write`` sends the setpoint command(s).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from pzctl.hw import _options as opt
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec

from pzctl.errors import ConfigError

DEFAULT_COMMANDS = {"write": "SVA {axis} {volts:.6f}", "write_all": None, "read": "POS? {axis}",
                    "read_all": None, "identify": "*IDN?", "error_query": "ERR?", "stop": "STP"}
_NUM = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _check_template(t: Any, key: str, path: str, kind: str, n: int) -> None:
    if t is None:
        return
    if not isinstance(t, str) or not t:
        raise ConfigError(f"{path}.{key}", t, "a command template string or null")
    try:
        if kind == "axis":
            t.format(axis="1", volts=0.0)
        elif kind == "query":
            t.format(axis="1")
        elif kind == "all":
            t.format(**{f"v{i}": 0.0 for i in range(n)})
        else:
            t.format()
    except (KeyError, IndexError, ValueError) as exc:
        fields = {"axis": "{axis} and {volts}", "query": "{axis}", "all": f"{{v0}} .. {{v{n - 1}}}",
                  "plain": "no fields"}[kind]
        raise ConfigError(f"{path}.{key}", t, f"a template using {fields} (bad field: {exc})") from None


class AsciiSerialDriver(Driver):
    """Text-protocol serial driver (entry point ``serial-ascii``)."""

    paced = False

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> None:
        o = opt.mapping(options, path)
        opt.no_unknown(o, path, ("port", "baudrate", "terminator", "axis_ids", "timeout_s",
                                 "max_consecutive_errors", "commands", "reply_scale"))
        opt.get_str(o, "port", path)
        opt.get_num(o, "baudrate", path, 115200, lo=300, integer=True)
        opt.get_str(o, "terminator", path, "\n")
        if "axis_ids" in o:
            ids = opt.get_list(o, "axis_ids", path, n_axes)
            for i, a in enumerate(ids):
                if not isinstance(a, str | int) or isinstance(a, bool):
                    raise ConfigError(f"{path}.axis_ids[{i}]", a, "a string or integer axis id")
        opt.get_num(o, "timeout_s", path, 0.1, lo=0, lo_open=True, hi=60)
        opt.get_num(o, "max_consecutive_errors", path, 5, lo=1, integer=True)
        opt.get_num(o, "reply_scale", path, 1.0)
        c = opt.mapping(o.get("commands", {}), f"{path}.commands")
        cp = f"{path}.commands"
        opt.no_unknown(c, cp, tuple(DEFAULT_COMMANDS))
        cmds = {**DEFAULT_COMMANDS, **c}
        _check_template(cmds["write"], "write", cp, "axis", n_axes)
        _check_template(cmds["read"], "read", cp, "query", n_axes)
        _check_template(cmds["write_all"], "write_all", cp, "all", n_axes)
        _check_template(cmds["read_all"], "read_all", cp, "plain", n_axes)
        for k in ("identify", "error_query", "stop"):
            _check_template(cmds[k], k, cp, "plain", n_axes)
        if cmds["write"] is None and cmds["write_all"] is None:
            raise ConfigError(f"{cp}.write", None, "a write or write_all template")
        if cmds["read"] is None and cmds["read_all"] is None:
            raise ConfigError(f"{cp}.read", None, "a read or read_all template")

    def on_configure(self, spec: DriverSpec) -> None:
        o = spec.options
        self.port = o["port"]
        self.baudrate = int(o.get("baudrate", 115200))
        self.term = o.get("terminator", "\n").encode("ascii")
        self.axis_ids = [str(a) for a in o.get("axis_ids", spec.axes)]
        self.timeout_s = float(o.get("timeout_s", 0.1))
        self.max_errors = int(o.get("max_consecutive_errors", 5))
        self.scale = float(o.get("reply_scale", 1.0))
        self.cmds = {**DEFAULT_COMMANDS, **o.get("commands", {})}
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self._ser = None
        self.n_reads = self.n_writes = 0
        self.timeouts = self.parse_errors = self.consecutive_errors = 0
        self.identity = ""
        # the read commands never change: encode them once
        c = self.cmds
        self._read_cmds = ([c["read_all"].format().encode("ascii") + self.term] if c["read_all"] else
                           [c["read"].format(axis=a).encode("ascii") + self.term for a in self.axis_ids])

    def _send(self, line: str) -> None:
        self._ser.write(line.encode("ascii") + self.term)

    def _reply(self) -> bytes:
        r = self._ser.read_until(self.term)
        if not r.endswith(self.term):
            self.timeouts += 1
            raise DriverError(f"serial-ascii: no reply from {self.port} within {self.timeout_s:g} s"
                              + (f" (partial {r!r})" if r else ""))
        return r[: -len(self.term)].strip()

    def _query(self, line: str) -> bytes:
        self._send(line)
        return self._reply()

    def on_activate(self) -> DeviceInfo:
        import serial

        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baudrate, timeout=self.timeout_s,
                                              write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverFault(f"serial-ascii: cannot open {self.port!r}: {exc}") from exc
        self._ser.reset_input_buffer()
        try:
            if self.cmds["identify"]:
                self.identity = self._query(self.cmds["identify"].format()).decode("ascii", "replace")
            if self.cmds["error_query"]:
                err = self._query(self.cmds["error_query"].format())
                if err not in (b"0", b"+0", b"0,\"No error\""):
                    raise DriverFault(f"serial-ascii: device reports error {err!r} on connect")
            self._write(self._safe)
        except DriverError as exc:
            self._close()
            raise DriverFault(f"serial-ascii: device at {self.port} does not answer the configured "
                              f"commands: {exc}") from None
        assert self.spec is not None
        return DeviceInfo(identity=self.identity or f"ascii device at {self.port}", axes=self.spec.axes,
                          paced=False, extra={"port": self.port, "commands": dict(self.cmds)})

    def on_deactivate(self) -> None:
        if self._ser is None:
            return
        try:
            self._write(self._safe)
            if self.cmds["stop"]:
                self._send(self.cmds["stop"].format())
            self._ser.flush()
        except Exception:
            pass

    def _close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            finally:
                self._ser = None

    def on_shutdown(self) -> None:
        self._close()

    def stats(self) -> dict[str, Any]:
        return {"reads": self.n_reads, "writes": self.n_writes, "timeouts": self.timeouts,
                "parse_errors": self.parse_errors, "consecutive_errors": self.consecutive_errors}

    def _error(self, exc: Exception) -> None:
        self.consecutive_errors += 1
        if self.consecutive_errors >= self.max_errors:
            raise DriverFault(f"serial-ascii: {self.consecutive_errors} failed ticks in a row with "
                              f"{self.port} (last: {exc})") from None
        raise exc if isinstance(exc, DriverError) else DriverError(str(exc))

    def _write(self, volts) -> None:
        c = self.cmds
        if c["write_all"]:
            self._send(c["write_all"].format(**{f"v{i}": float(v) for i, v in enumerate(volts)}))
        else:
            w = c["write"]
            for a, v in zip(self.axis_ids, volts, strict=True):
                self._send(w.format(axis=a, volts=float(v)))

    def read(self, out: np.ndarray) -> None:
        import serial

        self.n_reads += 1
        try:
            if len(self._read_cmds) == 1 and self.cmds["read_all"]:
                self._ser.write(self._read_cmds[0])
                nums = _NUM.findall(self._reply())
                if len(nums) < len(out):
                    self.parse_errors += 1
                    raise DriverError(f"serial-ascii: reply has {len(nums)} numbers, expected {len(out)}")
                for i in range(len(out)):
                    out[i] = float(nums[-len(out) + i]) * self.scale
            else:
                for cmd in self._read_cmds:  # pipelined: all queries out, then all replies in
                    self._ser.write(cmd)
                for i in range(len(out)):
                    nums = _NUM.findall(self._reply())
                    if not nums:
                        self.parse_errors += 1
                        raise DriverError(f"serial-ascii: no number in the reply for axis {self.axis_ids[i]}")
                    out[i] = float(nums[-1]) * self.scale
        except DriverError as exc:
            self._ser.reset_input_buffer()
            self._error(exc)
        except (serial.SerialException, OSError) as exc:
            raise DriverFault(f"serial-ascii: device at {self.port} disappeared ({exc})") from None
        self.consecutive_errors = 0

    def write(self, volts: np.ndarray) -> None:
        import serial

        self.n_writes += 1
        try:
            self._write(volts)
        except (serial.SerialException, OSError) as exc:
            raise DriverFault(f"serial-ascii: device at {self.port} disappeared ({exc})") from None


