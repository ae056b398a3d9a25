"""What a record can and cannot tell apart, decided from the record itself before any cause is named.

A cause is *not identifiable* from a record when the excitation cannot show it; the analysis then says
so ("not identifiable from this record, because …, would need …") instead of naming or dismissing it:

- ``sensor_nonlinearity``: a static gauge error acts after the structural mode, so it distorts step
  transients in a level-dependent way that an actuator-side nonlinearity (the mPI's superposition
  operator, before the mode) does not. Without steps at ≥ ``MIN_STEP_LEVELS`` distinct levels on the
  axis it is indistinguishable from the superposition operator.
- ``delay``, ``rate_dependence``: both change the output by ≈ (dy/dt)·(a few samples); when the
  record's rates are so low that a ``MIN_DELAY``-sample latency changes the output by less than a third
  of the nominal residual, neither can be seen.
- ``resonance``: needs input energy above ``RES_F_MIN`` Hz (steps or high lines).

Warnings (the causes stay candidates, but the answer may confuse them):
- a periodic input with few fundamental lines shows delay, rate dependence and a resonance all as a
  phase lag at the same few frequencies;
- an input whose lines are all harmonics/products of a few fundamentals hides tones at those frequencies.
"""

from __future__ import annotations

from typing import Any

import numpy as np

MIN_STEP_LEVELS = 3
MIN_DELAY = 3
RES_F_MIN = 20.0


def step_levels(u: np.ndarray, ts: float, after_s: float = 0.02) -> list[float]:
    """Levels the input steps to: a jump > 5 % of the range within one sample (a step, also on top of
    a multisine); its level is the mean input over ``after_s`` after the jump; distinct levels are
    ≥ 10 % of the range apart."""
    u = np.asarray(u, dtype=float)
    span = float(np.ptp(u)) or 1.0
    jumps = np.flatnonzero(np.abs(np.diff(u)) > 0.05 * span) + 1
    w = max(2, int(after_s / ts))
    levels: list[float] = []
    for k in jumps:
        seg = u[k : k + w]
        if seg.size == w:
            lv = float(seg.mean())
            if all(abs(lv - q) > 0.1 * span for q in levels):
                levels.append(lv)
    return levels


def n_steps(u: np.ndarray, ts: float) -> int:
    span = float(np.ptp(u)) or 1.0
    return int(np.sum(np.abs(np.diff(u)) > 0.05 * span))


def assess(U: np.ndarray, Yh: np.ndarray, resid: np.ndarray, ts: float, fit: slice, axes: tuple[str, ...],
           lines: list[tuple[float, float]]) -> dict[str, Any]:
    """``{"not_identifiable": {cause: {axis: reason}}, "warnings": [...], "excitation": {...}}``."""
    from pzctl.analysis.effects import excluded_tones

    out: dict[str, dict[str, str]] = {}
    warnings: list[str] = []
    exc: dict[str, Any] = {}
    tol = 2.0 / ((fit.stop - fit.start) * ts)
    from pzctl.analysis.effects import is_periodic

    fund = _fundamentals(lines, tol)
    periodic = (len(fund) == 1 and is_periodic(U[fit], ts, fund[0])) or 1 < len(fund) <= 4
    exc["fundamental_lines_hz"] = [round(f, 4) for f in fund[:8]]
    exc["periodic_like"] = periodic
    for i, a in enumerate(axes):
        u = U[fit, i]
        lv = step_levels(u, ts)
        ns = n_steps(u, ts)
        exc[a] = {"step_levels": len(lv), "steps": ns}
        if len(lv) < MIN_STEP_LEVELS:
            out.setdefault("sensor_nonlinearity", {})[a] = (
                f"not identifiable from this record, because the fit part has steps at {len(lv)} level(s) on "
                f"axis {a} (a gauge error after the mode shows only as level-dependent step transients, "
                f"otherwise it is the superposition operator's job); would need steps at >= {MIN_STEP_LEVELS} "
                "levels")
        # what a MIN_DELAY-sample latency would change, against the measurement noise (estimated from the
        # residual's second differences: robust to everything slower than the sample rate; not the whole
        # residual, which contains the effect itself)
        dy = np.diff(Yh[fit, i])
        effect = float(np.sqrt(np.mean(dy**2))) * MIN_DELAY
        d2 = np.diff(resid[fit, i], 2)
        noise = float(np.median(np.abs(d2 - np.median(d2)))) / 0.6745 / np.sqrt(6.0)
        exc[a]["delay_effect_um"] = effect
        exc[a]["noise_um"] = noise
        if effect < 3 * noise:
            why = (f"not identifiable from this record, because a {MIN_DELAY}-sample latency changes axis {a}'s "
                   f"output by {effect:.3g} µm rms, less than 3x the measurement noise ({noise:.3g} µm); "
                   "would need faster inputs (steps, higher frequencies)")
            out.setdefault("delay", {})[a] = why
            out.setdefault("rate_dependence", {})[a] = why.replace("latency changes", "latency (the size of "
                                                                   "a rate effect) changes")
        high = [f for f, _ in lines if f >= RES_F_MIN]
        if ns < 3 and not high:
            out.setdefault("resonance", {})[a] = (
                f"not identifiable from this record, because axis {a}'s input has no step and no line above "
                f"{RES_F_MIN:g} Hz, so no mode above that is excited; would need steps or a broadband input")
    if periodic:
        warnings.append(
            f"periodic input (fundamental lines {', '.join(f'{f:.3g}' for f in fund)} Hz): delay, rate_dependence "
            "and resonance all show as phase lag at these few frequencies and may be confused; a multisine "
            "or steps would separate them")
        n_ex = excluded_tones(lines, 0.5 / ts, tol, periodic=len(fund) == 1).size
        warnings.append(f"{n_ex} frequencies (harmonics/products of the input's lines, ±{tol:.3g} Hz) are not "
                        "taken for periodic disturbances: a tone there cannot be told from the plant's own "
                        "distortion of a periodic input")
    return {"not_identifiable": out, "warnings": warnings, "excitation": exc}


def _fundamentals(lines: list[tuple[float, float]], tol: float) -> list[float]:
    fund: list[float] = []
    for fk, _ in lines:
        if not any(round(fk / f0) >= 1 and abs(fk - round(fk / f0) * f0) <= tol for f0 in fund):
            fund.append(fk)
    return fund
