"""The recorder: every loop sample (time, reference, commanded voltage, measured position per axis) to a
file, in chunks.

File format (``.csv``, the shared format of ``pzctl.data``)::

    # pzctl recording v1
    # started: 2026-12-13T08:00:00Z  rate_hz: 5000  axes: x,y,z  config: /etc/pzctl/pzctl.yaml
    t,r_x,r_y,r_z,u_x,u_y,u_z,y_x,y_y,y_z,k,late_us,state,flags
    0,...

t [s] is the nominal sample time since the recording started (tick index × period, so skipped ticks show
as gaps in t and in k); r [µm] reference, u [V] commanded amplifier input after limits, y [µm] measured;
k the loop's tick index, late_us the tick's lateness, state the loop state (1 running, 2 fault,
3 stopping), flags = mode (0 open, 1 comp, 2 comp+dec) + 8 when a fault is latched. ``pzctl.data.read_csv``
reads it (extra columns are ignored; use ``resample=True`` if ticks were skipped); :mod:`pzctl.recording`
reads both formats, a file cut by SIGKILL included.

Rows are written in chunks (``recorder.chunk_s``), each chunk with one ``write(2)`` of whole lines on an
unbuffered file, so a daemon killed with SIGKILL leaves a file that is readable up to the last chunk.
A ``.npy``-free binary alternative is ``.f64``: the same header lines (as ``#`` comments, terminated by a
line ``# end``), then little-endian float64 rows of the same columns, also chunked.
"""

from __future__ import annotations

import datetime as dt
import io
import os
import time

import numpy as np

from pzctl.daemon.protocol import ROW_FIXED, ROW_FLAGS, ROW_K, ROW_LATE, ROW_STATE, ROW_T
from pzctl.recording import read_recording as read_recording  # the one reader (re-exported for old callers)


def file_layout(axes: tuple[str, ...]) -> tuple[list[str], list[int]]:
    """A recording's columns, and for each the ring-row index it is taken from (every format writes these)."""
    n = len(axes)
    columns = (["t"] + [f"r_{a}" for a in axes] + [f"u_{a}" for a in axes] + [f"y_{a}" for a in axes]
               + ["k", "late_us", "state", "flags"])
    src_cols = [ROW_T, *range(ROW_FIXED, ROW_FIXED + 3 * n), ROW_K, ROW_LATE, ROW_STATE, ROW_FLAGS]
    return columns, src_cols


#: a recording's format, by its name's extension (one table: the recorder and record_start read it)
FORMATS = {".csv": "csv", ".f64": "f64", ".h5": "hdf5", ".hdf5": "hdf5"}


def format_of(name: str) -> str:
    """The format a recording named ``name`` is written in, by its extension; ValueError for any other
    name (a ``.txt`` would otherwise hold CSV under a name no reader expects)."""
    ext = os.path.splitext(str(name))[1].lower()
    if ext not in FORMATS:
        raise ValueError(f"{name!r}: a recording's name ends with one of {', '.join(FORMATS)} "
                         f"(it picks the format), not {ext or 'no extension'!r}")
    return FORMATS[ext]


class Recorder:
    """Writes to ``fd``, a new regular file the caller opened (see :class:`pzctl.daemon.files.FileArea`:
    the recorder never opens a path itself); ``name`` is for status and logs (its extension picks the
    format)."""

    def __new__(cls, fd: int, name: str, *args, **kwargs):
        # a name ending .h5 selects the HDF5 writer (pzctl.h5rec: same interface, layout there)
        if cls is Recorder and format_of(name) == "hdf5":
            from pzctl.h5rec import H5Recorder

            return super().__new__(H5Recorder)
        return super().__new__(cls)

    def __init__(self, fd: int, name: str, axes: tuple[str, ...], rate_hz: float, chunk_s: float = 0.25,
                 config_source: str = "", meta: dict | None = None):
        self._start(fd, name, axes, rate_hz, chunk_s)
        self.binary = format_of(self.path) == "f64"
        now = dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        head = [
            "# pzctl recording v1",
            f"# started: {now}  rate_hz: {rate_hz:g}  axes: {','.join(axes)}  config: {config_source}",
            "# t s since start (nominal tick time); r um reference; u V commanded; y um measured",
        ]
        if meta:  # stage identity, model version (the HDF5 writer keeps them as attributes)
            head.append("# " + "  ".join(f"{k}: {v}" for k, v in meta.items()))
        if self.binary:
            head.append("# columns: " + ",".join(self.columns))
            head.append("# end")
        else:
            head.append(",".join(self.columns))
        os.write(self.fd, ("\n".join(head) + "\n").encode())
        self.t_open = time.monotonic()

    def _start(self, fd: int, name: str, axes: tuple[str, ...], rate_hz: float, chunk_s: float) -> None:
        """The state every format's writer keeps (the HDF5 writer's constructor calls this too)."""
        self.path = str(name)
        self.axes = axes
        self.n = len(axes)
        self.chunk_rows = max(1, int(chunk_s * rate_hz))
        self.columns, self.src_cols = file_layout(axes)
        self.fd = fd
        self.rows = 0
        self.t0: float | None = None
        self.pending: list[np.ndarray] = []
        self.pending_rows = 0
        self.chunks = 0

    def add(self, rows: np.ndarray) -> None:
        if rows.shape[0] == 0:
            return
        sel = rows[:, self.src_cols]
        if self.t0 is None:
            self.t0 = float(sel[0, 0])
        sel[:, 0] -= self.t0
        self.pending.append(sel)
        self.pending_rows += sel.shape[0]
        if self.pending_rows >= self.chunk_rows:
            self.flush()

    def flush(self) -> None:
        """Write the pending rows as one chunk (the format's :meth:`_write`)."""
        if not self.pending:
            return
        block = np.concatenate(self.pending) if len(self.pending) > 1 else self.pending[0]
        self.pending = []
        self.pending_rows = 0
        self._write(block)
        self.rows += block.shape[0]
        self.chunks += 1

    def _write(self, block: np.ndarray) -> None:
        if self.binary:
            data = np.ascontiguousarray(block, dtype="<f8").tobytes()
        else:
            buf = io.StringIO()
            n = self.n
            fmt = ["%.7f"] + ["%.6g"] * (3 * n) + ["%d", "%.2f", "%d", "%d"]
            np.savetxt(buf, block, delimiter=",", fmt=fmt)
            data = buf.getvalue().encode()
        view = memoryview(data)
        while view:  # one write(2) normally; loop only on a short write
            k = os.write(self.fd, view)
            view = view[k:]

    def close(self) -> None:
        if self.fd < 0:
            return
        try:
            self.flush()
            os.fsync(self.fd)
        finally:
            os.close(self.fd)
            self.fd = -1
