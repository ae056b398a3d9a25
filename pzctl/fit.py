"""Offline identification from a recording, with model selection by validation inside the training part.

For each axis: the training part [train_from, train_until) is split into an inner fit part (first 70 %)
and an inner validation part (last 30 %). Delay and model size are chosen by the *output-error*
NRMSE of a free-running simulation on the inner validation part, never by looking at the hold-out.
The chosen structure is then refitted on the whole training part and evaluated on the hold-out.

Everything before ``train_from`` is burn-in: it drives the operator states (so the first training
sample starts from the actuator's real history, mpi-notes pitfall 2) but does not enter the QP.

NRMSE (paper, centred): ‖y − ŷ‖ / ‖y − ȳ‖ over the segment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from pzctl.data import Record
from pzctl.errors import DataError
from pzctl.ident.database import Database
from pzctl.ident.grids import Grids
from pzctl.ident.qp import IdentQP
from pzctl.ident.regressor import regressor
from pzctl.mpi.model import forward_axis
from pzctl.mpi.params import AxisParams, ModelSet

KINDS = ("linear", "pi", "mpi", "mpi+creep")


@dataclass(frozen=True)
class Structure:
    kind: str
    n_play: int
    n_sup: int  # per side
    delay: int

    def label(self) -> str:
        return f"{self.kind}(plays={self.n_play}, sup=±{self.n_sup}, delay={self.delay})"


@dataclass
class AxisFit:
    axis: str
    structure: Structure
    params: AxisParams
    nrmse_train: float
    nrmse_holdout: float | None
    rmse_holdout_um: float | None
    per_kind: dict[str, dict] = field(default_factory=dict)


def nrmse(y: np.ndarray, y_hat: np.ndarray) -> float:
    yc = y - y.mean()
    return float(np.linalg.norm(y - y_hat) / max(np.linalg.norm(yc), 1e-300))


def _grids(u: np.ndarray, y: np.ndarray, ts: float, s: Structure, duration: float) -> Grids:
    mpi = s.kind in ("mpi", "mpi+creep")
    return Grids.from_data(
        u, y, ts, duration=duration, n_play=1 if s.kind == "linear" else s.n_play, n_sup=s.n_sup if mpi else 0,
        creep_taus=(0.01, 0.1, 1.0, 10.0) if s.kind == "mpi+creep" else (),
    )


def fit_structure(u: np.ndarray, y: np.ndarray, ts: float, lo: int, hi: int, s: Structure,
                  grid_span: slice | None = None) -> AxisParams | None:
    """Fit one structure on samples [lo, hi) (states driven from sample 0). None if the QP fails."""
    span = grid_span or slice(lo, hi)
    g = _grids(u[span], y[span], ts, s, (hi - lo) * ts)
    x = u - g.x0
    xd = np.concatenate((np.full(s.delay, x[0]), x[: x.size - s.delay])) if s.delay else x
    phi, _ = regressor(xd[:hi], y[:hi], g)
    db = Database.from_regressor(phi[lo:hi], xd[lo:hi])
    res = IdentQP(g).solve(db, delay=s.delay)
    return res.params if res.ok else None


def simulate(p: AxisParams, u: np.ndarray) -> np.ndarray:
    return forward_axis(p, u)[0]


def _score(u, y, ts, fit_lo, fit_hi, val_hi, s, span) -> tuple[float, AxisParams | None]:
    p = fit_structure(u, y, ts, fit_lo, fit_hi, s, grid_span=span)
    if p is None:
        return np.inf, None
    y_hat = simulate(p, u[:val_hi])
    return nrmse(y[fit_hi:val_hi], y_hat[fit_hi:val_hi]), p


def select_structure(
    u: np.ndarray, y: np.ndarray, ts: float, lo: int, hi: int, *, max_delay: int = 50,
    kinds: Sequence[str] = KINDS, progress=None,
) -> tuple[Structure, dict[str, tuple[Structure, float]]]:
    """Choose delay and size by inner validation on [lo, hi) only. Returns (best, best per kind)."""
    cut = lo + int(0.7 * (hi - lo))
    span = slice(lo, hi)
    # 1) the delay, with a mid-size asymmetric model: coarse grid, then refined around the best
    base = Structure("mpi", 10, 2, 0)
    scores: dict[int, float] = {}

    def score_delay(d: int) -> float:
        if d not in scores:
            scores[d] = _score(u, y, ts, lo, cut, hi, Structure(base.kind, base.n_play, base.n_sup, d), span)[0]
            if progress:
                progress(f"delay {d}: inner-validation NRMSE {scores[d]:.5f}")
        return scores[d]

    step = max(1, max_delay // 10)
    for d in range(0, max_delay + 1, step):
        score_delay(d)
    d0 = min(scores, key=scores.get)
    for d in range(max(0, d0 - step + 1), min(max_delay, d0 + step - 1) + 1):
        score_delay(d)
    delay = min(scores, key=scores.get)
    # 2) the size of each kind at that delay
    sizes = {
        "linear": [(1, 0)],
        "pi": [(4, 0), (8, 0), (12, 0), (16, 0)],
        "mpi": [(n, l) for n in (4, 8, 12, 16) for l in (1, 2, 3)],
        "mpi+creep": [(n, l) for n in (8, 12, 16) for l in (2, 3)],
    }
    per_kind: dict[str, tuple[Structure, float]] = {}
    for k in kinds:
        best = (None, np.inf)
        for n, l in sizes[k]:
            s = Structure(k, n, l, delay)
            sc = _score(u, y, ts, lo, cut, hi, s, span)[0]
            if sc < best[1]:
                best = (s, sc)
        if best[0] is not None:
            per_kind[k] = best
        if progress:
            progress(f"{k}: best {best[0].label() if best[0] else '-'} inner NRMSE {best[1]:.5f}")
    overall = min(per_kind.values(), key=lambda t: t[1])[0]
    return overall, per_kind


def fit_record(
    rec: Record,
    *,
    train_from: float | None = None,
    train_until: float | None = None,
    holdout: Record | None = None,
    max_delay: int = 50,
    progress=None,
) -> tuple[ModelSet, dict[str, AxisFit]]:
    """Identify every axis of ``rec``; evaluate on the rest of the record or on ``holdout``."""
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
    fits: dict[str, AxisFit] = {}
    params = []
    for a in rec.axes:
        u, y = rec.u[a], rec.y[a]
        if progress:
            progress(f"axis {a}: selecting structure on t=[{rec.t[lo]:.3f}, {rec.t[hi - 1]:.3f}] s")
        best, per_kind = select_structure(u, y, ts, lo, hi, max_delay=max_delay, progress=progress)
        kinds_out: dict[str, dict] = {}
        chosen = None
        for k, (s, inner) in per_kind.items():
            p = fit_structure(u, y, ts, lo, hi, s)
            if p is None:
                continue
            entry = {"structure": s.label(), "nrmse_inner_validation": inner}
            y_hat = simulate(p, u)
            entry["nrmse_train"] = nrmse(y[lo:hi], y_hat[lo:hi])
            ho = _holdout_eval(p, rec, a, hi, holdout)
            if ho is not None:
                entry["nrmse_holdout"], entry["rmse_holdout_um"] = ho
            kinds_out[k] = entry
            if s == best:
                chosen = (s, p, entry)
        if chosen is None:
            raise DataError(f"axis {a}: identification failed for every structure", rec.source)
        s, p, entry = chosen
        fits[a] = AxisFit(a, s, p, entry["nrmse_train"], entry.get("nrmse_holdout"),
                          entry.get("rmse_holdout_um"), kinds_out)
        params.append(p)
    model = ModelSet(rec.axes, tuple(params), 1, {"source": rec.source, "kind": "fit"})
    return model, fits


def _holdout_eval(p: AxisParams, rec: Record, a: str, hi: int, holdout: Record | None):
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
    return nrmse(y, y_hat), float(np.sqrt(np.mean((y - y_hat) ** 2)))


def predict_holdout(model: ModelSet, rec: Record, hi_t: float | None, holdout: Record | None):
    """(t, {axis: ŷ}) over the hold-out."""
    if holdout is not None:
        return holdout.t, {a: simulate(model[a], holdout.u[a]) for a in model.axes if a in holdout.u}
    hi = int(np.searchsorted(rec.t, hi_t))
    return rec.t[hi:], {a: simulate(model[a], rec.u[a])[hi:] for a in model.axes}
