"""Plant family "boucwen_wiener": a two-axis piezo stage of a third class (neither ``sim/stage.py`` nor
``sim/plant_preisach.py``), written to test the model-discrepancy analysis on unseen plants. Per axis::

    u [V] ─► drive x = u − u_c ─(hard rails and slew limit, if on)
      ─► coupling ON THE INPUT through a lag  x_i + g_ij·lag(x_j)          (stage: on h, lead-lag)
      ─► creep on the input  + Σ γ_k lag_τk(·)
      ─► mode ω²/(s²+2ζωs+ω²) TUSTIN-discretised, WIENER order (dynamics before the hysteresis)
      ─► Bouc-Wen hysteresis (n = 1) on the mode output in the piezo form p = k·m − k_h·w (Low & Guo
         1995), passive (β ≥ |γ|), dissipation falling with the rate if on, plus a mild static
         asymmetry                                                           = p [µm]
      ─► (extra resonance: a parallel mode, (1 − r)·p + r·M₂(p))
      ─► + c·lag(p_j²) (cross-coupling) + drift r·t + q·t²
      ─► sensor: p + a·p|p|/R + b·p³/R² (if on), + mains tone with its 3rd harmonic, + noise,
         16-bit quantised, one sample of pipeline latency (+ the hidden output delay, if on) = y
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pzctl.sim import effects as fx
from pzctl.sim.linear import resonance_tustin
from pzctl.sim.plant_preisach import AXES, U_CENTER, U_RANGE, Plant, lag_filter, quantise16
from scipy.signal import lfilter

__all__ = ["AXES", "U_CENTER", "U_RANGE", "BoucWenWienerPlant", "bouc_wen", "draw_cause", "tustin_mode"]


def tustin_mode(freq_hz: float, damping: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """ω²/(s²+2ζωs+ω²) by the bilinear transform with pre-warping at ω (no latency of its own): the
    stage's own discretisation (``pzctl.sim.linear.resonance_tustin``)."""
    s = resonance_tustin(freq_hz, damping, ts)
    return s.b, s.a


def bouc_wen(x: np.ndarray, A: float, beta: float, gamma: float, rho_k: np.ndarray | None,
             dx_max: float = 0.01) -> np.ndarray:
    """dw = A·dx − s·(β|dx|w + γ dx|w|), s = 1/(1 + k·ρ) (rate dependence) or 1, integrated along the
    input path in sub-steps of at most ``dx_max`` (an input step is a path, not one Euler step: the
    model is rate independent only when the integration does not depend on the sampling)."""
    dx = np.diff(np.concatenate(([0.0], x))).tolist()
    s = [1.0] * len(dx) if rho_k is None else (1.0 / (1.0 + rho_k)).tolist()
    out = [0.0] * len(dx)
    w = 0.0
    for k, d in enumerate(dx):
        sk = s[k]
        m = int(abs(d) / dx_max) + 1
        h = d / m
        ah = abs(h)
        for _ in range(m):
            w += A * h - sk * (beta * ah * w + gamma * h * abs(w))
        out[k] = w
    return np.asarray(out)


@dataclass
class BoucWenWienerPlant(Plant):
    family: str = "boucwen_wiener"

    def __post_init__(self) -> None:
        rng = np.random.default_rng(9_100_019 + self.seed)
        self.axes = AXES
        self.modes = [(float(rng.uniform(200.0, 400.0)), float(rng.uniform(0.04, 0.1))) for _ in AXES]
        self.coupling = {(0, 1): float(rng.uniform(0.01, 0.04)), (1, 0): float(rng.uniform(-0.04, -0.01))}
        self.coupling_tau = float(rng.uniform(0.01, 0.03))
        self.creep = ((0.03, 0.3, 3.0, 30.0), tuple(float(rng.uniform(0.008, 0.015)) for _ in range(4)))
        # passive Bouc-Wen, β ≥ |γ| (Ismail, Ikhouane & Rodellar 2009, the model's thermodynamically
        # admissible class): w's slope is largest right after a reversal, so p = k·m − k_h·w has its
        # smallest slope there and the loop runs counter-clockwise (the position lags the input), as a
        # piezo's does. (Until round 4 this read β < γ with p = k·m + k_h·w: a clockwise loop, the output
        # ahead of the input — an active element, which no PI/mPI with positive play weights can be, so
        # the twin's plays all came out 0.) Loop opening 3–10 % of the stroke.
        self.bw = []
        for _ in AXES:
            gamma = float(rng.uniform(0.0, 0.08))
            beta = float(rng.uniform(0.15, 0.3))
            self.bw.append((1.0, beta, gamma))
        self.k_lin = [float(rng.uniform(5.0, 6.0)) for _ in AXES]   # µm/V of the reversible part
        self.k_hys = [float(rng.uniform(0.5, 1.0)) for _ in AXES]   # µm per unit w
        self.asym = [float(rng.uniform(-2e-3, 2e-3)) for _ in AXES]  # 1/µm, static output asymmetry
        self.noise_um = 0.004

    def simulate(self, U: np.ndarray) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        n, na = U.shape
        t = np.arange(n) * self.ts
        X = U - U_CENTER
        for i in range(na):
            e = self.on("saturation", i)
            if e:
                x = np.clip(X[:, i], float(e["v_min"]), float(e["v_max"]))
                X[:, i] = fx.slew_limit(x, float(e["slew_v_per_s"]) * self.ts, 0.0)
        Xc = X.copy()
        bl, al = lag_filter(self.coupling_tau, self.ts)
        for (i, j), g in self.coupling.items():
            Xc[:, i] += g * lfilter(bl, al, X[:, j])
        P = np.empty_like(Xc)
        for i in range(na):
            x = Xc[:, i]
            xc = x.copy()
            for tau, g in zip(*self.creep, strict=True):
                xc += g * lfilter(*lag_filter(tau, self.ts), x)
            m = lfilter(*tustin_mode(*self.modes[i], self.ts), xc)
            rk = None
            e = self.on("rate_dependence", i)
            if e:
                rk = float(e["k_s"]) * fx.rate_rho(m, self.ts, float(e["tau_s"]))
            A, beta, gamma = self.bw[i]
            p = self.k_lin[i] * m - self.k_hys[i] * bouc_wen(m, A, beta, gamma, rk)
            P[:, i] = p + self.asym[i] * p * p
            e = self.on("resonance", i)
            if e:
                r = float(e["share"])
                P[:, i] = (1 - r) * P[:, i] + r * lfilter(*tustin_mode(float(e["freq_hz"]), float(e["damping"]),
                                                                      self.ts), P[:, i])
        Y = P.copy()
        e = self.effects.get("cross_coupling")
        if e:
            i, j = AXES.index(e["onto"]), AXES.index(e["from"])
            Y[:, i] += lfilter(*lag_filter(0.004, self.ts), fx.cross_coupling_term(P[:, j], float(e["c_per_um"])))
        rng = np.random.default_rng(self.seed)
        for i in range(na):
            e = self.on("drift", i)
            if e:
                Y[:, i] += float(e["rate_um_per_s"]) * t + float(e["quad_um_per_s2"]) * t * t
            e = self.on("sensor_nonlinearity", i)
            if e:
                R = float(e["range_um"])
                y = Y[:, i]
                Y[:, i] = y + float(e["even"]) * y * np.abs(y) / R + float(e["odd"]) * y**3 / R**2
            e = self.on("periodic_disturbance", i)
            if e:
                w, ph = 2 * math.pi * float(e["freq_hz"]), math.radians(float(e["phase_deg"]))
                a = float(e["amplitude_um"])
                Y[:, i] += fx.tone(t, a, w, ph) + fx.tone(t, a / 3, 3 * w, 2 * ph)
            Y[:, i] += self.noise_um * rng.standard_normal(n)
        Y = quantise16(Y)
        # one sample of sensor pipeline latency on every axis, plus the hidden output delay
        out = np.empty_like(Y)
        for i in range(na):
            e = self.on("delay", i)
            d = 1 + (int(e["samples"]) if e else 0)
            out[:d, i] = Y[0, i]
            out[d:, i] = Y[: n - d, i]
        return out


def draw_cause(cause: str, rng: np.random.Generator, axis: str, other: str) -> dict[str, Any]:
    if cause == "delay":
        return {"samples": int(rng.integers(3, 21))}
    if cause == "rate_dependence":
        return {"k_s": float(rng.uniform(0.03, 0.08)), "tau_s": float(rng.uniform(0.02, 0.1))}
    if cause == "drift":
        s = float(rng.choice([-1.0, 1.0]))
        return {"rate_um_per_s": s * float(rng.uniform(0.05, 0.12)),
                "quad_um_per_s2": s * float(rng.uniform(0.0, 2e-3))}
    if cause == "resonance":
        return {"freq_hz": float(rng.uniform(60.0, 180.0)), "damping": float(rng.uniform(0.01, 0.04)),
                "share": float(rng.uniform(0.3, 0.6))}
    if cause == "cross_coupling":
        return {"onto": axis, "from": other, "c_per_um": float(rng.choice([-1, 1]) * rng.uniform(8e-4, 1.6e-3))}
    if cause == "sensor_nonlinearity":
        return {"even": float(rng.choice([-1, 1]) * rng.uniform(0.015, 0.03)),
                "odd": float(rng.choice([-1, 1]) * rng.uniform(0.01, 0.03)), "range_um": 50.0}
    if cause == "periodic_disturbance":
        return {"freq_hz": float(rng.uniform(20.0, 300.0)), "amplitude_um": float(rng.uniform(0.3, 1.0)),
                "phase_deg": float(rng.uniform(0.0, 360.0))}
    if cause == "saturation":
        return {"v_min": float(-rng.uniform(2.8, 3.6)), "v_max": float(rng.uniform(2.8, 3.6)),
                "slew_v_per_s": float(rng.uniform(150.0, 400.0))}
    raise ValueError(f"unknown cause {cause!r}")
