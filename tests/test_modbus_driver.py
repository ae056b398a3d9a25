"""ModbusDriver against a real pymodbus TCP server on 127.0.0.1 (ephemeral port) whose registers the plant
drives (pzctl.sim.modbus_device), plus the register map's parsing, codec and batching plan."""

from __future__ import annotations

import contextlib
import time

import numpy as np
import pytest

pytest.importorskip("pymodbus")

from driver_conformance import run_ticks
from emulators import sim_serve
from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes
from pzctl.hw.base import DriverError, DriverFault, DriverSpec, DriverState
from pzctl.hw.modbus_driver import ModbusDriver
from pzctl.hw.modbus_map import decode_raw, encode_raw, load_map, parse_map
from pzctl.sim.modbus_device import ModbusDeviceEmulator

from pzctl.errors import ConfigError

AXES = ("x", "y", "z")
SAFE = (0.0, 0.0, 5.0)
INPUT_MAP = {"setpoint": {"address": 0}, "position": {"table": "input", "address": 0}}
HOLDING_MAP = {"setpoint": {"address": 0}, "position": {"table": "holding", "address": 100}}


def plant(u):
    return 10.0 * np.asarray(u) + np.array([0.0, 1.0, 2.0])


def start_emu(regs, **kw):
    return ModbusDeviceEmulator(plant, parse_map(regs, "r", 3), v_safe=SAFE, **kw).start()


@contextlib.contextmanager
def emulator(regs, **kw):
    """:func:`start_emu`, stopped when the block ends."""
    emu = start_emu(regs, **kw)
    try:
        yield emu
    finally:
        emu.stop()


def make_driver(port, regs, **opts):
    d = ModbusDriver()
    d.configure(DriverSpec(axes=AXES, rate_hz=500.0, v_min=(0.0,) * 3, v_max=(10.0,) * 3, safe_volts=SAFE,
                           options={"host": "127.0.0.1", "port": port, "registers": regs, "timeout_s": 0.5,
                                    **opts}))
    return d


def ticks(d, n, u=(1.0, 2.0, 3.0)):
    return run_ticks(d, n, u)


# ---- register map -------------------------------------------------------------------------------------
@pytest.mark.parametrize("word_order", ["big", "little"])
@pytest.mark.parametrize(("type_", "dt", "value"), [
    ("float32", "FLOAT32", -12.375), ("int32", "INT32", -123456), ("uint32", "UINT32", 3_000_000_000),
    ("int16", "INT16", -1234), ("uint16", "UINT16", 54321),
])
def test_codec_agrees_with_pymodbus(word_order, type_, dt, value):
    regs = encode_raw(type_, word_order, value)
    ref = ModbusTcpClient.convert_to_registers(value, getattr(ModbusTcpClient.DATATYPE, dt),
                                               word_order=word_order)
    assert list(regs) == list(ref)
    assert decode_raw(type_, word_order, regs) == pytest.approx(value)


def test_batching_plan():
    m = parse_map(INPUT_MAP, "r", 3)
    assert [(r.start, r.count) for r in m.write_runs()] == [(0, 6)]
    assert [(r.start, r.count) for r in m.read_runs()] == [(0, 6)]
    assert not m.fc23_possible()
    assert parse_map(HOLDING_MAP, "r", 3).fc23_possible()
    spread = parse_map({"setpoint": {"addresses": [0, 2, 40]},
                        "position": {"addresses": [10, 14, 300], "type": "int16"}, "max_read_gap": 4}, "r", 3)
    assert [(r.start, r.count) for r in spread.write_runs()] == [(0, 4), (40, 2)]
    assert [(r.start, r.count) for r in spread.read_runs()] == [(10, 5), (300, 1)]
    assert spread.read_runs()[0].axes == ((0, 0), (1, 4))


@pytest.mark.parametrize(("regs", "path"), [
    ({"position": {"address": 0}}, "driver.options.registers.setpoint"),
    ({"setpoint": {"address": 0, "type": "float64"}, "position": {"address": 0}},
     "driver.options.registers.setpoint.type"),
    ({"setpoint": {"address": 65534}, "position": {"address": 0}}, "driver.options.registers.setpoint.address"),
    ({"setpoint": {"addresses": [0, 1, 4]}, "position": {"address": 0}},
     "driver.options.registers.setpoint.addresses[1]"),
    ({"setpoint": {"address": 0}, "position": {"addresses": [0, 2, -1]}},
     "driver.options.registers.position.addresses[2]"),
    ({"setpoint": {"address": 0}, "position": {"table": "holding", "address": 4}},
     "driver.options.registers.position.address"),
    ({"setpoint": {"address": 0, "table": "input"}, "position": {"address": 0}},
     "driver.options.registers.setpoint.table"),
    ({"setpoint": {"address": 0, "scale": 0}, "position": {"address": 0}},
     "driver.options.registers.setpoint.scale"),
    ({"setpoint": {"address": 0}, "position": {"address": 0}, "word_order": "middle"},
     "driver.options.registers.word_order"),
    ({"setpoint": {"address": 0, "adress": 1}, "position": {"address": 0}},
     "driver.options.registers.setpoint.adress"),
])
def test_misconfigured_maps_are_clear_config_errors(regs, path):
    with pytest.raises(ConfigError) as ei:
        ModbusDriver.check_options({"registers": regs}, "driver.options", 3)
    assert ei.value.path == path


def test_integer_setpoints_must_fit_the_loop_range():
    regs = {"setpoint": {"address": 0, "type": "int16", "scale": 10000.0}, "position": {"address": 0}}
    with pytest.raises(ConfigError) as ei:
        make_driver(502, regs)
    assert ei.value.path == "driver.options.registers.setpoint.scale"


def test_register_map_from_yaml_file(tmp_path):
    f = tmp_path / "map.yaml"
    f.write_text("registers:\n  word_order: little\n  setpoint: {address: 10, type: int32, scale: 1000}\n"
                 "  position: {table: input, address: 0, type: int16, scale: 0.01}\n")
    m = load_map({"register_map": str(f)}, "driver.options", 3)
    assert m.word_order == "little" and m.setpoint.addresses == (10, 12, 14) and m.position.scale == 0.01
    f.write_text("registers:\n  setpoint: {address: 10, type: int64}\n  position: {address: 0}\n")
    with pytest.raises(ConfigError) as ei:
        load_map({"register_map": str(f)}, "driver.options", 3)
    assert ei.value.path == "registers.setpoint.type" and ei.value.where == f"{f}:2"  # the map file's own line


# ---- over the wire ------------------------------------------------------------------------------------
@pytest.mark.parametrize("regs", [INPUT_MAP, HOLDING_MAP], ids=["fc16+fc04", "fc23"])
def test_tracks_the_plant_over_tcp(regs):
    with emulator(regs) as emu:
        d = make_driver(emu.port, regs)
        info = d.activate()
        assert info.extra["requests_per_tick"] == (2 if regs is INPUT_MAP else 1)
        out = np.zeros(3)
        d.read(out)
        np.testing.assert_allclose(out, plant(SAFE), rtol=1e-6)  # activation applied the safe value
        r0 = emu.requests
        for k in range(30):
            u = np.array([1.0, 2.0, 0.2 * k])
            d.write(u)
            d.read(out)
            np.testing.assert_allclose(out, plant(u.astype(np.float32)), rtol=1e-6)
        assert emu.requests - r0 == 30 * info.extra["requests_per_tick"]  # batched as the map allows
        d.shutdown()
        np.testing.assert_allclose(emu.u, SAFE)


def test_scaled_integer_registers_little_word_order():
    regs = {"word_order": "little", "setpoint": {"addresses": [0, 10, 20], "type": "int32", "scale": 1e5},
            "position": {"table": "input", "address": 5, "type": "int32", "scale": 1e-3, "offset": -100.0}}
    with emulator(regs) as emu:
        d = make_driver(emu.port, regs)
        d.activate()
        out = np.zeros(3)
        d.write(np.array([1.23456, 2.5, 7.0]))
        d.read(out)
        np.testing.assert_allclose(emu.u, [1.23456, 2.5, 7.0], atol=1e-5)
        np.testing.assert_allclose(out, plant([1.23456, 2.5, 7.0]), atol=2e-3)
        d.shutdown()


def test_exception_responses_are_counted_and_n_in_a_row_fault_then_safe():
    with emulator(INPUT_MAP) as emu:
        d = make_driver(emu.port, INPUT_MAP, max_consecutive_errors=3)
        d.activate()
        ticks(d, 3)
        emu.fail_next(1, ExcCodes.DEVICE_BUSY)
        ok, err, out = ticks(d, 3)
        assert err == 1 and d.stats()["exception_responses"] == 1
        assert d.stats()["last_exception_code"] == int(ExcCodes.DEVICE_BUSY)
        emu.fail_next(3)
        out = np.zeros(3)
        for _ in range(2):
            with pytest.raises(DriverError) as ei:
                d.read(out)
            assert not isinstance(ei.value, DriverFault)
        with pytest.raises(DriverFault, match="3 failed ticks in a row"):
            d.read(out)
        d.fault("exceptions")  # the loop's reaction: outputs to the safe value
        np.testing.assert_allclose(emu.u, SAFE)
        assert d.state is DriverState.FAULT
        d.reset()


def test_timeouts_are_counted_and_late_answers_do_not_poison_later_ticks():
    with emulator(HOLDING_MAP) as emu:
        d = make_driver(emu.port, HOLDING_MAP, timeout_s=0.1)
        d.activate()
        ticks(d, 3)
        emu.delay_next(1, 0.6)
        ok, err, _ = ticks(d, 1, u=(4.0, 4.0, 4.0))
        assert err == 1 and d.stats()["timeouts"] == 1
        # the late answer goes out on the dropped connection; wait for it, bounded, instead of sleeping
        deadline = time.monotonic() + 20
        while emu.delayed_answers == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert emu.delayed_answers == 1
        out = np.zeros(3)
        for k in range(5):
            u = np.array([1.0, 1.5, 2.0 + k])
            d.write(u)
            d.read(out)
            np.testing.assert_allclose(out, plant(u), rtol=1e-6)
        d.shutdown()


def test_server_goes_away_and_comes_back():
    with emulator(INPUT_MAP) as emu:
        d = make_driver(emu.port, INPUT_MAP, timeout_s=0.2, max_consecutive_errors=1000,
                        reconnect={"attempts": 100, "interval_s": 0.05})
        d.activate()
        ticks(d, 3)
        emu.go_away()
        deadline = time.monotonic() + 20
        while d.stats()["disconnects"] == 0 and time.monotonic() < deadline:
            ticks(d, 1)
        assert d.stats()["disconnects"] == 1
        emu.come_back()
        while d.stats()["reconnects"] == 0 and time.monotonic() < deadline:
            ticks(d, 1)
            time.sleep(0.01)
        assert d.stats()["reconnects"] == 1
        ok, err, out = ticks(d, 3, u=(2.0, 2.0, 2.0))
        assert (ok, err) == (3, 0)
        np.testing.assert_allclose(out, plant([2.0, 2.0, 2.0]), rtol=1e-6)
        d.shutdown()
        np.testing.assert_allclose(emu.u, SAFE)


def test_server_gone_for_good_is_a_fault():
    with emulator(INPUT_MAP) as emu:
        d = make_driver(emu.port, INPUT_MAP, timeout_s=0.2, reconnect={"attempts": 2, "interval_s": 0.01})
        d.activate()
        ticks(d, 2)
        emu.go_away()
        deadline = time.monotonic() + 20
        with pytest.raises(DriverFault, match=r"unreachable|reconnect"):
            while time.monotonic() < deadline:
                ticks(d, 1)
                time.sleep(0.01)
        d.fault("gone")
        d.reset()


def test_device_watchdog_goes_safe_when_the_host_stops():
    with emulator(INPUT_MAP, watchdog_s=0.1) as emu:
        d = make_driver(emu.port, INPUT_MAP)
        d.activate()
        ticks(d, 2, u=(8.0, 8.0, 8.0))
        np.testing.assert_allclose(emu.u, [8.0, 8.0, 8.0])
        deadline = time.monotonic() + 10
        while emu.watchdog_trips == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        np.testing.assert_allclose(emu.u, SAFE)
        d.shutdown()


def test_a_device_that_does_not_serve_the_map_is_refused():
    with emulator(INPUT_MAP) as emu:
        regs = {"setpoint": {"address": 0}, "position": {"table": "input", "address": 50}}
        d = make_driver(emu.port, regs)
        with pytest.raises(DriverFault, match="does not serve the register map"):
            d.activate()
        d.reset()
        d = make_driver(emu.port, INPUT_MAP, device_id=7)  # nothing answers as device 7
        with pytest.raises(DriverFault):
            d.activate()
        d.reset()


def test_nothing_listening_is_a_clear_fault():
    emu = start_emu(INPUT_MAP)
    port = emu.port
    emu.stop()
    d = make_driver(port, INPUT_MAP)
    with pytest.raises(DriverFault, match="cannot connect"):
        d.activate()


def test_sim_serve_modbus_cli_serves_a_real_server_on_loopback():
    from pzctl.hw.modbus_map import DEFAULT_MAP

    with sim_serve("--modbus", "127.0.0.1:0", "--plant", "linear") as info:
        assert info["host"] == "127.0.0.1" and info["port"] > 0
        d = make_driver(info["port"], DEFAULT_MAP)
        d.activate()
        out = np.zeros(3)
        d.write(np.array([6.0, 5.0, 4.0]))
        d.read(out)
        np.testing.assert_allclose(out, [20.0, 0.0, -20.0], atol=1e-5)  # 20 µm/V · (u − 5 V)
        d.shutdown()


def test_rtu_over_a_pty_null_modem():
    """Modbus RTU: a pymodbus serial server on one end of a virtual null-modem cable, the driver on the other."""
    from pzctl.sim.serial_device import PtyNullModem

    with PtyNullModem() as nm:
        emu = ModbusDeviceEmulator(plant, parse_map(INPUT_MAP, "r", 3), v_safe=SAFE, serial_port=nm.a).start()
        try:
            d = ModbusDriver()
            d.configure(DriverSpec(axes=AXES, rate_hz=50.0, v_min=(0.0,) * 3, v_max=(10.0,) * 3, safe_volts=SAFE,
                                   options={"transport": "rtu", "serial_port": nm.b, "baudrate": 115200,
                                            "registers": INPUT_MAP, "timeout_s": 2.0}))
            info = d.activate()
            assert "rtu" in info.identity
            out = np.zeros(3)
            for k in range(5):
                u = np.array([1.0, 2.0, 3.0 + k])
                d.write(u)
                d.read(out)
                np.testing.assert_allclose(out, plant(u), rtol=1e-6)
            d.shutdown()
            np.testing.assert_allclose(emu.u, SAFE)
        finally:
            emu.stop()


def test_rtu_options_are_checked():
    with pytest.raises(ConfigError) as ei:
        ModbusDriver.check_options({"transport": "rtu", "registers": INPUT_MAP}, "driver.options", 3)
    assert ei.value.path == "driver.options.serial_port"
    with pytest.raises(ConfigError) as ei:
        ModbusDriver.check_options({"transport": "rtu", "serial_port": "/dev/x", "parity": "X",
                                    "registers": INPUT_MAP}, "driver.options", 3)
    assert ei.value.path == "driver.options.parity"
