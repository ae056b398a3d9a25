"""Loading recordings for the analysis: the shared CSV format, the recorder's ``.csv``/``.f64`` files, and
header-less CSV files given column names (``columns=",t,y_x,u_x"``: empty names are ignored).

All paths end in :func:`pzctl.data.parse_csv`, so its treatment of bad data applies everywhere: NaN or
empty cells and irregular sampling are errors unless asked to drop/resample, too few rows and constant
inputs are errors.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from pzctl.data import Record, parse_csv
from pzctl.errors import DataError


def load_record(path: str | Path, *, columns: str | None = None, resample: bool = False,
                drop_nan: bool = False) -> Record:
    path = Path(path)
    kw = {"resample": resample, "nan_policy": "drop" if drop_nan else "error"}
    if path.suffix == ".f64":
        from pzctl.daemon.recorder import read_f64

        try:
            cols, arr = read_f64(str(path))
        except (OSError, ValueError) as exc:
            raise DataError(f"cannot read recording: {exc}", str(path)) from exc
        buf = io.StringIO()
        buf.write(",".join(cols) + "\n")
        np.savetxt(buf, arr, delimiter=",", fmt="%.17g")
        return parse_csv(buf.getvalue(), source=str(path), **kw)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"cannot read: {exc.strerror}", str(path)) from exc
    if columns is not None:
        names = [c.strip() for c in columns.split(",")]
        names = [c if c else f"_ignored{i}" for i, c in enumerate(names)]
        text = ",".join(names) + "\n" + text
    return parse_csv(text, source=str(path), **kw)


def shared_data_dir() -> Path:
    """The real measured records (not part of the repo): ``$PZCTL_SHARED_DATA`` if set, else
    ``../shared/data`` next to the repository (as the tests' conftest resolves it)."""
    env = os.environ.get("PZCTL_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def load_smarthysteresis(path: str | Path | None = None) -> Record:
    """The measured record of Chandra et al. 2023 (MIT licence): CSV without header, columns
    (index, t [s], displacement [µm], voltage [V]); one axis, named x here."""
    p = Path(path) if path else shared_data_dir() / "smarthysteresis_piezo" / "hysteresis_v_150_1hz.csv"
    return load_record(p, columns=",t,y_x,u_x")
