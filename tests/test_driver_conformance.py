"""Every driver runs the conformance suite (tests/driver_conformance.py): the simulated stage, the binary
serial driver and the text serial driver over the in-memory transport (simulated time: no pty, no sleep),
the Modbus driver against a real pymodbus server on loopback (its back-off on a simulated clock), and a
third-party driver written only against pzctl.hw's public API. (The NI driver's adaptation is issue 17's.)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from driver_conformance import DriverConformance, Harness
from memory_transport import AsciiFrontEnd, BinaryFrontEnd, MemoryTransport, SimClock
from pzctl.hw.base import DeviceInfo, Driver, DriverSpec
from pzctl.hw.serial_ascii import AsciiSerialDriver
from pzctl.hw.serial_driver import SerialDriver
from pzctl.hw.sim_driver import SimDriver

from pzctl.validate import PLAIN

REPO = Path(__file__).resolve().parents[1]


def plant(u: np.ndarray) -> np.ndarray:
    return 10.0 * np.asarray(u) + np.array([0.0, 1.0, 2.0])


# ---- the simulated stage ---------------------------------------------------------------------------------
class SimHarness(Harness):
    can_break = False  # nothing between the driver and the stage can fail
    can_refuse = False

    def options(self) -> dict[str, Any]:
        return {"stage_config": str(REPO / "config" / "xyz200m-sim.yaml"), "seed": 3}

    def driver(self) -> Driver:
        return SimDriver()


class TestSimDriver(DriverConformance):
    harness_class = SimHarness


# ---- the serial drivers over the in-memory transport ------------------------------------------------------
class MemHarness(Harness):
    """A driver whose transport is a MemoryTransport to ``device()``, on the transport's simulated clock."""

    driver_class: ClassVar[type[Driver]]

    def device(self) -> Any:
        raise NotImplementedError

    def __init__(self) -> None:
        self.clock = SimClock()
        self.dev = self.device()
        self.tr = MemoryTransport(self.dev, self.clock)

    def driver(self) -> Driver:
        d = self.driver_class()
        d.clock = self.clock
        d.make_transport = lambda o: self.tr  # type: ignore[attr-defined]
        return d

    def measured(self) -> np.ndarray:
        return np.asarray(self.dev.u)

    def refuse(self) -> None:
        self.tr.refuse_open = True

    def wait(self, seconds: float) -> None:
        self.clock.advance(seconds)


class SerialMemHarness(MemHarness):
    driver_class = SerialDriver
    can_reconnect = True

    def device(self) -> BinaryFrontEnd:
        return BinaryFrontEnd(plant, 3, v_min=(-1.0,) * 3, v_max=(11.0,) * 3)

    def options(self) -> dict[str, Any]:
        return {"port": "mem://frontend", "timeout_s": 0.02, "handshake_timeout_s": 0.05}

    def break_device(self) -> None:
        self.dev.script.extend(["silent"] * 10_000)

    def lose(self) -> None:
        self.tr.disappear()

    def restore(self) -> None:
        self.tr.reappear()


class TestSerialDriver(DriverConformance):
    harness_class = SerialMemHarness


class AsciiMemHarness(MemHarness):
    driver_class = AsciiSerialDriver

    def device(self) -> AsciiFrontEnd:
        return AsciiFrontEnd(plant, self.axes)

    def options(self) -> dict[str, Any]:
        return {"port": "mem://ascii", "timeout_s": 0.05}

    def break_device(self) -> None:
        self.dev.mute = 10**9


class TestAsciiSerialDriver(DriverConformance):
    harness_class = AsciiMemHarness


# ---- Modbus TCP, a real server on loopback ---------------------------------------------------------------
class ModbusHarness(Harness):
    can_reconnect = True
    REGS: ClassVar[dict[str, Any]] = {"setpoint": {"address": 0}, "position": {"table": "input", "address": 0}}

    def __init__(self) -> None:
        pytest.importorskip("pymodbus")
        from pzctl.hw.modbus_map import parse_map
        from pzctl.sim.modbus_device import ModbusDeviceEmulator

        self.clock = SimClock()
        self.emu = ModbusDeviceEmulator(plant, parse_map(self.REGS, "r", 3), v_safe=self.safe).start()
        self.port = self.emu.port

    def options(self) -> dict[str, Any]:
        return {"host": "127.0.0.1", "port": self.port, "registers": self.REGS, "timeout_s": 0.2}

    def driver(self) -> Driver:
        from pzctl.hw.modbus_driver import ModbusDriver

        d = ModbusDriver()
        d.clock = self.clock
        return d

    def measured(self) -> np.ndarray:
        return self.emu.u

    def break_device(self) -> None:
        self.emu.fail_next(10**9)

    def refuse(self) -> None:
        self.emu.stop()

    def lose(self) -> None:
        self.emu.go_away()

    def restore(self) -> None:
        self.emu.come_back()

    def wait(self, seconds: float) -> None:
        self.clock.advance(seconds)

    def close(self) -> None:
        self.emu.stop()


class TestModbusDriver(DriverConformance):
    harness_class = ModbusHarness


# ---- a third-party driver, written against the public API only -------------------------------------------
@dataclass(frozen=True)
class EchoOptions:
    gain: float = 2.0


class EchoDriver(Driver):
    """What a plugin author writes: typed options, the hooks, read/write."""

    options: EchoOptions

    @classmethod
    def check_options(cls, options: Any, path: str, n_axes: int) -> EchoOptions:
        o = PLAIN.mapping(options, path, ("gain",), none_is_empty=False)
        return EchoOptions(gain=PLAIN.num(o, "gain", path, EchoOptions.gain, lo=0, lo_open=True))

    def on_configure(self, spec: DriverSpec, options: EchoOptions) -> None:
        self.u = np.array(spec.safe_volts, dtype=float)
        self.n_reads = self.n_writes = 0

    def on_activate(self) -> DeviceInfo:
        assert self.spec is not None
        return DeviceInfo(identity="echo", axes=self.spec.axes, paced=False)

    def on_deactivate(self) -> None:
        assert self.spec is not None
        self.u[:] = self.spec.safe_volts

    def read(self, out: np.ndarray) -> None:
        self.n_reads += 1
        out[:] = self.options.gain * self.u

    def write(self, volts: np.ndarray) -> None:
        self.n_writes += 1
        self.u[:] = volts

    def stats(self) -> dict[str, Any]:
        return {"reads": self.n_reads, "writes": self.n_writes}


class EchoHarness(Harness):
    can_break = False
    can_refuse = False

    def __init__(self) -> None:
        self.d: EchoDriver | None = None

    def options(self) -> dict[str, Any]:
        return {"gain": 3.0}

    def driver(self) -> Driver:
        self.d = EchoDriver()
        return self.d

    def measured(self) -> np.ndarray | None:
        return None if self.d is None else self.d.u


class TestThirdPartyDriver(DriverConformance):
    harness_class = EchoHarness
