"""NiDriver: a National Instruments DAQ through nidaqmx, hardware-timed single point, DAQ-clock paced.

Options (``driver.options``)::

    device: Dev1                       # NI MAX / nilsdev name; a cDAQ chassis name (cDAQ1) for cDAQ
    ai:                                # strain-gauge conditioner outputs, one channel per axis
      channels: [Dev1/ai0, Dev1/ai1, Dev1/ai2]
      terminal_config: differential    # default | rse | nrse | differential | pseudo_differential
      min_v: -10.0                     # input range [V], a number or one per axis
      max_v: 10.0
      um_per_v: 10.0                   # scaling: µm = (V - offset_v) * um_per_v, a number or one per axis
      offset_v: 0.0
    ao:                                # amplifier inputs, one channel per axis
      channels: [Dev1/ao0, Dev1/ao1, Dev1/ao2]
      min_v: -10.0                     # output range [V]; must contain the loop's limits
      max_v: 10.0
    enable: {line: Dev1/port0/line0}   # DO line wired to the amplifier's enable input (active high)
    pacing: wait                       # wait: DAQmx Wait For Next Sample Clock, then read | read: read blocks
    sample_clock_source: ""            # AI sample clock terminal; "" = the device's onboard clock
    read_timeout_s: 0.05               # how long a wait/read may block for the sample clock (< watchdog)
    max_consecutive_late: 5            # late ticks in a row that make a fault
    max_consecutive_errors: 3          # wait/read timeouts in a row that make a fault
    watchdog: {enabled: auto, timeout_s: 0.1, ao_expiration: auto}

Protection. A hardware watchdog timer (``nidaqmx.system.WatchdogTask``) puts lines at their expiration
states if the process stops feeding it (dies, hangs, the loop faults). On X Series it covers DIO/PFI
lines, not AO, so the documented protection is the **enable line**: a DO line driven high only while the
loop runs, with expiration state low, wired to the amplifier's enable input; an X Series line powers up
as an input with a pull-down, so an undriven line (no process, power-up, expiry) means *disabled*. Where
the device also supports AO expiration states (cDAQ AO modules) the AO channels go to the safe volts too.
``enabled: auto`` runs without a watchdog only when the device has none (DAQmx -200662, or an old
runtime without the function) and says so loudly in the identity shown by ``pzctl status`` and in the
log; any other DAQmx error is a fault; running unprotected on purpose is ``enabled: false``. A watchdog
that protects nothing (no AO expiration states, no enable line) is a configuration error.

Timing: the AI task runs hardware-timed single point (HWTSP) at the loop rate; the AO task runs HWTSP on
``/<device>/ai/SampleClock``. Both have DAQmx's real-time property Report Missed Samples on and Convert
Late Errors To Warnings off, set through the DAQmx C functions nidaqmx 1.7 does not wrap
(``DAQmxSetRealTimeReportMissedSamp``, ``DAQmxSetRealTimeConvLateErrorsToWarnings``,
``DAQmxWaitForNextSampleClock``) via nidaqmx's own library loader. With ``pacing: wait`` each tick waits
for the next sample clock (the call returns ``isLate`` and -209802/-209803 when clocks were missed), then
reads the sample; with ``pacing: read`` the read blocks (late: -209800/-201027). A late write is -209801.
A late tick is counted; a late wait keeps the sample (the wait resynchronised to the next clock), a late
read skips the tick; ``max_consecutive_late`` in a row is a fault. Any other DAQmx error is a fault.
No warnings filter is installed: warnings from the wait come back as status codes, and with late errors
not converted, read/write raise no late-tick warnings.

Watchdog lifecycle: armed during activation before the clock starts and the amplifier is enabled, fed
as the last step of activation, again before the first tick's wait, then after every write. Deactivate
(and the fault path) stops AI/AO, switches AO to on-demand timing, writes the safe value, drives the
enable line low, and only when every write was confirmed disarms the watchdog; if not, the watchdog is
left armed and unfed so the hardware expires it into the safe states. After an expiry the device keeps
the lines locked until the expiration is cleared: activation then refuses (the status says why) unless
the operator asked for recovery (``pzctl reset``, or ``python -m pzctl.hw.ni_driver clear-watchdog DEV``
before a restart), which clears the expiration (cDAQ: resets the chassis). See docs/ni-bringup.md.
"""

from __future__ import annotations

import ctypes
import logging
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec, ErrorBudget

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN

log = logging.getLogger("pzctl.hw.ni")

#: late-tick status codes as errors, and which DAQmx calls return them
LATE_ERRORS = {
    -209800: "read did not complete before the next sample clock",    # Read
    -209801: "write did not complete before the next sample clock",   # Write
    -209802: "missed one or more sample clocks",                      # Wait For Next Sample Clock
    -209803: "missed 3 or more sample clocks",                        # Wait For Next Sample Clock
    -201027: "missed 3 or more sample clocks",                        # Wait For Next Sample Clock or Read
}
#: the same as warnings (Convert Late Errors To Warnings); +209803 is NOT late (output data transfer cond.)
LATE_WARNINGS = frozenset({209800, 209801, 209802})
WATCHDOG_NOT_SUPPORTED = -200662
CANT_RESET_EXPIRED_WATCHDOG = -200644
#: longest watchdog timeout per device family [s] (32-bit timer: X Series ≈ 34 s, cDAQ ≈ 107 s)
WD_MAX_TIMEOUT_S = {"x_series": 34.36, "cdaq": 107.37}
TERMINAL = {"default": "DEFAULT", "rse": "RSE", "nrse": "NRSE", "differential": "DIFF",
            "pseudo_differential": "PSEUDO_DIFF"}
PACING = ("wait", "read")
_KNOWN = ("device", "ai", "ao", "enable", "pacing", "sample_clock_source", "read_timeout_s",
          "max_consecutive_late", "max_consecutive_errors", "watchdog", "task_prefix")
#: a sample clock edge that did not come within read_timeout_s: counted (a glitch on an external clock),
#: a fault after max_consecutive_errors in a row. Every other DAQmx error is a fault at once.
TIMEOUTS = frozenset({-200474, -200284})  # OperationTimedOut, SamplesNotYetAvailable
_LINE = re.compile(r"^[^/]+/port\d+/line\d+$", re.IGNORECASE)
_EXPIRED_HELP = ("check the stage and amplifier, then recover: `pzctl reset` on a running daemon, or "
                 "`python -m pzctl.hw.ni_driver clear-watchdog {dev}` before restarting it "
                 "(docs/ni-bringup.md, 'After a watchdog expiry')")


def _on_device(chan: str, device: str) -> bool:
    """A channel belongs to ``device`` or, for a cDAQ chassis, to one of its modules (cDAQ1Mod3)."""
    dev = chan.lstrip("/").split("/")[0].lower()
    d = device.lower()
    return dev == d or (dev.startswith(d + "mod") and dev[len(d) + 3:].isdigit())


@dataclass(frozen=True)
class NiOptions:
    """``driver.options`` parsed once (check_options and on_configure share the parse)."""

    device: str
    ai_channels: tuple[str, ...]
    terminal: str
    ai_min: tuple[float, ...]
    ai_max: tuple[float, ...]
    um_per_v: tuple[float, ...]
    offset_v: tuple[float, ...]
    ao_channels: tuple[str, ...]
    ao_min: tuple[float, ...]
    ao_max: tuple[float, ...]
    enable_line: str | None
    pacing: str
    clock_source: str
    read_timeout_s: float
    max_late: int
    max_errors: int
    watchdog: bool | str  # True | False | "auto"
    watchdog_timeout_s: float
    ao_expiration: bool | str  # True | False | "auto"
    prefix: str


def parse_options(options: Mapping[str, Any], path: str, n_axes: int) -> NiOptions:
    """Every bad value raises ConfigError naming its key path. No I/O."""
    v = PLAIN
    o = v.mapping(options, path, _KNOWN, none_is_empty=False)
    device = v.string(o, "device", path)
    if "/" in device:
        raise ConfigError(f"{path}.device", device, "a device name such as 'Dev1' or 'cDAQ1' (no '/')")
    sides: dict[str, Any] = {}
    for side in ("ai", "ao"):
        p = f"{path}.{side}"
        if side not in o:
            raise ConfigError(p, None, f"the {side} section (channels: one per axis)")
        keys = ("channels", "terminal_config", "min_v", "max_v", "um_per_v", "offset_v") if side == "ai" \
            else ("channels", "min_v", "max_v")
        s = v.mapping(o[side], p, keys, none_is_empty=False)
        chans = v.seq(s, "channels", p, n_axes)
        for i, c in enumerate(chans):
            if not isinstance(c, str) or "/" not in c:
                raise ConfigError(f"{p}.channels[{i}]", c, f"a physical channel like '{device}/{side}0'")
            if not _on_device(c, device):
                raise ConfigError(f"{p}.channels[{i}]", c, f"a channel on device '{device}' (driver.options"
                                  f".device), or on its cDAQ modules '{device}ModN'")
        if len({c.lower() for c in chans}) != len(chans):
            raise ConfigError(f"{p}.channels", chans, "distinct channels")
        lo = v.per_axis_num(s, "min_v", p, n_axes, -10.0)
        hi = v.per_axis_num(s, "max_v", p, n_axes, 10.0)
        for i in range(n_axes):
            if not lo[i] < hi[i]:
                raise ConfigError(f"{p}.max_v", s.get("max_v"), f"max_v > min_v on every axis (axis {i})")
        sides[side] = (tuple(chans), tuple(lo), tuple(hi), s)
    ai = sides["ai"][3]
    terminal = TERMINAL[v.string(ai, "terminal_config", f"{path}.ai", "differential", choices=tuple(TERMINAL))]
    k = v.per_axis_num(ai, "um_per_v", f"{path}.ai", n_axes, 1.0)
    if any(x == 0 for x in k):
        raise ConfigError(f"{path}.ai.um_per_v", ai.get("um_per_v"), "a non-zero scale")
    off = v.per_axis_num(ai, "offset_v", f"{path}.ai", n_axes, 0.0)
    enable_line = None
    if "enable" in o:
        en = v.mapping(o["enable"], f"{path}.enable", ("line", "active"), none_is_empty=False)
        enable_line = v.string(en, "line", f"{path}.enable")
        if not _LINE.match(enable_line):
            raise ConfigError(f"{path}.enable.line", enable_line,
                              f"one DO line like '{device}/port0/line0' (X Series PFI n is port1/2 lines)")
        if not _on_device(enable_line, device):
            raise ConfigError(f"{path}.enable.line", enable_line, f"a line on device '{device}'")
        v.string(en, "active", f"{path}.enable", "high", choices=("high",))  # only the fail-safe polarity
    pacing = v.string(o, "pacing", path, "wait", choices=PACING)
    clock = o.get("sample_clock_source", "")
    if not isinstance(clock, str):
        raise ConfigError(f"{path}.sample_clock_source", clock,
                          "a terminal name such as '/Dev1/PFI0', or '' for the onboard clock")
    read_timeout = v.num(o, "read_timeout_s", path, 0.05, lo=0, lo_open=True, hi=10)
    max_late = v.integer(o, "max_consecutive_late", path, 5, lo=1)
    max_errors = v.integer(o, "max_consecutive_errors", path, 3, lo=1)
    prefix = v.string(o, "task_prefix", path, "pzctl")
    wp = f"{path}.watchdog"
    wd = v.mapping(o.get("watchdog", {}), wp, ("enabled", "timeout_s", "ao_expiration"), none_is_empty=False)
    modes = {}
    for key in ("enabled", "ao_expiration"):
        m = wd.get(key, "auto")
        if not (m is True or m is False or m == "auto"):  # `is`: 1 == True must not pass for true
            raise ConfigError(f"{wp}.{key}", m, "true, false or auto")
        modes[key] = m
    # the largest any family allows; activation checks the device's own bound
    timeout = v.num(wd, "timeout_s", wp, 0.1, lo=0, lo_open=True, hi=max(WD_MAX_TIMEOUT_S.values()))
    if modes["enabled"] is not False and not read_timeout < timeout:
        # a stalled clock must be reported as what it is (a timeout) before the watchdog expires
        raise ConfigError(f"{path}.read_timeout_s", read_timeout,
                          f"less than watchdog.timeout_s ({timeout:g} s)")
    return NiOptions(device, sides["ai"][0], terminal, sides["ai"][1], sides["ai"][2], tuple(k), tuple(off),
                     sides["ao"][0], sides["ao"][1], sides["ao"][2], enable_line, pacing, clock,
                     float(read_timeout), int(max_late), int(max_errors), modes["enabled"], float(timeout),
                     modes["ao_expiration"], prefix)


def _c_function(name: str, argtypes: Sequence[Any]) -> Any:
    """A DAQmx C function nidaqmx has no wrapper for, through nidaqmx's own loader (same library, same
    lock discipline as its generated interpreter); argtypes as NIDAQmx.h declares them."""
    from nidaqmx._lib import lib_importer

    fn = getattr(lib_importer.windll, name)  # DaqFunctionNotSupportedError on a runtime without it
    if fn.argtypes is None:
        with fn.arg_lock:
            if fn.argtypes is None:
                fn.argtypes = list(argtypes)
    return fn


def _daq_error(code: int, what: str) -> Exception:
    """A DaqError for a status returned by a direct C call, with DAQmx's extended error text."""
    from nidaqmx.errors import DaqError

    try:
        buf = ctypes.create_string_buffer(2048)
        _c_function("DAQmxGetExtendedErrorInfo", [ctypes.c_char_p, ctypes.c_uint])(buf, 2048)
        msg = buf.value.decode("utf-8", "replace") or f"DAQmx status {code}"
    except Exception:  # the error text is a nicety; the code is what matters
        msg = f"DAQmx status {code}"
    return DaqError(f"{what}: {msg}", code)


def _first_line(exc: BaseException) -> str:
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__


class NiDriver(Driver):
    """NI DAQ driver (entry point ``ni``); needs the ``ni`` extra (nidaqmx) and the NI-DAQmx runtime.
    Hardware-paced: ``DeviceInfo.paced`` is True (read blocks on the DAQ's sample clock)."""

    def __init__(self) -> None:
        super().__init__()
        # survives reset()/configure(): set by an operator's fault reset, consumed by the next activation
        self._operator_recovery = False
        # nidaqmx objects (the package ships no type stubs) and the prebuilt ctypes call of the tick
        self._ai: Any = None
        self._ao: Any = None
        self._do: Any = None
        self._wd: Any = None
        self._reader: Any = None
        self._writer: Any = None
        self._en_writer: Any = None
        self._wait_fn: Any = None
        self._is_late: Any = None
        self._late_ref: Any = None
        self._ai_handle: Any = None

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> NiOptions:
        return parse_options(options, path, n_axes)

    def on_configure(self, spec: DriverSpec, options: NiOptions) -> None:
        o = self.o = options
        self.path = spec.config_path
        for i, ax in enumerate(spec.axes):
            if spec.v_min[i] < o.ao_min[i] or spec.v_max[i] > o.ao_max[i]:
                raise ConfigError(f"{self.path}.ao.max_v", spec.options["ao"].get("max_v"),
                                  f"an AO range containing the loop's limits on axis {ax} "
                                  f"[{spec.v_min[i]:g}, {spec.v_max[i]:g}] V")
        for i, s in enumerate(spec.safe_volts):
            if not o.ao_min[i] <= s <= o.ao_max[i]:
                raise ConfigError(f"{self.path}.ao.min_v", spec.options["ao"].get("min_v"),
                                  f"an AO range containing the safe value {s:g} V on axis {spec.axes[i]}")
        if o.read_timeout_s < 2.0 / spec.rate_hz:
            raise ConfigError(f"{self.path}.read_timeout_s", o.read_timeout_s,
                              f"at least two sample periods at {spec.rate_hz:g} Hz ({2.0 / spec.rate_hz:g} s)")
        self.device = o.device
        self._rate_hz = float(spec.rate_hz)
        self._um_per_v = np.array(o.um_per_v)
        self._offset_v = np.array(o.offset_v)
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self._vbuf = np.zeros(spec.n_axes, dtype=np.float64)
        self._wbuf = np.zeros(spec.n_axes, dtype=np.float64)
        self._last_written = self._safe.copy()
        # the tasks' stream readers/writers and the C-level hooks on them: made by on_activate
        self._reader = self._writer = self._en_writer = self._ai_handle = None
        self._wait_fn = self._is_late = self._late_ref = None
        self._first_tick = self._keep_wd_armed = False
        self.family = "unknown"
        self.product = ""
        self.late_ticks = self.late_warnings = self.late_errors = 0
        self.consecutive_late = 0
        # a sample clock edge that did not come (wait/read timeout): max_consecutive_errors in a row fault
        self._timeouts = ErrorBudget(o.max_errors, "ni", f"the sample clock of {o.device}", "wait/read timeouts")
        self.other_warnings = 0
        self.last_warning_code: int | None = None
        self.last_late_code: int | None = None
        self.n_reads = self.n_writes = 0
        self.watchdog_state = "not started"  # armed | disarmed | absent | disabled | expired | left armed
        self.protection = ""  # what the watchdog covers, for status
        self.deactivate_step_v = 0.0
        self.safe_confirmed: bool | None = None

    # ---- lifecycle -------------------------------------------------------------------------------
    def on_activate(self) -> DeviceInfo:
        from nidaqmx.errors import DaqError, DaqFunctionNotSupportedError, DaqNotFoundError

        assert self.spec is not None
        self._close_all()  # a re-activation: old tasks (same names) must be gone first (DAQmx -200089)
        recovery, self._operator_recovery = self._operator_recovery, False
        try:
            self._probe_device()
            self._open_watchdog(recovery)
            self._open_tasks()
            self._start()
        except DaqNotFoundError as exc:
            self._close_all()
            raise DriverFault(f"ni: the NI-DAQmx runtime is not installed ({exc})") from None
        except DaqFunctionNotSupportedError as exc:
            self._close_all()
            raise DriverFault(f"ni: this NI-DAQmx runtime lacks a function the driver needs: {exc}") from None
        except DaqError as exc:
            self._close_all()
            raise DriverFault(f"ni: DAQmx error {exc.error_code} while setting up {self.device}: "
                              f"{_first_line(exc)}") from None
        except BaseException:
            self._close_all()
            raise
        self.consecutive_late = 0
        self._first_tick = True
        o = self.o
        identity = f"NI-DAQmx {self.device} ({self.product or self.family}); {self.protection}"
        if self.watchdog_state in ("absent", "disabled"):
            log.warning("ni: %s", identity)
        else:
            log.info("ni: %s", identity)
        return DeviceInfo(identity=identity, axes=self.spec.axes, paced=True, rate_hz=float(self.spec.rate_hz),
                          v_min=o.ao_min, v_max=o.ao_max,
                          extra={"ai": list(o.ai_channels), "ao": list(o.ao_channels), "enable": o.enable_line,
                                 "ao_clock": f"/{self.device}/ai/SampleClock", "pacing": o.pacing,
                                 "family": self.family, "watchdog": self.watchdog_state,
                                 "protection": self.protection})

    def _probe_device(self) -> None:
        """Device family from DAQmx: refuse USB (no HWTSP), bound the watchdog timeout per family."""
        from nidaqmx.constants import BusType, ProductCategory
        from nidaqmx.system import Device

        dev = Device(self.device)
        cat = dev.product_category
        bus = dev.bus_type
        try:
            self.product = dev.product_type
        except Exception:
            self.product = ""
        self.family = {ProductCategory.X_SERIES_DAQ: "x_series",
                       ProductCategory.COMPACT_DAQ_CHASSIS: "cdaq"}.get(cat, getattr(cat, "name", str(cat)).lower())
        if bus == BusType.USB:
            raise DriverFault(f"ni: {self.device} ({self.product}) is a USB device: USB devices do not support "
                              f"hardware-timed single point; use a PCIe/PXIe X Series or a cDAQ controller "
                              f"(docs/ni-bringup.md, 'Which devices')")
        limit = WD_MAX_TIMEOUT_S.get(self.family)
        if self.o.watchdog is not False and limit is not None and self.o.watchdog_timeout_s > limit:
            raise ConfigError(f"{self.path}.watchdog.timeout_s", self.o.watchdog_timeout_s,
                              f"at most {limit:g} s on {self.family} ({self.product})")

    def _open_watchdog(self, recovery: bool) -> None:
        from nidaqmx.constants import Level, WatchdogAOExpirState
        from nidaqmx.errors import DaqError, DaqFunctionNotSupportedError
        from nidaqmx.system import WatchdogTask
        from nidaqmx.types import AOExpirationState, DOExpirationState

        o = self.o
        unprotected = "outputs hold their last value if the daemon hangs or dies"
        if o.watchdog is False:
            self.watchdog_state = "disabled"
            self.protection = f"NO HARDWARE WATCHDOG (watchdog.enabled: false): {unprotected}"
            return
        name = f"{o.prefix}_wd"
        try:
            wd = WatchdogTask(self.device, task_name=name, timeout=o.watchdog_timeout_s)
        except (DaqError, DaqFunctionNotSupportedError) as exc:
            code = getattr(exc, "error_code", None)
            missing = isinstance(exc, DaqFunctionNotSupportedError) or code == WATCHDOG_NOT_SUPPORTED
            if o.watchdog == "auto" and missing:
                self.watchdog_state = "absent"
                why = f"DAQmx {code}" if code is not None else "runtime without watchdog functions"
                self.protection = f"NO HARDWARE WATCHDOG ({self.device} has none: {why}): {unprotected}"
                return
            raise
        self._wd = wd
        if wd.expired:
            if not recovery:
                self.watchdog_state = "expired"
                raise DriverFault(f"ni: the {self.device} watchdog has expired (a previous run stopped feeding "
                                  f"it); its lines are held at the expiration states. "
                                  + _EXPIRED_HELP.format(dev=self.device))
            self._clear_expiration()
            wd = self._wd
            log.warning("ni: watchdog expiration on %s cleared by an operator reset", self.device)
        covered = []
        if o.enable_line is not None:
            wd.cfg_watchdog_do_expir_states([DOExpirationState(o.enable_line, Level.LOW)])
            covered.append(f"{o.enable_line} low (amplifier disabled)")
        if o.ao_expiration is not False:
            try:
                wd.cfg_watchdog_ao_expir_states([
                    AOExpirationState(ch, float(self._safe[i]), WatchdogAOExpirState.VOLTAGE)
                    for i, ch in enumerate(o.ao_channels)])
                covered.append("AO at the safe volts")
            except (DaqError, DaqFunctionNotSupportedError) as exc:
                code = getattr(exc, "error_code", None)
                if o.ao_expiration is True or not (code == WATCHDOG_NOT_SUPPORTED or code is None):
                    raise
        if not covered:
            why = ("watchdog.ao_expiration: false" if o.ao_expiration is False
                   else f"{self.family}: its watchdog covers DIO/PFI lines, not AO")
            raise DriverFault(f"ni: the {self.device} watchdog would protect nothing: no AO expiration states "
                              f"({why}) and no enable line is configured; wire the amplifier's enable input to "
                              f"a DO line and set {self.path}.enable.line (docs/ni-bringup.md, 'Wiring'), or set "
                              f"{self.path}.watchdog.enabled: false to run without one")
        self.protection = f"watchdog {o.watchdog_timeout_s:g} s: " + ", ".join(covered)

    def _clear_expiration(self) -> None:
        """Operator-gated: unlock an expired device (cDAQ: reset the chassis), then re-create the task."""
        from nidaqmx.system import Device, WatchdogTask

        assert self._wd is not None
        if self.family == "cdaq":
            self._wd.close()
            self._wd = None
            Device(self.device).reset_device()
            self._wd = WatchdogTask(self.device, task_name=f"{self.o.prefix}_wd",
                                    timeout=self.o.watchdog_timeout_s)
        else:
            self._wd.clear_expiration()

    def _open_tasks(self) -> None:
        import nidaqmx
        from nidaqmx._lib import c_bool32, lib_importer
        from nidaqmx.constants import AcquisitionType, LineGrouping, TerminalConfiguration, VoltageUnits
        from nidaqmx.stream_readers import AnalogMultiChannelReader
        from nidaqmx.stream_writers import AnalogMultiChannelWriter, DigitalSingleChannelWriter

        o, spec = self.o, self.spec
        assert spec is not None
        rate = float(spec.rate_hz)
        term = getattr(TerminalConfiguration, o.terminal)
        if o.enable_line is not None:
            # first: the enable line driven low (amplifier disabled) while everything else is set up
            self._do = nidaqmx.Task(f"{o.prefix}_en")
            self._do.do_channels.add_do_chan(o.enable_line, "amp_enable", LineGrouping.CHAN_PER_LINE)
            # started, not auto-started per write: a running task keeps the line reserved, so another
            # process cannot drive the enable line while this one runs (it gets DAQmx -50103)
            self._do.start()
            self._en_writer = DigitalSingleChannelWriter(self._do.out_stream, auto_start=False)
            self._en_writer.write_one_sample_one_line(False, timeout=o.read_timeout_s)
        self._ai = nidaqmx.Task(f"{o.prefix}_ai")
        for i, ch in enumerate(o.ai_channels):
            self._ai.ai_channels.add_ai_voltage_chan(
                ch, name_to_assign_to_channel=f"pos_{spec.axes[i]}", terminal_config=term,
                min_val=o.ai_min[i], max_val=o.ai_max[i], units=VoltageUnits.VOLTS)
        self._ai.timing.cfg_samp_clk_timing(rate, source=o.clock_source,
                                            sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)
        self._ao = nidaqmx.Task(f"{o.prefix}_ao")
        for i, ch in enumerate(o.ao_channels):
            self._ao.ao_channels.add_ao_voltage_chan(
                ch, name_to_assign_to_channel=f"amp_{spec.axes[i]}", min_val=o.ao_min[i],
                max_val=o.ao_max[i], units=VoltageUnits.VOLTS)
        self._ao.timing.cfg_samp_clk_timing(rate, source=f"/{self.device}/ai/SampleClock",
                                            sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)
        th = lib_importer.task_handle
        report = _c_function("DAQmxSetRealTimeReportMissedSamp", [th, c_bool32])
        to_warn = _c_function("DAQmxSetRealTimeConvLateErrorsToWarnings", [th, c_bool32])
        for t in (self._ai, self._ao):
            for fn, val in ((report, True), (to_warn, False)):
                code = fn(t._handle, val)
                if code < 0:
                    raise _daq_error(code, f"{fn.__name__} on {t.name}")
        if o.pacing == "wait":
            self._wait_fn = _c_function("DAQmxWaitForNextSampleClock", [th, ctypes.c_double,
                                                                        ctypes.POINTER(c_bool32)])
            self._is_late = c_bool32(False)
            self._late_ref = ctypes.byref(self._is_late)  # built once: nothing allocated per tick for it
        self._ai_handle = self._ai._handle
        self._reader = AnalogMultiChannelReader(self._ai.in_stream)
        self._reader.verify_array_shape = False
        self._writer = AnalogMultiChannelWriter(self._ao.out_stream, auto_start=False)
        self._writer.verify_array_shape = False

    def _start(self) -> None:
        """Safe AO sample (HWTSP AO needs data before start), AO armed on AI's clock, watchdog armed, AI
        starts the clock, amplifier enabled, watchdog fed last."""
        o = self.o
        self._writer.write_one_sample(self._safe, timeout=o.read_timeout_s)
        self._last_written[:] = self._safe
        self._ao.start()
        if self._wd is not None:
            self._wd.start()
            self.watchdog_state = "armed"
        self._ai.start()
        if self._en_writer is not None:
            self._en_writer.write_one_sample_one_line(True, timeout=o.read_timeout_s)
        if self._wd is not None:
            self._wd.reset_timer()

    def on_deactivate(self) -> None:
        """Stop the clocked tasks, AO to on-demand, safe value out and confirmed, amplifier disabled; only
        then disarm the watchdog. The loop has already ramped the outputs to the safe value."""
        from nidaqmx.constants import SampleTimingType

        if self._ai is None and self._ao is None and self._do is None:
            return  # nothing open (already deactivated, or the fault path after a failed deactivate)
        self.deactivate_step_v = float(np.max(np.abs(self._last_written - self._safe))) if self._ao else 0.0
        if self.deactivate_step_v > 1e-3:
            log.warning("ni: deactivate with outputs %.3g V from the safe value (not ramped by the loop)",
                        self.deactivate_step_v)
        failures = []
        for t in (self._ai, self._ao):
            if t is not None:
                try:
                    t.stop()
                except Exception as exc:
                    failures.append(f"stop {t.name}: {_first_line(exc)}")
        confirmed = self._ao is not None and self._writer is not None
        if confirmed:
            try:
                self._ao.timing.samp_timing_type = SampleTimingType.ON_DEMAND
                self._ao.start()
                n = self._writer.write_one_sample(self._safe, timeout=self.o.read_timeout_s)
                confirmed = n == 1
                if not confirmed:
                    failures.append(f"safe AO write reported {n} samples written")
                self._last_written[:] = self._safe
            except Exception as exc:
                confirmed = False
                failures.append(f"safe AO write: {_first_line(exc)}")
        if self._en_writer is not None:
            try:
                n = self._en_writer.write_one_sample_one_line(False, timeout=self.o.read_timeout_s)
                if n not in (None, 1):
                    confirmed = False
                    failures.append(f"enable line low reported {n} samples written")
            except Exception as exc:
                confirmed = False
                failures.append(f"enable line low: {_first_line(exc)}")
        self.safe_confirmed = confirmed
        if self._wd is not None and self.watchdog_state == "armed":
            if confirmed:
                try:
                    self._wd.stop()
                    self.watchdog_state = "disarmed"
                except Exception as exc:
                    failures.append(f"watchdog stop: {_first_line(exc)}")
            else:
                # never disarm over an unconfirmed output: the unfed timer expires into the safe states
                self._keep_wd_armed = True
                self.watchdog_state = "left armed"
        self._close_all()
        if failures:
            tail = (f"; the watchdog was left armed and unfed: it expires in {self.o.watchdog_timeout_s:g} s "
                    f"into the safe states ({self.protection})" if self._keep_wd_armed else "")
            raise DriverFault("ni: safe shutdown incomplete: " + "; ".join(failures) + tail)

    def on_shutdown(self) -> None:
        self._close_all()

    def reset(self) -> None:
        """An operator's fault reset (``pzctl reset``): the next activation may clear an expired watchdog.
        Outside FAULT it does nothing, like the base class, and grants nothing."""
        from pzctl.hw.base import DriverState

        if self.state is DriverState.FAULT:
            self._operator_recovery = True
            self._keep_wd_armed = False
        super().reset()

    def _close_all(self) -> None:
        for name in ("_ai", "_ao", "_do"):
            t = getattr(self, name, None)
            if t is not None:
                try:
                    t.close()  # DAQmxClearTask (stops it first)
                except Exception:
                    pass
                setattr(self, name, None)
        if getattr(self, "_wd", None) is not None and not getattr(self, "_keep_wd_armed", False):
            try:
                self._wd.close()  # clearing a running watchdog task disarms it
            except Exception:
                pass
            self._wd = None
        self._reader = self._writer = self._en_writer = None
        self._wait_fn = None

    def stats(self) -> dict[str, Any]:
        if not hasattr(self, "o"):
            return {}  # never configured
        return {"reads": self.n_reads, "writes": self.n_writes, "late_ticks": self.late_ticks,
                "late_warnings": self.late_warnings, "late_errors": self.late_errors,
                "consecutive_late": self.consecutive_late, "last_late_code": self.last_late_code,
                "timeouts": self._timeouts.total, "consecutive_errors": self._timeouts.consecutive,
                "other_warnings": self.other_warnings, "last_warning_code": self.last_warning_code,
                "watchdog": self.watchdog_state, "protection": self.protection,
                "safe_confirmed": self.safe_confirmed, "deactivate_step_v": self.deactivate_step_v}

    # ---- real time -------------------------------------------------------------------------------
    def _late(self, code: int, what: str) -> None:
        self.late_ticks += 1
        self.consecutive_late += 1
        self.last_late_code = code
        if self.consecutive_late >= self.o.max_late:
            raise DriverFault(f"ni: {self.consecutive_late} late ticks in a row (DAQmx {code}, {what}: "
                              f"{LATE_ERRORS.get(-abs(code), '')}): the loop cannot keep "
                              f"{self._rate_hz:g} Hz")

    def _timeout(self, code: int, what: str) -> None:
        """A clock edge that did not come: counted and the tick skipped; a run of them is a fault."""
        self._timeouts.fail(f"{what} timed out (DAQmx {code}, no clock edge within {self.o.read_timeout_s:g} s)")

    def _status(self, code: int, what: str) -> bool:
        """A status code from a direct C call: True if the tick's sample is usable."""
        if code > 0:
            if code in LATE_WARNINGS:
                self.late_warnings += 1
                self._late(code, what)
            else:
                self.other_warnings += 1
                self.last_warning_code = code
            return True
        if code in LATE_ERRORS:
            self.late_errors += 1
            self._late(code, what)
            return True  # the wait resynchronised to the next clock: the sample is current
        if code in TIMEOUTS:
            self._timeout(code, what)
        raise DriverFault(f"ni: DAQmx error {code} during {what}: {_first_line(_daq_error(code, what))}")

    def _daq_exc(self, exc: Exception, what: str) -> None:
        code = getattr(exc, "error_code", None)
        if code in TIMEOUTS and what == "read":
            self._timeout(code, what)
        if code in LATE_ERRORS:
            self.late_errors += 1
            self._late(code, what)
            raise DriverError(f"ni: late {what} (DAQmx {code})")
        if code == -200678 or code == CANT_RESET_EXPIRED_WATCHDOG:
            self.watchdog_state = "expired"
            raise DriverFault(f"ni: the watchdog expired during {what} (DAQmx {code}): the lines are at their "
                              f"expiration states; " + _EXPIRED_HELP.format(dev=self.device))
        raise DriverFault(f"ni: DAQmx error {code} during {what}: {_first_line(exc)}")

    def _feed(self) -> None:
        try:
            self._wd.reset_timer()
        except Exception as exc:
            if getattr(exc, "error_code", None) is None:
                raise
            self._daq_exc(exc, "watchdog reset")

    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        if self._first_tick:
            self._first_tick = False
            if self._wd is not None:
                self._feed()  # just before the loop's first wait: covers the daemon's set-up time
        late = False
        if self._wait_fn is not None:
            code = self._wait_fn(self._ai_handle, self.o.read_timeout_s, self._late_ref)
            if code:
                self._status(code, "wait for next sample clock")
                late = True
        try:
            self._reader.read_one_sample(self._vbuf, timeout=self.o.read_timeout_s)
        except Exception as exc:  # DaqError / DaqReadError
            if getattr(exc, "error_code", None) is None:
                raise
            self._daq_exc(exc, "read")
        self._timeouts.ok()
        np.subtract(self._vbuf, self._offset_v, out=out)
        np.multiply(out, self._um_per_v, out=out)
        if not late:
            self.consecutive_late = 0

    def write(self, volts: np.ndarray) -> None:
        self.n_writes += 1
        self._wbuf[:] = volts
        try:
            self._writer.write_one_sample(self._wbuf, timeout=self.o.read_timeout_s)
        except Exception as exc:
            code = getattr(exc, "error_code", None)
            if code is None:
                raise
            if code in LATE_ERRORS:  # late but accepted: the loop is alive, the watchdog is still fed
                self._last_written[:] = self._wbuf
                if self._wd is not None:
                    self._feed()
            self._daq_exc(exc, "write")
        self._last_written[:] = self._wbuf
        if self._wd is not None:
            self._feed()


def _clear_watchdog_cli(argv: list[str]) -> int:
    """``python -m pzctl.hw.ni_driver clear-watchdog DEV``: the operator's recovery after an expiry."""
    import argparse

    from nidaqmx.errors import DaqError, DaqFunctionNotSupportedError, DaqNotFoundError

    p = argparse.ArgumentParser(prog="python -m pzctl.hw.ni_driver")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("clear-watchdog", help="clear an expired watchdog (cDAQ: reset the chassis)")
    c.add_argument("device")
    args = p.parse_args(argv)
    try:
        return _clear_watchdog(args.device)
    except DaqNotFoundError:
        msg = "the NI-DAQmx runtime is not installed (docs/ni-bringup.md, step 1)"
    except DaqFunctionNotSupportedError as exc:
        msg = f"this NI-DAQmx runtime lacks a function: {exc}"
    except DaqError as exc:
        msg = f"DAQmx error {exc.error_code}: {_first_line(exc)}"
        if exc.error_code == WATCHDOG_NOT_SUPPORTED:
            msg = f"{args.device} has no watchdog timer (DAQmx {exc.error_code}): nothing to clear"
    print(f"clear-watchdog {args.device}: error: {msg}", file=sys.stderr)
    return 1


def _clear_watchdog(device: str) -> int:
    from nidaqmx.constants import ProductCategory
    from nidaqmx.system import Device, WatchdogTask

    wd = WatchdogTask(device, task_name="pzctl_wd_clear", timeout=1.0)
    try:
        if not wd.expired:
            print(f"{device}: the watchdog has not expired; nothing to clear")
            return 0
        if Device(device).product_category == ProductCategory.COMPACT_DAQ_CHASSIS:
            wd.close()
            wd = None
            Device(device).reset_device()
            print(f"{device}: chassis reset; outputs at their power-up states")
        else:
            wd.clear_expiration()
            print(f"{device}: watchdog expiration cleared; lines unlocked at their expiration states")
        return 0
    finally:
        if wd is not None:
            wd.close()


if __name__ == "__main__":  # pragma: no cover - operator tool, exercised through _clear_watchdog_cli
    sys.exit(_clear_watchdog_cli(sys.argv[1:]))
