"""Offline identification of a recording, with model selection that predicts generalisation.

The same pipeline as online identification (:mod:`pzctl.ident.online`): one regressor
(:func:`~pzctl.ident.regressor.regressor`), one grid rule (:meth:`~pzctl.ident.grids.Grids.from_data`),
one QP with one constraint scaling (:class:`~pzctl.ident.qp.IdentQP`). What is offline-only:

1. **The record's segments.** The actuator's history before the record is unknown, so are its play
   states at t = 0. Every play is *wiped out* (its state no longer depends on the initial one) once the
   input has visited both ends of its range: the samples until then are *burn-in* — they drive the
   operator states but do not enter the QP nor the validation. *Rest* segments (the input still for
   ≥ 0.1 s) carry the offset and creep, not hysteresis: after the burn-in they enter the QP with their
   total weight capped at ``REST_WEIGHT`` of the moving samples, so a long pause cannot pull the loop
   towards one point. ``train_from`` given: no burn-in detection, the user's start is used.
2. **Blocked cross-validation.** The usable part is cut into ``folds`` contiguous blocks in time; each
   candidate is fitted on all blocks but one and simulated free-running (output error, states driven
   by the input from sample 0) over the left-out block; a fold's error is its RMS error over the
   standard deviation of the whole training output (the pooled normalisation: a quiet block does not
   blow up). The expected error is the mean over folds, its spread the standard error.
3. **The simplest model within the validation noise** (one-standard-error rule): among all candidates,
   the fewest free weights whose CV mean is within one standard error of the best.
4. **The superposition operator regularised toward identity**: its non-central S⁻¹ weights carry a
   relative ridge ``SUP_RIDGE`` toward 0 (a linear S), and its thresholds lie inside the output range
   the training data reached (the grid rule), beyond which S continues with its outermost slope.

The chosen structure is refitted on all usable samples and evaluated on the hold-out (the rest of the
record after ``train_until``, or another recording) — which never takes part in any choice.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pzctl.data import Record
from pzctl.errors import DataError
from pzctl.ident.database import Database
from pzctl.ident.grids import Grids
from pzctl.ident.qp import IdentQP, QPSettings
from pzctl.ident.regressor import RegressorState, assemble
from pzctl.metrics import nrmse_centred
from pzctl.mpi.operators import creep_bank, play_bank, superposition
from pzctl.mpi.params import AxisParams, ModelSet

KINDS = ("linear", "pi", "mpi", "mpi+creep")

#: offline QP: the S⁻¹ partial slopes ≥ 0.2 × (input/output range), i.e. the forward S no steeper than
#: ≈ 5× the average gain (one badly excited threshold cannot make an almost vertical output curve)
OFFLINE_QP = QPSettings(eps_sup=0.2, ridge=1e-9)
#: relative ridge on the non-central S⁻¹ weights (toward a linear S): a fraction of each column's energy
SUP_RIDGE = 1e-2
#: rest samples together weigh at most this fraction of the moving samples in the QP
REST_WEIGHT = 0.1
#: creep lags offline: thresholds 0 only (an exact linear filter), τ log-spaced (the grid rule drops
#: τ < 2 T_s and τ > duration/3; :func:`excited_taus` those the record does not move)
CREEP_TAUS = (0.01, 0.1, 1.0, 10.0)
#: a creep lag is identifiable only if its state moves: its std over the usable samples ≥ this × the input's
CREEP_EXCITATION = 0.25

SIZES: dict[str, list[tuple[int, int]]] = {
    "linear": [(1, 0)],
    "pi": [(4, 0), (6, 0), (8, 0), (12, 0), (16, 0)],
    "mpi": [(n, s) for n in (4, 8, 12, 16) for s in (1, 2, 3)],
    "mpi+creep": [(n, s) for n in (8, 12, 16) for s in (1, 2, 3)],
}

Progress = Callable[[str], None] | None


@dataclass(frozen=True)
class Structure:
    kind: str
    n_play: int
    n_sup: int  # per side
    delay: int

    def label(self) -> str:
        return f"{self.kind}(plays={self.n_play}, sup=±{self.n_sup}, delay={self.delay})"

    def with_delay(self, d: int) -> Structure:
        return Structure(self.kind, self.n_play, self.n_sup, d)

    def grids(self, u: np.ndarray, y: np.ndarray, ts: float, duration: float,
              taus: Sequence[float] = CREEP_TAUS) -> Grids:
        """The grid rule over the range the training data reached."""
        mpi = self.kind in ("mpi", "mpi+creep")
        return Grids.from_data(
            u, y, ts, duration=duration, n_play=1 if self.kind == "linear" else self.n_play,
            n_sup=self.n_sup if mpi else 0, creep_taus=taus if self.kind == "mpi+creep" else (),
        )

    def n_free(self, g: Grids) -> int:
        """Free weights (the complexity the one-standard-error rule minimises)."""
        return g.n_params


@dataclass(frozen=True)
class CVScore:
    mean: float
    se: float
    folds: tuple[float, ...]

    def to_dict(self) -> dict[str, Any]:
        return {"nrmse_mean": self.mean, "nrmse_se": self.se, "folds": list(self.folds)}


@dataclass
class Segments:
    """How one axis's training part [lo, hi) is used."""

    lo: int
    hi: int
    b0: int  # first usable sample (after the burn-in)
    rest: np.ndarray  # (N,) bool: input at rest
    weights: np.ndarray  # (N,) QP row weights (0 outside [b0, hi))
    folds: list[slice]
    burn_in_detected: bool
    note: str = ""
    delay_from: str = ""
    taus: tuple[float, ...] | None = None  # creep lags for mpi+creep (None: those this axis excites)
    noise_floor: float | None = None  # sensor noise from the rest segments, over the training output's std

    def to_dict(self, ts: float) -> dict[str, Any]:
        sl = slice(self.lo, self.hi)
        return {"burn_in_s": (self.b0 - self.lo) * ts, "burn_in_detected": self.burn_in_detected,
                "rest_s": float(self.rest[sl].sum() * ts), "folds": len(self.folds), "note": self.note,
                "delay_from": self.delay_from, "noise_floor_nrmse": self.noise_floor}


def noise_floor(y: np.ndarray, rest: np.ndarray, lo: int, hi: int, b0: int) -> float | None:
    """What the rest segments carry besides offset and creep: the sensor noise, as a fraction of the
    training output's std (the floor no model can beat). From first differences (a creep trend cancels),
    over runs of ≥ 50 rest samples; None without rest."""
    r = rest[lo:hi]
    if r.sum() < 50:
        return None
    yy = y[lo:hi]
    both = r[1:] & r[:-1]
    d = np.diff(yy)[both]
    sd = float(np.std(y[b0:hi]))
    return float(np.std(d) / math.sqrt(2) / sd) if sd > 0 else None


@dataclass
class AxisFit:
    axis: str
    structure: Structure
    params: AxisParams
    cv: CVScore
    nrmse_train: float
    nrmse_holdout: float | None
    rmse_holdout_um: float | None
    segments: dict[str, Any] = field(default_factory=dict)
    per_kind: dict[str, dict[str, Any]] = field(default_factory=dict)
    candidates: list[dict[str, Any]] = field(default_factory=list)


# ---- the record's segments -------------------------------------------------------------------------------


def rest_mask(u: np.ndarray, ts: float, full_range: float, *, window_s: float = 0.02,
              min_len_s: float = 0.1, rel_tol: float = 2e-3) -> np.ndarray:
    """Samples where the input stays within ``rel_tol`` of its full range for ≥ ``min_len_s``."""
    n = u.size
    m = max(2, round(window_s / ts))
    if n < 2 * m + 1:
        return np.zeros(n, dtype=bool)
    w = np.lib.stride_tricks.sliding_window_view(u, 2 * m + 1)
    still = np.zeros(n, dtype=bool)
    still[m : n - m] = np.ptp(w, axis=1) <= rel_tol * full_range
    # keep runs of at least min_len_s
    out = np.zeros(n, dtype=bool)
    d = np.diff(np.concatenate(([0], still.view(np.int8), [0])))
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    min_len = max(3, round(min_len_s / ts))
    for s, e in zip(starts, ends, strict=True):
        if e - s >= min_len:
            out[max(0, s - m) : min(n, e + m)] = True
    return out


def burn_in_end(u: np.ndarray, lo: int, hi: int, tol: float = 0.02) -> int | None:
    """First sample after the input has reached both ends of its range in [lo, hi) (within ``tol`` of
    the range): from there on every play's state is independent of the unknown initial one. None if
    never."""
    seg = u[lo:hi]
    a, b = float(seg.min()), float(seg.max())
    t = tol * (b - a)
    i_lo = np.flatnonzero(seg <= a + t)
    i_hi = np.flatnonzero(seg >= b - t)
    if not i_lo.size or not i_hi.size:
        return None
    return lo + max(int(i_lo[0]), int(i_hi[0])) + 1


def segments(u: np.ndarray, ts: float, lo: int, hi: int, *, detect_burn_in: bool, n_folds: int) -> Segments:
    full = float(np.ptp(u[lo:hi]))
    rest = rest_mask(u, ts, full)
    b0, detected, note = lo, False, ""
    if detect_burn_in:
        b = burn_in_end(u, lo, hi)
        if b is not None and (hi - b) >= 0.4 * (hi - lo):
            b0, detected = b, True
        else:
            note = ("the input reaches both ends of its range only late in the training part: "
                    "the operator states are taken as virgin at the grid centre (no burn-in)")
    wts = np.zeros(u.size)
    wts[b0:hi] = 1.0
    r = rest & (wts > 0)
    n_rest, n_move = int(r.sum()), int(((~rest) & (wts > 0)).sum())
    if n_rest and n_rest > REST_WEIGHT * n_move:
        wts[r] = REST_WEIGHT * n_move / n_rest
    n = hi - b0
    k = max(2, min(n_folds, n // 200))
    edges = [b0 + (n * i) // k for i in range(k + 1)]
    folds = [slice(edges[i], edges[i + 1]) for i in range(k)]
    return Segments(lo, hi, b0, rest, wts, folds, detected, note)


def with_noise_floor(seg: Segments, y: np.ndarray) -> Segments:
    seg.noise_floor = noise_floor(y, seg.rest, seg.lo, seg.hi, seg.b0)
    return seg


# ---- the latency, where it is identifiable independently of the hysteresis model -------------------------


def turning_points(u: np.ndarray, min_move: float) -> list[int]:
    """Indices of the input's extrema, each followed by a move of at least ``min_move`` the other way."""
    out: list[int] = []
    k_ext, ext, direction = 0, float(u[0]), 0
    for k in range(1, u.size):
        v = float(u[k])
        if direction == 0:
            if abs(v - u[0]) >= min_move:
                direction = 1 if v > u[0] else -1
                k_ext, ext = k, v
        elif direction == 1:
            if v > ext:
                k_ext, ext = k, v
            elif ext - v >= min_move:
                out.append(k_ext)
                direction, k_ext, ext = -1, k, v
        else:
            if v < ext:
                k_ext, ext = k, v
            elif v - ext >= min_move:
                out.append(k_ext)
                direction, k_ext, ext = 1, k, v
    return out


def near_run(u: np.ndarray, k0: int, tol: float) -> tuple[int, int]:
    """[a, b]: the run of samples around ``k0`` with |u − u[k0]| ≤ tol, found in a window that doubles
    until the run ends inside it (not a mask over the whole record per turning point: on a 2-million-row
    circle with 1361 turning points that was 3·10⁹ comparisons, ~50 s per axis)."""
    n, v, w = u.size, u[k0], 256
    while True:
        lo, hi = max(0, k0 - w), min(n, k0 + w + 1)
        far = np.abs(u[lo:hi] - v) > tol
        left = np.flatnonzero(far[: k0 - lo])
        right = np.flatnonzero(far[k0 - lo + 1 :])
        if (left.size or lo == 0) and (right.size or hi == n):
            a = lo + int(left[-1]) + 1 if left.size else 0
            b = k0 + int(right[0]) if right.size else n - 1
            return a, b
        w *= 2


def turning_point_latency(u: np.ndarray, y: np.ndarray, lo: int, hi: int, max_delay: int, *,
                          frac: float = 0.03, min_turns: int = 3) -> tuple[int | None, int]:
    """The I/O latency [samples] from the input's turning points in [lo, hi): (delay or None, turns used).

    Any rate-independent hysteresis with finite branch slopes reverses with its input, so near a turning
    point u_e at k_e the output is y(k) ≈ c + g₁ Δu + g₂ Δu² with Δu = u(k − d) − u_e and separate (g₁, g₂)
    before and after the turn (the branch slopes differ). The delay d minimising the summed residual of
    these local fits (within ``frac`` of the input range of each extremum; the median over the turning
    points' own best delays) does not depend on the loop
    model, whereas a delay chosen by the fit error of a too-simple model absorbs its shape error (a delay
    shears the loop) and then fails at another rate. Lags (amplifier, sensor, creep at the turn) count
    in as they look at the record's rates. None with fewer than ``min_turns`` usable turning points."""
    rng = float(np.ptp(u[lo:hi]))
    if rng <= 0:
        return None, 0
    seg_u = u[lo:hi]
    wins = []
    for k0 in turning_points(seg_u, 0.2 * rng):
        a, b = near_run(seg_u, k0, frac * rng)
        if k0 - a >= 4 and b - k0 >= 4 and a + lo - max_delay >= 0:
            wins.append((lo + a, lo + k0, lo + b))
    if len(wins) < min_turns:
        return None, len(wins)
    cost = np.zeros((len(wins), max_delay + 1))
    for i, (a, k0, b) in enumerate(wins):
        kk = np.arange(a, b + 1)
        yk = y[kk]
        for d in range(max_delay + 1):
            du = u[kk - d] - u[k0]
            after = (kk - d) > k0
            X = np.column_stack([np.ones(kk.size), du * ~after, du**2 * ~after, du * after, du**2 * after])
            coef = np.linalg.lstsq(X, yk, rcond=None)[0]
            r = yk - X @ coef
            cost[i, d] = float(r @ r)
    # each turning point votes for its own best delay; the median ignores the few whose window holds a
    # kink (a nested small loop, a superposition threshold) that the local quadratic cannot follow
    return round(float(np.median(np.argmin(cost, axis=1)))), len(wins)


# ---- one structure: design, fits, cross-validation --------------------------------------------------------


def excited_taus(u: np.ndarray, ts: float, seg: Segments, taus: Sequence[float] = CREEP_TAUS) -> tuple[float, ...]:
    """The creep lags the record can inform: a lag whose state (the input low-passed at τ, from rest at
    the first input) barely moves over the usable samples is a constant there — collinear with the
    offset, its weight set by noise — and would extrapolate as a slow drift on any record whose mean
    input moves (a 0.3 Hz sine says nothing about τ = 10 s)."""
    x = np.asarray(u[: seg.hi], dtype=float)
    sx = float(np.std(x[seg.b0 :])) or 1.0
    out = []
    for tau in taus:
        from scipy.signal import lfilter  # here, not at import: scipy.signal costs seconds to import

        a = math.exp(-ts / tau)
        z = lfilter([1 - a], [1, -a], x, zi=[a * x[0]])[0]
        if float(np.std(z[seg.b0 :])) >= CREEP_EXCITATION * sx:
            out.append(tau)
    return tuple(out)


#: rows of the regressor built at a time: the fit's working memory is O(CHUNK_ROWS × columns), whatever
#: the record's length (2 million rows × 35 columns in one piece would be 0.56 GB per array)
CHUNK_ROWS = 1 << 16


def delayed_input(u: np.ndarray, g: Grids | AxisParams, delay: int) -> np.ndarray:
    """The centred input the operators see at sample k: x(k − delay), the first input before the record
    (the regressor's and :func:`forward_axis`'s convention)."""
    x = np.asarray(u, dtype=float) - g.x0
    return np.concatenate((np.full(delay, x[0]), x[: x.size - delay])) if delay else x


def operator_states(
    g: Grids | AxisParams, xd: np.ndarray, hi: int
) -> Iterator[tuple[int, int, np.ndarray, np.ndarray]]:
    """The play and creep states over samples [0, hi) in chunks of :data:`CHUNK_ROWS`, from
    :func:`initial_state`: yields (a, b, zh (b−a, n_h), zk (b−a, n_k, m)). The states depend on the grid and
    the input only — not on the weights — so one pass serves the regressor and every fold's simulation."""
    st = initial_state(g, float(xd[0]))
    z_h, z_k = st.z_h, st.z_k
    for a in range(0, hi, CHUNK_ROWS):
        b = min(hi, a + CHUNK_ROWS)
        zh = play_bank(xd[a:b], g.r_h, z_h)
        z_h = zh[-1]
        if g.n_c:  # one sample more: its row is the state used at b (previous-sample convention)
            zk_ext = creep_bank(xd[a : b + 1], g.r_k, g.lam, g.ts, z_k)
            zk, z_k = zk_ext[: b - a], zk_ext[-1]
        else:
            zk = np.zeros((b - a, 0, 0))
        yield a, b, zh, zk


def model_output(p: AxisParams, zh: np.ndarray, zk: np.ndarray) -> np.ndarray:
    """Γ = S[H + K + offset] from operator states (:func:`~pzctl.mpi.model.forward_axis`'s output line;
    ``tests/test_fit_chunked.py`` checks the two agree)."""
    v = zh @ p.w_h + p.offset
    if zk.size:
        v = v + np.einsum("nij,ij->n", zk, p.w_k)
    out: np.ndarray = p.y0 + superposition(v, p.r_s, p.w_s)
    return out


class Design:
    """The regressor of one structure (grid, delay) over a whole axis record, cut into the fold blocks'
    databases; fits of any union of blocks are sums of those (one regressor per structure). Built a chunk
    of rows at a time; only the databases (n_params² each) are kept."""

    def __init__(self, u: np.ndarray, y: np.ndarray, ts: float, seg: Segments, s: Structure):
        self.s = s
        span = slice(seg.lo, seg.hi)
        taus = (excited_taus(u, ts, seg) if seg.taus is None else seg.taus) if s.kind == "mpi+creep" else ()
        self.g = s.grids(u[span], y[span], ts, (seg.hi - seg.lo) * ts, taus)
        xd = delayed_input(u, self.g, s.delay)
        acc: list[Database | None] = [None] * len(seg.folds)
        for a, b, zh, zk in operator_states(self.g, xd, seg.hi):
            phi = assemble(zh, zk, y[a:b], self.g)
            sw = np.sqrt(seg.weights[a:b])
            phi *= sw[:, None]
            xw = xd[a:b] * sw
            for i, f in enumerate(seg.folds):
                lo, hi = max(a, f.start), min(b, f.stop)
                if lo < hi:
                    db = Database.from_regressor(phi[lo - a : hi - a], xw[lo - a : hi - a])
                    prev = acc[i]
                    acc[i] = db if prev is None else prev + db
        self.blocks = [d for d in acc if d is not None]
        self.qp = IdentQP(self.g, OFFLINE_QP)
        ridge = np.full(self.g.n_params, OFFLINE_QP.ridge)
        blk = self.g.blocks()
        sup = np.arange(blk["sup"].start, blk["sup"].stop)
        ridge[sup[sup != blk["sup"].start + self.g.i0]] = SUP_RIDGE
        self.ridge = ridge

    def fit(self, leave_out: int | None = None) -> AxisParams | None:
        dbs = [d for i, d in enumerate(self.blocks) if i != leave_out]
        tot = dbs[0]
        for d in dbs[1:]:
            tot = tot + d
        res = self.qp.solve(tot, delay=self.s.delay, ridge=self.ridge)
        return res.params if res.ok else None


def initial_state(g: Grids | AxisParams, x_first: float) -> RegressorState:
    """The operator states assumed before a record: plays virgin at the grid centre (the first sample
    then loads them monotonically), creep at rest at the first input (a record starts from rest, not
    from a jump: creep states at the centre would start a slow transient the actuator never made)."""
    return RegressorState(np.zeros(g.n_h), np.full((g.r_k.size, g.lam.size), x_first))


def simulate(p: AxisParams, u: np.ndarray) -> np.ndarray:
    """Free-running output for inputs u from :func:`initial_state` (the same as the regressor's), a chunk
    of rows at a time (memory O(CHUNK_ROWS × operators) besides the output)."""
    u = np.asarray(u, dtype=float)
    out = np.empty(u.size)
    if not u.size:
        return out
    for a, b, zh, zk in operator_states(p, delayed_input(u, p, p.delay), u.size):
        out[a:b] = model_output(p, zh, zk)
    return out


def cross_validate(u: np.ndarray, y: np.ndarray, ts: float, seg: Segments, s: Structure) -> tuple[CVScore, Design]:
    """Blocked CV of one structure: each fold's model simulated free-running from sample 0 over its
    left-out block. The operator states are the same for every fold (they do not depend on the weights),
    so one chunked pass over [0, hi) evaluates all folds (not one simulation from 0 per fold)."""
    d = Design(u, y, ts, seg, s)
    sd = float(np.std(y[seg.b0 : seg.hi])) or 1.0
    ps = [d.fit(leave_out=i) for i in range(len(seg.folds))]
    sse = np.zeros(len(seg.folds))
    live = [i for i, p in enumerate(ps) if p is not None]
    end = max((seg.folds[i].stop for i in live), default=0)
    if live and end > 0:
        for a, b, zh, zk in operator_states(d.g, delayed_input(u, d.g, s.delay), end):
            for i in live:
                f, p = seg.folds[i], ps[i]
                lo, hi = max(a, f.start), min(b, f.stop)
                if lo < hi and p is not None:
                    e = y[lo:hi] - model_output(p, zh[lo - a : hi - a], zk[lo - a : hi - a])
                    sse[i] += float(e @ e)  # NaN/inf propagate: such a fold scores inf below
    errs = [math.inf if ps[i] is None or not math.isfinite(sse[i])
            else math.sqrt(sse[i] / (f.stop - f.start)) / sd for i, f in enumerate(seg.folds)]
    arr = np.array(errs)
    if not np.isfinite(arr).all():
        return CVScore(math.inf, math.inf, tuple(errs)), d
    return CVScore(float(arr.mean()), float(arr.std(ddof=1) / math.sqrt(arr.size)), tuple(errs)), d


def select_structure(
    u: np.ndarray, y: np.ndarray, ts: float, seg: Segments, *, max_delay: int = 50,
    kinds: Sequence[str] = KINDS, progress: Progress = None,
) -> tuple[Structure, dict[Structure, tuple[CVScore, Design]]]:
    """The delay from the input's turning points (:func:`turning_point_latency`; by CV with a PI(8) when
    the record has too few), then every candidate size at that delay by blocked CV and the
    one-standard-error rule. Returns (chosen, all scored candidates)."""
    scored: dict[Structure, tuple[CVScore, Design]] = {}

    def score(s: Structure) -> CVScore:
        if s not in scored:
            scored[s] = cross_validate(u, y, ts, seg, s)
            if progress:
                sc = scored[s][0]
                progress(f"{s.label()}: CV NRMSE {sc.mean:.5f} ± {sc.se:.5f}")
        return scored[s][0]

    def best_delay(base: Structure, lo: int, hi: int, step: int) -> int:
        ds = {d: score(base.with_delay(d)).mean for d in range(lo, hi + 1, step)}
        return min(ds, key=ds.__getitem__)

    d_tp, turns = turning_point_latency(u, y, seg.b0, seg.hi, max_delay)
    if d_tp is not None:
        delay, how = d_tp, f"turning points ({turns})"
    else:  # too few turning points: the delay by CV with a PI(8), coarse then refined
        base = Structure("pi", 8, 0, 0)
        step = max(1, max_delay // 10)
        d0 = best_delay(base, 0, max_delay, step)
        delay = best_delay(base, max(0, d0 - step + 1), min(max_delay, d0 + step - 1), 1)
        how = f"cross-validation (only {turns} usable turning points)"
    if progress:
        progress(f"delay {delay} samples from {how}")
    seg.delay_from = how
    if "mpi+creep" in kinds and not (excited_taus(u, ts, seg) if seg.taus is None else seg.taus):
        kinds = [k for k in kinds if k != "mpi+creep"]  # no creep lag the record moves: it would be mPI
        if progress:
            progress("no creep lag excited by the record: mpi+creep not considered")
    cands = [Structure(k, n, sz, delay) for k in kinds for n, sz in SIZES[k]]
    for s in cands:
        score(s)
    return one_se_choice({s: scored[s] for s in cands}), scored


def common_choice(per_axis: list[tuple[Structure, dict[Structure, tuple[CVScore, Design]]]]) -> list[Structure]:
    """One structure (kind, plays, superposition) for every axis, each at its own delay: the one-SE rule
    on the axes' mean CV error (the compensator and the daemon need equal grid sizes on all axes)."""
    keyed = []
    for chosen, scored in per_axis:
        keyed.append({(s.kind, s.n_play, s.n_sup): (s, v) for s, v in scored.items() if s.delay == chosen.delay})
    keys = set.intersection(*(set(k) for k in keyed))
    comb: dict[Structure, tuple[CVScore, Design]] = {}
    for k in keys:
        scs = [kd[k][1][0] for kd in keyed]
        mean = float(np.mean([c.mean for c in scs]))
        se = float(math.sqrt(sum(c.se**2 for c in scs)) / len(scs))
        comb[keyed[0][k][0]] = (CVScore(mean, se, ()), keyed[0][k][1][1])
    pick = one_se_choice(comb)
    key = (pick.kind, pick.n_play, pick.n_sup)
    return [kd[key][0] for kd in keyed]


def one_se_choice(scored: dict[Structure, tuple[CVScore, Design]]) -> Structure:
    """The fewest free weights among candidates whose CV mean is within one SE of the best's."""
    ok = {s: v for s, v in scored.items() if math.isfinite(v[0].mean)}
    if not ok:
        raise DataError("identification failed for every candidate structure")
    best = min(ok, key=lambda s: ok[s][0].mean)
    limit = ok[best][0].mean + ok[best][0].se
    within = [s for s in ok if ok[s][0].mean <= limit]
    return min(within, key=lambda s: (s.n_free(ok[s][1].g), ok[s][0].mean))


# ---- a record ------------------------------------------------------------------------------------------------


def fit_record(
    rec: Record,
    *,
    train_from: float | None = None,
    train_until: float | None = None,
    holdout: Record | None = None,
    max_delay: int = 50,
    folds: int = 5,
    common: bool = True,
    progress: Progress = None,
) -> tuple[ModelSet, dict[str, AxisFit]]:
    """Identify every axis of ``rec``; evaluate on the rest of the record or on ``holdout``.

    ``common``: one structure (kind, plays, superposition thresholds, creep lags) for every axis, each at
    its own delay — what the compensator and the daemon need; False: each axis its own."""
    ts = rec.ts
    n = rec.n
    lo = 0 if train_from is None else int(np.searchsorted(rec.t, train_from))
    hi = n if train_until is None else int(np.searchsorted(rec.t, train_until))
    if hi - lo < 200:
        raise DataError(f"training part has {hi - lo} samples (need >= 200): check --train-from/--train-until",
                        rec.source)
    if holdout is None and train_until is not None and n - hi < 50:
        raise DataError("nothing left after --train-until to hold out", rec.source)
    if holdout is not None and abs(holdout.ts - ts) > 1e-3 * ts:
        raise DataError(f"hold-out sample time {holdout.ts:g} s differs from training {ts:g} s", holdout.source)
    if folds < 2:
        raise DataError(f"--folds {folds}: need at least 2 blocks for cross-validation", rec.source)
    if max_delay < 0:
        raise DataError(f"--max-delay {max_delay}: need >= 0 samples", rec.source)
    if max_delay > (hi - lo) // 4:  # a delay search as long as the record has nothing to align (and hangs)
        raise DataError(f"--max-delay {max_delay}: more than a quarter of the training part ({hi - lo} samples)",
                        rec.source)
    for a in rec.axes:
        for kind, v in (("u", rec.u[a][:hi]), ("y", rec.y[a][:hi])):
            if not np.isfinite(v).all():
                k = int(np.argmax(~np.isfinite(v)))
                raise DataError(f"axis {a}: {kind}_{a} is not finite at t = {rec.t[k]:g} s (sample {k})", rec.source)
            if np.ptp(v[lo:hi]) == 0:
                raise DataError(f"axis {a}: {kind}_{a} is constant over the training part; nothing to identify",
                                rec.source)
    fits: dict[str, AxisFit] = {}
    params = []
    segs = {a: with_noise_floor(segments(rec.u[a], ts, lo, hi, detect_burn_in=train_from is None, n_folds=folds),
                                rec.y[a]) for a in rec.axes}
    if common and len(rec.axes) > 1:  # one creep grid for all axes: the lags every axis excites
        shared = set.intersection(*(set(excited_taus(rec.u[a], ts, segs[a])) for a in rec.axes))
        for sg in segs.values():
            sg.taus = tuple(sorted(shared))
    selected = {}
    for a in rec.axes:
        u, y = rec.u[a], rec.y[a]
        seg = segs[a]
        if progress:
            progress(f"axis {a}: training t=[{rec.t[lo]:.3f}, {rec.t[hi - 1]:.3f}] s, burn-in until "
                     f"{rec.t[seg.b0]:.3f} s, {len(seg.folds)} CV blocks")
        try:
            selected[a] = select_structure(u, y, ts, seg, max_delay=max_delay, progress=progress)
        except DataError as exc:
            raise DataError(f"axis {a}: {exc.args[0] if exc.args else exc}", rec.source) from None
    if common and len(rec.axes) > 1:
        try:
            joint = common_choice([selected[a] for a in rec.axes])
        except (DataError, TypeError) as exc:
            raise DataError(f"no structure identifiable on every axis: {exc}", rec.source) from None
        selected = {a: (joint[i], selected[a][1]) for i, a in enumerate(rec.axes)}
        if progress:
            progress(f"one structure for all axes: {joint[0].label()}")
    for a in rec.axes:
        u, y = rec.u[a], rec.y[a]
        seg = segs[a]
        chosen, scored = selected[a]
        per_kind: dict[str, dict[str, Any]] = {}
        candidates: list[dict[str, Any]] = []
        final: dict[Structure, AxisParams | None] = {}
        for kind in KINDS:
            ks = [s for s in scored if s.kind == kind and s.delay == chosen.delay]
            ks = ks or [s for s in scored if s.kind == kind]
            if not ks:
                continue
            sk = min(ks, key=lambda s: scored[s][0].mean)
            p = _refit(sk, scored, final)
            if p is None:
                continue
            per_kind[kind] = _entry(sk, scored[sk][0], p, rec, a, seg, hi, holdout)
        for s, (sc, _) in scored.items():
            candidates.append({"structure": s.label(), **sc.to_dict()})
        p = _refit(chosen, scored, final)
        if p is None:
            raise DataError(f"axis {a}: the chosen structure {chosen.label()} failed on the whole training part",
                            rec.source)
        e = _entry(chosen, scored[chosen][0], p, rec, a, seg, hi, holdout)
        fits[a] = AxisFit(a, chosen, p, scored[chosen][0], e["nrmse_train"], e.get("nrmse_holdout"),
                          e.get("rmse_holdout_um"), seg.to_dict(ts), per_kind, candidates)
        params.append(p)
    model = ModelSet(rec.axes, tuple(params), 1, {"source": rec.source, "kind": "fit"})
    return model, fits


def _refit(s: Structure, scored: dict[Structure, tuple[CVScore, Design]],
           final: dict[Structure, AxisParams | None]) -> AxisParams | None:
    """The structure fitted on every usable sample (once per structure)."""
    if s not in final:
        final[s] = scored[s][1].fit()
    return final[s]


def _entry(s: Structure, sc: CVScore, p: AxisParams, rec: Record, a: str, seg: Segments, hi: int,
           holdout: Record | None) -> dict[str, Any]:
    u, y = rec.u[a], rec.y[a]
    y_hat = simulate(p, u[:hi])
    out: dict[str, Any] = {"structure": s.label(), "cv": sc.to_dict(),
           "nrmse_train": nrmse_centred(y[seg.b0 : hi], y_hat[seg.b0 : hi])}
    ho = _holdout_eval(p, rec, a, hi, holdout)
    if ho is not None:
        out["nrmse_holdout"], out["rmse_holdout_um"] = ho
    return out


def _holdout_eval(p: AxisParams, rec: Record, a: str, hi: int,
                  holdout: Record | None) -> tuple[float, float] | None:
    if holdout is not None:
        if a not in holdout.u:
            return None
        y_hat = simulate(p, holdout.u[a])
        y = holdout.y[a]
    else:
        if hi >= rec.n:
            return None
        y_hat = simulate(p, rec.u[a])[hi:]
        y = rec.y[a][hi:]
    return nrmse_centred(y, y_hat), float(np.sqrt(np.mean((y - y_hat) ** 2)))


def predict_holdout(model: ModelSet, rec: Record, hi_t: float | None,
                    holdout: Record | None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(t, {axis: ŷ}) over the hold-out."""
    if holdout is not None:
        return holdout.t, {a: simulate(model[a], holdout.u[a]) for a in model.axes if a in holdout.u}
    if hi_t is None:
        raise ValueError("predict_holdout: no hold-out (neither a holdout record nor hi_t)")
    hi = int(np.searchsorted(rec.t, hi_t))
    return rec.t[hi:], {a: simulate(model[a], rec.u[a])[hi:] for a in model.axes}
