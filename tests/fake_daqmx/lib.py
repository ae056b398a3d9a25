"""A fake NI-DAQmx C library: a Python object standing in for the ``ctypes.CDLL`` nidaqmx loads.

Where it plugs in: ``nidaqmx._lib.lib_importer`` holds the loaded library wrapped in a
``DaqFunctionImporter``; :func:`install` puts this object there instead. Everything above that seam is
nidaqmx's real code: ``Task``, ``WatchdogTask``, the stream readers/writers and the real
``LibraryInterpreter``, which sets ``argtypes`` on each function and calls it with ctypes objects
(``byref`` pointers, ``create_string_buffer`` buffers, numpy arrays through ``ndpointer``).

What each call checks, as a real CDLL would: the function exists (only real DAQmx names, see
prototypes.py); ``argtypes`` was set and matches NIDAQmx.h's prototype in size and kind; the argument
count; every argument goes through its argtype's ``from_param`` (the conversion ctypes does, so a float
where an int32 is declared fails the same way); ``restype`` is the default int. Then the call runs
against a small behaviour model of the parts the NI driver's safety depends on:

* task names are unique among live tasks (DAQmx -200089), handles die with ClearTask (-200088); a running
  task reserves its channels (another task starting on them, or auto-starting a write: -50103); one
  watchdog timer per device;
* devices by family: PCIe X Series (HWTSP, watchdog on DIO/PFI only: AO expiration states -200662),
  USB X Series (no HWTSP: -200077 on ``CfgSampClkTiming``), a cDAQ controller chassis (HWTSP, AO and DO
  expiration states, expiration cleared only by resetting the chassis);
* a watchdog timer in the device, armed by StartTask, fed by ControlWatchdogTask(RESET_TIMER), expiring
  ``timeout`` seconds of simulated time after the last feed: its expiration states go to the pins, the
  lines stay locked (writes -200678, starting a task on them -201434, RESET_TIMER -200644) until
  ClearExpiration (X Series) or ResetDevice; the timer keeps running when the owning process dies
  (:meth:`FakeDAQmx.kill_process`), stops on StopTask/ClearTask;
* hardware-timed single point on the AI sample clock: an AO task needs a sample written before it starts
  (-200462); a written AO sample reaches the pins at the next clock edge; a read blocks until the next
  edge unless one has passed; late ticks are reported only by the calls that raise them: -209802/-209803
  from WaitForNextSampleClock (always, ``isLate`` set), -209800/-201027 from ReadAnalogF64 and -209801
  from WriteAnalogF64 only when Report Missed Samples is on (off by default), and as +2098xx warnings
  instead when Convert Late Errors To Warnings is on.

Time is simulated: it moves only when a call blocks on a clock edge, when a call has a modelled cost
(StartTask: ``start_cost_s``) or when a test calls :meth:`FakeDAQmx.advance`. Nothing sleeps.

Why a Python object and not a small C library compiled at test time (``cc``/``gcc`` do exist on this CI
image): a compiled library receives raw registers, so an argtype of the wrong kind but the same size (an
int declared where NIDAQmx.h has float64) would pass garbage silently; here each declared argtype is
compared with the header's prototype and each argument goes through that argtype's ``from_param``, which
is the conversion ctypes itself performs, so both mistakes fail loudly. The behaviour model (simulated
time, pins, a watchdog that outlives a killed process) is what the findings depend on, and in Python the
tests can read it (``events``, ``device().ao_pins``) without an inspection API across the C boundary.
What it cannot show: the platform calling convention itself; the simulated-device tier and the rig do.

Modelled, not verified against NI hardware: which error code each family returns for an unsupported
feature (the codes are DAQmx's own, but the choice per situation is this model's), the default of Report
Missed Samples, that the watchdog timer outlives a killed process, and the cDAQ clear-by-reset rule.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from nidaqmx.utils import unflatten_channel_string

from .prototypes import PROTOTYPES, VARARGS, compatible

# DAQmx constants (NIDAQmx.h values)
HWTSP = 12522
ON_DEMAND = 10390
SAMPLE_CLOCK = 10388
VOLTAGE = 10322
LEVEL_HIGH, LEVEL_LOW = 10192, 10214
WDT_RESET_TIMER, WDT_CLEAR_EXPIRATION = 0, 1
ATTR_SAMP_TIMING_TYPE = 0x1347
ATTR_TASK_NAME = 0x1276
ATTR_WD_EXPIRED = 0x21A8
ATTR_DEV_PRODUCT_CATEGORY = 0x29A9
ATTR_DEV_BUS_TYPE = 0x2326
ATTR_DEV_PRODUCT_TYPE = 0x0631
ATTR_DEV_IS_SIMULATED = 0x22CA
ATTR_DEV_CHASSIS = 0x29B7
CAT_X_SERIES, CAT_CDAQ_CHASSIS, CAT_C_MODULE = 15858, 14658, 14659
BUS_PCIE, BUS_USB, BUS_COMPACT_DAQ = 13612, 12586, 14637

E_DUPLICATE_TASK = -200089
E_INVALID_TASK = -200088
E_INVALID_DEVICE = -200220
E_NO_SUCH_CHANNEL = -200170
E_INVALID_ATTRIBUTE_VALUE = -200077
E_OUTPUT_BUFFER_EMPTY = -200462
E_WATCHDOG_NOT_SUPPORTED = -200662
E_WATCHDOG_TIMEOUT_RANGE = -200668
E_CANT_RESET_EXPIRED = -200644
E_WRITE_FAILED_WD_EXPIRED = -200678
E_CONFIG_FAILED_WD_EXPIRED = -201434
E_CHASSIS_WD_EXPIRED = -201478
E_RESOURCE_RESERVED = -50103
E_TIMEOUT = -200474
E_READ_LATE, E_WRITE_LATE, E_WAIT_MISSED, E_WAIT_3_MISSED, E_3_MISSED = -209800, -209801, -209802, -209803, -201027
E_BUFFER_TOO_SMALL = -200228
W_STRING_TRUNCATED = 200026

MESSAGES = {
    E_DUPLICATE_TASK: "Specified task name is already in use by a task that has not been cleared.",
    E_INVALID_TASK: "Task specified is invalid or does not exist.",
    E_INVALID_DEVICE: "Device identifier is invalid.",
    E_NO_SUCH_CHANNEL: "Physical channel specified does not exist on this device.",
    E_INVALID_ATTRIBUTE_VALUE: "Requested value is not a supported value for this property.",
    E_OUTPUT_BUFFER_EMPTY: "Generation cannot be started, because the output buffer is empty.",
    E_WATCHDOG_NOT_SUPPORTED: "Watchdog timer is not supported by this device or these channels.",
    E_WATCHDOG_TIMEOUT_RANGE: "Watchdog timer timeout is out of range and not a special value.",
    E_CANT_RESET_EXPIRED: "Watchdog timer expired. Cannot reset the timer until expiration is cleared.",
    E_WRITE_FAILED_WD_EXPIRED: "Write failed, because the watchdog timer expired.",
    E_CONFIG_FAILED_WD_EXPIRED: "Configuration failed because the watchdog timer has expired.",
    E_CHASSIS_WD_EXPIRED: "The chassis watchdog timer has expired; reset the chassis.",
    E_RESOURCE_RESERVED: "The specified resource is reserved.",
    E_TIMEOUT: "The operation timed out.",
    E_READ_LATE: "DAQmx Read did not complete before the arrival of the next sample clock.",
    E_WRITE_LATE: "DAQmx Write did not complete before the arrival of the next sample clock.",
    E_WAIT_MISSED: "DAQmx Wait for Next Sample Clock detected one or more missed sample clocks.",
    E_WAIT_3_MISSED: "DAQmx Wait for Next Sample Clock detected 3 or more sample clocks since the last call.",
    E_3_MISSED: "Wait For Next Sample Clock or Read detected 3 or more missed sample clocks.",
}


class FakeDAQmxError(AssertionError):
    """A call the real library would have rejected or crashed on (wrong argtypes, argument count ...)."""


# ---- devices -------------------------------------------------------------------------------------------
@dataclass
class Device:
    name: str
    family: str  # "x_series_pcie" | "x_series_usb" | "cdaq"
    product_type: str
    category: int
    bus: int
    hwtsp: bool
    watchdog: bool
    ao_watchdog: bool
    wd_max_timeout_s: float
    clear_needs_reset: bool
    modules: tuple[str, ...] = ()
    n_ai: int = 8
    n_ao: int = 4
    n_lines: int = 8
    # hardware state
    ao_pins: dict[str, float] = field(default_factory=dict)
    do_pins: dict[str, bool | None] = field(default_factory=dict)  # None: undriven (power-up input)
    expired: bool = False
    locked: set[str] = field(default_factory=set)
    wd_armed: bool = False
    wd_timeout: float = 0.0
    wd_last_fed: float = 0.0
    wd_ao: dict[str, float] = field(default_factory=dict)
    wd_do: dict[str, bool] = field(default_factory=dict)
    wd_owner: int | None = None

    def owns(self, dev: str) -> bool:
        return dev.lower() == self.name.lower() or dev.lower() in (m.lower() for m in self.modules)

    def power_up(self) -> None:
        self.ao_pins = {c: 0.0 for c in self.channels("ao")}
        self.do_pins = {c: None for c in self.channels("do")}

    def channels(self, kind: str) -> list[str]:
        mods = self.modules or (self.name,) * 3
        ai_dev, ao_dev, do_dev = (mods + mods[-1:] * 3)[:3]
        if kind == "ai":
            return [f"{ai_dev}/ai{i}" for i in range(self.n_ai)]
        if kind == "ao":
            return [f"{ao_dev}/ao{i}" for i in range(self.n_ao)]
        return [f"{do_dev}/port0/line{i}" for i in range(self.n_lines)]


def x_series_pcie(name: str = "Dev1") -> Device:
    # X Series: the watchdog covers DIO/PFI lines, not AO; timer ≈ 34 s max
    d = Device(name, "x_series_pcie", "PCIe-6363", CAT_X_SERIES, BUS_PCIE, hwtsp=True, watchdog=True,
               ao_watchdog=False, wd_max_timeout_s=34.36, clear_needs_reset=False)
    d.power_up()
    return d


def x_series_usb(name: str = "Dev1") -> Device:
    d = Device(name, "x_series_usb", "USB-6363", CAT_X_SERIES, BUS_USB, hwtsp=False, watchdog=True,
               ao_watchdog=False, wd_max_timeout_s=34.36, clear_needs_reset=False)
    d.power_up()
    return d


def cdaq_chassis(name: str = "cDAQ1") -> Device:
    d = Device(name, "cdaq", "cDAQ-9136", CAT_CDAQ_CHASSIS, BUS_COMPACT_DAQ, hwtsp=True, watchdog=True,
               ao_watchdog=True, wd_max_timeout_s=107.37, clear_needs_reset=True,
               modules=(f"{name}Mod1", f"{name}Mod2", f"{name}Mod3"))
    d.power_up()
    return d


def no_watchdog_pcie(name: str = "Dev1") -> Device:
    d = Device(name, "m_series_pcie", "PCIe-6251", 14643, BUS_PCIE, hwtsp=True, watchdog=False,
               ao_watchdog=False, wd_max_timeout_s=0.0, clear_needs_reset=False)
    d.power_up()
    return d


# ---- tasks ---------------------------------------------------------------------------------------------
@dataclass
class Task:
    handle: int
    name: str
    device: Device | None = None
    kind: str | None = None  # "ai" | "ao" | "do" | "wd"
    chans: list[str] = field(default_factory=list)
    timing: int = ON_DEMAND
    rate: float = 0.0
    clock: str = ""
    running: bool = False
    t_start: float = 0.0
    k_done: int = 0  # the last clock edge a wait/read consumed
    waited: bool = False  # a WaitForNextSampleClock since the last read
    pending: np.ndarray | None = None
    t_written: float = 0.0
    ever_written: bool = False
    report_missed: bool = False
    late_to_warnings: bool = False
    wd_timeout: float = 0.0
    wd_ao: dict[str, float] = field(default_factory=dict)  # expiration states configured on this task
    wd_do: dict[str, bool] = field(default_factory=dict)


# ---- the library ---------------------------------------------------------------------------------------
class FakeFunction:
    """One exported C function: holds argtypes/restype as a ctypes function pointer does."""

    def __init__(self, lib: FakeDAQmx, name: str) -> None:
        self._lib = lib
        self.__name__ = name
        self.argtypes: list[type] | None = None
        self.restype: type = ctypes.c_int

    def __call__(self, *args: Any) -> int:
        return self._lib._call(self, args)


class FakeDAQmx:
    """The fake library (stands in for the CDLL). ``devices``: the devices "NI MAX" would list."""

    start_cost_s = 0.02  # modelled time a StartTask takes (real starts take milliseconds)

    def __init__(self, *devices: Device) -> None:
        self.devices = {d.name.lower(): d for d in (devices or (x_series_pcie(),))}
        self.t = 0.0
        self.tasks: dict[int, Task] = {}
        self._next_handle = 0x1000
        self._functions: dict[str, FakeFunction] = {}
        self.calls: list[tuple[str, tuple]] = []  # (name, decoded args) of every call
        self.events: list[tuple[float, str, Any]] = []  # what happened on the pins / timers
        self._last_error = ""
        self._inject: list[tuple[str, int, str | None, int, bool]] = []
        self.hidden: set[str] = set()  # functions this runtime lacks (an older NI-DAQmx)
        self.ai_input: dict[str, float] = {}  # volts on AI pins; default: loopback of AO k to AI k

    # ---- the CDLL face -------------------------------------------------------------------------------
    def __getattr__(self, name: str) -> FakeFunction:
        if name.startswith("_") or name not in PROTOTYPES or name in self.hidden:
            raise AttributeError(f"function '{name}' not found")  # what ctypes.CDLL says
        fn = self._functions.get(name)
        if fn is None:
            fn = self._functions[name] = FakeFunction(self, name)
        return fn

    def _call(self, fn: FakeFunction, args: tuple) -> int:
        name = fn.__name__
        proto = PROTOTYPES[name]
        fixed = [t for t in proto if t != VARARGS]
        if fn.argtypes is None:
            raise FakeDAQmxError(f"{name} called without argtypes: ctypes would pass Python objects by "
                                 f"default conversion")
        if fn.restype not in (ctypes.c_int, ctypes.c_int32):
            raise FakeDAQmxError(f"{name}: restype {fn.restype} but DAQmx returns int32")
        if len(fn.argtypes) != len(fixed):
            raise FakeDAQmxError(f"{name}: {len(fn.argtypes)} argtypes declared, NIDAQmx.h has {len(fixed)} "
                                 f"fixed parameters")
        for i, (tag, declared) in enumerate(zip(fixed, fn.argtypes, strict=True)):
            if not compatible(tag, declared):
                raise FakeDAQmxError(f"{name}: argument {i + 1} declared {declared!r}, NIDAQmx.h has {tag}")
        variadic = VARARGS in proto
        if len(args) < len(fixed) or (not variadic and len(args) != len(fixed)):
            raise FakeDAQmxError(f"{name}: {len(args)} arguments, NIDAQmx.h has {len(fixed)}"
                                 + (" and more" if variadic else ""))
        decoded = []
        for i, (tag, declared, a) in enumerate(zip(fixed, fn.argtypes, args, strict=False)):
            try:
                declared.from_param(a)  # the conversion ctypes performs; raises on a wrong type
            except Exception as exc:
                raise ctypes.ArgumentError(f"argument {i + 1}: {type(exc).__name__}: {exc}") from None
            decoded.append(_decode(tag, a))
        decoded.extend(args[len(fixed):])
        self.calls.append((name, tuple(decoded)))
        self._settle()
        injected = None
        for j, (fname, code, task_name, times, after) in enumerate(self._inject):
            if fname == name and (task_name is None or self._task_name_of(decoded) == task_name):
                if times <= 1:
                    del self._inject[j]
                else:
                    self._inject[j] = (fname, code, task_name, times - 1, after)
                if not after:
                    return self._err(code, "injected by the test")
                injected = code
                break
        handler = getattr(self, "_" + name[len("DAQmx"):], None)
        if handler is None:
            raise NotImplementedError(f"fake DAQmx: {name} is a real function the model does not implement")
        code = handler(*decoded)
        self._settle()
        if injected is not None and code == 0:
            return injected if injected > 0 else self._err(injected, "injected by the test")
        return code

    def _task_name_of(self, decoded: list) -> str | None:
        if decoded and isinstance(decoded[0], int) and decoded[0] in self.tasks:
            return self.tasks[decoded[0]].name
        return None

    # ---- test controls ---------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Simulated time passes (the process computes, sleeps or hangs) without any DAQmx call."""
        self.t += dt
        self._settle()

    def inject(self, function: str, code: int, task: str | None = None, times: int = 1,
               after: bool = False) -> None:
        """The next ``times`` calls of ``function`` (on the task named ``task``) return ``code``: instead of
        doing anything, or (``after``) once the call did its work and succeeded (a warning with data)."""
        self._inject.append((function, code, task, times, after))

    def kill_process(self) -> None:
        """The process owning every task dies (``kill -9``): DAQmx forgets its tasks, stops nothing; a
        running watchdog timer is in the device and keeps counting."""
        for t in self.tasks.values():
            if t.device is not None and t.device.wd_owner == t.handle:
                t.device.wd_owner = None
        self.tasks.clear()
        self.events.append((self.t, "process_killed", None))

    def device(self, name: str) -> Device:
        return self.devices[name.lower()]

    def task_named(self, name: str) -> Task | None:
        return next((t for t in self.tasks.values() if t.name == name), None)

    def names(self) -> list[str]:
        return [c[0] for c in self.calls]

    # ---- model internals -----------------------------------------------------------------------------
    def _err(self, code: int, detail: str = "") -> int:
        self._last_error = MESSAGES.get(code, f"DAQmx status {code}") + (f"\n{detail}" if detail else "")
        return code

    def _late(self, task: Task, code: int) -> int:
        """A late-tick status: an error, or the matching warning if late errors are converted."""
        if task.late_to_warnings:
            return {E_WAIT_3_MISSED: -E_WAIT_MISSED, E_3_MISSED: -E_READ_LATE}.get(code, -code)
        return self._err(code)

    def _resolve(self, phys: str) -> tuple[Device | None, str]:
        dev = phys.strip("/").split("/")[0]
        for d in self.devices.values():
            if d.owns(dev):
                return d, phys.strip("/")
        return None, phys

    def _edges(self, ai: Task, t: float) -> int:
        """Clock edges of a running HWTSP AI task up to time t (edge k at t_start + k/rate, k >= 1)."""
        return math.floor((t - ai.t_start) * ai.rate + 1e-9)

    def _edge_time(self, ai: Task, k: int) -> float:
        return ai.t_start + k / ai.rate

    def _clock_task(self, task: Task) -> Task | None:
        """The running AI task whose sample clock paces ``task`` (itself for AI)."""
        if task.kind == "ai":
            return task if task.running and task.timing == HWTSP else None
        dev = task.clock.strip("/").split("/")[0]
        for t in self.tasks.values():
            if t.kind == "ai" and t.running and t.timing == HWTSP and t.device is not None and t.device.owns(dev):
                return t
        return None

    def _settle(self) -> None:
        """Bring the hardware to time self.t: AO samples clocked out, watchdog expiry, in time order."""
        for d in self.devices.values():
            if d.wd_armed and not d.expired and self.t - d.wd_last_fed > d.wd_timeout:
                te = d.wd_last_fed + d.wd_timeout
                self._clock_out(te)
                d.expired = True
                d.wd_armed = False
                for ch, v in d.wd_ao.items():
                    d.ao_pins[ch] = v
                for ch, lvl in d.wd_do.items():
                    d.do_pins[ch] = lvl
                d.locked = set(d.wd_ao) | set(d.wd_do)
                self.events.append((te, "wd_expired", d.name))
        self._clock_out(self.t)

    def _clock_out(self, until: float) -> None:
        for t in self.tasks.values():
            if t.kind != "ao" or not t.running or t.timing != HWTSP or t.pending is None:
                continue
            ai = self._clock_task(t)
            if ai is None:
                continue
            k_after_write = self._edges(ai, max(t.t_written, ai.t_start)) + 1
            if self._edge_time(ai, k_after_write) <= until + 1e-12:
                self._set_ao(t, t.pending, self._edge_time(ai, k_after_write))
                t.pending = None

    def _set_ao(self, t: Task, values: np.ndarray, when: float) -> None:
        assert t.device is not None
        for ch, v in zip(t.chans, values, strict=True):
            if ch not in t.device.locked:
                t.device.ao_pins[ch] = float(v)
        self.events.append((when, "ao_pins", tuple(float(v) for v in values)))

    def _task(self, handle: int) -> Task | None:
        return self.tasks.get(handle)

    def _new_task(self, name: str, out: ctypes.c_void_p | None) -> int:
        if name and any(t.name == name for t in self.tasks.values()):
            return self._err(E_DUPLICATE_TASK, f"Task Name: {name}")
        h = self._next_handle
        self._next_handle += 0x10
        self.tasks[h] = Task(h, name or f"_unnamedTask<{h:X}>")
        if out is not None:
            out.value = h
        return 0

    def _add_chans(self, task: Task, kind: str, spec: str) -> int:
        for ch in unflatten_channel_string(spec):
            dev, ch = self._resolve(ch)
            if dev is None:
                return self._err(E_INVALID_DEVICE, f"Device: {ch.split('/')[0]}")
            if ch.lower() not in (c.lower() for c in dev.channels(kind)):
                return self._err(E_NO_SUCH_CHANNEL, f"Physical Channel: {ch}")
            if task.device is not None and task.device is not dev:
                return self._err(E_INVALID_ATTRIBUTE_VALUE, "channels of two devices in one task")
            task.device, task.kind = dev, kind
            task.chans.append(next(c for c in dev.channels(kind) if c.lower() == ch.lower()))
        return 0

    def _write_buf(self, buf: Any, size: int, text: str) -> int:
        data = text.encode()
        if size == 0 or buf is None:
            return len(data) + 1
        n = min(size - 1, len(data))
        ctypes.memmove(buf, data[:n] + b"\0", n + 1)
        return 0 if n == len(data) else W_STRING_TRUNCATED

    # ---- DAQmx functions: system -------------------------------------------------------------------
    def _SetRuntimeEnvironment(self, *_: Any) -> int:
        return 0

    def _GetSystemInfoAttribute(self, attribute: int, value: Any, *rest: Any) -> int:
        _out(value).value = {0x1272: 25, 0x1923: 0, 0x2F22: 0}.get(attribute, 0)
        return 0

    def _GetErrorString(self, code: int, buf: Any, size: int) -> int:
        # warnings +209800..+209802 are the late-tick errors' twins; +209803 is an unrelated warning
        key = -code if code in (209800, 209801, 209802) else code
        return self._write_buf(buf, size, MESSAGES.get(key, f"DAQmx status {code}"))

    def _GetExtendedErrorInfo(self, buf: Any, size: int) -> int:
        return self._write_buf(buf, size, self._last_error)

    def _GetDeviceAttribute(self, name: str, attribute: int, value: Any, *rest: Any) -> int:
        dev, _ = self._resolve(name)
        if dev is None:
            return self._err(E_INVALID_DEVICE, f"Device: {name}")
        if attribute == ATTR_DEV_PRODUCT_TYPE:
            return self._write_buf(value, int(rest[0]) if rest else 0, dev.product_type)
        if attribute == ATTR_DEV_CHASSIS:
            return self._write_buf(value, int(rest[0]) if rest else 0, dev.name if dev.modules else "")
        vals = {ATTR_DEV_PRODUCT_CATEGORY: dev.category, ATTR_DEV_BUS_TYPE: dev.bus, ATTR_DEV_IS_SIMULATED: 0}
        if attribute not in vals:
            raise NotImplementedError(f"fake DAQmx: device attribute 0x{attribute:X}")
        _out(value).value = vals[attribute]
        return 0

    def _ResetDevice(self, name: str) -> int:
        dev, _ = self._resolve(name)
        if dev is None:
            return self._err(E_INVALID_DEVICE, f"Device: {name}")
        for t in self.tasks.values():
            if t.device is dev:
                t.running = False  # DAQmx aborts the device's tasks
        dev.expired, dev.locked, dev.wd_armed, dev.wd_owner = False, set(), False, None
        dev.power_up()
        self.events.append((self.t, "device_reset", dev.name))
        return 0

    # ---- tasks ---------------------------------------------------------------------------------------
    def _CreateTask(self, name: str, out: Any) -> int:
        return self._new_task(name, out)

    def _StartTask(self, h: int) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        if t.running:
            return 0
        if t.kind == "wd":
            d = t.device
            assert d is not None
            if d.expired:
                return self._err(E_CONFIG_FAILED_WD_EXPIRED, f"Device: {d.name}")
            if d.wd_armed:  # one watchdog timer per device
                return self._err(E_RESOURCE_RESERVED, f"Task Name: {t.name}\nDevice: {d.name} (watchdog timer)")
            d.wd_armed, d.wd_timeout, d.wd_last_fed, d.wd_owner = True, t.wd_timeout, self.t, h
            d.wd_ao, d.wd_do = dict(t.wd_ao), dict(t.wd_do)
            t.running = True
            self.events.append((self.t, "wd_armed", d.name))
            return 0
        if t.device is not None and set(t.chans) & t.device.locked:
            return self._err(E_CONFIG_FAILED_WD_EXPIRED, f"Channels: {sorted(set(t.chans) & t.device.locked)}")
        for o in self.tasks.values():
            if o is not t and o.running and set(o.chans) & set(t.chans):
                return self._err(E_RESOURCE_RESERVED, f"Task Name: {t.name}")
        if t.kind == "ao" and t.timing == HWTSP and not t.ever_written:
            return self._err(E_OUTPUT_BUFFER_EMPTY, f"Task Name: {t.name}")
        self.t += self.start_cost_s
        t.running, t.t_start, t.k_done, t.waited = True, self.t, 0, False
        if t.kind == "ao" and t.timing == HWTSP and t.pending is not None:
            t.t_written = self.t
        if t.kind == "ao" and t.timing == ON_DEMAND and t.pending is not None:
            self._set_ao(t, t.pending, self.t)
            t.pending = None
        self.events.append((self.t, "started", t.name))
        return 0

    def _StopTask(self, h: int) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        self._settle()
        if t.kind == "wd" and t.running and t.device is not None and t.device.wd_owner == h:
            t.device.wd_armed, t.device.wd_owner = False, None
            self.events.append((self.t, "wd_disarmed", t.device.name))
        t.running = False
        t.pending = None  # an HWTSP sample not yet clocked out is discarded
        self.events.append((self.t, "stopped", t.name))
        return 0

    def _ClearTask(self, h: int) -> int:
        if h not in self.tasks:
            return self._err(E_INVALID_TASK)
        t = self.tasks[h]
        if t.running or (t.kind == "wd" and t.device is not None and t.device.wd_owner == h):
            self._StopTask(h)  # DAQmx stops a running task before clearing it
        del self.tasks[h]
        return 0

    def _TaskControl(self, h: int, action: int) -> int:
        if h not in self.tasks:
            return self._err(E_INVALID_TASK)
        if action == 6:  # DAQmx_Val_Task_Abort
            return self._StopTask(h)
        return 0

    def _GetTaskAttribute(self, h: int, attribute: int, value: Any, *rest: Any) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        if attribute == ATTR_TASK_NAME:
            return self._write_buf(value, int(rest[0]) if rest else 0, t.name)
        raise NotImplementedError(f"fake DAQmx: task attribute 0x{attribute:X}")

    # ---- channels ------------------------------------------------------------------------------------
    def _CreateAIVoltageChan(self, h: int, phys: str, name: str, term: int, lo: float, hi: float, units: int,
                             scale: str) -> int:
        t = self._task(h)
        return self._err(E_INVALID_TASK) if t is None else self._add_chans(t, "ai", phys)

    def _CreateAOVoltageChan(self, h: int, phys: str, name: str, lo: float, hi: float, units: int,
                             scale: str) -> int:
        t = self._task(h)
        return self._err(E_INVALID_TASK) if t is None else self._add_chans(t, "ao", phys)

    def _CreateDOChan(self, h: int, lines: str, name: str, grouping: int) -> int:
        t = self._task(h)
        return self._err(E_INVALID_TASK) if t is None else self._add_chans(t, "do", lines)

    # ---- timing --------------------------------------------------------------------------------------
    def _CfgSampClkTiming(self, h: int, source: str, rate: float, edge: int, mode: int, n: int) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        if mode == HWTSP and t.device is not None and not t.device.hwtsp:
            return self._err(E_INVALID_ATTRIBUTE_VALUE,
                             f"Property: DAQmx_SampQuant_SampMode\nRequested Value: "
                             f"DAQmx_Val_HWTimedSinglePoint\nDevice: {t.device.name}")
        if mode != HWTSP:
            raise NotImplementedError("fake DAQmx: only hardware-timed single point is modelled")
        t.timing, t.rate, t.clock = HWTSP, rate, source
        return 0

    def _SetTimingAttribute(self, h: int, attribute: int, value: Any, *rest: Any) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        if attribute != ATTR_SAMP_TIMING_TYPE:
            raise NotImplementedError(f"fake DAQmx: timing attribute 0x{attribute:X}")
        v = value.value if isinstance(value, ctypes._SimpleCData) else int(value)
        if v not in (ON_DEMAND, SAMPLE_CLOCK, HWTSP):
            return self._err(E_INVALID_ATTRIBUTE_VALUE)
        if t.running:
            return self._err(-200557, "Property cannot be set while the task is running.")
        t.timing = ON_DEMAND if v == ON_DEMAND else HWTSP
        return 0

    # ---- real time -----------------------------------------------------------------------------------
    def _set_flag(self, h: int, flag: str, value: int) -> int:
        """DAQmxSet<bool attribute>: the task's ``flag`` (a Task field)."""
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        setattr(t, flag, bool(value))
        return 0

    def _get_flag(self, h: int, flag: str, out: Any) -> int:
        """DAQmxGet<bool attribute>: the task's ``flag`` into ``out`` (a bool32 by reference)."""
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        out.value = int(getattr(t, flag))
        return 0

    def _SetRealTimeReportMissedSamp(self, h: int, value: int) -> int:
        return self._set_flag(h, "report_missed", value)

    def _GetRealTimeReportMissedSamp(self, h: int, out: Any) -> int:
        return self._get_flag(h, "report_missed", out)

    def _SetRealTimeConvLateErrorsToWarnings(self, h: int, value: int) -> int:
        return self._set_flag(h, "late_to_warnings", value)

    def _GetRealTimeConvLateErrorsToWarnings(self, h: int, out: Any) -> int:
        return self._get_flag(h, "late_to_warnings", out)

    def _WaitForNextSampleClock(self, h: int, timeout: float, is_late: Any) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        ai = self._clock_task(t)
        if ai is not t:
            return self._err(-200985, "Wait For Next Sample Clock needs a running hardware-timed "
                             "single-point input task.")
        k_now = self._edges(t, self.t)
        passed = k_now - t.k_done  # edges since the last wait/read returned
        nxt = self._edge_time(t, k_now + 1)
        if nxt - self.t > timeout:
            return self._err(E_TIMEOUT)
        self.t = nxt
        t.k_done, t.waited = k_now + 1, True
        late = passed >= 1
        if is_late is not None:
            is_late.value = int(late)
        if not late:
            return 0
        return self._late(t, E_WAIT_3_MISSED if passed >= 3 else E_WAIT_MISSED)

    # ---- read / write --------------------------------------------------------------------------------
    def _ReadAnalogF64(self, h: int, n: int, timeout: float, fill: int, arr: np.ndarray, size: int,
                       read: Any, reserved: Any) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        if t.kind != "ai" or not t.running or t.timing != HWTSP or n != 1:
            raise NotImplementedError("fake DAQmx: only one-sample HWTSP reads of a running AI task")
        if size < len(t.chans):
            return self._err(E_BUFFER_TOO_SMALL)
        k_now = self._edges(t, self.t)
        code = 0
        if t.waited:  # the sample of the edge the wait returned on
            late_by = k_now - t.k_done
            if late_by >= 1 and t.report_missed:
                code = self._late(t, E_READ_LATE)
        else:
            passed = k_now - t.k_done
            if passed == 0:
                nxt = self._edge_time(t, k_now + 1)
                if nxt - self.t > timeout:
                    return self._err(E_TIMEOUT)
                self.t = nxt
                k_now += 1
                self._settle()
            elif t.report_missed:
                code = self._late(t, E_3_MISSED if passed >= 3 else E_READ_LATE)
            t.k_done = k_now
        t.waited = False
        assert t.device is not None
        dev = t.device
        ao = dev.channels("ao")
        for i, ch in enumerate(t.chans):
            arr[i] = self.ai_input.get(ch, dev.ao_pins.get(ao[i], 0.0) if i < len(ao) else 0.0)
        if read is not None:
            read.value = 1
        return code

    def _write_out(self, t: Task, data: np.ndarray, auto_start: int) -> int:
        d = t.device
        assert d is not None
        if set(t.chans) & d.locked:
            return self._err(E_WRITE_FAILED_WD_EXPIRED, f"Task Name: {t.name}")
        if t.kind == "do":
            if not t.running and not auto_start:
                raise NotImplementedError("fake DAQmx: DO writes to a stopped task without auto start")
            if not t.running:  # auto start: reserved for the write, released after it
                for o in self.tasks.values():
                    if o is not t and o.running and set(o.chans) & set(t.chans):
                        return self._err(E_RESOURCE_RESERVED, f"Task Name: {t.name}")
            for ch, v in zip(t.chans, data, strict=True):
                d.do_pins[ch] = bool(v)
            self.events.append((self.t, "do_pins", tuple(bool(v) for v in data)))
            return 0
        t.ever_written = True
        if t.timing == ON_DEMAND:
            if t.running or auto_start:
                self._set_ao(t, data, self.t)
            else:
                t.pending = data.copy()
            return 0
        code = 0
        ai = self._clock_task(t)
        if t.running and ai is not None and t.report_missed:
            if self._edges(ai, self.t) > ai.k_done:  # an edge passed since this tick's read
                code = self._late(t, E_WRITE_LATE)
        t.pending, t.t_written = data.copy(), self.t
        return code

    def _WriteAnalogF64(self, h: int, n: int, auto_start: int, timeout: float, layout: int, arr: np.ndarray,
                        written: Any, reserved: Any) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        if n != 1 or arr is None or arr.size != len(t.chans):
            raise NotImplementedError("fake DAQmx: only one-sample writes with one value per channel")
        code = self._write_out(t, np.array(arr, dtype=np.float64), auto_start)
        if written is not None:
            written.value = 1 if code >= 0 or code in (E_WRITE_LATE,) else 0
        return code

    def _WriteDigitalLines(self, h: int, n: int, auto_start: int, timeout: float, layout: int, arr: np.ndarray,
                           written: Any, reserved: Any) -> int:
        t = self._task(h)
        if t is None:
            return self._err(E_INVALID_TASK)
        code = self._write_out(t, np.array(arr, dtype=bool), auto_start)
        if written is not None:
            written.value = 1 if code >= 0 else 0
        return code

    # ---- watchdog ------------------------------------------------------------------------------------
    def _CreateWatchdogTimerTaskEx(self, device: str, name: str, out: Any, timeout: float) -> int:
        dev, _ = self._resolve(device)
        if dev is None:
            return self._err(E_INVALID_DEVICE, f"Device: {device}")
        if not dev.watchdog:
            return self._err(E_WATCHDOG_NOT_SUPPORTED, f"Device: {device}")
        if not (0 < timeout <= dev.wd_max_timeout_s or timeout == -1):
            return self._err(E_WATCHDOG_TIMEOUT_RANGE, f"Requested Value: {timeout}\nDevice: {device}")
        code = self._new_task(name, out)
        if code == 0:
            t = self.tasks[out.value]
            t.device, t.kind, t.wd_timeout = dev, "wd", timeout
        return code

    def _wd_task(self, h: int) -> Task | None:
        t = self._task(h)
        return t if t is not None and t.kind == "wd" else None

    def _CfgWatchdogAOExpirStates(self, h: int, names: str, states: np.ndarray, types: np.ndarray, n: int) -> int:
        t = self._wd_task(h)
        if t is None:
            return self._err(-200635)
        assert t.device is not None
        if not t.device.ao_watchdog:
            return self._err(E_WATCHDOG_NOT_SUPPORTED, "Channel type: analog output")
        chans = unflatten_channel_string(names)
        if len(chans) != n or len(states) != n or any(int(x) != VOLTAGE for x in types):
            return self._err(E_INVALID_ATTRIBUTE_VALUE)
        for ch, v in zip(chans, states, strict=True):
            dev, ch = self._resolve(ch)
            if dev is not t.device or ch not in dev.channels("ao"):
                return self._err(E_NO_SUCH_CHANNEL, f"Physical Channel: {ch}")
            t.wd_ao[ch] = float(v)
        return 0

    def _CfgWatchdogDOExpirStates(self, h: int, names: str, states: np.ndarray, n: int) -> int:
        t = self._wd_task(h)
        if t is None:
            return self._err(-200635)
        assert t.device is not None
        chans = unflatten_channel_string(names)
        if len(chans) != n or len(states) != n:
            return self._err(E_INVALID_ATTRIBUTE_VALUE)
        for ch, s in zip(chans, states, strict=True):
            dev, ch = self._resolve(ch)
            if dev is not t.device or ch not in dev.channels("do"):
                return self._err(E_NO_SUCH_CHANNEL, f"Physical Channel: {ch}")
            if int(s) not in (LEVEL_HIGH, LEVEL_LOW):
                return self._err(E_INVALID_ATTRIBUTE_VALUE)
            t.wd_do[ch] = int(s) == LEVEL_HIGH
        return 0

    def _ControlWatchdogTask(self, h: int, action: int) -> int:
        t = self._wd_task(h)
        if t is None:
            return self._err(-200635)
        d = t.device
        assert d is not None
        if action == WDT_RESET_TIMER:
            if d.expired:
                return self._err(E_CANT_RESET_EXPIRED, f"Device: {d.name}")
            if d.wd_armed and d.wd_owner == h:
                d.wd_last_fed = self.t
                self.events.append((self.t, "wd_fed", d.name))
            return 0
        if action == WDT_CLEAR_EXPIRATION:
            if d.clear_needs_reset and d.expired:
                return self._err(E_CHASSIS_WD_EXPIRED, f"Device: {d.name}")
            d.expired, d.locked = False, set()
            self.events.append((self.t, "wd_cleared", d.name))
            return 0
        return self._err(E_INVALID_ATTRIBUTE_VALUE)

    def _GetWatchdogAttribute(self, h: int, lines: str, attribute: int, value: Any, *rest: Any) -> int:
        t = self._wd_task(h)
        if t is None:
            return self._err(-200635)
        if attribute != ATTR_WD_EXPIRED:
            raise NotImplementedError(f"fake DAQmx: watchdog attribute 0x{attribute:X}")
        assert t.device is not None
        _out(value).value = int(t.device.expired)
        return 0


def _out(p: Any) -> Any:
    """The object a ``byref(x)`` argument points to."""
    return getattr(p, "_obj", p)


def _decode(tag: str, a: Any) -> Any:
    """The Python value of argument ``a`` of C type ``tag`` (after ctypes accepted it)."""
    if tag == "TaskHandle":
        v = a.value if isinstance(a, ctypes.c_void_p) else a
        return int(v or 0)
    if tag == "const char[]":
        if a is None:
            return ""
        if isinstance(a, ctypes.c_char_p):
            return (a.value or b"").decode()
        return a.decode() if isinstance(a, bytes) else str(a)
    if tag == "char[]":
        return a  # the caller's buffer, written in place
    if tag in ("int32", "uInt32", "uInt64", "bool32"):
        return int(a.value if isinstance(a, ctypes._SimpleCData) else a)
    if tag == "float64":
        return float(a.value if isinstance(a, ctypes._SimpleCData) else a)
    if tag.endswith("*"):
        return None if a is None else _out(a)
    return a  # arrays: the numpy array itself


@contextmanager
def install(lib: FakeDAQmx) -> Iterator[FakeDAQmx]:
    """Put ``lib`` behind nidaqmx's library loader for the duration (real LibraryInterpreter above it)."""
    import nidaqmx._lib as nlib
    from nidaqmx._lib import DaqFunctionImporter

    imp = nlib.lib_importer
    saved = (imp._windll, imp._cdll, imp._encoding)
    imp._windll = imp._cdll = DaqFunctionImporter(lib)
    imp._encoding = "utf-8"
    try:
        yield lib
    finally:
        imp._windll, imp._cdll, imp._encoding = saved
