"""AsciiSerialDriver over real pty pairs: against the ASCII emulator, and PyMeasure-style against a scripted
list of (command, response) pairs that must all be consumed, in order, with nothing else sent."""

from __future__ import annotations

import time

import numpy as np
import pytest

pytest.importorskip("serial")

from memory_transport import LineDevice, MemoryTransport
from pzctl.hw.base import DriverError, DriverFault, DriverSpec, DriverState
from pzctl.hw.serial_ascii import AsciiSerialDriver
from pzctl.sim.serial_device import SerialDeviceEmulator

from pzctl.errors import ConfigError

AXES = ("x", "y", "z")
SAFE = (0.0, 0.0, 0.0)


def plant(u):
    return 10.0 * u


def spec(port, **opts):
    return DriverSpec(axes=AXES, rate_hz=100.0, v_min=(0.0,) * 3, v_max=(10.0,) * 3, safe_volts=SAFE,
                      options={"port": port, "timeout_s": 1.0, **opts})


def mem_driver(pairs, **opts):
    """The driver over an in-memory transport whose device answers exactly ``pairs`` (command, reply) in order."""
    dev = LineDevice(pairs)
    tr = MemoryTransport(dev)
    d = AsciiSerialDriver()
    d.clock = tr.sim
    d.make_transport = lambda o: tr
    d.configure(spec("mem://scripted", **opts))
    return d, dev, tr


def test_scripted_pairs_are_all_consumed_in_order():
    opts = {"axis_ids": ["A", "B", "C"], "terminator": "\n",
            "commands": {"write": "MOV {axis} {volts:.3f}", "read": "POS? {axis}", "identify": "*IDN?",
                         "error_query": "ERR?", "stop": "HLT"}}
    pairs = [("*IDN?", "ACME PZ-3 fw 2.1"), ("ERR?", "0"),
             ("MOV A 0.000", None), ("MOV B 0.000", None), ("MOV C 0.000", None),
             ("POS? A", "1.500"), ("POS? B", "-2.25"), ("POS? C", "POS C = 7e1"),
             ("MOV A 1.000", None), ("MOV B 2.500", None), ("MOV C 9.999", None),
             ("MOV A 0.000", None), ("MOV B 0.000", None), ("MOV C 0.000", None), ("HLT", None)]
    d, dev, tr = mem_driver(pairs, **opts)
    info = d.activate()
    assert info.identity == "ACME PZ-3 fw 2.1"
    out = np.zeros(3)
    d.read(out)
    np.testing.assert_allclose(out, [1.5, -2.25, 70.0])
    d.write(np.array([1.0, 2.5, 9.999]))
    d.shutdown()
    assert list(dev.pairs) == [], f"not consumed: {dev.pairs}"
    assert dev.unexpected == []
    assert not tr.is_open and tr.closes == 1


def test_a_device_that_does_not_answer_is_counted_then_faults():
    d, dev, tr = mem_driver([("POS", "1 2 3")], timeout_s=0.05, max_consecutive_errors=2,
                            commands={"identify": None, "error_query": None, "read": None, "read_all": "POS",
                                      "write": None, "write_all": "SET {v0} {v1} {v2}"})
    d.activate()
    out = np.zeros(3)
    d.read(out)
    np.testing.assert_allclose(out, [1, 2, 3])
    t0 = tr.sim()
    with pytest.raises(DriverError) as ei:
        d.read(out)
    assert not isinstance(ei.value, DriverFault)
    assert tr.sim() - t0 == pytest.approx(0.05)  # it waited its timeout, no longer
    with pytest.raises(DriverFault, match="2 failed ticks in a row"):
        d.read(out)
    assert d.stats()["timeouts"] == 2
    d.fault("no answer")
    assert d.state is DriverState.FAULT
    d.reset()
    assert dev.unexpected[:1] == ["SET 0.0 0.0 0.0"]


def test_a_device_reporting_an_error_on_connect_is_refused_and_closed():
    d, _dev, tr = mem_driver([("*IDN?", "X"), ("ERR?", "-113")])
    with pytest.raises(DriverFault, match="reports error b'-113' on connect"):
        d.activate()
    assert d.state is DriverState.FAULT and not tr.is_open


def test_against_the_ascii_emulator_tracks_the_plant():
    emu = SerialDeviceEmulator(plant, 3, v_min=[0] * 3, v_max=[10] * 3, v_safe=SAFE, dialect="ascii",
                               axis_ids=["1", "2", "3"], name="pzctl ascii sim").start()
    try:
        d = AsciiSerialDriver()
        d.configure(spec(emu.path, axis_ids=["1", "2", "3"]))
        assert d.activate().identity == "pzctl ascii sim"
        out = np.zeros(3)
        for k in range(20):
            u = np.array([1.0, 2.0, 0.25 * k])
            d.write(u)
            d.read(out)
            np.testing.assert_allclose(out, plant(u), atol=1e-5)
        d.shutdown()
        # the STOP line is fire-and-forget: give the emulator's thread (on a loaded machine) time to read it
        deadline = time.monotonic() + 10.0
        while emu.stops < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.stops == 1
        np.testing.assert_array_equal(emu.u, SAFE)
        assert "POS? 1" in emu.commands and "SVA 3 4.750000" in emu.commands
    finally:
        emu.stop()


def test_ascii_emulator_with_read_all_and_write_all():
    emu = SerialDeviceEmulator(plant, 3, v_min=[0] * 3, v_max=[10] * 3, v_safe=SAFE, dialect="ascii").start()
    try:
        d = AsciiSerialDriver()
        d.configure(spec(emu.path, axis_ids=["1", "2", "3"],
                         commands={"read": None, "read_all": "POS?", "write": None,
                                   "write_all": "SVA {v0:.4f} {v1:.4f} {v2:.4f}"}))
        d.activate()
        out = np.zeros(3)
        d.write(np.array([3.0, 2.0, 1.0]))
        d.read(out)
        np.testing.assert_allclose(out, [30.0, 20.0, 10.0], atol=1e-4)
        d.shutdown()
    finally:
        emu.stop()


@pytest.mark.parametrize(("commands", "path"), [
    ({"write": "SVA {axis} {volt}"}, "driver.options.commands.write"),
    ({"read": "POS? {axis} {volts}"}, "driver.options.commands.read"),
    ({"write": None, "write_all": "SVA {v0} {v3}"}, "driver.options.commands.write_all"),
    ({"write": None}, "driver.options.commands.write"),
    ({"pos": "POS?"}, "driver.options.commands.pos"),
    ({"identify": 5}, "driver.options.commands.identify"),
])
def test_bad_templates_are_config_errors(commands, path):
    with pytest.raises(ConfigError) as ei:
        AsciiSerialDriver.check_options({"port": "/dev/x", "commands": commands}, "driver.options", 3)
    assert ei.value.path == path
