"""NiDriver: a National Instruments DAQ through nidaqmx, hardware-timed single point, DAQ-clock paced.

Options (``driver.options``)::

    device: Dev1                       # the device name in NI MAX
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
    sample_clock_source: ""            # AI sample clock terminal; "" = the device's onboard clock
    read_timeout_s: 0.5                # how long a read may block waiting for the sample clock
    max_consecutive_late: 5            # late ticks in a row that make a fault
    watchdog: {enabled: auto, timeout_s: 0.1}   # auto: use it where the device supports it

Timing: the AI task runs hardware-timed single point (``HW_TIMED_SINGLE_POINT``) at the loop rate on its
sample clock; the AO task runs HWTSP on ``/<device>/ai/SampleClock``, so one clock paces both and ``read``
blocks on it (``paced = True``). Start order: watchdog, the safe AO value, AO (armed, waiting for the
clock), then AI (its clock starts both). Late ticks are the DAQmx codes -209800 (read not complete before
the sample clock), -209801 (write not complete), -209802 (missed sample clock), -201027 (3 or more
missed) arriving as errors, or as warnings +209800..+209802 when DAQmx reports them so: each is counted,
a warning keeps the sample (it is valid), an error skips the tick, ``max_consecutive_late`` in a row is a
fault. Any other DAQmx error is a fault.

``nidaqmx.system.WatchdogTask`` puts the AO channels at the safe value if the process stops resetting it
(it dies, hangs, or the loop faults), on devices that have a watchdog timer.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from pzctl.hw import _options as opt
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec

from pzctl.errors import ConfigError

LATE_ERRORS = frozenset({-209800, -209801, -209802, -201027})
LATE_WARNINGS = frozenset({209800, 209801, 209802})
TERMINAL = {"default": "DEFAULT", "rse": "RSE", "nrse": "NRSE", "differential": "DIFF",
            "pseudo_differential": "PSEUDO_DIFF"}
_KNOWN = ("device", "ai", "ao", "sample_clock_source", "read_timeout_s", "max_consecutive_late", "watchdog",
          "task_prefix")


class NiDriver(Driver):
    """NI DAQ driver (entry point ``ni``); needs the ``ni`` extra (nidaqmx) and the NI-DAQmx runtime."""

    paced = True

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> None:
        o = opt.mapping(options, path)
        opt.no_unknown(o, path, _KNOWN)
        opt.get_str(o, "device", path)
        for side in ("ai", "ao"):
            p = f"{path}.{side}"
            if side not in o:
                raise ConfigError(p, None, f"the {side} section (channels: one per axis)")
            s = opt.mapping(o[side], p)
            keys = ("channels", "terminal_config", "min_v", "max_v", "um_per_v", "offset_v") if side == "ai" \
                else ("channels", "min_v", "max_v")
            opt.no_unknown(s, p, keys)
            chans = opt.get_list(s, "channels", p, n_axes)
            for i, c in enumerate(chans):
                if not isinstance(c, str) or "/" not in c:
                    raise ConfigError(f"{p}.channels[{i}]", c, "a physical channel like 'Dev1/ai0'")
            if len(set(chans)) != len(chans):
                raise ConfigError(f"{p}.channels", chans, "distinct channels")
            lo = opt.per_axis_num(s, "min_v", p, n_axes, -10.0)
            hi = opt.per_axis_num(s, "max_v", p, n_axes, 10.0)
            for i in range(n_axes):
                if not lo[i] < hi[i]:
                    raise ConfigError(f"{p}.max_v", s.get("max_v"), f"max_v > min_v on every axis (axis {i})")
            if side == "ai":
                opt.get_str(s, "terminal_config", p, "differential", choices=tuple(TERMINAL))
                k = opt.per_axis_num(s, "um_per_v", p, n_axes, 1.0)
                if any(x == 0 for x in k):
                    raise ConfigError(f"{p}.um_per_v", s.get("um_per_v"), "a non-zero scale")
                opt.per_axis_num(s, "offset_v", p, n_axes, 0.0)
        if not isinstance(o.get("sample_clock_source", ""), str):
            raise ConfigError(f"{path}.sample_clock_source", o["sample_clock_source"],
                              "a terminal name such as '/Dev1/PFI0', or '' for the onboard clock")
        opt.get_num(o, "read_timeout_s", path, 0.5, lo=0, lo_open=True, hi=60)
        opt.get_num(o, "max_consecutive_late", path, 5, lo=1, integer=True)
        opt.get_str(o, "task_prefix", path, "pzctl")
        wd = opt.mapping(o.get("watchdog", {}), f"{path}.watchdog")
        opt.no_unknown(wd, f"{path}.watchdog", ("enabled", "timeout_s"))
        en = wd.get("enabled", "auto")
        if en not in (True, False, "auto"):
            raise ConfigError(f"{path}.watchdog.enabled", en, "true, false or auto")
        opt.get_num(wd, "timeout_s", f"{path}.watchdog", 0.1, lo=0, lo_open=True, hi=1000)

    def on_configure(self, spec: DriverSpec) -> None:
        o = spec.options
        n = spec.n_axes
        path = spec.config_path
        self.device = o["device"]
        ai, ao = o["ai"], o["ao"]
        self.ai_channels = list(ai["channels"])
        self.ao_channels = list(ao["channels"])
        self.terminal = TERMINAL[ai.get("terminal_config", "differential")]
        self.ai_min = opt.per_axis_num(ai, "min_v", f"{path}.ai", n, -10.0)
        self.ai_max = opt.per_axis_num(ai, "max_v", f"{path}.ai", n, 10.0)
        self.ao_min = opt.per_axis_num(ao, "min_v", f"{path}.ao", n, -10.0)
        self.ao_max = opt.per_axis_num(ao, "max_v", f"{path}.ao", n, 10.0)
        for i, ax in enumerate(spec.axes):
            if spec.v_min[i] < self.ao_min[i] or spec.v_max[i] > self.ao_max[i]:
                raise ConfigError(f"{path}.ao.max_v", o["ao"].get("max_v"),
                                  f"an AO range containing the loop's limits on axis {ax} "
                                  f"[{spec.v_min[i]:g}, {spec.v_max[i]:g}] V")
        self._um_per_v = np.array(opt.per_axis_num(ai, "um_per_v", f"{path}.ai", n, 1.0))
        self._offset_v = np.array(opt.per_axis_num(ai, "offset_v", f"{path}.ai", n, 0.0))
        self.clock_source = o.get("sample_clock_source", "") or ""
        self.read_timeout_s = float(o.get("read_timeout_s", 0.5))
        self.max_late = int(o.get("max_consecutive_late", 5))
        wd = o.get("watchdog", {})
        self.watchdog_mode = wd.get("enabled", "auto")
        self.watchdog_timeout_s = float(wd.get("timeout_s", 0.1))
        self.prefix = o.get("task_prefix", "pzctl")
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self._vbuf = np.zeros(n, dtype=np.float64)
        self._wbuf = np.zeros(n, dtype=np.float64)
        self._ai = self._ao = self._wd = None
        self._reader = self._writer = None
        self._filter = None
        self.late_ticks = 0
        self.late_warnings = 0
        self.late_errors = 0
        self.consecutive_late = 0
        self.other_warnings = 0
        self.last_late_code: int | None = None
        self.n_reads = self.n_writes = 0
        self.watchdog_active = False
        self.config_warnings: list[str] = []

    # ---- lifecycle -------------------------------------------------------------------------------
    def on_activate(self) -> DeviceInfo:
        import nidaqmx
        from nidaqmx.constants import (
            AcquisitionType,
            TerminalConfiguration,
            VoltageUnits,
            WatchdogAOExpirState,
        )
        from nidaqmx.errors import DaqError, DaqNotFoundError, DaqWarning
        from nidaqmx.stream_readers import AnalogMultiChannelReader
        from nidaqmx.stream_writers import AnalogMultiChannelWriter
        from nidaqmx.system import WatchdogTask
        from nidaqmx.types import AOExpirationState

        assert self.spec is not None
        spec = self.spec
        rate = float(spec.rate_hz)
        term = getattr(TerminalConfiguration, self.terminal)
        try:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", DaqWarning)
                self._ai = nidaqmx.Task(f"{self.prefix}_ai")
                for i, ch in enumerate(self.ai_channels):
                    self._ai.ai_channels.add_ai_voltage_chan(
                        ch, name_to_assign_to_channel=f"pos_{spec.axes[i]}", terminal_config=term,
                        min_val=self.ai_min[i], max_val=self.ai_max[i], units=VoltageUnits.VOLTS)
                self._ai.timing.cfg_samp_clk_timing(rate, source=self.clock_source,
                                                    sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)
                self._ao = nidaqmx.Task(f"{self.prefix}_ao")
                for i, ch in enumerate(self.ao_channels):
                    self._ao.ao_channels.add_ao_voltage_chan(
                        ch, name_to_assign_to_channel=f"amp_{spec.axes[i]}", min_val=self.ao_min[i],
                        max_val=self.ao_max[i], units=VoltageUnits.VOLTS)
                self._ao.timing.cfg_samp_clk_timing(rate, source=f"/{self.device}/ai/SampleClock",
                                                    sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)
                self._reader = AnalogMultiChannelReader(self._ai.in_stream)
                self._reader.verify_array_shape = False
                self._writer = AnalogMultiChannelWriter(self._ao.out_stream, auto_start=False)
                self._writer.verify_array_shape = False
                self._start_watchdog(WatchdogTask, AOExpirationState, WatchdogAOExpirState.VOLTAGE, DaqError)
                self._writer.write_one_sample(self._safe, timeout=self.read_timeout_s)
                self._ao.start()  # armed: waits for AI's sample clock
                self._ai.start()  # the clock starts; both tasks run on it
            self.config_warnings = [str(w.message).strip() for w in caught]
        except DaqNotFoundError as exc:
            self._close_all()
            raise DriverFault(f"ni: the NI-DAQmx runtime is not installed ({exc})") from None
        except DaqError as exc:
            self._close_all()
            raise DriverFault(f"ni: DAQmx error {exc.error_code} while setting up {self.device}: "
                              f"{str(exc).strip().splitlines()[0]}") from None
        except BaseException:
            self._close_all()
            raise
        self._install_filter(DaqWarning)
        self.consecutive_late = 0
        return DeviceInfo(identity=f"NI-DAQmx {self.device}", axes=spec.axes, paced=True, rate_hz=rate,
                          v_min=tuple(self.ao_min), v_max=tuple(self.ao_max),
                          extra={"ai": self.ai_channels, "ao": self.ao_channels,
                                 "ao_clock": f"/{self.device}/ai/SampleClock",
                                 "watchdog": self.watchdog_active, "config_warnings": self.config_warnings})

    def _start_watchdog(self, WatchdogTask, AOExpirationState, voltage, DaqError) -> None:
        if self.watchdog_mode is False:
            return
        try:
            wd = WatchdogTask(self.device, task_name=f"{self.prefix}_wd", timeout=self.watchdog_timeout_s)
        except DaqError:
            if self.watchdog_mode is True:
                raise
            return  # auto: this device has no watchdog timer
        self._wd = wd
        try:
            wd.cfg_watchdog_ao_expir_states([AOExpirationState(ch, float(self._safe[i]), voltage)
                                             for i, ch in enumerate(self.ao_channels)])
            wd.start()
        except DaqError:
            self._wd = None
            wd.close()
            if self.watchdog_mode is True:
                raise
            return
        self.watchdog_active = True

    def _install_filter(self, DaqWarning) -> None:
        # DAQmx reports late ticks as warnings from inside the read/write; turn those into exceptions
        # only while streaming, so read() can count them without warnings.catch_warnings per tick
        warnings.filterwarnings("error", category=DaqWarning)
        self._filter = warnings.filters[0]

    def _remove_filter(self) -> None:
        if self._filter is not None:
            try:
                warnings.filters.remove(self._filter)
                warnings._filters_mutated()
            except (ValueError, AttributeError):
                pass
            self._filter = None

    def on_deactivate(self) -> None:
        """Safe value out, let one sample clock pass so it is generated, then stop AI and AO."""
        self._remove_filter()
        try:
            if self._writer is not None:
                self._writer.write_one_sample(self._safe, timeout=self.read_timeout_s)
            if self._reader is not None:
                self._reader.read_one_sample(self._vbuf, timeout=self.read_timeout_s)
        except Exception:
            pass
        for t in (self._ai, self._ao):
            if t is not None:
                try:
                    t.stop()
                except Exception:
                    pass

    def on_shutdown(self) -> None:
        self._remove_filter()
        self._close_all()

    def _close_all(self) -> None:
        if self._wd is not None:
            try:
                self._wd.stop()
            except Exception:
                pass
        for name in ("_ai", "_ao", "_wd"):
            t = getattr(self, name)
            if t is not None:
                try:
                    t.close()
                except Exception:
                    pass
                setattr(self, name, None)
        self._reader = self._writer = None
        self.watchdog_active = False

    def stats(self) -> dict[str, Any]:
        return {"reads": self.n_reads, "writes": self.n_writes, "late_ticks": self.late_ticks,
                "late_warnings": self.late_warnings, "late_errors": self.late_errors,
                "consecutive_late": self.consecutive_late, "last_late_code": self.last_late_code,
                "other_warnings": self.other_warnings, "watchdog": self.watchdog_active}

    # ---- real time -------------------------------------------------------------------------------
    def _late(self, code: int, what: str) -> None:
        self.late_ticks += 1
        self.consecutive_late += 1
        self.last_late_code = code
        if self.consecutive_late >= self.max_late:
            raise DriverFault(f"ni: {self.consecutive_late} late ticks in a row (DAQmx {code}, {what}): the "
                              f"loop cannot keep {self.spec.rate_hz:g} Hz")

    def _daq_exc(self, exc: Exception, what: str) -> None:
        code = getattr(exc, "error_code", None)
        if isinstance(exc, Warning):
            if code in LATE_WARNINGS:
                self.late_warnings += 1
                self._late(code, what)
                return  # the sample is valid
            self.other_warnings += 1
            return
        if code in LATE_ERRORS:
            self.late_errors += 1
            self._late(code, what)
            raise DriverError(f"ni: late {what} (DAQmx {code})")
        raise DriverFault(f"ni: DAQmx error {code} during {what}: {str(exc).strip().splitlines()[0]}")

    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        try:
            self._reader.read_one_sample(self._vbuf, timeout=self.read_timeout_s)
        except Exception as exc:  # DaqError / DaqReadError / DaqWarning (as exception)
            if getattr(exc, "error_code", None) is None:
                raise
            self._daq_exc(exc, "read")
            late = True
        else:
            late = False
        np.subtract(self._vbuf, self._offset_v, out=out)
        np.multiply(out, self._um_per_v, out=out)
        if not late:
            self.consecutive_late = 0

    def write(self, volts: np.ndarray) -> None:
        self.n_writes += 1
        self._wbuf[:] = volts
        try:
            self._writer.write_one_sample(self._wbuf, timeout=self.read_timeout_s)
        except Exception as exc:
            if getattr(exc, "error_code", None) is None:
                raise
            self._daq_exc(exc, "write")
        if self._wd is not None:
            try:
                self._wd.reset_timer()
            except Exception as exc:
                if getattr(exc, "error_code", None) is None:
                    raise
                raise DriverFault(f"ni: watchdog reset failed (DAQmx {exc.error_code}): outputs may have "
                                  f"gone to the safe value") from None
