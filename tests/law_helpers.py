"""What a test of the control law (pzctl.control.law) builds it from: an axis, the daemon's own
``AxisConfig``, and a linear stand-in for the compensator (tests/test_law.py, tests/test_servo.py)."""

from __future__ import annotations

from typing import Any

import numpy as np

from pzctl.daemon.config import AxisConfig

#: 0–10 V around 5 V, 20 µm/V, 2 kV/s slew, safe output 0 V, sensor range ±100 µm
AXIS = AxisConfig("x", 0.0, 10.0, 5.0, 20.0, 2000.0, 0.0, (-100.0, 100.0))


def axis(**changes: Any) -> AxisConfig:
    """:data:`AXIS` with some fields changed (``axis(safe_v=5.0)``)."""
    from dataclasses import replace

    return replace(AXIS, **changes)


class LinComp:
    """A linear 'compensator' u = u_center + y_d/gain of :data:`AXIS`; with ``record``, commit keeps what was
    applied (a list that grows: off where a test counts allocations per tick)."""

    def __init__(self, record: bool = True) -> None:
        self.applied: list[float] = []
        self.record = record

    def step(self, yd: np.ndarray, out: np.ndarray) -> None:
        np.multiply(yd, 1 / AXIS.gain_um_per_v, out=out)
        out += AXIS.u_center

    def commit(self, u: np.ndarray) -> None:
        if self.record:
            self.applied.append(float(u[0]))
