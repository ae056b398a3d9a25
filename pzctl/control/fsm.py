"""The measured FSM benchmark (3 piezo actuators → 3 displacement sensors, strongly coupled): its 3 × 3 FRF
with the same estimator and fits as the stage identification.

Data: M. Floren et al., "Data-driven state-space identification and nonlinearity assessment of the CubeSpec
Fine Steering Mirror", ISMA-USD 2024; repository merijnfloren/fsm-benchmark-data (commit 539a12f),
data/*_train.npy; licence CC BY 4.0 (Copyright (c) 2025 Merijn Floren, KU Leuven). pzctl reads the files
from ``../shared/data/fsm_mimo_piezo/`` and never copies them.

Layout: ``u_<A>mV_train.npy`` / ``y_<A>mV_train.npy``, (8192 samples, 3 channels, 6 realisations,
2 periods), fs = 6400 Hz, u [V], y [m]; random-phase multisines, all inputs excited at once.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pzctl.control.frf import FRF, frf_periodic
from pzctl.control.lti_fit import fit_allpass, fit_error, fit_rational
from pzctl.errors import DataError

FS_HZ = 6400.0
N_PERIOD = 8192
LEVELS = ("100", "200", "300")


def load_fsm(directory: str | Path, level: str = "200") -> tuple[np.ndarray, np.ndarray]:
    """(u, y) as (n_exp=6, N=16384, 3) arrays, u in V and y in µm."""
    d = Path(directory)
    pu, py = d / f"u_{level}mV_train.npy", d / f"y_{level}mV_train.npy"
    try:
        u, y = np.load(pu), np.load(py)
    except OSError as exc:
        raise DataError(f"cannot read FSM data: {exc}", str(d)) from exc
    if u.shape != y.shape or u.ndim != 4 or u.shape[1] != 3:
        raise DataError(f"unexpected FSM array shapes {u.shape}, {y.shape}", str(d))
    n, c, r, p = u.shape
    U = u.transpose(2, 3, 0, 1).reshape(r, p * n, c)
    Y = y.transpose(2, 3, 0, 1).reshape(r, p * n, c) * 1e6
    return U, Y


def fsm_frf(directory: str | Path, level: str = "200", skip_periods: int = 1) -> FRF:
    """3 × 3 FRF [µm/V] on every excited line (least squares over the 6 realisations)."""
    U, Y = load_fsm(directory, level)
    return frf_periodic(U, Y, FS_HZ, N_PERIOD, skip_periods=skip_periods, detrend=False)


def analyse_fsm(directory: str | Path, levels: tuple[str, ...] = LEVELS, *, gain_band_hz: float = 10.0,
                fit_band_hz: tuple[float, float] = (0.78, 300.0), n_bands: int = 40) -> dict[str, Any]:
    """Low-frequency gains per excitation level, and fit errors of the all-pass and rational(1,1)+delay fits
    on log-band-averaged lines in ``fit_band_hz`` (below the first resonance near 800 Hz)."""
    out: dict[str, Any] = {"source": "Floren et al., ISMA-USD 2024 (CC BY 4.0)", "levels": {}}
    for lv in levels:
        fr = fsm_frf(directory, lv)
        b = fr.log_bands(n_bands, *fit_band_hz)
        gains = fr.low_frequency_gain(gain_band_hz)
        ap = [[fit_allpass(b.freqs, b.H[:, i, j]) for j in range(3)] for i in range(3)]
        ra = [[fit_rational(b.freqs, b.H[:, i, j]) for j in range(3)] for i in range(3)]
        out["levels"][lv] = {
            "gain_um_per_v": gains.tolist(),
            "fit_band_hz": list(fit_band_hz),
            "n_lines": int(b.freqs.size),
            "err_allpass": [[fit_error(b.H[:, i, j], ap[i][j](b.freqs)) for j in range(3)] for i in range(3)],
            "err_rational": [[fit_error(b.H[:, i, j], ra[i][j](b.freqs)) for j in range(3)] for i in range(3)],
            "models_rational": [[ra[i][j].describe() for j in range(3)] for i in range(3)],
            "relative_noise": float(np.linalg.norm(fr.std) / np.linalg.norm(fr.H)) if fr.std is not None else None,
        }
    return out
