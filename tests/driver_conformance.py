"""The driver conformance suite (after python-microscope's ``DeviceTests`` mixins).

A driver's test module subclasses :class:`DriverConformance` with a :class:`Harness` that knows how to put
a device behind the driver (an emulator, an in-memory transport, nothing for a pure-software driver) and,
where the driver supports it, how to break the device and take it away. Every public behaviour of
:mod:`pzctl.hw.base` is then checked the same way for every driver: the lifecycle order and its refusals,
the options value, limits, faults, reconnection and the stats.

A third-party driver package can run the same suite: copy this file (it only needs pytest and pzctl).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from typing import Any, ClassVar

import numpy as np
import pytest
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec, DriverState

from pzctl.errors import ConfigError, PzctlError


class Harness:
    """One driver under test and the device behind it. Override what the driver supports."""

    axes: tuple[str, ...] = ("x", "y", "z")
    v_min: tuple[float, ...] = (0.0, 0.0, 0.0)
    v_max: tuple[float, ...] = (10.0, 10.0, 10.0)
    safe: tuple[float, ...] = (0.0, 0.0, 5.0)
    rate_hz: float = 500.0
    #: can the device be made to fail every tick (break_device), and be taken away and back?
    can_break: bool = True
    can_reconnect: bool = False
    #: can activation be made to fail (device missing)?
    can_refuse: bool = True

    def options(self) -> dict[str, Any]:
        raise NotImplementedError

    def driver(self) -> Driver:
        """A new, unconfigured driver wired to this harness's device."""
        raise NotImplementedError

    def spec(self, **extra: Any) -> DriverSpec:
        return DriverSpec(axes=self.axes, rate_hz=self.rate_hz, v_min=self.v_min, v_max=self.v_max,
                          safe_volts=self.safe, options={**self.options(), **extra})

    def measured(self) -> np.ndarray | None:
        """What the device's outputs are now (volts), when the harness can see them; None otherwise."""
        return None

    def break_device(self) -> None:
        """From now on every tick fails (no answer)."""
        raise NotImplementedError

    def refuse(self) -> None:
        """The device cannot be reached at all (activation must fail)."""
        raise NotImplementedError

    def lose(self) -> None:
        raise NotImplementedError

    def restore(self) -> None:
        raise NotImplementedError

    def wait(self, seconds: float) -> None:
        """Let ``seconds`` pass for the driver's clock (simulated where the harness has one)."""
        raise NotImplementedError

    def close(self) -> None:
        pass


def run_ticks(d: Driver, n: int, u: Any = None, n_axes: int = 3) -> tuple[int, int, np.ndarray]:
    """``n`` ticks of read then write: (good ticks, counted errors, last reading). ``u``: the volts, a function
    of the tick index, or None (1 V). A DriverFault propagates."""
    out = np.zeros(n_axes)
    ok = err = 0
    for k in range(n):
        bad = 0
        try:
            d.read(out)
        except DriverFault:
            raise
        except DriverError:
            bad += 1
        v = np.full(n_axes, 1.0) if u is None else np.asarray(u(k) if callable(u) else u, dtype=float)
        try:
            d.write(v)
        except DriverFault:
            raise
        except DriverError:
            bad += 1
        ok += bad == 0
        err += bad
    return ok, err, out


def tick(d: Driver, n_axes: int, u: np.ndarray | None = None) -> tuple[bool, np.ndarray]:
    """One read + write; (both went through, reading). A DriverFault propagates."""
    ok, _, out = run_ticks(d, 1, u, n_axes)
    return ok == 1, out


class DriverConformance:
    """Mixin: a test class sets ``harness_class`` and gets every test below."""

    harness_class: ClassVar[type[Harness]]
    #: ticks within which a broken device must have made the driver fault (its error budget + slack)
    fault_within: ClassVar[int] = 50

    @pytest.fixture
    def h(self) -> Iterator[Harness]:
        h = self.harness_class()
        try:
            yield h
        finally:
            h.close()

    def active(self, h: Harness, **extra: Any) -> tuple[Driver, DeviceInfo]:
        d = h.driver()
        d.configure(h.spec(**extra))
        return d, d.activate()

    # ---- lifecycle ---------------------------------------------------------------------------------
    def test_lifecycle_in_order_and_again_after_cleanup(self, h: Harness) -> None:
        d = h.driver()
        assert d.state is DriverState.UNCONFIGURED
        spec = h.spec()
        d.configure(spec)
        assert d.state is DriverState.INACTIVE and d.spec == spec
        info = d.activate()
        assert d.state is DriverState.ACTIVE
        assert isinstance(info, DeviceInfo) and info.axes == h.axes and isinstance(info.paced, bool)
        assert d.paced is info.paced  # the compatibility attribute says what DeviceInfo says
        for _ in range(5):
            ok, _ = tick(d, len(h.axes))
            assert ok
        d.deactivate()
        assert d.state is DriverState.INACTIVE
        if (m := h.measured()) is not None:
            np.testing.assert_allclose(m, h.safe, atol=1e-5)  # deactivated = outputs at the safe value
        d.cleanup()
        assert d.state is DriverState.UNCONFIGURED and d.options is None
        d.configure(h.spec())  # the same instance comes up again
        d.activate()
        assert tick(d, len(h.axes))[0]
        d.shutdown()
        assert d.state is DriverState.FINALIZED
        d.shutdown()  # idempotent
        assert d.state is DriverState.FINALIZED

    def test_steps_out_of_order_are_refused_without_changing_state(self, h: Harness) -> None:
        d = h.driver()
        with pytest.raises(DriverError, match=r"activate\(\) in state unconfigured"):
            d.activate()
        with pytest.raises(DriverError, match=r"cleanup\(\) in state unconfigured"):
            d.cleanup()
        assert d.state is DriverState.UNCONFIGURED
        d.configure(h.spec())
        with pytest.raises(DriverError, match=r"configure\(\) in state inactive"):
            d.configure(h.spec())
        d.activate()
        with pytest.raises(DriverError, match=r"cleanup\(\) in state active"):
            d.cleanup()
        assert d.state is DriverState.ACTIVE
        d.shutdown()

    def test_shutdown_from_active_puts_outputs_safe(self, h: Harness) -> None:
        d, _ = self.active(h)
        tick(d, len(h.axes), np.full(len(h.axes), 3.0))
        d.shutdown()
        assert d.state is DriverState.FINALIZED
        if (m := h.measured()) is not None:
            np.testing.assert_allclose(m, h.safe, atol=1e-5)

    # ---- options -----------------------------------------------------------------------------------
    def test_options_are_parsed_once_into_a_frozen_value(self, h: Harness) -> None:
        d = h.driver()
        spec = h.spec()
        value = type(d).check_options(spec.options, spec.config_path, spec.n_axes)
        assert dataclasses.is_dataclass(value) and not isinstance(value, type)
        field = dataclasses.fields(value)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(value, field, None)
        d.configure(spec)
        assert d.options == value  # what on_configure received is what check_options returns
        d.shutdown()

    def test_unknown_and_bad_options_name_their_key_path(self, h: Harness) -> None:
        d = h.driver()
        spec = h.spec(no_such_option=1)
        with pytest.raises(ConfigError) as ei:
            type(d).check_options(spec.options, "driver.options", spec.n_axes)
        assert ei.value.path == "driver.options.no_such_option"
        with pytest.raises(ConfigError):
            d.configure(spec)
        assert d.state is DriverState.UNCONFIGURED  # nothing was touched
        with pytest.raises(ConfigError) as ei:
            type(d).check_options("not a mapping", "driver.options", spec.n_axes)  # type: ignore[arg-type]
        assert ei.value.path == "driver.options"

    # ---- limits ------------------------------------------------------------------------------------
    def test_limits_reported_contain_the_loop_and_extremes_are_driven(self, h: Harness) -> None:
        d, info = self.active(h)
        if info.v_min is not None and info.v_max is not None:
            assert all(lo <= vmin for lo, vmin in zip(info.v_min, h.v_min, strict=True))
            assert all(hi >= vmax for hi, vmax in zip(info.v_max, h.v_max, strict=True))
        for u in (np.asarray(h.v_min), np.asarray(h.v_max), np.asarray(h.safe)):
            assert tick(d, len(h.axes), u)[0]
        d.shutdown()

    # ---- faults ------------------------------------------------------------------------------------
    def test_a_broken_device_faults_within_the_budget_then_reset_recovers(self, h: Harness) -> None:
        if not h.can_break:
            pytest.skip("the harness cannot break this driver's device")
        d, _ = self.active(h, max_consecutive_errors=3)
        assert tick(d, len(h.axes))[0]
        h.break_device()
        errors = 0
        with pytest.raises(DriverFault) as ei:
            for _ in range(self.fault_within):
                ok, _ = tick(d, len(h.axes))
                errors += not ok
        assert isinstance(ei.value, PzctlError)
        assert 1 <= errors <= 3  # counted errors first, the fault at the budget
        d.fault(str(ei.value))
        assert d.state is DriverState.FAULT and d.fault_reason == str(ei.value)
        d.reset()
        assert d.state is DriverState.UNCONFIGURED
        d.shutdown()

    def test_activation_failure_faults_and_shutdown_still_releases(self, h: Harness) -> None:
        if not h.can_refuse:
            pytest.skip("the harness cannot take this driver's device away")
        h.refuse()
        d = h.driver()
        d.configure(h.spec())
        with pytest.raises(DriverFault) as ei:
            d.activate()
        assert "Traceback" not in str(ei.value) and str(ei.value)  # one line for the CLI
        assert d.state is DriverState.FAULT
        d.shutdown()
        assert d.state is DriverState.FINALIZED

    # ---- reconnect ---------------------------------------------------------------------------------
    def test_a_lost_device_is_reconnected_with_back_off(self, h: Harness) -> None:
        if not h.can_reconnect:
            pytest.skip("this driver does not reconnect")
        d, _ = self.active(h, max_consecutive_errors=1000, reconnect={"attempts": 5, "interval_s": 0.5})
        assert tick(d, len(h.axes))[0]
        h.lose()
        for _ in range(3):
            assert not tick(d, len(h.axes))[0]
        st = d.stats()
        assert st["disconnects"] == 1 and st["reconnects"] == 0
        h.restore()
        # inside the back-off interval nothing is tried
        assert not tick(d, len(h.axes))[0] and d.stats()["reconnects"] == 0
        h.wait(0.6)
        for _ in range(3):
            tick(d, len(h.axes))
        st = d.stats()
        assert st["disconnects"] == 1 and st["reconnects"] == 1
        ok, _ = tick(d, len(h.axes))
        assert ok
        d.shutdown()

    def test_a_device_gone_for_good_faults_after_the_attempts(self, h: Harness) -> None:
        if not h.can_reconnect:
            pytest.skip("this driver does not reconnect")
        d, _ = self.active(h, max_consecutive_errors=1000, reconnect={"attempts": 2, "interval_s": 0.1})
        h.lose()
        with pytest.raises(DriverFault, match="2 reconnect attempts failed"):
            for _ in range(self.fault_within):
                tick(d, len(h.axes))
                h.wait(0.25)
        assert d.stats()["reconnects"] == 0
        d.fault("gone")
        d.shutdown()

    # ---- stats -------------------------------------------------------------------------------------
    def test_stats_are_json_and_count_ticks(self, h: Harness) -> None:
        d = h.driver()
        d.configure(h.spec())
        d.activate()
        before = d.stats()
        json.dumps(before)
        for _ in range(7):
            tick(d, len(h.axes))
        after = d.stats()
        json.dumps(after)
        assert set(before) <= set(after)
        for k, v in before.items():  # counters only grow
            if isinstance(v, int) and not isinstance(v, bool) and k not in ("consecutive_errors",
                                                                             "last_exception_code"):
                assert after[k] >= v, k
        for k in ("reads", "writes"):
            if k in after:
                assert after[k] - before.get(k, 0) == 7, (k, before, after)
        d.shutdown()
        json.dumps(d.stats())  # still answers after shutdown
