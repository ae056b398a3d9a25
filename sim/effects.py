"""The simulated stage's hidden effects as plain functions over arrays (``pzctl.sim.effects``).

One home for each effect's formula: the stage (``sim/stage.py``, per sample and in batch), the other
plant families (``sim/plants/``) and the analysis's twin (``pzctl/analysis/twin.py``) all call these,
so what the analysis fits is, by construction, what the stage runs. Every function accepts scalars or
arrays (broadcasting as numpy does) and allocates only its result.

The structural mode and the extra resonance are linear filters and live in ``sim/linear.py``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "cross_coupling_term", "drift", "narrowed_rails", "rate_coefficients", "rate_rho", "rate_rho_step",
    "sensor_coefficients", "sensor_distortion", "slew_limit", "tone",
]


# ---- amplifier: saturation ----------------------------------------------------------------------------

def narrowed_rails(lo: np.ndarray, hi: np.ndarray, slew: np.ndarray, mask: np.ndarray, v_out_min: float,
                   v_out_max: float, slew_v_per_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The amplifier's rails and slew [V_amp, V_amp/s] with the saturation effect on the axes in ``mask``:
    rails tightened to [v_out_min, v_out_max], slew to slew_v_per_s (never widened)."""
    return (np.where(mask, np.maximum(lo, v_out_min), lo), np.where(mask, np.minimum(hi, v_out_max), hi),
            np.where(mask, np.minimum(slew, slew_v_per_s), slew))


def slew_limit(V: np.ndarray, rs: np.ndarray | float, prev: np.ndarray | float) -> np.ndarray:
    """v(k) = clip(v_cmd(k), v(k−1) − rs, v(k−1) + rs) per column of V (N, n) [or (N,)], v(−1) = prev.

    Vectorised where the limit is inactive, sequential only where it acts (identical to the per-sample
    clip, bit for bit). ``rs`` is the per-sample step bound (slew·ts)."""
    one = np.ndim(V) == 1
    V = np.atleast_2d(np.asarray(V, dtype=float).T).T
    rs = np.broadcast_to(np.asarray(rs, dtype=float), (V.shape[1],))
    out = V.copy()
    n = V.shape[0]
    prev = np.broadcast_to(np.asarray(prev, dtype=float), (V.shape[1],)).copy()
    k = 0
    while k < n:
        d = np.diff(np.vstack([prev[None, :], out[k:]]), axis=0)
        bad = np.abs(d) > rs
        rows = np.flatnonzero(bad.any(axis=1))
        if rows.size == 0:
            break
        k += int(rows[0])
        if k > 0:
            prev = out[k - 1].copy()
        # sequential until every axis follows its command again
        while k < n:
            v = np.clip(V[k], prev - rs, prev + rs)
            out[k] = v
            prev = v
            k += 1
            if np.array_equal(v, V[k - 1]):
                break
        if k < n:
            prev = out[k - 1].copy()
    return out[:, 0] if one else out


# ---- rate dependence ----------------------------------------------------------------------------------

def rate_coefficients(ts: float, tau_s: float) -> tuple[float, float]:
    """(a, b) of the low-pass ρ(k) = a·ρ(k−1) + b·|Δv(k)|/ts on the amplifier's rate (ZOH of 1/(τs+1))."""
    return math.exp(-ts / tau_s), -math.expm1(-ts / tau_s)


def rate_rho_step(rho: np.ndarray, x: np.ndarray, x_prev: np.ndarray, a: float, b_ts: float,
                  tmp: np.ndarray) -> np.ndarray:
    """One sample of ρ in place (``rho`` updated and returned); b_ts = b/ts; ``tmp`` a work array."""
    t = np.subtract(x, x_prev, out=tmp)
    np.abs(t, out=t)
    t *= b_ts
    rho *= a
    rho += t
    return rho


def rate_rho(X: np.ndarray, ts: float, tau_s: float, x_prev: np.ndarray | float = 0.0,
             rho_prev: np.ndarray | float = 0.0) -> np.ndarray:
    """ρ over a block X (N, n) [or (N,)] of the amplifier output [V_amp]: low-passed |dv/dt| [V_amp/s],
    continuing from the previous sample x_prev and state rho_prev. The play thresholds then grow by
    threshold_v·ρ/rate_ref_v_per_s."""
    from scipy.signal import lfilter

    one = np.ndim(X) == 1
    X = np.atleast_2d(np.asarray(X, dtype=float).T).T
    a, b = rate_coefficients(ts, tau_s)
    n = X.shape[1]
    xp = np.broadcast_to(np.asarray(x_prev, dtype=float), (n,))
    rp = np.broadcast_to(np.asarray(rho_prev, dtype=float), (n,))
    dX = np.abs(np.diff(np.vstack([xp[None, :], X]), axis=0))
    dX *= b / ts
    rho = np.empty_like(dX)
    for q in range(n):
        rho[:, q], _ = lfilter([1.0], [1.0, -a], dX[:, q], zi=[a * rp[q]])
    return rho[:, 0] if one else rho


# ---- output side ----------------------------------------------------------------------------------------

def cross_coupling_term(p_j: np.ndarray | float, c_per_um: float) -> np.ndarray | float:
    """Nonlinear cross-coupling onto axis i from axis j's position p_j [µm]: Δy_i = c_ij·p_j²."""
    return c_per_um * p_j**2


def drift(t: np.ndarray | float, rate_um_per_s: float, exp_amplitude_um: float, tau_s: float
          ) -> np.ndarray | float:
    """Thermal drift [µm] at time t since reset [s]: rate·t + A·(1 − e^{−t/τ})."""
    if np.ndim(t) == 0:
        return rate_um_per_s * t + exp_amplitude_um * -math.expm1(-t / tau_s)
    return rate_um_per_s * t + exp_amplitude_um * -np.expm1(-t / tau_s)


def sensor_coefficients(quadratic: float, cubic: float, range_um: float) -> tuple[float, float]:
    """(q2, q3) [1/µm, 1/µm²] of the gauge error y = p + q2·p² + q3·p³ from the YAML's relative terms."""
    return quadratic / range_um, cubic / range_um**2


def sensor_distortion(y: np.ndarray, q2: np.ndarray | float, q3: np.ndarray | float) -> np.ndarray:
    """The gauge error added to the position y [µm]: q2·y² + q3·y³ (a static map, after the mode)."""
    return y * y * (q2 + q3 * y)


def tone(t: np.ndarray | float, amplitude_um: np.ndarray | float, omega: float, phase_rad: float
         ) -> np.ndarray | float:
    """Periodic disturbance on the measurement [µm]: A·sin(ω t + φ) (ω = 2π f)."""
    if np.ndim(t) == 0:
        return amplitude_um * math.sin(omega * t + phase_rad)
    return amplitude_um * np.sin(omega * t + phase_rad)
