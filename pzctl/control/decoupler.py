"""The decoupling controller of paper §3.3 / Fig. 4, designed from fitted plant models, run per tick.

Plant: G(s), the compensated stage from the compensator's desired input y_d to the measured position
(n × n, identified by ``pzctl identify``; each element a ``TF`` fit). The paper's scheme::

    y_d = C(s) · E,   E = G_a(s)·r_d − G_f(s)·y,   C = G⁻¹ G_d,   G_d = diag(G_11 … G_nn),
    G_f = diag(Bessel),  G_r = G_d (I + G_d G_f)⁻¹,   G_a = G_r⁻¹ = G_d⁻¹ + G_f  (diagonal blocks commute)

so that nominally y = r_d and the loop G_d·G_f rejects what the linear model does not explain
(residual hysteresis, creep, nonlinear cross-talk) by the sensitivity (I + G_d G_f)⁻¹ (½ at DC).

**Stable approximation.** With all-pass (or delayed) elements, G⁻¹ and G_d⁻¹ are unstable or non-causal:
a first-order all-pass k(1 − s/a)/(1 + s/a) has its zero at +a. We factor every fitted element as
G_ij = G_ij,mp · (all-pass / delay with low-frequency group delay τ_ij) (``TF.minimum_phase``), write
C = G⁻¹G_d = (I + M)⁻¹ with M_ij = G_ij/G_ii (i ≠ j, M_ii = 0), and realise

    M̃_ij = G_ij,mp / G_ii,mp · P(τ_ij − τ_ii),   P(Δ) = first-order Padé of e^{−sΔ} if Δ > 0, else 1

(the excess delay of the cross path is kept as an all-pass; an *advance* — cross path faster than the
direct one — cannot be realised causally and is dropped), C̃ = (I + M̃)⁻¹ (its poles are the zeros of
I + M̃, stable when ‖M̃‖∞ < 1 — checked, not assumed), and G̃_d⁻¹ = diag(1/G_ii,mp) when that is proper
and stable, else diag(1/k_ii) (the DC inverse). Roots beyond ``prune_hz`` (far above the band that was
fitted; default: the identification rate, i.e. 2 × its Nyquist) are dropped before realisation, keeping every
element proper. The all-pass/delay part of G_d is thereby not inverted: the
reference path keeps the plant's own delay, as it must.

**Realisation.** Every block is realised in continuous time and discretised (Tustin by default, or
exact ZOH), then one combined discrete system [r_d; y] → y_d is formed for the tick (``update``).
The continuous design depends only on the file, never on the loop's rate: pruning and the Padé threshold
use the rate the plant was identified at (``ts_design``, the file's ``ts``), so a decoupler identified at
2 kHz loads at 5 or 10 kHz (and the other way round) as the same controller, discretised by the same
method at the loop's rate. (Pruning at the loop's Nyquist instead dropped a pole but not its zero when the
rate fell: "improper transfer function".)
The nominal closed loop with the discretised plant model (the delay rounded to samples) is checked:
``closed_loop_poles`` (all |z| < 1 is asserted at design time).

Per tick (daemon): ``dec.update(r, y, yd)`` → y_d for the compensator (whole Fig. 4 chain, one matrix
product, no allocation), or ``dec.correction(r, y, v)`` = y_d − r for a blended mode switch
(y_d = r + w·v). ``dec.step(error, out)`` runs the block C alone (input E = G_a r − G_f y, as in Fig. 4),
with ``prefilter(r, out)`` (G_a) and ``filter(y, out)`` (G_f) for the other two blocks; use either the
three blocks or ``update``, not both (they hold separate states).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import yaml
from scipy.signal import bessel

from pzctl.control.lti import SS, LTIFilter, block_diag, feedback_poles
from pzctl.control.lti_fit import TF, unit_dc_poly
from pzctl.control.lti_fit import prune as _prune
from pzctl.errors import ConfigError, ModelError

FORMAT = "pzctl-decoupler/1"


@dataclass(frozen=True, eq=False)
class DecouplerDesign:
    """What a decoupler is built from: the plant model and the design choices (all that is saved)."""

    axes: tuple[str, ...]
    plant: tuple[tuple[TF, ...], ...]  # plant[i][j]: from desired input of axis j to the output of axis i
    ts: float
    filter_order: int = 2
    cutoff_hz: float = 30.0
    method: str = "tustin"
    prune_hz: float | None = None  # default: 2 × Nyquist
    meta: dict[str, Any] = field(default_factory=dict)
    #: optional direct fits of the coupling ratios M_ij = G_ij/G_ii (i ≠ j; None on the diagonal): used for
    #: M̃ instead of the ratio of the element fits when given
    coupling: tuple[tuple[TF | None, ...], ...] | None = None
    #: G_d normalised to unit DC gain in G_a = G_d⁻¹ + G_f: the online-identified compensator makes the
    #: compensated plant the identity at DC (its model error is driven to zero), while a fitted k_ii carries
    #: the small-signal gain of the frozen model used for the sweep; with a loop gain of 1, half of a gain
    #: error 1/k_ii − 1 appears in the tracking error.
    unit_dc: bool = True
    #: the sample time the plant was identified at (the file's ``ts``; default ``ts``): every rate-independent
    #: design choice (pruning, the Padé threshold) uses it, so the continuous design is the same at every
    #: loop rate and only the discretisation follows ``ts``
    ts_design: float | None = None

    @property
    def ts_ident(self) -> float:
        return self.ts_design if self.ts_design is not None else self.ts

    def __post_init__(self) -> None:
        n = len(self.axes)
        if len(self.plant) != n or any(len(r) != n for r in self.plant):
            raise ConfigError("decoupler.plant", f"{len(self.plant)} rows", f"an {n} × {n} matrix of models")
        if not self.ts > 0:
            raise ConfigError("decoupler.ts", self.ts, "a sample time > 0 s")
        if self.ts_design is not None and not self.ts_design > 0:
            raise ConfigError("decoupler.ts", self.ts_design, "a sample time > 0 s")
        if self.prune_hz is not None and not self.prune_hz > 0:
            raise ConfigError("decoupler.prune_hz", self.prune_hz, "a frequency > 0 Hz, or null")
        if not 1 <= self.filter_order <= 8:
            raise ConfigError("decoupler.filter.order", self.filter_order, "an integer in 1..8")
        if not 0 < self.cutoff_hz < 0.5 / self.ts:
            raise ConfigError("decoupler.filter.cutoff_hz", self.cutoff_hz, f"in (0, {0.5 / self.ts:g}) Hz (Nyquist)")
        if self.method not in ("tustin", "zoh", "exact"):
            raise ConfigError("decoupler.discretisation", self.method, "tustin or exact (zoh)")

    def with_ts(self, ts: float) -> DecouplerDesign:
        return DecouplerDesign(self.axes, self.plant, ts, self.filter_order, self.cutoff_hz, self.method,
                               self.prune_hz, dict(self.meta), self.coupling, self.unit_dc, self.ts_ident)

    def subset(self, axes: Sequence[str]) -> DecouplerDesign:
        idx = [self.axes.index(a) for a in axes]

        plant = _pick(self.plant, idx)
        coupling = None if self.coupling is None else _pick(self.coupling, idx)
        return DecouplerDesign(tuple(axes), plant, self.ts, self.filter_order, self.cutoff_hz,
                               self.method, self.prune_hz, dict(self.meta), coupling, self.unit_dc,
                               self.ts_design)


_E = TypeVar("_E")


def _pick(m: tuple[tuple[_E, ...], ...], idx: Sequence[int]) -> tuple[tuple[_E, ...], ...]:
    """The sub-matrix of rows and columns ``idx``."""
    return tuple(tuple(m[i][j] for j in idx) for i in idx)


# ---- building blocks (continuous) ------------------------------------------------------------------------


def _tf_ratio(a: TF, b: TF) -> TF:
    """a/b of the rational parts (delays ignored); if improper, the fastest zeros are dropped until proper."""
    num = np.polymul(a.num[::-1], b.den[::-1])[::-1]
    den = np.polymul(a.den[::-1], b.num[::-1])[::-1]
    r = TF(a.k / b.k, num / num[0], den / den[0], 0.0, "ratio")
    # cancel coinciding pole/zero pairs (e.g. the structural mode common to G_ij and G_ii)
    z, p = list(r.zeros), list(r.poles)  # lists: pairs are removed as they cancel
    for zz in list(z):
        if p:
            d = [abs(zz - pp) for pp in p]
            k = int(np.argmin(d))
            if d[k] <= 1e-6 * max(abs(zz), 1.0):
                z.remove(zz)
                p.pop(k)
    r = TF(r.k, unit_dc_poly(np.array(z)), unit_dc_poly(np.array(p)), 0.0, "ratio")
    if r.num.size > r.den.size:
        zs = r.zeros
        zs = zs[np.argsort(np.abs(zs))][: r.den.size - 1]
        r = TF(r.k, unit_dc_poly(zs), r.den, 0.0, "ratio-proper")
    return r


def _prune_proper(tf: TF, w_max: float) -> TF:
    """``prune`` that keeps the element proper: if dropping fast poles leaves more zeros than poles, the
    fastest zeros go too (beyond the fitted band both factors are ≈ 1 where the model is used)."""
    r = _prune(tf, w_max)
    if r.num.size > r.den.size:
        z = r.zeros
        z = z[np.argsort(np.abs(z))][: r.den.size - 1]
        r = TF(r.k, unit_dc_poly(z), r.den, r.delay, r.kind)
    return r


def _pade1(delta: float) -> TF:
    return TF(1.0, np.array([1.0, -delta / 2]), np.array([1.0, delta / 2]), 0.0, "pade1")


def bessel_lowpass(order: int, cutoff_hz: float, ts: float | None = None) -> SS:
    """Continuous Bessel low-pass (-3 dB at cutoff), pre-warped for Tustin when ``ts`` is given."""
    wc = 2 * np.pi * cutoff_hz
    if ts is not None:
        wc = 2.0 / ts * np.tan(wc * ts / 2.0)
    b, a = bessel(order, wc, btype="low", analog=True, norm="mag")
    b = np.atleast_1d(b)
    return SS.from_tf(TF(float(b[-1] / a[-1]), np.ones(1), (a / a[-1])[::-1], 0.0, "bessel"))


def plant_ss(plant: Sequence[Sequence[TF]], ts: float) -> SS:
    """Discrete model of the plant: each element's rational part by exact ZOH, its delay rounded to samples."""
    elems = []
    for row in plant:
        r = []
        for g in row:
            s = SS.from_tf(g).discretise(ts, "zoh")
            d = round(g.delay / ts)
            if d:
                s = SS.delay(d, ts).then(s)
            r.append(s)
        elems.append(r)
    return SS.from_elements(elems)


@dataclass(frozen=True, eq=False)
class DecouplerBlocks:
    """The designed blocks, discrete: C (n→n), G_a (n→n), G_f (n→n), full ([r; y] → y_d)."""

    C: SS
    Ga: SS
    Gf: SS
    full: SS
    M: SS  # continuous M̃ (for inspection)
    notes: tuple[str, ...]


def design_blocks(d: DecouplerDesign) -> DecouplerBlocks:
    n = len(d.axes)
    ts = d.ts
    # rate-independent: the identification rate, not the loop's (see the module docstring)
    w_max = 2 * np.pi * (d.prune_hz if d.prune_hz is not None else 1.0 / d.ts_ident)
    notes: list[str] = []
    mp: list[list[TF]] = []
    tau = np.zeros((n, n))
    for i in range(n):
        mp_row = []
        for j in range(n):
            m, t = d.plant[i][j].minimum_phase()
            mp_row.append(_prune_proper(m, w_max))
            tau[i, j] = t
        mp.append(mp_row)
    # M̃ (continuous), zero diagonal
    zero = SS.static([[0.0]])
    elems: list[list[SS]] = []
    for i in range(n):
        row: list[SS] = []
        for j in range(n):
            if i == j:
                row.append(zero)
                continue
            cij = None if d.coupling is None else d.coupling[i][j]
            if cij is not None:
                r, dl = cij.minimum_phase()
                r = _prune_proper(r, w_max)
            else:
                r = _prune_proper(_tf_ratio(mp[i][j], mp[i][i]), w_max)
                dl = tau[i, j] - tau[i, i]
            s = SS.from_tf(r)
            if dl > 0.25 * d.ts_ident:
                s = s.then(SS.from_tf(_pade1(dl)))
            elif dl < -0.25 * d.ts_ident:
                notes.append(f"M[{d.axes[i]},{d.axes[j]}]: cross path leads the direct one by {-dl * 1e3:.3g} ms "
                             "(non-causal advance dropped)")
            row.append(s)
        elems.append(row)
    M = SS.from_elements(elems)
    IM = SS(M.A, M.B, M.C, M.D + np.eye(n))
    Cc = IM.inv()
    if not Cc.stable():
        raise ModelError("decoupler: (I + M̃)⁻¹ is unstable (‖M̃‖∞ ≥ 1?): the coupling model cannot be inverted; "
                         f"poles {np.round(Cc.poles(), 3).tolist()}")
    # G̃_d⁻¹: inverse of the minimum-phase diagonal if proper and stable, else the DC inverse
    dinv = []
    for i in range(n):
        g = mp[i][i]
        k = 1.0 if d.unit_dc else g.k
        inv = TF(1.0 / k, g.den, g.num, 0.0, "inverse")
        if inv.num.size > inv.den.size or np.any(inv.poles.real >= 0):
            inv = TF(1.0 / k, np.ones(1), np.ones(1), 0.0, "dc-inverse")
            notes.append(f"G_d^-1[{d.axes[i]}]: improper or unstable, DC inverse 1/k used" +
                         (" (k normalised to 1)" if d.unit_dc else f" (k = {g.k:.4g})"))
        dinv.append(SS.from_tf(inv))
    Gdi = block_diag(*dinv)
    bf = bessel_lowpass(d.filter_order, d.cutoff_hz, ts if d.method == "tustin" else None)
    Gf = block_diag(*([bf] * n))
    Ga = Gdi + Gf
    Cd = Cc.discretise(ts, d.method)
    Gad = Ga.discretise(ts, d.method)
    Gfd = Gf.discretise(ts, d.method)
    full = Gad.hstack(-Gfd).then(Cd)
    return DecouplerBlocks(Cd, Gad, Gfd, full, M, tuple(notes))


class Decoupler:
    """The decoupling controller of Fig. 4 as per-tick state-space filters (see the module docstring)."""

    def __init__(self, design: DecouplerDesign, *, check: bool = True):
        self.design = design
        self.axes = design.axes
        self.n_axes = len(design.axes)
        self.ts = design.ts
        self.blocks = design_blocks(design)
        self._C = LTIFilter(self.blocks.C)
        self._Ga = LTIFilter(self.blocks.Ga)
        self._Gf = LTIFilter(self.blocks.Gf)
        self._full = LTIFilter(self.blocks.full)
        self._meas = LTIFilter(self.blocks.C)  # decouple(): C on the measurement, its own state
        self._ry = np.zeros(2 * self.n_axes)
        if check:
            p = self.closed_loop_poles()
            if p.size and np.abs(p).max() >= 1.0:
                raise ModelError(f"decoupler: nominal closed loop unstable, max |z| = {np.abs(p).max():.6f}")

    # ---- real time ----------------------------------------------------------------------------------------
    def reset(self, r0: np.ndarray | None = None, y0: np.ndarray | None = None) -> None:
        """Zero the states, or start in steady state for a held reference r0 and position y0."""
        if r0 is None and y0 is None:
            for f in (self._C, self._Ga, self._Gf, self._full, self._meas):
                f.reset()
            return
        self._meas.reset(y0)
        r0 = np.zeros(self.n_axes) if r0 is None else np.asarray(r0, dtype=float)
        y0 = np.zeros(self.n_axes) if y0 is None else np.asarray(y0, dtype=float)
        self._Ga.reset(r0)
        self._Gf.reset(y0)
        e0 = self.blocks.Ga.dc_gain() @ r0 - self.blocks.Gf.dc_gain() @ y0
        self._C.reset(e0)
        self._full.reset(np.concatenate([r0, y0]))

    def update(self, r: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
        """The whole chain: out = C(G_a r − G_f y) = the compensator's desired input y_d [µm]."""
        n = self.n_axes
        self._ry[:n] = r
        self._ry[n:] = y
        self._full.step(self._ry, out)

    def correction(self, r: np.ndarray, y: np.ndarray, out: np.ndarray) -> None:
        """out = y_d − r (add w·out to r for a blended switch-on)."""
        self.update(r, y, out)
        out -= r

    def step(self, error: np.ndarray, out: np.ndarray) -> None:
        """Block C of Fig. 4 alone: out = C(z)·error with error = G_a r − G_f y."""
        self._C.step(error, out)

    def prefilter(self, r: np.ndarray, out: np.ndarray) -> None:
        """Block G_a (amplification pre-filter on the reference)."""
        self._Ga.step(r, out)

    def filter(self, y: np.ndarray, out: np.ndarray) -> None:
        """Block G_f (Bessel filter on the measured position)."""
        self._Gf.step(y, out)

    def decouple(self, Y: np.ndarray) -> np.ndarray:
        """The actuators' own outputs behind the coupling, (I + M̃)⁻¹·y, for a block Y (N, n) of measurements
        (not real time: for identification). Feeding these instead of y to the per-axis mPI identification
        keeps the compensator a model of each actuator alone, so that it does not learn the linear coupling
        as hysteresis (for a circle the coupling g·A sin ωt on y looks like a loop opening of y vs u_y) and
        compensate it a second time."""
        return self._meas.run(np.asarray(Y, dtype=float))

    # ---- analysis -----------------------------------------------------------------------------------------
    def closed_loop_poles(self, plant: Sequence[Sequence[TF]] | SS | None = None) -> np.ndarray:
        """Poles of the loop y_d = C(G_a r − G_f y), y = G y_d with the discretised plant model (default: the
        design model). All |z| < 1 ⇔ the nominal closed loop is stable."""
        P = plant if isinstance(plant, SS) else plant_ss(plant if plant is not None else self.design.plant, self.ts)
        K = -(self.blocks.Gf.then(self.blocks.C))  # u = −C G_f y
        return feedback_poles(P, K)

    def sensitivity_peak(self, plant: Sequence[Sequence[TF]] | None = None, n_freq: int = 400) -> float:
        """max over frequency of σ_max((I + G C G_f)⁻¹): how much the loop can amplify a disturbance."""
        P = plant_ss(plant if plant is not None else self.design.plant, self.ts)
        f = np.geomspace(0.01, 0.499 / self.ts, n_freq)
        Pf = P.freqresp(f)
        Kf = self.blocks.Gf.then(self.blocks.C).freqresp(f)
        eye = np.eye(self.n_axes)
        return float(max(np.linalg.svd(np.linalg.inv(eye + Pf[k] @ Kf[k]), compute_uv=False)[0]
                         for k in range(f.size)))

    def summary(self) -> dict[str, Any]:
        p = self.closed_loop_poles()
        return {
            "closed_loop_max_abs_pole": float(np.abs(p).max()) if p.size else 0.0,
            "n_closed_loop_poles": int(p.size),
            "controller_max_abs_pole": float(max([np.abs(b.poles()).max() for b in
                                                  (self.blocks.C, self.blocks.Ga, self.blocks.Gf) if b.n] or [0.0])),
            "n_states": int(self.blocks.full.n),
            "sensitivity_peak": self.sensitivity_peak(),
            "notes": list(self.blocks.notes),
        }

    # ---- persistence --------------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        d = self.design
        return {
            "format": FORMAT,
            "axes": list(d.axes),
            "ts": float(d.ts_ident),  # the identification rate's: the continuous design does not change
            "filter": {"kind": "bessel", "order": int(d.filter_order), "cutoff_hz": float(d.cutoff_hz)},
            "discretisation": d.method,
            "prune_hz": d.prune_hz,
            "unit_dc": bool(d.unit_dc),
            "plant": {a: {b: d.plant[i][j].to_dict() for j, b in enumerate(d.axes)} for i, a in enumerate(d.axes)},
            "coupling": None if d.coupling is None else
            {a: {b: m.to_dict() for b, m in zip(d.axes, row, strict=True) if m is not None}
             for a, row in zip(d.axes, d.coupling, strict=True)},
            "check": self.summary(),
            "meta": _plain(d.meta),
        }

    def to_yaml(self, path: str | Path | None = None) -> str:
        text = "# pzctl decoupler (paper §3.3): plant[out][in] = fitted model of the compensated stage\n" + \
            yaml.safe_dump(self.to_dict(), sort_keys=False, width=120)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], *, where: str = "<dict>", axes: Sequence[str] | None = None,
                  ts: float | None = None) -> Decoupler:
        if not isinstance(d, Mapping) or d.get("format") != FORMAT:
            raise ConfigError("format", d.get("format") if isinstance(d, Mapping) else d, FORMAT, where)
        ax = tuple(d["axes"])
        try:
            plant = tuple(tuple(TF.from_dict(d["plant"][a][b]) for b in ax) for a in ax)
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError("plant", "…", f"a model for every (output, input) pair of {list(ax)}", where) from exc
        cpl = None
        if d.get("coupling"):
            c = d["coupling"]
            cpl = tuple(tuple(TF.from_dict(c[a][b]) if (a != b and b in (c.get(a) or {})) else None for b in ax)
                        for a in ax)
        flt = d.get("filter") or {}
        try:
            ts_file = float(d["ts"])
        except (KeyError, TypeError, ValueError):
            raise ConfigError("ts", d.get("ts"), "the sample time the plant was identified at [s]", where) from None
        design = DecouplerDesign(ax, plant, ts_file, int(flt.get("order", 2)),
                                 float(flt.get("cutoff_hz", 30.0)), str(d.get("discretisation", "tustin")),
                                 d.get("prune_hz"), dict(d.get("meta") or {}), cpl, bool(d.get("unit_dc", True)))
        if axes is not None and tuple(axes) != ax:
            if not set(axes) <= set(ax):
                raise ConfigError("axes", list(ax), f"the axes {list(axes)} of the loop", where)
            design = design.subset(tuple(axes))
        if ts is not None and abs(ts - design.ts) > 1e-12:
            design = design.with_ts(float(ts))  # continuous models: re-discretise for the loop's rate
        return cls(design)

    @classmethod
    def from_yaml(cls, path: str | Path, *, axes: Sequence[str] | None = None, ts: float | None = None) -> Decoupler:
        from pzctl.validate import read_referenced_yaml

        d = read_referenced_yaml(path, "control.decoupler", "a decoupler YAML file")
        return cls.from_dict(d, where=str(path), axes=axes, ts=ts)


def load_decoupler(path: str | Path, axes: Sequence[str] | None = None, ts: float | None = None) -> Decoupler:
    """Load a decoupler YAML for a loop with these axes and sample time (re-discretised if ts differs)."""
    return Decoupler.from_yaml(path, axes=axes, ts=ts)


def _plain(x: Any) -> Any:
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x
