"""The simulated multi-axis piezo stage (``pzctl.sim.stage``).

Signal chain per sample k (per axis unless stated; t = k·ts, k = samples since reset)::

    u [V] ─(input delay)─► amplifier: v = clip(g·u + v_off, rails), slew-limited  [V]
      ─► x = v − v_center ─► hysteresis h(x)  [µm]     (Preisach bank, or the mPI twin on u)
      ─► creep q = h + γ Σ_decades lag_τ[h]               (log(t)-type; twin: inside the mPI model)
      ─► coupling e_i = q_i + Σ_j g_ij F(s) q_j          (antagonistic x–y: g_xy, g_yx < 0)
      ─► structural mode ω²/(s²+2ζωs+ω²) (─► extra resonance)     = p  [µm]
      ─► + nonlinear cross-coupling c_ij p_j² + thermal drift
      ─► sensor: nonlinearity, + offset + white noise (+ mains hum), quantised ─(output delay)─► y [µm]

The per-sample path (:meth:`Stage.step`) and the batch path (:meth:`Stage.simulate`) share one state
and give the same result (the play recursions bit for bit; the linear part to rounding). See
``docs/sim-stage.md`` and ``config/xyz200m-sim.yaml``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pzctl.sim import effects as fx
from pzctl.sim.hysteresis import PreisachBank, TwinBank
from pzctl.sim.linear import LinearPart
from pzctl.sim.stage_config import StageConfig, load_config

from pzctl.errors import ConfigError

__all__ = ["Stage", "StageConfig", "load_stage", "twin_overrides"]

_NOISE_BLOCK = 4096
_CHUNK = 8192


class _Noise:
    """White sensor noise drawn in fixed blocks, so step-by-step and batch draw identical numbers."""

    def __init__(self, sigma: np.ndarray, seed: int) -> None:
        self.sigma = sigma
        self.on = bool((sigma > 0).any())
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.pos = _NOISE_BLOCK
        self.buf = np.zeros((_NOISE_BLOCK, self.sigma.size))

    def _refill(self) -> None:
        self.buf = self.rng.standard_normal((_NOISE_BLOCK, self.sigma.size)) * self.sigma
        self.pos = 0

    def row(self) -> np.ndarray:
        if self.pos >= _NOISE_BLOCK:
            self._refill()
        r = self.buf[self.pos]
        self.pos += 1
        return r

    def take(self, n: int) -> np.ndarray:
        out = np.empty((n, self.sigma.size))
        i = 0
        while i < n:
            if self.pos >= _NOISE_BLOCK:
                self._refill()
            m = min(n - i, _NOISE_BLOCK - self.pos)
            out[i : i + m] = self.buf[self.pos : self.pos + m]
            self.pos += m
            i += m
        return out


class _Delay:
    """Per-axis integer delays with one ring buffer of length max(d)+1 (works for step and batch)."""

    def __init__(self, d: np.ndarray, fill: np.ndarray) -> None:
        self.d = d.astype(int)
        self.L = int(self.d.max()) + 1
        self.fill = fill
        self.on = self.L > 1
        self.cols = np.arange(d.size)
        self.reset()

    def reset(self) -> None:
        self.ring = np.tile(self.fill, (self.L, 1))

    def step(self, v: np.ndarray, k: int) -> np.ndarray:
        self.ring[k % self.L] = v
        return self.ring[(k - self.d) % self.L, self.cols]

    def batch(self, V: np.ndarray, k0: int) -> np.ndarray:
        L, n = self.L, V.shape[0]
        hist = self.ring[(k0 - (L - 1) + np.arange(L - 1)) % L]  # samples k0−L+1 .. k0−1
        ext = np.vstack([hist, V])
        out = np.empty_like(V)
        for i, d in enumerate(self.d):
            out[:, i] = ext[L - 1 - d : L - 1 - d + n, i]
        last = ext[-L:]  # samples k0+n−L .. k0+n−1
        idx = (k0 + n - L + np.arange(L)) % L
        self.ring[idx] = last
        return out


class Stage:
    """A multi-axis piezo stage simulated at sample time ``ts``. Build it with :func:`load_stage`."""

    def __init__(self, config: StageConfig, seed: int = 0, ts: float | None = None) -> None:
        self.config = config
        self.axes = config.axis_names
        n = self.n = len(self.axes)
        self.ts = float(ts) if ts is not None else 1.0 / config.sample_rate_hz
        if not (self.ts > 0 and math.isfinite(self.ts)):
            raise ConfigError("ts", ts, "a sample time > 0 s")
        self.seed = int(seed)
        ax = config.axes
        eff = config.effects
        amp = [a.amplifier for a in ax]
        self.v_min = np.array([a.v_in_min for a in amp])
        self.v_max = np.array([a.v_in_max for a in amp])
        self.u_center = np.array([a.u_center_v for a in amp])
        self.gain_um_per_v = np.array([a.sensitivity_um_per_v for a in ax])
        self.axis_index = {a: i for i, a in enumerate(self.axes)}

        def mask(names) -> np.ndarray:
            return np.array([a in names for a in self.axes])

        # amplifier (+ saturation effect)
        self._g = np.array([a.gain_v_per_v for a in amp])
        self._off = np.array([a.offset_v for a in amp])
        lo = np.array([a.v_out_min for a in amp])
        hi = np.array([a.v_out_max for a in amp])
        slew = np.array([a.slew_v_per_s for a in amp])
        if eff.saturation.enabled:
            sat = eff.saturation
            lo, hi, slew = fx.narrowed_rails(lo, hi, slew, mask(sat.axes), sat.v_out_min, sat.v_out_max,
                                             sat.slew_v_per_s)
            if (hi <= lo).any():
                raise ConfigError("effects.saturation", eff.saturation.to_dict(), "rails overlapping the amplifier's")
        self._rail_lo, self._rail_hi = lo, hi
        self._rs = slew * self.ts
        self._vc = np.clip(self._g * self.u_center + self._off, lo, hi)

        # delays
        d_in = np.zeros(n, dtype=int)
        d_out = np.zeros(n, dtype=int)
        if eff.delay.enabled:
            m = mask(eff.delay.axes)
            d_in[m] = eff.delay.samples
            d_out[m] = eff.delay.output_samples
        self._din = _Delay(d_in, self.u_center)
        self._dout = _Delay(d_out, np.zeros(n))

        # rate dependence
        self._rate_on = eff.rate_dependence.enabled
        if self._rate_on:
            rd = eff.rate_dependence
            self._rate_a, self._rate_b = fx.rate_coefficients(self.ts, rd.tau_s)
            self._rate_k = np.where(mask(rd.axes), rd.threshold_v / rd.rate_ref_v_per_s, 0.0)

        # hysteresis
        kinds = [a.hysteresis.kind for a in ax]
        self._rich_idx = np.array([i for i, k in enumerate(kinds) if k == "preisach"], dtype=int)
        self._twin_idx = np.array([i for i, k in enumerate(kinds) if k == "twin"], dtype=int)
        self._all_rich = len(self._rich_idx) == n
        self._bank = PreisachBank([ax[i].hysteresis for i in self._rich_idx]) if self._rich_idx.size else None
        self._twin = TwinBank(
            [ax[i].hysteresis.mpi.axis_params(self.ts, float(self.u_center[i])) for i in self._twin_idx]
        ) if self._twin_idx.size else None
        self._ht = np.empty(max(1, self._twin_idx.size))

        # linear part
        idx = self.axis_index
        couplings = [(idx[k[0]], idx[k[1]], g) for k, g in config.coupling.gains]
        res: dict[int, tuple[float, float]] = {}
        if eff.resonance.enabled:
            r = eff.resonance
            if r.freq_hz >= 0.5 / self.ts:
                raise ConfigError("effects.resonance.freq_hz", r.freq_hz, f"< Nyquist ({0.5 / self.ts:g} Hz)")
            res = {idx[a]: (r.freq_hz, r.damping) for a in r.axes}
        creep_gain = np.array([a.creep.per_decade if a.hysteresis.kind == "preisach" else 0.0 for a in ax])
        self._lin = LinearPart(
            n, self.ts, [a.creep.taus for a in ax], creep_gain, couplings,
            config.coupling.zero_hz, config.coupling.pole_hz,
            [(a.dynamics.freq_hz, a.dynamics.damping) for a in ax], res,
        )
        self._M = self._lin.step_matrix()
        self._ns = ns = self._lin.ns
        if self._all_rich:
            # fast path: w = [linear state | play states z (n·P) | z²]; h = W1·z + W2·z² is folded into
            # one matrix, so a sample costs one matrix-vector product after the play update
            bank = self._bank
            nP = n * bank.p
            self._w = np.zeros(ns + 2 * nP)
            bank.z = self._w[ns : ns + nP].reshape(n, bank.p)
            self._z2 = self._w[ns + nP :].reshape(n, bank.p)
            Wh = np.zeros((n, 2 * nP))
            for i in range(n):
                Wh[i, i * bank.p : (i + 1) * bank.p] = bank.W1[i]
                Wh[i, nP + i * bank.p : nP + (i + 1) * bank.p] = bank.W2[i]
            L = self._lin
            self._Mf = np.block([[L.C, L.D @ Wh], [L.A, L.B @ Wh]])
            self._lo = np.empty((n, bank.p))
            self._hi = np.empty((n, bank.p))
            self._rsc = np.empty((n, bank.p))
        else:
            self._w = np.zeros(ns + n)  # [linear state | h]
        self._res = np.empty(ns + n)

        # output-side effects
        cc = eff.cross_coupling
        self._nlc = [(idx[k[0]], idx[k[1]], c) for k, c in cc.coefficients_per_um if c] if cc.enabled else []
        dr = eff.drift
        self._drift = (np.where(mask(dr.axes), 1.0, 0.0), dr) if dr.enabled else None
        sn = eff.sensor_nonlinearity
        if sn.enabled:
            m = mask(sn.axes)
            q2, q3 = fx.sensor_coefficients(sn.quadratic, sn.cubic, sn.range_um)
            self._sn = (np.where(m, q2, 0.0), np.where(m, q3, 0.0))
        else:
            self._sn = None
        pdist = eff.periodic_disturbance
        self._hum = (np.where(mask(pdist.axes), pdist.amplitude_um, 0.0), 2 * math.pi * pdist.freq_hz,
                     math.radians(pdist.phase_deg)) if pdist.enabled else None
        sens = [a.sensor for a in ax]
        self._offset = np.array([s.offset_um for s in sens])
        self._lsb = np.array([s.resolution_um for s in sens])
        # quantisation per axis; an axis with resolution 0 is not quantised (step 1 and rint skipped by
        # a mask, so the common all-quantised case stays three numpy calls)
        self._quant = bool((self._lsb > 0).any())
        self._qmask = None if (self._lsb > 0).all() else (self._lsb > 0)
        self._inv_lsb = np.where(self._lsb > 0, 1.0 / np.where(self._lsb > 0, self._lsb, 1.0), 1.0)
        self._noise = _Noise(np.array([s.noise_rms_um for s in sens]), self.seed)

        # work arrays
        self._v = np.empty(n)
        self._x = np.empty(n)
        self._hr = np.empty(max(1, self._rich_idx.size))
        self._y = np.empty(n)
        self._tmp = np.empty(n)
        self._vlo = np.empty(n)
        self._vhi = np.empty(n)
        self._scale = np.ones(max(1, self._rich_idx.size))
        self.reset(self.seed)
        from pzctl.mpi.kernels import stage_fast_step

        # the common path compiled (numba; None: the numpy code below runs; issue 13, tests/test_kernels.py)
        self._fast_step = stage_fast_step(self)

    # ---- state --------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """Back to the initial state: virgin hysteresis and all lags at rest at ``u_center``."""
        if seed is not None:
            self.seed = int(seed)
        self.k = 0
        self._vprev = self._vc.copy()
        self._xprev = np.zeros(self.n)
        self._rho = np.zeros(self.n)
        if self._bank is not None:
            self._bank.reset()
        if self._twin is not None:
            self._twin.reset()
        self._lin.reset()
        self._w[:] = 0.0  # also the play states (a view in the fast path)
        self._din.reset()
        self._dout.reset()
        self._noise.reset(self.seed)

    @property
    def n_axes(self) -> int:
        return self.n

    @property
    def t(self) -> float:
        """Time since reset [s] (k·ts)."""
        return self.k * self.ts

    # ---- per sample ---------------------------------------------------------------------------------
    def step(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Apply amplifier inputs ``u`` (n_axes,) [V] for one sample; return measured positions [µm].

        With ``out`` (a float64 (n_axes,) array) the result is written there and ``out`` is returned,
        so a real-time caller allocates nothing; otherwise a new array is returned."""
        if self._fast_step is not None:
            return self._fast_step(u, out)
        k = self.k
        if self._din.on:
            u = self._din.step(u, k)
        v = self._v
        mx, mn = np.maximum, np.minimum
        # amplifier: rails, then slew limit around the previous output (= clip, bit for bit)
        np.multiply(u, self._g, out=v)
        v += self._off
        mn(mx(v, self._rail_lo, out=v), self._rail_hi, out=v)
        vp = self._vprev
        np.subtract(vp, self._rs, out=self._vlo)
        np.add(vp, self._rs, out=self._vhi)
        mn(mx(v, self._vlo, out=v), self._vhi, out=v)
        vp[:] = v
        x = np.subtract(v, self._vc, out=self._x)
        ns = self._ns
        w = self._w
        if self._all_rich:
            r = self._bank.R
            if self._rate_on:
                fx.rate_rho_step(self._rho, x, self._xprev, self._rate_a, self._rate_b / self.ts, self._tmp)
                self._xprev[:] = x
                sc = np.multiply(self._rho, self._rate_k, out=self._scale)
                r = np.add(r, sc[:, None], out=self._rsc)
            xc = x[:, None]
            z = self._bank.z
            mn(mx(z, np.subtract(xc, r, out=self._lo), out=z), np.add(xc, r, out=self._hi), out=z)
            np.multiply(z, z, out=self._z2)
            res = np.dot(self._Mf, w, out=self._res)
        else:
            self._hyst_mixed(x, v, w[ns:])
            res = np.dot(self._M, w, out=self._res)
        w[:ns] = res[self.n :]
        y = self._y
        y[:] = res[: self.n]
        self._output_step(y, k)
        self.k = k + 1
        if self._dout.on:
            y = self._dout.step(y, k)
        if out is None:
            return y.copy()
        out[:] = y
        return out

    def _hyst_mixed(self, x: np.ndarray, v: np.ndarray, h: np.ndarray) -> None:
        ri = self._rich_idx
        if ri.size:
            scale = None
            if self._rate_on:
                fx.rate_rho_step(self._rho, x, self._xprev, self._rate_a, self._rate_b / self.ts, self._tmp)
                self._xprev[:] = x
                scale = self._rho[ri] * self._rate_k[ri]
            self._bank.step(x[ri], scale, self._hr[: ri.size])
            h[ri] = self._hr[: ri.size]
        ti = self._twin_idx
        if ti.size:
            nt = ti.size
            self._twin.step((v[ti] - self._off[ti]) / self._g[ti], self._ht[:nt])
            h[ti] = self._ht[:nt]

    def _output_step(self, y: np.ndarray, k: int) -> None:
        for i, j, c in self._nlc:
            y[i] += fx.cross_coupling_term(self._res[j], c)
        t = k * self.ts
        if self._drift is not None:
            m, dr = self._drift
            y += m * fx.drift(t, dr.rate_um_per_s, dr.exp_amplitude_um, dr.tau_s)
        if self._sn is not None:
            q2, q3 = self._sn
            y += fx.sensor_distortion(y, q2, q3)
        y += self._offset
        nz = self._noise
        if nz.on:
            if nz.pos >= _NOISE_BLOCK:
                nz._refill()
            y += nz.buf[nz.pos]
            nz.pos += 1
        if self._hum is not None:
            a, w, ph = self._hum
            y += fx.tone(t, a, w, ph)
        if self._quant:
            self._quantise(y)

    def _quantise(self, y: np.ndarray) -> None:
        """Round a sample (n,) or a block (N, n) in place to each axis's resolution (an axis with 0 is
        left as it is); one home for step() and simulate(), bit for bit the same."""
        if self._qmask is None:
            y *= self._inv_lsb
            np.rint(y, out=y)
            y *= self._lsb
        else:
            q = self._qmask
            y[..., q] = np.rint(y[..., q] * self._inv_lsb[q]) * self._lsb[q]

    # ---- batch --------------------------------------------------------------------------------------
    def simulate(self, U: np.ndarray) -> np.ndarray:
        """Inputs U (N, n_axes) [V] → measured Y (N, n_axes) [µm]; same as N calls of :meth:`step`."""
        U = np.asarray(U, dtype=float)
        if U.ndim != 2 or U.shape[1] != self.n:
            raise ValueError(f"U must have shape (N, {self.n}), got {U.shape}")
        out = np.empty_like(U)
        for s in range(0, U.shape[0], _CHUNK):
            out[s : s + _CHUNK] = self._simulate_chunk(U[s : s + _CHUNK])
        return out

    def _slew(self, V: np.ndarray) -> np.ndarray:
        """Slew limiting over a chunk (``sim.effects.slew_limit``), continuing from the last sample."""
        out = fx.slew_limit(V, self._rs, self._vprev)
        if V.shape[0]:
            self._vprev[:] = out[-1]
        return out

    def _simulate_chunk(self, U: np.ndarray) -> np.ndarray:
        n_s = U.shape[0]
        k0 = self.k
        if self._din.on:
            U = self._din.batch(U, k0)
        V = U * self._g
        V += self._off
        np.clip(V, self._rail_lo, self._rail_hi, out=V)
        V = self._slew(V)
        X = V - self._vc
        H = np.empty_like(X)
        ri = self._rich_idx
        if ri.size:
            Xr = X[:, ri]
            scale = None
            if self._rate_on:
                rho = fx.rate_rho(Xr, self.ts, self.config.effects.rate_dependence.tau_s, self._xprev[ri],
                                  self._rho[ri])
                self._rho[ri] = rho[-1]
                self._xprev[ri] = Xr[-1]
                scale = rho * self._rate_k[ri]
            H[:, ri] = self._bank.batch(Xr, scale)
        ti = self._twin_idx
        if ti.size:
            H[:, ti] = self._twin.batch((V[:, ti] - self._off[ti]) / self._g[ti])
        self._lin.x[:] = self._w[: self._ns]
        P = self._lin.batch(H)
        self._w[: self._ns] = self._lin.x
        Y = P.copy()
        for i, j, c in self._nlc:
            Y[:, i] += fx.cross_coupling_term(P[:, j], c)
        t = (k0 + np.arange(n_s)) * self.ts
        if self._drift is not None:
            m, dr = self._drift
            Y += m * fx.drift(t, dr.rate_um_per_s, dr.exp_amplitude_um, dr.tau_s)[:, None]
        if self._sn is not None:
            q2, q3 = self._sn
            Y += fx.sensor_distortion(Y, q2, q3)
        Y += self._offset
        if self._noise.on:
            Y += self._noise.take(n_s)
        if self._hum is not None:
            a, w, ph = self._hum
            Y += fx.tone(t[:, None], a, w, ph)
        if self._quant:
            self._quantise(Y)
        self.k = k0 + n_s
        if self._dout.on:
            Y = self._dout.batch(Y, k0)
        return Y

    # ---- helpers ------------------------------------------------------------------------------------
    def ideal_input(self, target_um: np.ndarray) -> np.ndarray:
        """An analysis oracle: the amplifier inputs [V] that make each Preisach axis's hysteresis + creep
        output q (before the coupling, the structural mode and the sensor) equal ``target_um`` at the next
        :meth:`step`, from the present state (not changed): the stage's own exact inverse, which no
        compensator can know. What then remains of the error is the coupling, the dynamics, the sensor,
        the slew limit and the loop's one-tick lag (issue 10's decomposition of the compensated column).
        A twin axis, or any axis with rate dependence or an input delay, gets :meth:`static_input`."""
        u = self.static_input(target_um)
        ri = self._rich_idx
        if not ri.size or self._rate_on or self._din.on:
            return u
        if not hasattr(self, "_creep_rows"):
            L = self._lin  # q_i = d_i h_i + γ_i Σ_j s_j over axis i's creep lag states s_j (DF2T: y = s + b0 h)
            rows = []
            for i in ri:
                idx = [L.sl[("c", int(i), j)] for j in range(len(L.creep[i]))]
                rows.append((np.array(idx, dtype=int), np.full(len(idx), L.creep_gain[i])))
            d = np.array([1.0 + L.creep_gain[i] * sum(f.b[0] for f in L.creep[i]) for i in ri])
            self._creep_rows, self._creep_d = rows, d
        st = self._w[: self._ns]
        h = np.array([float(np.asarray(target_um)[i]) for i in ri])
        for q, (idx, c) in enumerate(self._creep_rows):
            h[q] = (h[q] - float(c @ st[idx])) / self._creep_d[q]
        lo = np.maximum(self._rail_lo, self._g * self.v_min + self._off)[ri] - self._vc[ri]
        hi = np.minimum(self._rail_hi, self._g * self.v_max + self._off)[ri] - self._vc[ri]
        x = self._bank.inverse(h, lo, hi)
        u[ri] = (x + self._vc[ri] - self._off[ri]) / self._g[ri]
        return np.clip(u, self.v_min, self.v_max)

    def static_input(self, r_um: np.ndarray) -> np.ndarray:
        """Open-loop input for a reference [µm]: u_center + r/gain_um_per_v (no compensation), clipped."""
        return np.clip(self.u_center + np.asarray(r_um) / self.gain_um_per_v, self.v_min, self.v_max)


def load_stage(path: str | Path = "config/xyz200m-sim.yaml", seed: int = 0, ts: float | None = None,
               overrides: Mapping[str, Any] | None = None) -> Stage:
    """Build a :class:`Stage` from a YAML stage description, with optional nested ``overrides``."""
    from pzctl.resources import find

    path = find(path)  # a user's file as given, else the shipped description of that name
    return Stage(load_config(path, overrides), seed=seed, ts=ts)


def twin_overrides(model, coupling: Mapping[str, float] | None = None,
                   dynamics: Mapping[str, Mapping[str, float]] | None = None) -> dict[str, Any]:
    """Overrides that turn a stage description into a digital twin of an identified model.

    ``model``: a ``pzctl.mpi.params.ModelSet`` (or a mapping axis → ``AxisParams``); each of its axes
    gets ``hysteresis.kind: twin`` with that parameter set (its input is the amplifier input in V, as
    the identification sees it; ``x0`` and ``offset`` are kept). ``coupling``: static gains
    {"xy": g, ...} (onto x from y); ``dynamics``: {"x": {"freq_hz": f, "damping": z}, ...}. A model
    input delay (``AxisParams.delay``, equal on all axes) becomes ``effects.delay.samples``.
    Use as ``load_stage(path, overrides=twin_overrides(model, ...))``.
    """
    items = list(zip(model.axes, model.params, strict=True)) if hasattr(model, "params") else list(model.items())
    axes: dict[str, Any] = {}
    delays = set()
    for a, p in items:
        if float(getattr(p, "y0", 0.0)) != 0.0:
            # the twin's mPI has no output centre: dropping y0 would shift the whole output silently
            raise ConfigError(f"model.axes.{a}.y0", float(p.y0),
                              "0 (the stage's twin mPI has no output centre; identify on centred output)")
        mpi = {
            "r_h": p.r_h.tolist(), "w_h": p.w_h.tolist(), "r_s": p.r_s.tolist(), "w_s": p.w_s.tolist(),
            "r_k": p.r_k.tolist(), "lam": p.lam.tolist(), "w_k": np.asarray(p.w_k).tolist(),
            "offset": float(p.offset), "x0": float(p.x0),
        }
        axes[a] = {"hysteresis": {"kind": "twin", "mpi": mpi}}
        if dynamics and a in dynamics:
            axes[a]["dynamics"] = dict(dynamics[a])
        delays.add(int(getattr(p, "delay", 0)))
    out: dict[str, Any] = {"axes": axes}
    if coupling is not None:
        out["coupling"] = {"gains": dict(coupling)}
    if delays - {0}:
        if len(delays) != 1:
            raise ConfigError("model.delay", sorted(delays), "one input delay shared by all axes")
        out["effects"] = {"delay": {"enabled": True, "samples": delays.pop(), "axes": [a for a, _ in items]}}
    return out
