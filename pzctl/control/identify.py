"""Identification of the compensated plant by a multisine on each axis, fits, and the decoupler design
(paper §4.2): the procedure behind ``pzctl identify``.

1. **Pre-identification** (the mPI compensator needs a model before the plant it linearises can be
   measured): the compensator starts from the linear model and runs with online identification over
   recursive databases on a three-axis sine excitation at the trajectories' amplitude (±2 V, 0.23–0.37 Hz)
   for ``pre_s`` seconds; the model is then frozen.
2. **Sweep**: one experiment per axis: a Schroeder-phase multisine on that axis's desired input
   (log-spaced lines ``f_lo``–``f_hi``), the other axes held at 0 µm; ``skip`` transient periods, then
   ``periods`` measured periods. The plant is taken as the loop sees it: y_d,k → y_{k−1} (one sample of
   loop delay, see :mod:`pzctl.control.loop`).
3. **FRF** by the period-averaged DFT ratio at the excited lines (``frf_periodic``), MIMO by least squares
   over the experiments (here U is diagonal).
4. **Fits** per element on [f_lo, fit_hi]: the paper's first-order all-pass, and a low-order rational
   with delay (default 1 zero / 3 poles: lead–lag coupling × the structural mode); and the coupling
   ratios M_ij = H_ij/H_ii directly (rational 1/1 + delay).
5. **Decoupler** (:mod:`pzctl.control.decoupler`) from the chosen model family, with its closed-loop
   pole check against both fitted plant models.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pzctl.control.decoupler import Decoupler, DecouplerDesign, plant_ss
from pzctl.control.fit import fit_allpass, fit_error, fit_rational
from pzctl.control.frf import FRF, frf_periodic, multisine, multisine_bins
from pzctl.control.loop import CompensatedLoop, IdentSettings, default_ident


@dataclass
class SweepSettings:
    n_period: int | None = None  # None: the power of two nearest 4.1 s (8192 at 2 kHz: lines from 0.24 Hz)
    f_lo: float = 0.25
    f_hi: float = 450.0
    n_lines: int = 56
    rms_um: float = 6.0
    skip: int = 1
    periods: int = 2
    pre_s: float = 20.0
    fit_hi: float = 450.0  # rational fits
    fit_hi_allpass: float = 100.0  # the paper's all-pass: a low-frequency model (its band of interest 0-10 Hz)
    rational_order: tuple[int, int] = (1, 3)

    def to_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["rational_order"] = list(self.rational_order)
        return d


@dataclass
class IdentResult:
    frf: FRF
    fits_allpass: list[list[Any]]
    fits_rational: list[list[Any]]
    fits_coupling: list[list[Any]]
    errors: dict[str, dict[str, np.ndarray]]  # family → band ("low", "full") → (n, n) relative errors
    err_coupling: np.ndarray
    decoupler: Decoupler
    report: dict[str, Any] = field(default_factory=dict)
    records: dict[str, np.ndarray] = field(default_factory=dict)


def period_samples(ts: float, seconds: float = 4.096) -> int:
    return int(2 ** round(np.log2(seconds / ts)))


def pre_excitation(stage, seconds: float) -> np.ndarray:
    n = round(seconds / stage.ts)
    t = np.arange(n) * stage.ts
    amp = 2.0 * np.asarray(stage.gain_um_per_v)  # ±2 V of the linearised input, as the trajectories
    freqs = (0.3, 0.23, 0.37)
    R = np.zeros((n, len(stage.axes)))
    env = np.minimum(1.0, t / 2.0)
    for i in range(len(stage.axes)):
        R[:, i] = env * amp[i] * np.sin(2 * np.pi * freqs[i % 3] * t + 0.7 * i)
    return R


def sweep(loop: CompensatedLoop, s: SweepSettings, decoupler: Decoupler | None = None) -> tuple[FRF, dict]:
    """One multisine experiment per axis through the (frozen) compensator; FRF y_d → y_{k−1}."""
    st = loop.stage
    n = len(st.axes)
    if s.n_period is None:
        s.n_period = period_samples(st.ts)
    bins = multisine_bins(s.n_period, 1.0 / st.ts, s.f_lo, s.f_hi, s.n_lines)
    ms = multisine(s.n_period, 1.0 / st.ts, bins, rms=s.rms_um)
    N = (s.skip + s.periods) * s.n_period
    R_all = np.zeros((n, N, n))
    Y_all = np.zeros((n, N, n))
    for j in range(n):
        R = np.zeros((N, n))
        R[:, j] = np.tile(ms, s.skip + s.periods)
        res = loop.run(R, decoupler)
        R_all[j] = res.R if decoupler is not None else res.YD
        # the loop's measurement at tick k is y_{k−1}: periodic steady state → circular shift by one
        Y_all[j] = np.roll(res.Y, 1, axis=0)
    fr = frf_periodic(R_all, Y_all, 1.0 / st.ts, s.n_period, bins=bins, skip_periods=s.skip)
    return fr, {"R": R_all, "Y": Y_all, "bins": bins}


def fit_all(fr: FRF, s: SweepSettings):
    """All-pass fits on [f_lo, fit_hi_allpass], rational fits on [f_lo, fit_hi], coupling ratios on
    [f_lo, 100 Hz]. Errors: every family on both bands, ``{"allpass": {"low": E, "full": E}, ...}``."""
    lo = s.f_lo * 0.99
    b_full = fr.band(lo, s.fit_hi)
    b_low = fr.band(lo, s.fit_hi_allpass)
    n = fr.H.shape[1]
    nz, npl = s.rational_order
    ap = [[fit_allpass(b_low.freqs, b_low.H[:, i, j]) for j in range(n)] for i in range(n)]
    ra = [[fit_rational(b_full.freqs, b_full.H[:, i, j], n_num=nz, n_den=npl) for j in range(n)] for i in range(n)]
    cp: list[list[Any]] = [[None] * n for _ in range(n)]
    ecp = np.full((n, n), np.nan)
    bc = fr.band(lo, min(s.fit_hi, 100.0))
    for i in range(n):
        for j in range(n):
            if i != j:
                m = bc.H[:, i, j] / bc.H[:, i, i]
                cp[i][j] = fit_rational(bc.freqs, m, n_num=1, n_den=1)
                ecp[i, j] = fit_error(m, cp[i][j](bc.freqs))

    def errs(models, b):
        return np.array([[fit_error(b.H[:, i, j], models[i][j](b.freqs)) for j in range(n)] for i in range(n)])

    err = {"allpass": {"low": errs(ap, b_low), "full": errs(ap, b_full)},
           "rational": {"low": errs(ra, b_low), "full": errs(ra, b_full)}}
    return ap, ra, cp, err, ecp


def identify(stage, *, ident: IdentSettings | None = None, sweep_settings: SweepSettings | None = None,
             model_kind: str = "rational", filter_order: int = 2, cutoff_hz: float = 30.0,
             method: str = "tustin", keep_records: bool = False, progress=None) -> IdentResult:
    """The whole procedure on a stage object (``pzctl.sim.stage.Stage`` or anything with its interface).
    ``progress``: called with a message at each step (pzctl.progress)."""
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    ident = ident or default_ident(1.0 / stage.ts)
    s = sweep_settings or SweepSettings()
    stage.reset()
    loop = CompensatedLoop(stage, ident=ident)
    say(f"pre-identification of the mPI models ({s.pre_s:g} s)")
    loop.run(pre_excitation(stage, s.pre_s))
    n_db = int(loop.ident.counters["databases"]) if loop.ident is not None else 0
    swaps = loop.swaps
    loop.freeze()
    say("multisine sweep of the compensated plant")
    fr, rec = sweep(loop, s)
    t_sim = time.perf_counter() - t0
    say("fitting the FRF models, designing the decoupler")
    ap, ra, cp, err, ecp = fit_all(fr, s)
    axes = tuple(stage.axes)
    plant = tuple(tuple(row) for row in (ra if model_kind == "rational" else ap))
    coupling = tuple(tuple(row) for row in cp) if model_kind == "rational" else None
    design = DecouplerDesign(axes, plant, stage.ts, filter_order, cutoff_hz, method, None,
                             {"identified_with": "multisine", "sweep": s.to_dict(), "ident": ident.to_dict(),
                              "model_kind": model_kind}, coupling)
    dec = Decoupler(design)
    # cross-checks: the designed loop against both fitted plant models
    p_ap = dec.closed_loop_poles(plant_ss(ap, stage.ts))
    p_ra = dec.closed_loop_poles(plant_ss(ra, stage.ts))
    summ = dec.summary()
    low = fr.low_frequency_gain(2.0)
    report = {
        "axes": list(axes),
        "ts": stage.ts,
        "pre_identification": {"seconds": s.pre_s, "databases": n_db, "swaps": swaps},
        "frf_lines": int(fr.freqs.size),
        "low_frequency_gain": low.tolist(),
        "fit_bands_hz": {"low": [s.f_lo, s.fit_hi_allpass], "full": [s.f_lo, s.fit_hi]},
        "fit_error": {fam: {b: v.tolist() for b, v in d.items()} for fam, d in err.items()},
        "fit_error_coupling_ratio": np.where(np.isnan(ecp), None, ecp).tolist(),
        "models_allpass": [[m.describe() for m in row] for row in ap],
        "models_rational": [[m.describe() for m in row] for row in ra],
        "models_coupling": [[None if m is None else m.describe() for m in row] for row in cp],
        "decoupler": summ,
        "closed_loop_max_abs_pole_vs_allpass_plant": float(np.abs(p_ap).max()),
        "closed_loop_max_abs_pole_vs_rational_plant": float(np.abs(p_ra).max()),
        "seconds_simulation": t_sim,
        "seconds_total": time.perf_counter() - t0,
    }
    res = IdentResult(fr, ap, ra, cp, err, ecp, dec, report, rec if keep_records else {})
    return res
