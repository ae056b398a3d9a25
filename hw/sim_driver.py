"""SimDriver: the simulated stage in-process, through the same driver interface (entry point ``sim``).

Options (``driver.options``)::

    stage_config: config/xyz200m-sim.yaml   # the stage description (pzctl.sim.stage)
    seed: 0                                 # sensor-noise seed
    overrides: {}                           # nested overrides of the stage description

Tick semantics (shared by the emulated serial and Modbus devices, so tracking results compare one to one):
``write(u)`` advances the stage one sample with amplifier inputs ``u``; the next ``read`` returns the
position measured in that sample. Activation applies the safe value once. Not paced: the daemon's
software pacer sets the rate, and ``ts = 1/rate`` so simulated time follows the loop.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from pzctl.hw import _options as opt
from pzctl.hw.base import DeviceInfo, Driver, DriverFault, DriverSpec

from pzctl.errors import ConfigError

DEFAULT_STAGE = "config/xyz200m-sim.yaml"


class SimDriver(Driver):
    paced = False

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> None:
        o = opt.mapping(options, path)
        opt.no_unknown(o, path, ("stage_config", "seed", "overrides"))
        opt.get_str(o, "stage_config", path, DEFAULT_STAGE)
        opt.get_num(o, "seed", path, 0, lo=0, integer=True)
        if "overrides" in o and o["overrides"] is not None:
            opt.mapping(o["overrides"], f"{path}.overrides")

    def on_configure(self, spec: DriverSpec) -> None:
        o = spec.options
        self.stage_config = o.get("stage_config", DEFAULT_STAGE)
        self.seed = int(o.get("seed", 0))
        self.overrides = o.get("overrides") or None
        self.stage = None
        self._y = np.zeros(spec.n_axes)
        self._safe = np.array(spec.safe_volts, dtype=np.float64)
        self.steps = 0

    def on_activate(self) -> DeviceInfo:
        from pzctl.sim.stage import load_stage

        assert self.spec is not None
        spec = self.spec
        try:
            self.stage = load_stage(self.stage_config, seed=self.seed, ts=1.0 / spec.rate_hz,
                                    overrides=self.overrides)
        except FileNotFoundError as exc:
            raise ConfigError(f"{spec.config_path}.stage_config", self.stage_config,
                              f"an existing stage description ({exc.strerror})") from None
        axes = tuple(self.stage.axes)
        if axes != tuple(spec.axes):
            raise DriverFault(f"sim: the stage {self.stage_config} has axes {axes}, the loop {spec.axes}")
        self._y[:] = self.stage.step(self._safe)
        self.steps = 1
        return DeviceInfo(identity=f"pzctl simulated stage ({self.stage_config}, seed {self.seed})",
                          axes=axes, paced=False, rate_hz=None, v_min=tuple(self.stage.v_min),
                          v_max=tuple(self.stage.v_max))

    def on_deactivate(self) -> None:
        if self.stage is not None:
            self._y[:] = self.stage.step(self._safe)
            self.steps += 1

    def on_shutdown(self) -> None:
        self.stage = None

    def read(self, out: np.ndarray) -> None:
        out[:] = self._y

    def write(self, volts: np.ndarray) -> None:
        self._y[:] = self.stage.step(volts)
        self.steps += 1

    def stats(self) -> dict[str, Any]:
        return {"steps": self.steps}
