"""Normalised root-mean-square errors, each named for what it computes.

Three different quantities have been called "NRMSE" in this project; they are not interchangeable:

- :func:`nrmse_paper` — the reference paper's definition (eq. in §4, Table 1):
  ``‖y_d − y‖₂ / ‖y_d‖₂``, *not* centred: the error relative to the size of the reference itself.
  Use it for tracking results that are compared with the paper (Table 1).
- :func:`nrmse_centred` — ``‖y − ŷ‖₂ / ‖y − ȳ‖₂``: the error relative to the signal's variation about its
  mean (1.0 = no better than predicting the mean). Use it for model fits, where an offset in the
  measured signal must not make a fit look good.
- :func:`nrmse_pooled` — the centred form over several columns at once:
  ``sqrt(Σ e² / Σ (y − ȳ_col)²)``, each column centred on its own mean, errors pooled. For one column it
  equals :func:`nrmse_centred`.
"""

from __future__ import annotations

import math

import numpy as np

#: floor of the denominators of the centred forms, so a constant signal gives a huge number, not a ZeroDivision
_TINY = 1e-300


def nrmse_paper(y_ref: np.ndarray, y: np.ndarray) -> float | None:
    """The paper's NRMSE ``‖y_ref − y‖₂ / ‖y_ref‖₂`` (uncentred); ``None`` when ``y_ref`` is all zero."""
    ref = np.asarray(y_ref, dtype=float)
    nr = float(np.linalg.norm(ref))
    return float(np.linalg.norm(ref - np.asarray(y, dtype=float)) / nr) if nr > 0 else None


def nrmse_centred(y: np.ndarray, y_hat: np.ndarray) -> float:
    """``‖y − ŷ‖₂ / ‖y − ȳ‖₂`` for one signal (``y`` 1-D; a 2-D ``y`` is centred on its overall mean)."""
    y = np.asarray(y, dtype=float)
    yc = y - y.mean()
    return float(np.linalg.norm(y - np.asarray(y_hat, dtype=float)) / max(float(np.linalg.norm(yc)), _TINY))


def nrmse_pooled(y: np.ndarray, y_hat: np.ndarray) -> float:
    """Pooled centred NRMSE over columns: ``sqrt(Σ e² / Σ (y − ȳ_col)²)`` (1-D input is one column)."""
    y = np.atleast_2d(np.asarray(y, dtype=float).T).T
    y_hat = np.atleast_2d(np.asarray(y_hat, dtype=float).T).T
    yc = y - y.mean(axis=0)
    return float(math.sqrt(np.sum((y - y_hat) ** 2) / max(float(np.sum(yc**2)), _TINY)))
