"""Any pzctl driver seen as a "stage" for identification (``pzctl identify --daemon-config``).

The identification procedure (:mod:`pzctl.control.identify`) only needs ``axes``, ``ts``, the amplifier
limits, ``u_center``, ``gain_um_per_v`` and ``step(u) → y`` / ``simulate(U) → Y`` / ``reset()``. This adapter
provides them on top of a driver (serial, Modbus, NI, the in-process simulation) configured from a daemon
config, with the driver tick semantics: ``write(u)`` applies a sample, the next ``read`` returns the
position measured in it. Non-paced drivers can be paced in software (sleep, then spin to the deadline);
a paced driver's ``read`` blocks until its sample clock ticks.

Hardware cannot be reset to a virgin state: ``reset()`` only ramps the outputs to ``u_center`` (at the
configured slew rate) so that each experiment starts from the operating point. Per-sample writes are
clipped to [v_min, v_max] and slew-limited like the daemon's loop.
"""

from __future__ import annotations

import time

import numpy as np


class DriverStage:
    def __init__(self, driver, cfg, *, pace: bool | None = None):
        self.driver = driver
        self.cfg = cfg
        self.axes = tuple(cfg.axis_names)
        self.ts = 1.0 / cfg.rate_hz
        self.v_min = np.array([a.v_min for a in cfg.axes], dtype=float)
        self.v_max = np.array([a.v_max for a in cfg.axes], dtype=float)
        self.u_center = np.array([a.u_center for a in cfg.axes], dtype=float)
        self.gain_um_per_v = np.array([a.gain_um_per_v for a in cfg.axes], dtype=float)
        self._dv = np.array([a.slew_v_per_s for a in cfg.axes], dtype=float) * self.ts
        self.pace = (not getattr(driver, "paced", False)) if pace is None else pace
        self._u = self.u_center.copy()
        self._y = np.zeros(len(self.axes))
        self._next = None
        self.late = 0

    def _tick(self) -> None:
        if not self.pace:
            return
        now = time.perf_counter()
        if self._next is None or now > self._next + 10 * self.ts:
            self._next = now
        if now > self._next + self.ts:
            self.late += 1
        while True:
            now = time.perf_counter()
            rest = self._next - now
            if rest <= 0:
                break
            if rest > 2e-4:
                time.sleep(rest - 1.5e-4)
        self._next += self.ts

    def step(self, u: np.ndarray) -> np.ndarray:
        v = np.clip(u, self.v_min, self.v_max)
        v = np.clip(v, self._u - self._dv, self._u + self._dv)
        self._tick()
        self.driver.write(v)
        self._u[:] = v
        self.driver.read(self._y)
        return self._y.copy()

    def simulate(self, U: np.ndarray) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        return np.vstack([self.step(U[k]) for k in range(U.shape[0])]) if U.shape[0] else U.copy()

    def reset(self, seed: int | None = None) -> None:
        del seed
        while np.any(np.abs(self._u - self.u_center) > 1e-12):
            self.step(self.u_center)
