"""Actuators outside the mPI class, written for the identification tests, and the lab-pair proxy.

- :func:`bouc_wen`: the Bouc–Wen hysteresis of a piezo stack, y = d·u − h with
  dh = α·d·du − β·|du|·|h|^(n−1)·h − γ·du·|h|^n (rate independent, a smooth loop whose shape depends on
  the amplitude, not a superposition of plays), integrated per sample on a fine grid;
- :func:`lab_actuator`: Bouc–Wen plus what makes a real actuator rate dependent at a 200 Hz sample rate —
  a first-order sensor/amplifier lag, a transport delay, a small log-like creep and sensor noise —
  simulated at 2 kHz and block-averaged (the ADC's anti-alias integration) to 200 Hz;
- :func:`lab_pair`: the held-back pair's situation (issue 11): an identification record (one trajectory,
  slow) and a test record with another trajectory and input rates up to 3× faster, same voltage range.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import lfilter

from pzctl.data import Record


def bouc_wen(u: np.ndarray, *, d: float = 0.16, alpha: float = 0.45, beta: float = 0.012, gamma: float = 0.004,
             n: float = 1.0, h0: float = 0.0) -> np.ndarray:
    """Bouc–Wen output y = d·u − h [µm] for inputs u [V] (per-sample increments; the sample grid must be
    fine enough that d·|du| is small against the loop)."""
    u = np.asarray(u, dtype=float)
    du = np.diff(u, prepend=u[0])
    h = np.empty_like(u)
    hk = h0
    for k in range(u.size):
        a = abs(hk)
        hk = hk + alpha * d * du[k] - beta * abs(du[k]) * a ** (n - 1.0) * hk - gamma * du[k] * a**n
        h[k] = hk
    return d * u - h


def lab_actuator(u_fine: np.ndarray, fs_fine: float, *, decim: int, lag_s: float = 0.006, delay_s: float = 0.01,
                 creep: float = 0.02, noise_um: float = 0.02, seed: int = 0) -> np.ndarray:
    """The measured output at fs_fine/decim for inputs u_fine at fs_fine (the ADC averages each block)."""
    y = bouc_wen(u_fine)
    # log-like creep: equal weights over decades of first-order lags on the input (mpi-notes §3.2)
    for tau in (0.1, 1.0, 10.0):
        a = np.exp(-1.0 / (fs_fine * tau))
        y = y + creep * 0.16 * (lfilter([1 - a], [1, -a], u_fine, zi=[a * u_fine[0]])[0] - u_fine)
    a = np.exp(-1.0 / (fs_fine * lag_s))
    y = lfilter([1 - a], [1, -a], y, zi=[a * y[0]])[0]
    nd = round(delay_s * fs_fine)
    y = np.concatenate((np.full(nd, y[0]), y[: y.size - nd]))
    if decim == 1:
        return y
    nb = y.size // decim
    y = y[: nb * decim].reshape(nb, decim).mean(axis=1)
    rng = np.random.default_rng(seed)
    return y + rng.normal(0.0, noise_um, y.size)


def lab_pair(seed: int = 0, fs: float = 200.0, factor: int = 10) -> tuple[Record, Record]:
    """(A, B) cut from one continuous run of one actuator (so each record starts from the state the
    previous motion left, unknown to the fit):

    earlier use (random steps and sweeps) → 2 s rest → **A**: 60 s of a slow amplitude-modulated sine
    (≈0.3 Hz) → a return move and 1 s rest at the low end → **B**: 39 s of triangles at 2× A's peak input
    rate, then a sine chirp whose rate grows to 3× A's peak rate; both over the same voltage range."""
    rng = np.random.default_rng(seed)
    ff = fs * factor
    v_lo, v_hi = 0.0, 100.0
    mid, half = 0.5 * (v_lo + v_hi), 0.5 * (v_hi - v_lo)
    # earlier use: 8 s of smoothed random steps over most of the range, then back to the middle
    n_pre = int(8 * ff)
    steps = np.repeat(rng.uniform(v_lo + 5, v_hi - 5, 16), n_pre // 16)
    a = np.exp(-1.0 / (0.15 * ff))
    pre = lfilter([1 - a], [1, -a], steps, zi=[a * mid])[0]
    back = np.linspace(pre[-1], mid, int(1.0 * ff))
    rest_a = np.full(int(2 * ff), mid)
    # A
    ta = np.arange(int(60 * ff)) / ff
    f_a = 0.3 + 0.02 * rng.uniform()
    env = 0.75 + 0.25 * np.sin(2 * np.pi * ta / 20.0)
    ua = mid + half * 0.98 * env * np.sin(2 * np.pi * f_a * ta)
    peak_rate_a = float(np.max(np.abs(np.diff(ua))) * ff)
    # between: down to the low end, rest there
    low = v_lo + 0.02 * half
    between = np.concatenate((np.linspace(ua[-1], low, int(1.5 * ff)), np.full(int(1.0 * ff), low)))
    # B: triangles at 2× A's peak rate, then (from a triangle's low point) a chirp up to 3× A's peak rate
    tb = np.arange(int(39 * ff)) / ff
    r2 = 2.0 * peak_rate_a
    span = 0.96 * 2 * half
    period = 2 * span / r2
    tri = np.abs(((tb / period) % 1.0) * 2 - 1)  # 1 → 0 → 1
    ub = low + (1 - tri) * span
    t_sw = np.ceil(19.0 / period) * period
    tc = tb[tb >= t_sw] - t_sw
    amp = 0.5 * span
    f0, f1 = f_a, 3.0 * peak_rate_a / (2 * np.pi * amp)
    ph = 2 * np.pi * (f0 * tc + 0.5 * (f1 - f0) / (tb[-1] - t_sw) * tc**2)
    ub[tb >= t_sw] = low + amp * (1 - np.cos(ph))
    parts = [pre, back, rest_a, ua, between, ub]
    u_all = np.concatenate(parts)
    y_all = lab_actuator(u_all, ff, decim=1, seed=seed)  # the plant at the fine rate, noise added below
    starts = np.cumsum([0] + [p.size for p in parts])

    def cut(i0: int, i1: int, name: str, s: int) -> Record:
        i0 -= i0 % factor
        nb = (i1 - i0) // factor
        u = u_all[i0 : i0 + nb * factor].reshape(nb, factor)[:, 0]  # the command held over each block
        y = y_all[i0 : i0 + nb * factor].reshape(nb, factor).mean(axis=1)  # the ADC integrates the block
        return Record(t=np.arange(nb) / fs, u={"x": u}, y={"x": y + np.random.default_rng(s).normal(0, 0.02, nb)},
                      source=name)

    return cut(starts[2], starts[4], "lab-proxy-A", seed * 2 + 1), cut(starts[4] + int(1.5 * ff), starts[6],
                                                                         "lab-proxy-B", seed * 2 + 2)
