"""The driver seam's shared machinery on its own (simulated time): ErrorBudget, Reconnect, the lifecycle
guard that turns a transport's exception into a DriverFault, and drivers written before typed options."""

from __future__ import annotations

import numpy as np
import pytest
from memory_transport import SimClock
from pzctl.hw import base
from pzctl.hw.base import DeviceInfo, Driver, DriverError, DriverFault, DriverSpec, DriverState

from pzctl.errors import PzctlError


def test_error_budget_counts_runs_and_faults_at_the_limit():
    b = base.ErrorBudget(3, "dev", "port0", "late ticks")
    for _ in range(2):
        with pytest.raises(DriverError) as ei:
            b.fail("late")
        assert not isinstance(ei.value, DriverFault) and str(ei.value) == "dev: late"
    b.ok()  # a good tick ends the run
    assert b.stats() == {"consecutive_errors": 0, "errors": 2}
    with pytest.raises(DriverError):
        b.fail(DriverError("dev: one"))
    with pytest.raises(DriverError):
        b.fail(DriverError("dev: two"))
    with pytest.raises(DriverFault, match=r"^dev: 3 late ticks in a row with port0 \(last: dev: three\)$"):
        b.fail(DriverError("dev: three"))
    with pytest.raises(DriverFault, match="gone"):
        b.fail(DriverFault("gone"))  # a fault passes through, uncounted
    assert b.stats() == {"consecutive_errors": 3, "errors": 5}


def test_reconnect_backs_off_linearly_and_gives_up_after_the_attempts():
    clock = SimClock()
    r = base.Reconnect(base.ReconnectOptions(attempts=3, interval_s=1.0), "dev", "device at p", clock)
    tries: list[float] = []

    def connect():
        tries.append(clock())
        raise OSError("still gone")

    with pytest.raises(DriverError, match=r"disappeared .*reconnecting"):
        r.lost(OSError("hup"))
    with pytest.raises(DriverError):
        r.lost(OSError("hup again"))  # the same outage: one disconnect
    assert r.disconnects == 1 and r.down
    t0 = clock()
    for _ in range(40):  # 0.1 s ticks
        clock.advance(0.1)
        try:
            r.attempt(connect)
        except DriverFault as exc:
            assert "3 reconnect attempts failed (last: still gone)" in str(exc)
            break
        except DriverError:
            pass
    else:
        pytest.fail("no fault after the attempts")
    # try k at k × interval after the outage began (the drivers' old rule tried twice at 1 × interval)
    assert [round(t - t0, 1) for t in tries] == [1.0, 2.0, 3.0]
    assert r.reconnects == 0


def test_reconnect_succeeds_and_a_later_outage_counts_again():
    clock = SimClock()
    r = base.Reconnect(base.ReconnectOptions(attempts=2, interval_s=0.5), "dev", "p", clock)
    with pytest.raises(DriverError):
        r.lost("x")
    clock.advance(0.5)
    r.attempt(lambda: None)
    assert not r.down and r.stats() == {"disconnects": 1, "reconnects": 1}
    with pytest.raises(DriverError):
        r.lost("y")
    assert r.disconnects == 2
    off = base.Reconnect(base.ReconnectOptions(attempts=0), "dev", "p", clock)
    with pytest.raises(DriverFault, match="reconnect disabled"):
        off.lost("z")


class _Legacy(Driver):
    """Written against the old seam: check_options returns None, on_configure(spec) reads spec.options."""

    @classmethod
    def check_options(cls, options, path, n_axes):
        return None

    def on_configure(self, spec):
        self.gain = spec.options.get("gain", 1.0)

    def on_activate(self):
        return DeviceInfo(identity="legacy", axes=self.spec.axes, paced=True)

    def on_deactivate(self):
        pass

    def read(self, out):
        out[:] = self.gain

    def write(self, volts):
        pass


SPEC = DriverSpec(axes=("x",), rate_hz=100.0, v_min=(0.0,), v_max=(1.0,), safe_volts=(0.0,), options={"gain": 2.0})


def test_a_legacy_driver_still_configures_and_paced_comes_from_device_info():
    d = _Legacy()
    assert d.paced is False  # nothing known before activation
    d.configure(SPEC)
    assert d.options == {"gain": 2.0} and d.gain == 2.0
    info = d.activate()
    assert info.paced and d.paced
    out = np.zeros(1)
    d.read(out)
    assert out[0] == 2.0
    d.shutdown()


class _Flaky(_Legacy):
    def on_activate(self):
        raise OSError(5, "Input/output error")


def test_a_transport_exception_in_a_step_becomes_a_driver_fault_naming_the_step():
    d = _Flaky()
    d.configure(SPEC)
    with pytest.raises(DriverFault, match=r"^_Flaky\.activate\(\): OSError: \[Errno 5\] Input/output error$") as ei:
        d.activate()
    assert isinstance(ei.value, PzctlError) and isinstance(ei.value.__cause__, OSError)
    assert d.state is DriverState.FAULT and "OSError" in (d.fault_reason or "")
    d.shutdown()
    assert d.state is DriverState.FINALIZED
