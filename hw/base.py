"""The driver interface: a small ABC with an explicit lifecycle (after ros2_control's hardware components).

Lifecycle::

    UNCONFIGURED --configure()--> INACTIVE --activate()--> ACTIVE
         ^                           |  ^                    |
         |                           |  +---deactivate()-----+
         +------ shutdown() <--------+
    any state --(error)--> FAULT --reset()--> UNCONFIGURED

`configure` parses and checks the driver's own options and opens nothing that moves the stage;
`activate` opens the transport, checks the device identity/limits and leaves the outputs at the safe
value; `deactivate` puts the outputs at the safe value and stops streaming; `shutdown` releases everything.

The real-time pair is :meth:`Driver.read` and :meth:`Driver.write`. They are called once per tick, in
that order, from the loop process: they must not allocate, log or take locks that can block, and they
report trouble by raising :class:`DriverError` (a recoverable, counted event such as one bad frame) or
:class:`DriverFault` (the loop must go to the safe state). A driver whose device owns a sample clock sets
``paced = True``: its ``read`` blocks until the next sample and so paces the loop (hardware pacing).
"""

from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

import numpy as np

from pzctl.errors import ConfigError, PzctlError

ENTRY_POINT_GROUP = "pzctl.drivers"


class DriverState(enum.Enum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"
    FAULT = "fault"


class DriverError(PzctlError, RuntimeError):
    """A recoverable I/O problem in one tick (bad CRC, one timeout): counted, the tick is skipped.

    A :class:`~pzctl.errors.PzctlError`, so the CLI shows it as one line (exit 1); still a RuntimeError
    for callers that caught it as one.
    """


class DriverFault(DriverError):
    """The device can no longer be driven (gone, too many errors): the loop must fault and go safe."""


@dataclass(frozen=True)
class DriverSpec:
    """What the daemon tells a driver at configure time. Immutable.

    axes: axis names in loop order, e.g. ("x", "y", "z").
    rate_hz: the loop rate; a paced driver programs its sample clock to it.
    v_min, v_max: amplifier input limits per axis [V]; a driver may refuse a device with narrower ones.
    safe_volts: the value the outputs go to when deactivated or faulted [V].
    options: the driver's own config section (already a plain mapping).
    config_path: key path of that section, for error messages (e.g. "driver.options").
    """

    axes: tuple[str, ...]
    rate_hz: float
    v_min: tuple[float, ...]
    v_max: tuple[float, ...]
    safe_volts: tuple[float, ...]
    options: Mapping[str, Any] = field(default_factory=dict)
    config_path: str = "driver.options"

    @property
    def n_axes(self) -> int:
        return len(self.axes)


@dataclass(frozen=True)
class DeviceInfo:
    """What a driver learned on activation (identity string, limits the device reports)."""

    identity: str
    axes: tuple[str, ...]
    paced: bool
    rate_hz: float | None = None
    v_min: tuple[float, ...] | None = None
    v_max: tuple[float, ...] | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)


class Driver(ABC):
    """Base class of all drivers. Subclasses implement the ``on_*`` hooks plus ``read``/``write``."""

    #: True when read() blocks on the device's sample clock (hardware pacing).
    paced: bool = False

    def __init__(self) -> None:
        self.state = DriverState.UNCONFIGURED
        self.spec: DriverSpec | None = None
        self.info: DeviceInfo | None = None
        self.fault_reason: str | None = None

    # ---- configuration checking (no I/O) ---------------------------------------------------------
    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> None:
        """Raise ConfigError naming the key path if the driver's options are unusable. No I/O.

        Called by ``pzctl config check`` and before anything touches hardware. Override it.
        """
        if not isinstance(options, Mapping):
            raise ConfigError(path, options, "a mapping of driver options")

    # ---- lifecycle ---------------------------------------------------------------------------------
    def configure(self, spec: DriverSpec) -> None:
        self._expect(DriverState.UNCONFIGURED, "configure")
        type(self).check_options(spec.options, spec.config_path, spec.n_axes)
        self._guard(self.on_configure, spec)
        self.spec = spec
        self.state = DriverState.INACTIVE

    def activate(self) -> DeviceInfo:
        self._expect(DriverState.INACTIVE, "activate")
        self.info = self._guard(self.on_activate)
        self.state = DriverState.ACTIVE
        return self.info

    def deactivate(self) -> None:
        if self.state is DriverState.ACTIVE:
            self._guard(self.on_deactivate)
            self.state = DriverState.INACTIVE

    def shutdown(self) -> None:
        if self.state is DriverState.FINALIZED:
            return
        try:
            if self.state is DriverState.ACTIVE:
                self.on_deactivate()
        finally:
            try:
                self.on_shutdown()
            finally:
                self.state = DriverState.FINALIZED

    def fault(self, reason: str) -> None:
        """Enter FAULT: try to put outputs at the safe value, remember why."""
        self.fault_reason = reason
        try:
            self.on_error(reason)
        finally:
            self.state = DriverState.FAULT

    def reset(self) -> None:
        """Leave FAULT for UNCONFIGURED, releasing the transport; the daemon reconfigures from scratch."""
        if self.state is DriverState.FAULT:
            try:
                self.on_shutdown()
            finally:
                self.state = DriverState.UNCONFIGURED
                self.fault_reason = None

    # ---- hooks -------------------------------------------------------------------------------------
    def on_configure(self, spec: DriverSpec) -> None:  # noqa: B027 - optional hook
        """Parse options; open nothing that can move the stage."""

    @abstractmethod
    def on_activate(self) -> DeviceInfo:
        """Open the transport, identify the device, set outputs to the safe value."""

    @abstractmethod
    def on_deactivate(self) -> None:
        """Outputs to the safe value, stop streaming; keep the transport if cheap to reopen."""

    def on_shutdown(self) -> None:  # noqa: B027 - optional hook
        """Release the transport and every OS resource."""

    def on_error(self, reason: str) -> None:
        """Best effort: outputs to the safe value. Must not raise."""
        try:
            self.on_deactivate()
        except Exception:  # already faulting: nothing better to do
            pass

    # ---- real time ---------------------------------------------------------------------------------
    @abstractmethod
    def read(self, out: np.ndarray) -> None:
        """Fill ``out`` (float64, one entry per axis) with the measured positions [µm]."""

    @abstractmethod
    def write(self, volts: np.ndarray) -> None:
        """Apply ``volts`` (float64, one per axis, already limited by the loop) to the amplifier inputs."""

    def stats(self) -> dict[str, Any]:
        """Counters for status (late ticks, CRC errors, reconnects ...). Not real time."""
        return {}

    # ---- helpers -----------------------------------------------------------------------------------
    def _expect(self, state: DriverState, action: str) -> None:
        if self.state is not state:
            raise DriverError(f"{type(self).__name__}.{action}() in state {self.state.value}")

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except Exception as exc:
            self.fault(f"{type(exc).__name__}: {exc}")
            if isinstance(exc, PzctlError):
                raise
            # a transport's own exception (OSError, SerialException, a pymodbus or nidaqmx error) becomes a
            # DriverFault naming the driver and the step, so callers handle one family and users read one line
            step = getattr(fn, "__name__", "lifecycle").removeprefix("on_")
            raise DriverFault(f"{type(self).__name__}.{step}(): {type(exc).__name__}: {exc}") from exc


def available_drivers() -> dict[str, Any]:
    """Entry points registered under ``pzctl.drivers``, by name (not loaded)."""
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def load_driver(name: str) -> type[Driver]:
    """The driver class registered as ``name``; a clear error lists what is available."""
    eps = available_drivers()
    if name not in eps:
        raise ConfigError("driver.name", name, "one of " + ", ".join(sorted(eps)) if eps else "a driver")
    cls = eps[name].load()
    if not (isinstance(cls, type) and issubclass(cls, Driver)):
        raise ConfigError("driver.name", name, f"an entry point to a pzctl.hw.Driver subclass, got {cls!r}")
    return cls
