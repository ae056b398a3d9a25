"""Stage description: frozen dataclasses parsed from YAML, every value checked with its key path.

The YAML layout (see ``config/xyz200m-sim.yaml`` for the documented default)::

    stage:    {name, sample_rate_hz}
    axes:     {x: AxisConfig, y: ..., z: ...}     # order of the mapping = axis order
    coupling: {gains: {xy: -0.025, ...}, zero_hz, pole_hz}
    effects:  {delay: {...}, rate_dependence: {...}, drift: {...}, resonance: {...},
               cross_coupling: {...}, sensor_nonlinearity: {...}, periodic_disturbance: {...},
               saturation: {...}}

A bad value raises :class:`pzctl.errors.ConfigError` whose ``path`` is the dotted key path
(``axes.x.hysteresis.width``) and whose ``where`` is the file name when loaded from a file.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import yaml

from pzctl.validate import REQUIRED, Validator, load_yaml_lines, read_referenced

# ---- small checked getters ---------------------------------------------------------------------------


class _Ctx(Validator):
    """The stage file's getters, on the one validator (:mod:`pzctl.validate`): same error form, file:line.

    Unlike the validator's own getters these check the default too, and accept YAML 1.1's text numbers
    ("5e4"), as stage files have always been read.
    """

    def __init__(self, where: str | None, lines: Mapping[str, int] | None = None):
        super().__init__(where, lines)

    def num(self, d: Mapping[str, Any], key: str, path: str, default: Any = REQUIRED, *,  # type: ignore[override]
            lo: float | None = None, hi: float | None = None, lo_open: bool = False,
            hi_open: bool = False) -> float:
        return float(self.check_num(d.get(key, default), f"{path}.{key}", lo=lo, hi=hi, lo_open=lo_open,
                                    hi_open=hi_open, yaml_text=True))

    def int_(self, d: Mapping[str, Any], key: str, path: str, default: int, *, lo: int = 0,
             hi: int | None = None) -> int:
        return int(self.integer({key: d.get(key, default)}, key, path, lo=lo, hi=hi, whole_floats=True))

    def bool_(self, d: Mapping[str, Any], key: str, path: str, default: bool) -> bool:
        return bool(self.boolean({key: d.get(key, default)}, key, path))

    def str_(self, d: Mapping[str, Any], key: str, path: str, default: str,
             choices: tuple[str, ...] | None = None) -> str:
        return str(self.string({key: d.get(key, default)}, key, path, choices=choices, allow_empty=True))

    def axes_list(self, d: Mapping[str, Any], key: str, path: str, default: tuple[str, ...],
                  axes: tuple[str, ...]) -> tuple[str, ...]:
        p = f"{path}.{key}"
        v = d.get(key, list(default))
        if isinstance(v, str):
            v = [v]
        if not isinstance(v, (list, tuple)) or not v:
            raise self.err(p, v, "a non-empty list of axis names")
        for a in v:
            if a not in axes:
                raise self.err(p, v, "axis names among " + ", ".join(axes))
        return tuple(a for a in axes if a in v)


def _asdict(obj: Any) -> Any:
    """Dataclass → plain YAML-able structure (tuples → lists, nested dataclasses → dicts)."""
    if hasattr(obj, "to_dict"):
        return obj.to_dict()
    if isinstance(obj, (tuple, list)):
        return [_asdict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: _asdict(v) for k, v in obj.items()}
    return obj


class _Plain:
    #: fields left out of to_dict(): always (``_omit``), or when their value is None (``_omit_none``)
    _omit: ClassVar[tuple[str, ...]] = ()
    _omit_none: ClassVar[tuple[str, ...]] = ()

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if f.name in self._omit or (v is None and f.name in self._omit_none):
                continue
            out[f.name] = _asdict(v)
        return out


# ---- per-axis sections ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AmplifierConfig(_Plain):
    """Voltage amplifier: input [V] → output [V] = gain·u + offset, clipped to the rails, slew limited."""

    gain_v_per_v: float = 15.0
    offset_v: float = 0.0
    v_in_min: float = 0.0
    v_in_max: float = 10.0
    v_out_min: float = -20.0
    v_out_max: float = 150.0
    slew_v_per_s: float = 5.0e4
    u_center_v: float = 5.0

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx) -> AmplifierConfig:
        d = c.mapping(d, path, tuple(f.name for f in fields(cls)))
        cfg = cls(
            gain_v_per_v=c.num(d, "gain_v_per_v", path, cls.gain_v_per_v, lo=0, lo_open=True),
            offset_v=c.num(d, "offset_v", path, cls.offset_v),
            v_in_min=c.num(d, "v_in_min", path, cls.v_in_min),
            v_in_max=c.num(d, "v_in_max", path, cls.v_in_max),
            v_out_min=c.num(d, "v_out_min", path, cls.v_out_min),
            v_out_max=c.num(d, "v_out_max", path, cls.v_out_max),
            slew_v_per_s=c.num(d, "slew_v_per_s", path, cls.slew_v_per_s, lo=0, lo_open=True),
            u_center_v=c.num(d, "u_center_v", path, cls.u_center_v),
        )
        if cfg.v_in_max <= cfg.v_in_min:
            raise c.err(f"{path}.v_in_max", cfg.v_in_max, f"> v_in_min ({cfg.v_in_min:g})")
        if cfg.v_out_max <= cfg.v_out_min:
            raise c.err(f"{path}.v_out_max", cfg.v_out_max, f"> v_out_min ({cfg.v_out_min:g})")
        if not cfg.v_in_min <= cfg.u_center_v <= cfg.v_in_max:
            raise c.err(f"{path}.u_center_v", cfg.u_center_v, f"within [{cfg.v_in_min:g}, {cfg.v_in_max:g}]")
        vc = cfg.gain_v_per_v * cfg.u_center_v + cfg.offset_v
        if not cfg.v_out_min < vc < cfg.v_out_max:
            raise c.err(f"{path}.u_center_v", cfg.u_center_v, "a centre whose amplifier output is inside the rails")
        return cfg


@dataclass(frozen=True)
class MpiConfig(_Plain):
    """Identified mPI parameter set of one axis (twin mode), same meaning as pzctl.mpi.params.AxisParams:
    y = S[H[x − x0] + K[x − x0] + offset] with x the amplifier input [V] and y in µm."""

    r_h: tuple[float, ...] = (0.0,)
    w_h: tuple[float, ...] = (20.0,)
    r_s: tuple[float, ...] = (0.0,)
    w_s: tuple[float, ...] = (1.0,)
    r_k: tuple[float, ...] = (0.0,)
    lam: tuple[float, ...] = (1.0,)
    w_k: tuple[tuple[float, ...], ...] = ((0.0,),)
    offset: float = 0.0
    x0: float | None = None  # None: the amplifier's u_center_v

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx) -> MpiConfig:
        d = c.mapping(d, path, tuple(f.name for f in fields(cls)))
        r_h = c.numlist(d, "r_h", path, list(cls.r_h), lo=0)
        w_h = c.numlist(d, "w_h", path, list(cls.w_h))
        r_s = c.numlist(d, "r_s", path, list(cls.r_s))
        w_s = c.numlist(d, "w_s", path, list(cls.w_s))
        r_k = c.numlist(d, "r_k", path, list(cls.r_k), lo=0)
        lam = c.numlist(d, "lam", path, list(cls.lam), lo=0)
        raw = d.get("w_k", [list(r) for r in cls.w_k])
        if isinstance(raw, (list, tuple)) and raw and not isinstance(raw[0], (list, tuple)):
            raw = [[v] * len(lam) for v in raw] if len(raw) == len(r_k) else [raw]
        if not isinstance(raw, (list, tuple)) or len(raw) != len(r_k):
            raise c.err(f"{path}.w_k", raw, f"a {len(r_k)}×{len(lam)} nested list (r_k × lam)")
        w_k = []
        for i, row in enumerate(raw):
            vals = c.numlist({"row": row}, "row", f"{path}.w_k[{i}]", None, lo=0)
            if len(vals) != len(lam):
                raise c.err(f"{path}.w_k[{i}]", row, f"{len(lam)} values (one per eigenvalue)")
            w_k.append(vals)
        if len(w_h) != len(r_h):
            raise c.err(f"{path}.w_h", list(w_h), f"{len(r_h)} values (one per r_h)")
        if len(w_s) != len(r_s):
            raise c.err(f"{path}.w_s", list(w_s), f"{len(r_s)} values (one per r_s)")
        x0 = d.get("x0")
        if x0 is not None:
            x0 = c.num(d, "x0", path, 0.0)
        cfg = cls(r_h, w_h, r_s, w_s, r_k, lam, tuple(w_k), c.num(d, "offset", path, 0.0), x0)
        try:
            cfg.axis_params(1e-4, 0.0).validate(path)
        except Exception as exc:  # ModelError: report it as a config problem at this key
            raise c.err(path, "mPI parameter set", f"a valid, invertible set ({exc})") from exc
        return cfg

    def axis_params(self, ts: float, x0_default: float):
        from pzctl.mpi.params import AxisParams

        return AxisParams(
            r_h=self.r_h, w_h=self.w_h, r_s=self.r_s, w_s=self.w_s, r_k=self.r_k, lam=self.lam,
            w_k=[list(r) for r in self.w_k], ts=ts, offset=self.offset,
            x0=x0_default if self.x0 is None else self.x0,
        )

    _omit_none: ClassVar[tuple[str, ...]] = ("x0",)


@dataclass(frozen=True)
class HysteresisConfig(_Plain):
    """Rate-independent hysteresis of one axis.

    kind "preisach": a discrete Preisach model written as a bank of ``n_plays`` play operators with
    thresholds r_i = i·r_max_v/(n_plays−1) on the centred amplifier output x = v − v_center [V], each
    followed by its own quadratic output function g_i(z) = w_i·(z + a·z²/(2 r_max_v)) (a = asymmetry):
    that is a Preisach density μ(r, s) = w(r)·(1 + a·s/r_max_v), which depends on the loop centre s,
    so minor loops are not congruent and no PI/mPI model represents it exactly.
    Weights: w_0 = (1 − width)·scale, w_{i≥1} ∝ exp(−r_i/decay_v) summing to width·scale.
    kind "twin": the identified mPI parameter set in ``mpi`` (creep then comes from the mPI model).
    """

    kind: str = "preisach"
    n_plays: int = 40
    r_max_v: float = 75.0
    scale_um_per_v: float = 1.35
    width: float = 0.5
    decay_v: float = 25.0
    asymmetry: float = 0.1
    mpi: MpiConfig | None = None

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx) -> HysteresisConfig:
        d = c.mapping(d, path, tuple(f.name for f in fields(cls)))
        kind = c.str_(d, "kind", path, cls.kind, ("preisach", "twin"))
        mpi = None
        if kind == "twin":
            if "mpi" not in d:
                raise c.err(f"{path}.mpi", None, "an mPI parameter set (kind: twin)")
            mpi = MpiConfig.parse(d["mpi"], f"{path}.mpi", c)
        elif d.get("mpi") is not None:
            mpi = MpiConfig.parse(d["mpi"], f"{path}.mpi", c)
        return cls(
            kind=kind,
            n_plays=c.int_(d, "n_plays", path, cls.n_plays, lo=2, hi=400),
            r_max_v=c.num(d, "r_max_v", path, cls.r_max_v, lo=0, lo_open=True),
            scale_um_per_v=c.num(d, "scale_um_per_v", path, cls.scale_um_per_v, lo=0, lo_open=True),
            width=c.num(d, "width", path, cls.width, lo=0, hi=1, hi_open=True),
            decay_v=c.num(d, "decay_v", path, cls.decay_v, lo=0, lo_open=True),
            asymmetry=c.num(d, "asymmetry", path, cls.asymmetry, lo=-1, hi=1, lo_open=True, hi_open=True),
            mpi=mpi,
        )

    _omit_none: ClassVar[tuple[str, ...]] = ("mpi",)


@dataclass(frozen=True)
class CreepConfig(_Plain):
    """Linear log(t)-type creep: q = h + per_decade·Σ_j lag_j[h], one first-order lag per decade with
    time constants log-spaced from tau_min_s to tau_max_s: after a step, +per_decade of the step per
    decade of time in between."""

    per_decade: float = 0.015
    tau_min_s: float = 0.01
    tau_max_s: float = 1.0e4

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx) -> CreepConfig:
        d = c.mapping(d, path, tuple(f.name for f in fields(cls)))
        cfg = cls(
            per_decade=c.num(d, "per_decade", path, cls.per_decade, lo=0, hi=0.2),
            tau_min_s=c.num(d, "tau_min_s", path, cls.tau_min_s, lo=0, lo_open=True),
            tau_max_s=c.num(d, "tau_max_s", path, cls.tau_max_s, lo=0, lo_open=True),
        )
        if cfg.tau_max_s < cfg.tau_min_s:
            raise c.err(f"{path}.tau_max_s", cfg.tau_max_s, f">= tau_min_s ({cfg.tau_min_s:g})")
        return cfg

    @property
    def taus(self) -> tuple[float, ...]:
        n = max(1, round(math.log10(self.tau_max_s / self.tau_min_s)) + 1)
        if n == 1:
            return (self.tau_min_s,)
        return tuple(self.tau_min_s * (self.tau_max_s / self.tau_min_s) ** (i / (n - 1)) for i in range(n))


@dataclass(frozen=True)
class DynamicsConfig(_Plain):
    """First structural mode of the axis: ω²/(s² + 2ζωs + ω²), DC gain 1."""

    freq_hz: float = 330.0
    damping: float = 0.05

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx) -> DynamicsConfig:
        d = c.mapping(d, path, tuple(f.name for f in fields(cls)))
        return cls(
            freq_hz=c.num(d, "freq_hz", path, cls.freq_hz, lo=0, lo_open=True),
            damping=c.num(d, "damping", path, cls.damping, lo=0, lo_open=True, hi=10),
        )


@dataclass(frozen=True)
class SensorConfig(_Plain):
    """Strain-gauge position sensor: y = p + offset + white noise, quantised to ``resolution_um``."""

    noise_rms_um: float = 0.0015
    resolution_um: float = 0.002
    offset_um: float = 0.0

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx) -> SensorConfig:
        d = c.mapping(d, path, tuple(f.name for f in fields(cls)))
        return cls(
            noise_rms_um=c.num(d, "noise_rms_um", path, cls.noise_rms_um, lo=0),
            resolution_um=c.num(d, "resolution_um", path, cls.resolution_um, lo=0),
            offset_um=c.num(d, "offset_um", path, cls.offset_um),
        )


@dataclass(frozen=True)
class AxisConfig(_Plain):
    name: str
    sensitivity_um_per_v: float = 20.0
    amplifier: AmplifierConfig = field(default_factory=AmplifierConfig)
    hysteresis: HysteresisConfig = field(default_factory=HysteresisConfig)
    creep: CreepConfig = field(default_factory=CreepConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)

    _KEYS = ("sensitivity_um_per_v", "amplifier", "hysteresis", "creep", "dynamics", "sensor")

    @classmethod
    def parse(cls, name: str, d: Any, path: str, c: _Ctx) -> AxisConfig:
        d = c.mapping(d, path, cls._KEYS)
        return cls(
            name=name,
            sensitivity_um_per_v=c.num(d, "sensitivity_um_per_v", path, 20.0, lo=0, lo_open=True),
            amplifier=AmplifierConfig.parse(d.get("amplifier"), f"{path}.amplifier", c),
            hysteresis=HysteresisConfig.parse(d.get("hysteresis"), f"{path}.hysteresis", c),
            creep=CreepConfig.parse(d.get("creep"), f"{path}.creep", c),
            dynamics=DynamicsConfig.parse(d.get("dynamics"), f"{path}.dynamics", c),
            sensor=SensorConfig.parse(d.get("sensor"), f"{path}.sensor", c),
        )

    _omit: ClassVar[tuple[str, ...]] = ("name",)


# ---- coupling ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CouplingConfig(_Plain):
    """Linear cross-coupling: axis i's structural input is q_i + Σ_j g_ij·F(s)·q_j, with q the actuator
    displacements [µm] and F(s) = (1 + s/ω_z)/(1 + s/ω_p) (DC gain 1, growing with frequency when
    pole_hz > zero_hz). ``gains`` keys are "ij" = onto axis i from axis j (e.g. "xy": y on x)."""

    gains: tuple[tuple[str, float], ...] = ()
    zero_hz: float = 40.0
    pole_hz: float = 160.0

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx, axes: tuple[str, ...]) -> CouplingConfig:
        d = c.mapping(d, path, ("gains", "zero_hz", "pole_hz"))
        g = c.mapping(d.get("gains"), f"{path}.gains")
        gains = []
        for k in g:
            if not (isinstance(k, str) and len(k) == 2 and k[0] in axes and k[1] in axes and k[0] != k[1]):
                raise c.err(f"{path}.gains.{k}", g[k], "a key 'ij' of two different axis names (onto i from j)")
            gains.append((k, c.num(g, k, f"{path}.gains", 0.0, lo=-0.5, hi=0.5)))
        return cls(
            gains=tuple(gains),
            zero_hz=c.num(d, "zero_hz", path, cls.zero_hz, lo=0, lo_open=True),
            pole_hz=c.num(d, "pole_hz", path, cls.pole_hz, lo=0, lo_open=True),
        )

    def to_dict(self) -> dict[str, Any]:
        return {"gains": dict(self.gains), "zero_hz": self.zero_hz, "pole_hz": self.pole_hz}


# ---- effects ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DelayEffect(_Plain):
    """Pure latency: the input reaches the amplifier ``samples`` samples late, the measurement reaches the
    caller ``output_samples`` samples late."""

    enabled: bool = False
    samples: int = 0
    output_samples: int = 0
    axes: tuple[str, ...] = ("x", "y", "z")


@dataclass(frozen=True)
class RateDependenceEffect(_Plain):
    """Rate-dependent hysteresis (rate-dependent PI form, thresholds r_i + β|v̇|): every play threshold,
    including the r = 0 one, grows by threshold_v·ρ/rate_ref_v_per_s [V_amp], with ρ the |dv/dt| of the
    amplifier output [V_amp/s] low-passed with time constant tau_s. The loop opens wider the faster it
    is driven; at low rates the stage is rate independent."""

    enabled: bool = False
    threshold_v: float = 2.0
    rate_ref_v_per_s: float = 200.0
    tau_s: float = 0.05
    axes: tuple[str, ...] = ("x", "y", "z")


@dataclass(frozen=True)
class DriftEffect(_Plain):
    """Thermal drift added to the position: rate_um_per_s·t + exp_amplitude_um·(1 − e^{−t/tau_s}),
    t from reset."""

    enabled: bool = False
    rate_um_per_s: float = 0.002
    exp_amplitude_um: float = 0.3
    tau_s: float = 600.0
    axes: tuple[str, ...] = ("x", "y", "z")


@dataclass(frozen=True)
class ResonanceEffect(_Plain):
    """An extra lightly damped mode in series with the structure: ω²/(s² + 2ζωs + ω²) (DC gain 1),
    discretised by Tustin with pre-warping at freq_hz."""

    enabled: bool = False
    freq_hz: float = 120.0
    damping: float = 0.02
    axes: tuple[str, ...] = ("x", "y")


@dataclass(frozen=True)
class CrossCouplingEffect(_Plain):
    """Nonlinear cross-coupling: the coupling gain grows with the other axis's position, Δp_i = c_ij·p_j²
    (c_ij in 1/µm; keys "ij" = onto i from j), e.g. flexure arc motion."""

    enabled: bool = False
    coefficients_per_um: tuple[tuple[str, float], ...] = (("xy", 2.0e-4), ("yx", 2.0e-4))

    def to_dict(self) -> dict[str, Any]:
        return {"enabled": self.enabled, "coefficients_per_um": dict(self.coefficients_per_um)}


@dataclass(frozen=True)
class SensorNonlinearityEffect(_Plain):
    """Gauge error: y = p + quadratic·p²/range_um + cubic·p³/range_um² (the error at p = range_um is
    (quadratic + cubic)·range_um)."""

    enabled: bool = False
    quadratic: float = 0.002
    cubic: float = 0.001
    range_um: float = 100.0
    axes: tuple[str, ...] = ("x", "y", "z")


@dataclass(frozen=True)
class PeriodicDisturbanceEffect(_Plain):
    """Mains hum on the measurement: amplitude_um·sin(2π·freq_hz·t + phase_deg), t from reset."""

    enabled: bool = False
    freq_hz: float = 50.0
    amplitude_um: float = 0.01
    phase_deg: float = 0.0
    axes: tuple[str, ...] = ("x", "y", "z")


@dataclass(frozen=True)
class SaturationEffect(_Plain):
    """A weaker amplifier: output rails narrowed to [v_out_min, v_out_max] [V] and slew limited to
    slew_v_per_s [V/s] (the tighter of this and the amplifier's own values applies)."""

    enabled: bool = False
    v_out_min: float = 0.0
    v_out_max: float = 120.0
    slew_v_per_s: float = 2000.0
    axes: tuple[str, ...] = ("x", "y", "z")


_EFFECTS: dict[str, type] = {
    "delay": DelayEffect,
    "rate_dependence": RateDependenceEffect,
    "drift": DriftEffect,
    "resonance": ResonanceEffect,
    "cross_coupling": CrossCouplingEffect,
    "sensor_nonlinearity": SensorNonlinearityEffect,
    "periodic_disturbance": PeriodicDisturbanceEffect,
    "saturation": SaturationEffect,
}

# numeric constraints per effect field: (lo, lo_open)
_EFFECT_LIMITS: dict[str, tuple[float | None, bool]] = {
    "threshold_v": (0.0, False), "rate_ref_v_per_s": (0.0, True), "tau_s": (0.0, True), "freq_hz": (0.0, True),
    "damping": (0.0, True), "range_um": (0.0, True), "amplitude_um": (0.0, False),
    "slew_v_per_s": (0.0, True), "exp_amplitude_um": (None, False), "rate_um_per_s": (None, False),
    "quadratic": (None, False), "cubic": (None, False), "phase_deg": (None, False),
    "v_out_min": (None, False), "v_out_max": (None, False),
}


@dataclass(frozen=True)
class EffectsConfig(_Plain):
    delay: DelayEffect = field(default_factory=DelayEffect)
    rate_dependence: RateDependenceEffect = field(default_factory=RateDependenceEffect)
    drift: DriftEffect = field(default_factory=DriftEffect)
    resonance: ResonanceEffect = field(default_factory=ResonanceEffect)
    cross_coupling: CrossCouplingEffect = field(default_factory=CrossCouplingEffect)
    sensor_nonlinearity: SensorNonlinearityEffect = field(default_factory=SensorNonlinearityEffect)
    periodic_disturbance: PeriodicDisturbanceEffect = field(default_factory=PeriodicDisturbanceEffect)
    saturation: SaturationEffect = field(default_factory=SaturationEffect)

    @classmethod
    def parse(cls, d: Any, path: str, c: _Ctx, axes: tuple[str, ...]) -> EffectsConfig:
        d = c.mapping(d, path, tuple(_EFFECTS))
        out = {}
        for name, ecls in _EFFECTS.items():
            p = f"{path}.{name}"
            e = c.mapping(d.get(name), p, tuple(f.name for f in fields(ecls)))
            kw: dict[str, Any] = {}
            for f in fields(ecls):
                default = f.default
                if f.name == "enabled":
                    kw[f.name] = c.bool_(e, "enabled", p, False)
                elif f.name == "axes":
                    kw[f.name] = c.axes_list(e, "axes", p, tuple(a for a in default if a in axes) or axes, axes)
                elif f.name in ("samples", "output_samples"):
                    kw[f.name] = c.int_(e, f.name, p, default, lo=0, hi=10000)
                elif f.name == "coefficients_per_um":
                    dflt = {k: v for k, v in default if k[0] in axes and k[1] in axes}
                    g = c.mapping(e.get(f.name, dflt), f"{p}.{f.name}")
                    pairs = []
                    for k in g:
                        if not (isinstance(k, str) and len(k) == 2 and k[0] in axes and k[1] in axes
                                and k[0] != k[1]):
                            raise c.err(f"{p}.{f.name}.{k}", g[k], "a key 'ij' of two different axis names")
                        pairs.append((k, c.num(g, k, f"{p}.{f.name}", 0.0, lo=-0.01, hi=0.01)))
                    kw[f.name] = tuple(pairs)
                else:
                    lo, lo_open = _EFFECT_LIMITS.get(f.name, (None, False))
                    kw[f.name] = c.num(e, f.name, p, default, lo=lo, lo_open=lo_open)
            eff = ecls(**kw)
            if name == "saturation" and eff.v_out_max <= eff.v_out_min:
                raise c.err(f"{p}.v_out_max", eff.v_out_max, f"> v_out_min ({eff.v_out_min:g})")
            out[name] = eff
        return cls(**out)


# ---- the whole stage --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StageConfig(_Plain):
    name: str
    sample_rate_hz: float
    axes: tuple[AxisConfig, ...]
    coupling: CouplingConfig
    effects: EffectsConfig

    @property
    def axis_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.axes)

    def axis(self, name: str) -> AxisConfig:
        for a in self.axes:
            if a.name == name:
                return a
        raise KeyError(name)

    @classmethod
    def from_dict(cls, d: Any, where: str | None = None, lines: Mapping[str, int] | None = None) -> StageConfig:
        c = _Ctx(where, lines)
        d = c.mapping(d, "", ("stage", "axes", "coupling", "effects"))
        st = c.mapping(d.get("stage"), "stage", ("name", "sample_rate_hz", "description"))
        name = c.str_(st, "name", "stage", "sim-stage")
        rate = c.num(st, "sample_rate_hz", "stage", 5000.0, lo=10.0, hi=1.0e6)
        ax = c.mapping(d.get("axes"), "axes")
        if not ax:
            raise c.err("axes", d.get("axes"), "a mapping of at least one axis (x, y, z)")
        names = tuple(ax)
        for n in names:
            if n not in ("x", "y", "z"):
                raise c.err(f"axes.{n}", ax[n], "axis names among x, y, z")
        axes = tuple(AxisConfig.parse(n, ax[n], f"axes.{n}", c) for n in names)
        return cls(
            name=name, sample_rate_hz=rate, axes=axes,
            coupling=CouplingConfig.parse(d.get("coupling"), "coupling", c, names),
            effects=EffectsConfig.parse(d.get("effects"), "effects", c, names),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "stage": {"name": self.name, "sample_rate_hz": self.sample_rate_hz},
            "axes": {a.name: a.to_dict() for a in self.axes},
            "coupling": self.coupling.to_dict(),
            "effects": self.effects.to_dict(),
        }

    def to_yaml(self, path: str | Path | None = None) -> str:
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=110)
        if path is not None:
            Path(path).write_text(text)
        return text

    def with_overrides(self, overrides: Mapping[str, Any] | None) -> StageConfig:
        if not overrides:
            return self
        return StageConfig.from_dict(merge(self.to_dict(), overrides), where="<overrides>")


def merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Recursive merge of ``over`` into a deep copy of ``base`` (mappings merge, anything else replaces)."""
    out = copy.deepcopy(dict(base))
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_config(path: str | Path, overrides: Mapping[str, Any] | None = None) -> StageConfig:
    path = Path(path)
    text = read_referenced(path, "stage file")  # a regular file, size-capped
    raw, lines = load_yaml_lines(text, str(path))  # the one validator's YAML: errors name file:line
    if overrides:
        raw = merge(raw or {}, overrides)
    return StageConfig.from_dict(raw, where=str(path), lines=lines)
