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
from dataclasses import dataclass
from typing import Any

import numpy as np
from pzctl.hw.base import DeviceInfo, Driver, DriverFault, DriverSpec

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN

DEFAULT_STAGE = "config/xyz200m-sim.yaml"


@dataclass(frozen=True)
class SimOptions:
    """``driver.options`` of the simulated stage, parsed once."""

    stage_config: str = DEFAULT_STAGE
    seed: int = 0
    overrides: Mapping[str, Any] | None = None


class SimDriver(Driver):
    options: SimOptions

    @classmethod
    def check_options(cls, options: Mapping[str, Any], path: str, n_axes: int) -> SimOptions:
        v = PLAIN
        o = v.mapping(options, path, ("stage_config", "seed", "overrides"), none_is_empty=False)
        D = SimOptions
        ov = o.get("overrides")
        return SimOptions(stage_config=v.string(o, "stage_config", path, D.stage_config),
                          seed=v.integer(o, "seed", path, D.seed, lo=0),
                          overrides=dict(v.mapping(ov, f"{path}.overrides")) or None if ov is not None else None)

    def on_configure(self, spec: DriverSpec, options: SimOptions) -> None:
        self.stage_config = options.stage_config
        self.seed = options.seed
        self.overrides = options.overrides
        self.stage: Any = None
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
