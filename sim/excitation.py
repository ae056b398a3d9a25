"""A rich, non-periodic excitation for identification and discrepancy analysis.

Per axis, independently drawn: random steps with random dwell times (their corners excite the
dynamics), plus a sum of sines at incommensurate random frequencies (0.1–6 Hz: major and minor loops
at several rates), plus low-pass filtered noise (≈ 0–25 Hz), scaled into the input range. Nothing
repeats, so no tone in the data can be mistaken for the excitation's own period.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import butter, sosfilt


def rich_excitation(n: int, ts: float, n_axes: int, rng: np.random.Generator, *, lo: float = 0.5,
                    hi: float = 9.5, step_share: float = 0.45, preamble_s: float = 1.0) -> np.ndarray:
    """Inputs (n, n_axes) [V] within [lo, hi]. Each axis starts with one full-range triangle of
    ``preamble_s`` (centre → hi → lo → centre, a major loop) so that any fit part covers the whole input
    range; the axes take turns (axis i in slot i, the others at the centre meanwhile), so no two inputs
    are ever correlated, which a cross-axis term would otherwise hide in the other axis's hysteresis."""
    t = np.arange(n) * ts
    out = np.empty((n, n_axes))
    sos = butter(2, min(25.0 * 2 * ts, 0.9), output="sos")
    for i in range(n_axes):
        steps = np.empty(n)
        k = 0
        while k < n:
            dwell = int(max(0.04, rng.exponential(0.25)) / ts)
            steps[k : k + dwell] = rng.uniform(-1, 1)
            k += dwell
        f = np.exp(rng.uniform(np.log(0.1), np.log(6.0), 5))
        amp = rng.uniform(0.3, 1.0, 5) / np.sqrt(f / 0.1) ** 0.5
        sines = (amp[None, :] * np.sin(2 * np.pi * f[None, :] * t[:, None] + rng.uniform(0, 2 * np.pi, 5))).sum(1)
        sines /= np.max(np.abs(sines)) + 1e-12
        noise = sosfilt(sos, rng.standard_normal(n))
        noise /= np.max(np.abs(noise)) + 1e-12
        s = step_share * steps + (1 - step_share) * (0.75 * sines + 0.25 * noise)
        s /= np.max(np.abs(s)) + 1e-12
        npre = min(int(preamble_s / ts), n // (2 * n_axes))
        if npre > 3:
            tri = np.interp(np.linspace(0, 1, npre), [0, 0.25, 0.75, 1.0], [0.0, 1.0, -1.0, 0.0])
            start = n_axes * npre
            ramp = np.clip(np.arange(n - start) / max(int(0.2 / ts), 1), 0, 1)  # blend into the rich part
            pre = np.zeros(start)
            pre[i * npre : (i + 1) * npre] = tri
            s = np.concatenate((pre, s[start:] * ramp))
        out[:, i] = 0.5 * (lo + hi) + 0.5 * (hi - lo) * s
    return out
