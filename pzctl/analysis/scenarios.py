"""Hidden-effect scenarios: data from the rich simulated stage with one effect switched on, its
parameters and axis drawn from a seeded generator over physically sensible ranges.

Used by the tests (``tests/test_analysis.py``) and the documentation's detection table; the ranges
and the recovery tolerances are stated here once (docs/analysis.md repeats them).

The stage is the rich one (Preisach hysteresis with a centre-dependent density, log(t) creep, lead-lag
coupling, 330 Hz structural modes, sensor noise and quantisation), not the nominal twin, so the
analysis faces a real structural mismatch.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pzctl.analysis.excitation import rich_excitation
from pzctl.data import Record

#: the stage description used when config/xyz200m-sim.yaml is absent: defaults of the stage's schema,
#: two axes with antagonistic linear coupling
DEFAULT_STAGE: dict[str, Any] = {
    "stage": {"name": "analysis-test", "sample_rate_hz": 2000.0},
    "axes": {"x": {}, "y": {}},
    "coupling": {"gains": {"xy": -0.025, "yx": -0.02}, "zero_hz": 40.0, "pole_hz": 160.0},
}

STAGE_YAML = Path(__file__).resolve().parents[2] / "config" / "xyz200m-sim.yaml"


def stage_config(axes: tuple[str, ...] = ("x", "y"), effects: dict[str, Any] | None = None):
    """The rich stage description (the repository's xyz200m-sim.yaml if present, else DEFAULT_STAGE)
    restricted to ``axes``, with ``effects``."""
    import yaml

    from pzctl.sim.stage_config import StageConfig, merge

    if STAGE_YAML.exists():
        d = yaml.safe_load(STAGE_YAML.read_text())
        d["axes"] = {a: d["axes"][a] for a in axes}
        g = (d.get("coupling") or {}).get("gains") or {}
        d.setdefault("coupling", {})["gains"] = {k: v for k, v in g.items() if k[0] in axes and k[1] in axes}
        d["effects"] = {}
    else:
        d = merge(DEFAULT_STAGE, {})
        d["axes"] = {a: {} for a in axes}
    d = merge(d, {"effects": effects or {}})
    return StageConfig.from_dict(d, where="<scenario>")


def draw_effect(cause: str, rng: np.random.Generator, axes: tuple[str, ...]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(effects overrides for the stage, the truth: axis and parameters) for one hidden cause."""
    a = str(rng.choice(axes))

    def sgn() -> float:
        return float(rng.choice([-1.0, 1.0]))

    if cause == "delay":
        p = {"samples": int(rng.integers(3, 21)), "output_samples": 0}
    elif cause == "rate_dependence":
        p = {"threshold_v": float(rng.uniform(2.0, 6.0)), "rate_ref_v_per_s": 200.0,
             "tau_s": float(rng.uniform(0.02, 0.1))}
    elif cause == "drift":
        s = sgn()  # a warming amplifier: the exponential settling and the slow trend go the same way
        p = {"rate_um_per_s": s * float(rng.uniform(0.08, 0.2)),
             "exp_amplitude_um": s * float(rng.uniform(1.0, 3.0)), "tau_s": float(rng.uniform(3.0, 20.0))}
    elif cause == "resonance":
        p = {"freq_hz": float(rng.uniform(60.0, 200.0)), "damping": float(rng.uniform(0.01, 0.05))}
    elif cause == "cross_coupling":
        b = str(rng.choice([x for x in axes if x != a]))
        c = sgn() * float(rng.uniform(6e-4, 1.5e-3))
        return ({"cross_coupling": {"enabled": True, "coefficients_per_um": {a + b: c}}},
                {"axis": a, "from": b, "coefficients_per_um": {a + b: c}})
    elif cause == "sensor_nonlinearity":
        p = {"quadratic": sgn() * float(rng.uniform(0.01, 0.03)), "cubic": sgn() * float(rng.uniform(0.01, 0.03)),
             "range_um": 100.0}
    elif cause == "periodic_disturbance":
        p = {"freq_hz": float(rng.uniform(20.0, 300.0)), "amplitude_um": float(rng.uniform(0.8, 2.0)),
             "phase_deg": float(rng.uniform(0.0, 360.0))}
    elif cause == "saturation":
        p = {"v_out_min": float(rng.uniform(10.0, 25.0)), "v_out_max": float(rng.uniform(115.0, 135.0)),
             "slew_v_per_s": float(rng.uniform(1500.0, 6000.0))}
    else:
        raise ValueError(f"unknown cause {cause!r}")
    eff = {cause: dict(p, enabled=True, axes=[a])}
    return eff, dict(p, axis=a)


def make_record(effects: dict[str, Any] | None, seed: int, *, seconds: float = 12.0, fs: float = 1000.0,
                axes: tuple[str, ...] = ("x", "y")) -> tuple[Record, Any]:
    """Simulate the rich stage on a rich excitation; returns (record, the stage's config without effects)."""
    from pzctl.sim.stage import Stage

    cfg = stage_config(axes, effects)
    stage = Stage(cfg, seed=seed, ts=1.0 / fs)
    n = round(seconds * fs)
    rng = np.random.default_rng(10_000 + seed)
    lo = float(max(stage.v_min.max(), 0.0)) + 0.05 * float(np.min(stage.v_max - stage.v_min))
    hi = float(stage.v_max.min()) - 0.05 * float(np.min(stage.v_max - stage.v_min))
    U = rich_excitation(n, 1.0 / fs, len(axes), rng, lo=lo, hi=hi)
    Y = stage.simulate(U)
    t = np.arange(n) / fs
    rec = Record(t=t, u={a: U[:, i].copy() for i, a in enumerate(axes)},
                 y={a: Y[:, i].copy() for i, a in enumerate(axes)}, source=f"<sim seed {seed}>")
    return rec, stage_config(axes, None)
