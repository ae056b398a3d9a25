"""Plant family "preisach_lag": a two-axis piezo stage of another class than ``sim/stage.py``.

Written to test the model-discrepancy analysis on a plant it was not built around. Per axis::

    u [V] ─(input delay)─► drive x = u − u_c  (saturation: a soft knee into a limit, if on)
      ─► creep ON THE INPUT  x_c = x + Σ γ_k lag_τk(x)                   (stage: creep on h)
      ─► Preisach relay grid, density μ(r, s) NON-SEPARABLE: the centre spread grows with r and its
         mean moves with r (no PI/mPI model is exact); thresholds widen with the input rate if on
      ─► + reversible part k_r·x_c                                        = h [µm]
      ─► coupling through a first-order LAG  e_i = h_i + g_ij·lag(h_j)     (stage: lead-lag)
      ─► mode ω²/(s²+2ζωs+ω²) ZOH-discretised, Hammerstein order, one sample of latency (b0 = 0)
      ─► (extra resonance: a second ZOH mode in series)                  = p
      ─► + c·p_j² (cross-coupling) + drift A·log(1 + t/τ) + r·t
      ─► sensor: p + q2 p²/R + q3 p³/R² (if on), + tone, + noise, 16-bit quantised over ±range = y

Hidden causes have their own forms here (log drift, tanh saturation, widened relay thresholds), so the
analysis's candidate terms (the stage's formulas) are approximations of them, as on a real stage.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pzctl.sim import effects as fx
from scipy.signal import cont2discrete, lfilter

AXES = ("x", "y")
U_CENTER = 5.0
U_RANGE = (0.0, 10.0)
#: 16-bit sensor over ±SENSOR_RANGE_UM
SENSOR_RANGE_UM = 100.0
#: relays run side by side in chunks of this many (memory: 3 × samples × chunk floats)
RELAY_CHUNK = 32


def zoh_mode(freq_hz: float, damping: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """ω²/(s²+2ζωs+ω²) by zero-order hold: b0 = 0, i.e. one sample of latency, unit DC gain."""
    w = 2 * math.pi * freq_hz
    b, a, _ = cont2discrete(([w * w], [1.0, 2 * damping * w, w * w]), ts, "zoh")
    return np.ravel(b), np.ravel(a)


def lag_filter(tau_s: float, ts: float) -> tuple[np.ndarray, np.ndarray]:
    a = math.exp(-ts / tau_s)
    return np.array([0.0, 1.0 - a]), np.array([1.0, -a])


def quantise16(y: np.ndarray, range_um: float = SENSOR_RANGE_UM) -> np.ndarray:
    lsb = 2 * range_um / 65536
    return np.clip(np.rint(y / lsb), -32768, 32767) * lsb


@dataclass
class Plant:
    """What every plant family written for the analysis has: sample time, seed (it draws the nominal
    parameters and the noise), the hidden causes {cause: params incl. ``axes``}, and a family name."""

    ts: float
    seed: int
    effects: dict[str, dict[str, Any]] = field(default_factory=dict)
    family: str = ""

    def on(self, cause: str, i: int) -> dict[str, Any] | None:
        """The cause's parameters if it acts on axis i, else None."""
        e = self.effects.get(cause)
        return e if e is not None and AXES[i] in e.get("axes", ()) else None


@dataclass
class PreisachLagPlant(Plant):
    """Drawn nominal parameters (from ``seed``); ``effects`` {cause: params incl. axes}."""

    family: str = "preisach_lag"

    def __post_init__(self) -> None:
        rng = np.random.default_rng(7_000_003 + self.seed)
        self.axes = AXES
        self.modes = [(float(rng.uniform(250.0, 450.0)), float(rng.uniform(0.03, 0.08))) for _ in AXES]
        self.coupling = {(0, 1): float(rng.uniform(-0.04, -0.01)), (1, 0): float(rng.uniform(-0.04, -0.01))}
        self.coupling_tau = float(rng.uniform(0.002, 0.01))
        self.creep = [(0.05, 0.5, 5.0), (float(rng.uniform(0.01, 0.02)), float(rng.uniform(0.01, 0.02)),
                                          float(rng.uniform(0.01, 0.02)))]
        self.noise_um = 0.003
        # relay grid: α ≥ β on levels in [-5.5, 5.5] V; μ(r, s) with r = (α−β)/2, s = (α+β)/2
        lv = np.linspace(-5.5, 5.5, 23)
        A, B = np.meshgrid(lv, lv, indexing="ij")
        keep = A > B
        self.alpha_i, self.beta_i = np.nonzero(keep)
        self.levels = lv
        r, s = (A - B)[keep] / 2, (A + B)[keep] / 2
        self.mus = []
        for _ in AXES:
            rd = float(rng.uniform(1.0, 2.0))
            sig0, sig1 = float(rng.uniform(0.6, 1.0)), float(rng.uniform(0.3, 0.6))
            shift = float(rng.uniform(-0.3, 0.3))
            mu = np.exp(-r / rd) * np.exp(-0.5 * ((s - shift * r) / (sig0 + sig1 * r)) ** 2)
            self.mus.append(mu)
        # scale: full stroke (x ±5 V) ≈ ±45 µm, reversible share ~55 %
        self.k_rev = [float(rng.uniform(4.5, 5.5)) for _ in AXES]
        for i in range(len(AXES)):
            full = float(self.mus[i].sum())  # relay part swing from −1 to +1 is 2·Σμ
            self.mus[i] *= (0.45 * 2 * 5.0 * self.k_rev[i] / 0.55) / (2 * full)

    def _preisach(self, xc: np.ndarray, mu: np.ndarray, widen: np.ndarray | None) -> np.ndarray:
        """Σ μ·relay over the (α, β) grid, each relay switching along a ramp one level spacing δ wide
        (up from −1 to +1 as the input rises from α − δ to α, down as it falls from β + δ to β): the
        density spread evenly over its cell, i.e. a continuous Preisach density. (Until round 4 the
        relays switched at the levels: the output was a staircase of 23 steps of up to 5 µm, on a
        triangle a phase-coherent line at |du/dt|/δ and its harmonics.) Each relay is a running clip,
        z(k) = clip(z(k−1), ramp_up(x), ramp_down(x)) (``pzctl.mpi.operators.clamp_scan``), a chunk of
        relays at a time."""
        from pzctl.mpi.operators import clamp_scan

        up_x = xc if widen is None else xc - widen
        dn_x = xc if widen is None else xc + widen
        lv = self.levels
        dl = float(lv[1] - lv[0])
        al, be = lv[self.alpha_i], lv[self.beta_i]
        # virgin (demagnetised) state: relays with s < 0 up
        s0 = np.where(al + be < 0, 1.0, -1.0)
        out = np.zeros(xc.size)
        for c in range(0, al.size, RELAY_CHUNK):
            sl = slice(c, c + RELAY_CHUNK)
            lo = np.clip(2.0 * (up_x[:, None] - al[None, sl]) / dl + 1.0, -1.0, 1.0)
            hi = np.clip(2.0 * (dn_x[:, None] - be[None, sl]) / dl - 1.0, -1.0, 1.0)
            out += clamp_scan(lo, hi, s0[sl]) @ mu[sl]
        return out - float(np.dot(mu, s0))  # zero at rest

    def simulate(self, U: np.ndarray) -> np.ndarray:
        U = np.asarray(U, dtype=float)
        n, na = U.shape
        t = np.arange(n) * self.ts
        H = np.empty((n, na))
        for i in range(na):
            u = U[:, i]
            e = self.on("delay", i)
            if e:
                d = int(e["samples"])
                u = np.concatenate((np.full(d, U_CENTER), u[: n - d]))
            x = u - U_CENTER
            e = self.on("saturation", i)
            if e:
                # a soft knee: linear up to the knee, then a tanh rounding into the limit knee + width
                kn, w = float(e["knee_v"]), float(e["width_v"])
                ax = np.abs(x)
                x = np.where(ax > kn, np.sign(x) * (kn + w * np.tanh((ax - kn) / w)), x)
            taus, gams = self.creep
            xc = x.copy()
            for tau, g in zip(taus, gams, strict=True):
                xc += g * lfilter(*lag_filter(tau, self.ts), x)
            widen = None
            e = self.on("rate_dependence", i)
            if e:
                widen = float(e["k_s"]) * fx.rate_rho(xc, self.ts, float(e["tau_s"]))
            H[:, i] = self._preisach(xc, self.mus[i], widen) + self.k_rev[i] * xc
        E = H.copy()
        bl, al = lag_filter(self.coupling_tau, self.ts)
        for (i, j), g in self.coupling.items():
            E[:, i] += g * lfilter(bl, al, H[:, j])
        P = np.empty_like(E)
        for i in range(na):
            P[:, i] = lfilter(*zoh_mode(*self.modes[i], self.ts), E[:, i])
            e = self.on("resonance", i)
            if e:
                P[:, i] = lfilter(*zoh_mode(float(e["freq_hz"]), float(e["damping"]), self.ts), P[:, i])
        Y = P.copy()
        e = self.effects.get("cross_coupling")
        if e:
            i, j = AXES.index(e["onto"]), AXES.index(e["from"])
            Y[:, i] += fx.cross_coupling_term(P[:, j], float(e["c_per_um"]))
        rng = np.random.default_rng(self.seed)
        for i in range(na):
            e = self.on("drift", i)
            if e:
                Y[:, i] += (float(e["log_amplitude_um"]) * np.log1p(t / float(e["tau_s"]))
                            + float(e["rate_um_per_s"]) * t)
            e = self.on("sensor_nonlinearity", i)
            if e:
                q2, q3 = fx.sensor_coefficients(float(e["quadratic"]), float(e["cubic"]), float(e["range_um"]))
                Y[:, i] += fx.sensor_distortion(Y[:, i], q2, q3)
            e = self.on("periodic_disturbance", i)
            if e:
                Y[:, i] += fx.tone(t, float(e["amplitude_um"]), 2 * math.pi * float(e["freq_hz"]),
                                   math.radians(float(e["phase_deg"])))
            Y[:, i] += self.noise_um * rng.standard_normal(n)
        return quantise16(Y)


def draw_cause(cause: str, rng: np.random.Generator, axis: str, other: str) -> dict[str, Any]:
    """Parameters of one hidden cause on ``axis`` in this family's own terms."""
    if cause == "delay":
        return {"samples": int(rng.integers(3, 21))}
    if cause == "rate_dependence":
        return {"k_s": float(rng.uniform(0.02, 0.05)), "tau_s": float(rng.uniform(0.02, 0.1))}
    if cause == "drift":
        s = float(rng.choice([-1.0, 1.0]))
        return {"log_amplitude_um": s * float(rng.uniform(0.6, 1.5)), "tau_s": float(rng.uniform(1.0, 5.0)),
                "rate_um_per_s": s * float(rng.uniform(0.03, 0.08))}
    if cause == "resonance":
        return {"freq_hz": float(rng.uniform(60.0, 200.0)), "damping": float(rng.uniform(0.01, 0.05))}
    if cause == "cross_coupling":
        return {"onto": axis, "from": other, "c_per_um": float(rng.choice([-1, 1]) * rng.uniform(8e-4, 1.6e-3))}
    if cause == "sensor_nonlinearity":
        return {"quadratic": float(rng.choice([-1, 1]) * rng.uniform(0.015, 0.03)),
                "cubic": float(rng.choice([-1, 1]) * rng.uniform(0.01, 0.03)), "range_um": 50.0}
    if cause == "periodic_disturbance":
        return {"freq_hz": float(rng.uniform(20.0, 300.0)), "amplitude_um": float(rng.uniform(0.3, 1.0)),
                "phase_deg": float(rng.uniform(0.0, 360.0))}
    if cause == "saturation":
        return {"knee_v": float(rng.uniform(2.6, 3.4)), "width_v": float(rng.uniform(0.2, 0.5))}
    raise ValueError(f"unknown cause {cause!r}")
