"""NiDriver against a MOCK of nidaqmx's interpreter: no NI-DAQmx runtime or hardware exists here.

This is the seam NI's own unit tests use (nidaqmx-python tests/unit/conftest.py): ``nidaqmx.utils.
_select_interpreter`` is patched to return an autospec'd ``BaseInterpreter``, so the real nidaqmx
``Task``/``WatchdogTask``/stream reader/writer code runs and every DAQmx C-API call the driver causes is
recorded. The tests assert the exact sequence of those calls (channels, timing mode, clock source, start
order, reads/writes, watchdog, clean shutdown on error). What this cannot show: that a real device
accepts this configuration, that HWTSP timing holds at the loop rate, or that the watchdog really drives
the outputs: see docs/ni-bringup.md and the ``hardware`` tests below.
"""

from __future__ import annotations

import os
import warnings
from unittest import mock

import numpy as np
import pytest

nidaqmx = pytest.importorskip("nidaqmx")
from nidaqmx._base_interpreter import BaseInterpreter  # noqa: E402
from nidaqmx.constants import (  # noqa: E402
    AcquisitionType,
    Edge,
    FillMode,
    TerminalConfiguration,
    VoltageUnits,
    WatchdogAOExpirState,
    WDTTaskAction,
)
from nidaqmx.errors import DaqError, DaqReadError, DaqWarning  # noqa: E402
from pzctl.hw.base import DriverError, DriverFault, DriverSpec, DriverState  # noqa: E402
from pzctl.hw.ni_driver import NiDriver  # noqa: E402

from pzctl.errors import ConfigError  # noqa: E402

RATE = 2000.0
HWTSP = AcquisitionType.HW_TIMED_SINGLE_POINT.value
GBC = FillMode.GROUP_BY_CHANNEL.value
DIFF = TerminalConfiguration.DIFF.value
VOLTS = VoltageUnits.VOLTS.value

OPTIONS = {
    "device": "Dev1",
    "ai": {"channels": ["Dev1/ai0", "Dev1/ai1", "Dev1/ai2"], "terminal_config": "differential",
           "min_v": -10.0, "max_v": 10.0, "um_per_v": [20.0, 20.0, 10.0], "offset_v": 0.5},
    "ao": {"channels": ["Dev1/ao0", "Dev1/ao1", "Dev1/ao2"], "min_v": -10.0, "max_v": 10.0},
    "read_timeout_s": 0.25,
    "max_consecutive_late": 3,
    "watchdog": {"enabled": True, "timeout_s": 0.1},
}


def spec(**over):
    opts = {**OPTIONS, **over}
    return DriverSpec(axes=("x", "y", "z"), rate_hz=RATE, v_min=(0.0,) * 3, v_max=(10.0,) * 3,
                      safe_volts=(0.0, 0.0, 1.5), options=opts)


@pytest.fixture
def interp():
    """A mock interpreter (autospec of nidaqmx's BaseInterpreter) behind every nidaqmx object."""
    m = mock.create_autospec(BaseInterpreter, instance=True)
    m.create_task.side_effect = [("ai_h", True), ("ao_h", True), ("x_h", True), ("y_h", True)]
    m.create_watchdog_timer_task_ex.return_value = ("wd_h", True)
    m.get_task_attribute_string.return_value = "task"
    m.get_watchdog_attribute_string.return_value = "wd"
    volts = {"v": [1.5, 2.5, 3.5]}

    def read_analog_f64(handle, n, timeout, fill_mode, data):
        data[:] = volts["v"]
        return 1

    m.read_analog_f64.side_effect = read_analog_f64
    m.write_analog_f64.return_value = 1
    m.volts = volts
    with mock.patch("nidaqmx.utils._select_interpreter", autospec=True, return_value=m):
        yield m


def calls(m):
    """(name, args) of every interpreter call, numpy arrays as lists; attribute getters and nidaqmx's own
    internal_* introspection left out."""
    out = []
    for c in m.mock_calls:
        name = c[0]
        if name.startswith(("get_", "internal_")) or "." in name:
            continue
        args = tuple(a.tolist() if isinstance(a, np.ndarray) else a for a in c[1])
        out.append((name, args))
    return out


def setup_calls():
    return [
        ("create_task", ("pzctl_ai",)),
        ("create_ai_voltage_chan", ("ai_h", "Dev1/ai0", "pos_x", DIFF, -10.0, 10.0, VOLTS, "")),
        ("create_ai_voltage_chan", ("ai_h", "Dev1/ai1", "pos_y", DIFF, -10.0, 10.0, VOLTS, "")),
        ("create_ai_voltage_chan", ("ai_h", "Dev1/ai2", "pos_z", DIFF, -10.0, 10.0, VOLTS, "")),
        ("cfg_samp_clk_timing", ("ai_h", RATE, "", Edge.RISING.value, HWTSP, 1000)),
        ("create_task", ("pzctl_ao",)),
        ("create_ao_voltage_chan", ("ao_h", "Dev1/ao0", "amp_x", -10.0, 10.0, VoltageUnits.VOLTS.value, "")),
        ("create_ao_voltage_chan", ("ao_h", "Dev1/ao1", "amp_y", -10.0, 10.0, VoltageUnits.VOLTS.value, "")),
        ("create_ao_voltage_chan", ("ao_h", "Dev1/ao2", "amp_z", -10.0, 10.0, VoltageUnits.VOLTS.value, "")),
        ("cfg_samp_clk_timing", ("ao_h", RATE, "/Dev1/ai/SampleClock", Edge.RISING.value, HWTSP, 1000)),
        ("create_watchdog_timer_task_ex", ("Dev1", "pzctl_wd", 0.1)),
        ("cfg_watchdog_ao_expir_states", ("wd_h", "Dev1/ao0:2", [0.0, 0.0, 1.5],
                                          [WatchdogAOExpirState.VOLTAGE.value] * 3)),
        ("start_task", ("wd_h",)),
        ("write_analog_f64", ("ao_h", 1, False, 0.25, GBC, [0.0, 0.0, 1.5])),
        ("start_task", ("ao_h",)),
        ("start_task", ("ai_h",)),
    ]


def test_activate_configures_hwtsp_with_ao_on_ai_clock_and_starts_ao_before_ai(interp):
    d = NiDriver()
    d.configure(spec())
    assert interp.mock_calls == []  # configure opens nothing
    info = d.activate()
    assert calls(interp) == setup_calls()
    assert info.paced and d.paced and info.rate_hz == RATE
    assert info.extra["watchdog"] is True
    d.shutdown()


def test_tick_reads_scales_writes_and_resets_watchdog_then_clean_shutdown(interp):
    d = NiDriver()
    d.configure(spec())
    d.activate()
    interp.reset_mock()
    out = np.zeros(3)
    d.read(out)
    np.testing.assert_allclose(out, [(1.5 - 0.5) * 20, (2.5 - 0.5) * 20, (3.5 - 0.5) * 10])
    d.write(np.array([1.0, 2.0, 3.0]))
    assert calls(interp) == [
        ("read_analog_f64", ("ai_h", 1, 0.25, GBC, [1.5, 2.5, 3.5])),
        ("write_analog_f64", ("ao_h", 1, False, 0.25, GBC, [1.0, 2.0, 3.0])),
        ("control_watchdog_task", ("wd_h", WDTTaskAction.RESET_TIMER.value)),
    ]
    interp.reset_mock()
    d.shutdown()
    assert calls(interp) == [
        ("write_analog_f64", ("ao_h", 1, False, 0.25, GBC, [0.0, 0.0, 1.5])),  # safe value out ...
        ("read_analog_f64", ("ai_h", 1, 0.25, GBC, [1.5, 2.5, 3.5])),  # ... one clock to generate it
        ("stop_task", ("ai_h",)),
        ("stop_task", ("ao_h",)),
        ("stop_task", ("wd_h",)),
        ("clear_task", ("ai_h",)),
        ("clear_task", ("ao_h",)),
        ("clear_task", ("wd_h",)),
    ]
    assert d.state is DriverState.FINALIZED


def test_error_during_setup_releases_every_task_and_starts_nothing(interp):
    def fail_on_ao(handle, *args):
        if handle == "ao_h":
            raise DaqError("Requested value is not a supported value for this property.", -200077)

    interp.cfg_samp_clk_timing.side_effect = fail_on_ao
    d = NiDriver()
    d.configure(spec())
    with pytest.raises(DriverFault, match="-200077"):
        d.activate()
    names = calls(interp)
    assert ("start_task", ("ai_h",)) not in names and ("start_task", ("ao_h",)) not in names
    assert names[-2:] == [("clear_task", ("ai_h",)), ("clear_task", ("ao_h",))]
    assert d.state is DriverState.FAULT


def test_late_warnings_are_counted_and_keep_the_sample(interp):
    d = NiDriver()
    d.configure(spec())
    d.activate()

    def late_read(handle, n, timeout, fill_mode, data):
        data[:] = [1.0, 1.0, 1.0]
        warnings.warn(DaqWarning("ReadNotCompleteBeforeSampClk", 209800), stacklevel=1)
        return 1

    interp.read_analog_f64.side_effect = late_read
    out = np.zeros(3)
    d.read(out)  # a warning: counted, the sample is still used
    np.testing.assert_allclose(out, [10.0, 10.0, 5.0])
    assert d.stats()["late_ticks"] == 1 and d.stats()["late_warnings"] == 1
    d.shutdown()


def test_late_errors_skip_the_tick_and_n_in_a_row_fault(interp):
    d = NiDriver()
    d.configure(spec())
    d.activate()
    good = interp.read_analog_f64.side_effect
    out = np.zeros(3)
    for code in (-209800, -201027):
        interp.read_analog_f64.side_effect = DaqReadError("late", code, 0)
        with pytest.raises(DriverError) as ei:
            d.read(out)
        assert not isinstance(ei.value, DriverFault)
    interp.read_analog_f64.side_effect = good
    d.read(out)  # an on-time tick resets the run
    assert d.consecutive_late == 0 and d.late_ticks == 2
    interp.write_analog_f64.side_effect = DaqError("WriteNotCompleteBeforeSampClk", -209801)
    with pytest.raises(DriverError):
        d.write(np.zeros(3))
    interp.write_analog_f64.side_effect = None
    interp.read_analog_f64.side_effect = DaqReadError("missed", -209802, 0)
    with pytest.raises(DriverError):
        d.read(out)
    with pytest.raises(DriverFault, match="3 late ticks in a row"):
        d.read(out)
    assert d.stats()["late_ticks"] == 5 and d.stats()["last_late_code"] == -209802
    d.fault("late")
    assert d.state is DriverState.FAULT
    d.reset()
    assert ("clear_task", ("ai_h",)) in calls(interp)


def test_other_daq_errors_are_faults(interp):
    d = NiDriver()
    d.configure(spec())
    d.activate()
    interp.read_analog_f64.side_effect = DaqReadError("Device has been removed", -88709, 0)
    with pytest.raises(DriverFault, match="-88709"):
        d.read(np.zeros(3))
    d.shutdown()


def test_watchdog_auto_skips_a_device_without_one(interp):
    interp.create_watchdog_timer_task_ex.side_effect = DaqError("not supported", -200452)
    d = NiDriver()
    d.configure(spec(watchdog={"enabled": "auto"}))
    info = d.activate()
    assert info.extra["watchdog"] is False
    assert ("start_task", ("ai_h",)) in calls(interp)
    interp.reset_mock()
    d.write(np.zeros(3))
    assert [c[0] for c in calls(interp)] == ["write_analog_f64"]  # no watchdog reset
    d.shutdown()


def test_watchdog_required_but_missing_is_a_fault(interp):
    interp.create_watchdog_timer_task_ex.side_effect = DaqError("not supported", -200452)
    d = NiDriver()
    d.configure(spec(watchdog={"enabled": True}))
    with pytest.raises(DriverFault):
        d.activate()
    assert calls(interp)[-2:] == [("clear_task", ("ai_h",)), ("clear_task", ("ao_h",))]


def test_without_the_ni_runtime_activation_fails_clearly():
    """No patch: the real LibraryInterpreter finds no NI-DAQmx library on this machine."""
    d = NiDriver()
    d.configure(spec())
    try:
        d.activate()
    except DriverFault as exc:
        assert "runtime" in str(exc) or "DAQmx" in str(exc)
    else:  # pragma: no cover - a machine with NI-DAQmx and a Dev1
        d.shutdown()
        pytest.skip("an NI-DAQmx runtime is installed here")


@pytest.mark.parametrize(("key", "value", "path"), [
    ("ai", {"channels": ["Dev1/ai0"]}, "driver.options.ai.channels"),
    ("ao", {"channels": ["Dev1/ao0", "Dev1/ao0", "Dev1/ao2"]}, "driver.options.ao.channels"),
    ("ai", {**OPTIONS["ai"], "terminal_config": "diff"}, "driver.options.ai.terminal_config"),
    ("ai", {**OPTIONS["ai"], "um_per_v": [1, 0, 1]}, "driver.options.ai.um_per_v"),
    ("ai", {**OPTIONS["ai"], "min_v": [0, 0, "x"]}, "driver.options.ai.min_v[2]"),
    ("watchdog", {"enabled": "yes"}, "driver.options.watchdog.enabled"),
    ("bogus", 1, "driver.options.bogus"),
])
def test_bad_options_name_their_key(key, value, path):
    with pytest.raises(ConfigError) as ei:
        NiDriver.check_options({**OPTIONS, key: value}, "driver.options", 3)
    assert ei.value.path == path


def test_ao_range_must_contain_the_loop_limits():
    d = NiDriver()
    with pytest.raises(ConfigError, match=r"ao\.max_v"):
        d.configure(spec(ao={"channels": OPTIONS["ao"]["channels"], "min_v": 0.0, "max_v": 5.0}))


@pytest.mark.hardware
@pytest.mark.skipif(os.environ.get("PZCTL_HARDWARE") != "1", reason="needs a real NI DAQ (PZCTL_HARDWARE=1)")
def test_hardware_open_loop_low_voltage():  # pragma: no cover - hardware only
    """On a rig (docs/ni-bringup.md): 1000 HWTSP ticks at 0.5 V, no late ticks, outputs safe after."""
    dev = os.environ.get("PZCTL_NI_DEVICE", "Dev1")
    opts = {**OPTIONS, "device": dev,
            "ai": {**OPTIONS["ai"], "channels": [f"{dev}/ai{i}" for i in range(3)]},
            "ao": {**OPTIONS["ao"], "channels": [f"{dev}/ao{i}" for i in range(3)]},
            "watchdog": {"enabled": "auto"}}
    d = NiDriver()
    d.configure(DriverSpec(axes=("x", "y", "z"), rate_hz=1000.0, v_min=(0.0,) * 3, v_max=(10.0,) * 3,
                           safe_volts=(0.0,) * 3, options=opts))
    d.activate()
    out = np.zeros(3)
    try:
        for _ in range(1000):
            d.read(out)
            d.write(np.full(3, 0.5))
        assert d.late_ticks == 0
    finally:
        d.shutdown()
