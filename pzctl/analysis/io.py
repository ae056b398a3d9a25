"""Loading recordings for the analysis: the shared CSV format, the recorder's ``.csv``/``.f64`` files, and
header-less CSV files given column names (``columns=",t,y_x,u_x"``: empty names are ignored).

All paths end in :func:`pzctl.data.parse_csv`, so its treatment of bad data applies everywhere: NaN or
empty cells and irregular sampling are errors unless asked to drop/resample, too few rows and constant
inputs are errors.
"""

from __future__ import annotations

import os
from pathlib import Path

from pzctl.data import Record, parse_csv, record_from_table
from pzctl.errors import DataError
from pzctl.recording import read_table


def load_record(path: str | Path, *, columns: str | None = None, resample: bool = False,
                drop_nan: bool = False, axes=None, skip_still: bool = False) -> Record:
    path = Path(path)
    kw = {"resample": resample, "nan_policy": "drop" if drop_nan else "error", "axes": axes,
          "skip_still": skip_still}
    if columns is None:  # every format the recorder writes (.csv, .f64, .h5), through the one reader
        return record_from_table(read_table(path), **kw)
    try:
        text = path.read_text()
    except OSError as exc:
        raise DataError(f"cannot read: {exc.strerror}", str(path)) from exc
    # a header-less CSV given its column names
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
