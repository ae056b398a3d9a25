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
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec, ErrorBudget
from pzctl.hw.transport import SerialTransport, Transport

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN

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


@dataclass(frozen=True)
class AsciiOptions:
    """``driver.options`` of the text serial driver, parsed once (the defaults live here only)."""

    port: str
    baudrate: int = 115200
    terminator: str = "\n"
    axis_ids: tuple[str, ...] | None = None  # None: the axis names
    timeout_s: float = 0.1
    max_consecutive_errors: int = 5
    reply_scale: float = 1.0
    commands: Mapping[str, str | None] = field(default_factory=lambda: dict(DEFAULT_COMMANDS))


class AsciiSerialDriver(Driver):
    """Text-protocol serial driver (entry point ``serial-ascii``)."""

    options: AsciiOptions

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> AsciiOptions:
        v = PLAIN
        o = v.mapping(options, path, ("port", "baudrate", "terminator", "axis_ids", "timeout_s",
                                      "max_consecutive_errors", "commands", "reply_scale"), none_is_empty=False)
        D = AsciiOptions
        ids = None
        if "axis_ids" in o:
            ids = v.seq(o, "axis_ids", path, n_axes)
            for i, a in enumerate(ids):
                if not isinstance(a, str | int) or isinstance(a, bool):
                    raise ConfigError(f"{path}.axis_ids[{i}]", a, "a string or integer axis id")
        cp = f"{path}.commands"
        c = v.mapping(o.get("commands", {}), cp, tuple(DEFAULT_COMMANDS))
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
        return AsciiOptions(
            port=v.string(o, "port", path),
            baudrate=v.integer(o, "baudrate", path, D.baudrate, lo=300),
            terminator=v.string(o, "terminator", path, D.terminator),
            axis_ids=None if ids is None else tuple(str(a) for a in ids),
            timeout_s=v.num(o, "timeout_s", path, D.timeout_s, lo=0, lo_open=True, hi=60),
            max_consecutive_errors=v.integer(o, "max_consecutive_errors", path, D.max_consecutive_errors, lo=1),
            reply_scale=v.num(o, "reply_scale", path, D.reply_scale),
            commands=MappingProxyType(cmds),
        )

    def make_transport(self, o: AsciiOptions) -> Transport:
        return SerialTransport(o.port, o.baudrate, label="serial-ascii", require_fd=False)

    def on_configure(self, spec: DriverSpec, options: AsciiOptions) -> None:
        o = options
        self.port = o.port
        self.term = o.terminator.encode("ascii")
        self.axis_ids = list(o.axis_ids or spec.axes)
        self.timeout_s = o.timeout_s
        self.scale = o.reply_scale
        self.cmds = dict(o.commands)
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self._tr = self.make_transport(o)
        self.n_reads = self.n_writes = 0
        self.timeouts = self.parse_errors = 0
        self.budget = ErrorBudget(o.max_consecutive_errors, "serial-ascii", self.port)
        self.identity = ""
        # the read commands never change: encode them once
        read_all, read = self.cmds["read_all"], self.cmds["read"]
        if read_all:
            self._read_cmds = [read_all.format().encode("ascii") + self.term]
        else:
            assert read is not None  # check_options: a read or a read_all template
            self._read_cmds = [read.format(axis=a).encode("ascii") + self.term for a in self.axis_ids]

    def _send(self, line: str) -> None:
        self._tr.write(line.encode("ascii") + self.term)

    def _reply(self) -> bytes:
        r = self._tr.read_until(self.term, self.timeout_s)
        if not r.endswith(self.term):
            self.timeouts += 1
            raise DriverError(f"serial-ascii: no reply from {self.port} within {self.timeout_s:g} s"
                              + (f" (partial {r!r})" if r else ""))
        return r[: -len(self.term)].strip()

    def _query(self, line: str) -> bytes:
        self._send(line)
        return self._reply()

    def on_activate(self) -> DeviceInfo:
        self._tr.open()
        try:
            if self.cmds["identify"]:
                self.identity = self._query(self.cmds["identify"].format()).decode("ascii", "replace")
            if self.cmds["error_query"]:
                err = self._query(self.cmds["error_query"].format())
                if err not in (b"0", b"+0", b"0,\"No error\""):
                    raise DriverFault(f"serial-ascii: device reports error {err!r} on connect")
            self._write(self._safe)
        except (DriverError, OSError) as exc:
            self._tr.close()
            if isinstance(exc, DriverFault):
                raise
            raise DriverFault(f"serial-ascii: device at {self.port} does not answer the configured "
                              f"commands: {exc}") from None
        assert self.spec is not None
        self.budget.ok()
        return DeviceInfo(identity=self.identity or f"ascii device at {self.port}", axes=self.spec.axes,
                          paced=False, extra={"port": self.port, "commands": dict(self.cmds)})

    def on_deactivate(self) -> None:
        if not self._tr.is_open:
            return
        try:
            self._write(self._safe)
            if self.cmds["stop"]:
                self._send(self.cmds["stop"].format())
        except (DriverError, OSError):  # best effort: the device may already be gone
            pass

    def on_shutdown(self) -> None:
        if hasattr(self, "_tr"):
            self._tr.close()

    def stats(self) -> dict[str, Any]:
        return {"reads": self.n_reads, "writes": self.n_writes, "timeouts": self.timeouts,
                "parse_errors": self.parse_errors, **self.budget.stats()}

    def _write(self, volts: np.ndarray) -> None:
        c = self.cmds
        if c["write_all"]:
            self._send(c["write_all"].format(**{f"v{i}": float(v) for i, v in enumerate(volts)}))
        else:
            w = c["write"]
            assert w is not None
            for a, v in zip(self.axis_ids, volts, strict=True):
                self._send(w.format(axis=a, volts=float(v)))

    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        try:
            if len(self._read_cmds) == 1 and self.cmds["read_all"]:
                self._tr.write(self._read_cmds[0])
                nums = _NUM.findall(self._reply())
                if len(nums) < len(out):
                    self.parse_errors += 1
                    raise DriverError(f"serial-ascii: reply has {len(nums)} numbers, expected {len(out)}")
                for i in range(len(out)):
                    out[i] = float(nums[-len(out) + i]) * self.scale
            else:
                for cmd in self._read_cmds:  # pipelined: all queries out, then all replies in
                    self._tr.write(cmd)
                for i in range(len(out)):
                    nums = _NUM.findall(self._reply())
                    if not nums:
                        self.parse_errors += 1
                        raise DriverError(f"serial-ascii: no number in the reply for axis {self.axis_ids[i]}")
                    out[i] = float(nums[-1]) * self.scale
        except DriverError as exc:
            self._tr.reset_input()
            self.budget.fail(exc)
        except OSError as exc:
            raise DriverFault(f"serial-ascii: device at {self.port} disappeared ({exc})") from None
        self.budget.ok()

    def write(self, volts: np.ndarray) -> None:
        self.n_writes += 1
        try:
            self._write(volts)
        except OSError as exc:
            raise DriverFault(f"serial-ascii: device at {self.port} disappeared ({exc})") from None
