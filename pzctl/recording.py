"""The one reader of recorded files: CSV tables (the shared format of :mod:`pzctl.data`) and the daemon
recorder's ``.csv`` and ``.f64`` files, as named columns of float64.

Everything that reads a recording goes through here, so the rules are the same everywhere:

- ``#`` lines are metadata and skipped; the first other non-blank line is the header (column names);
- every row must have as many fields as the header; a cell is a number, empty or ``nan`` (both NaN);
  anything else is a :class:`~pzctl.errors.DataError` naming the file and line (and column);
- a daemon killed mid-write (SIGKILL) leaves a file readable up to its last complete row: the recorder
  ends every row with a newline, so in a file it wrote (first line ``# pzctl recording``) an unterminated
  last line is a cut row and is dropped (``Table.truncated``); in a ``.f64`` file a partial last row is;
- a path that is not a regular file (a directory, a FIFO that would block the reader) is refused.

Semantics (which columns an identification needs, NaN policy, resampling) are :mod:`pzctl.data`'s.
"""

from __future__ import annotations

import csv
import io
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pzctl.errors import DataError

#: first line of every file the daemon's recorder writes
RECORDING_MAGIC = "# pzctl recording"


@dataclass(frozen=True)
class Table:
    """Named float64 columns read from a file; ``lines[i]`` is the file line (1-based) of row ``i``."""

    columns: tuple[str, ...]
    data: np.ndarray  # (N, n_columns), NaN where a cell was empty or "nan"
    lines: np.ndarray  # (N,) int
    source: str
    header_line: int  # file line of the header (f64: the '# columns:' line)
    truncated: bool = False  # a cut last row was dropped
    binary: bool = False  # .f64: ``lines`` are row numbers after the header

    def as_dict(self) -> dict[str, np.ndarray]:
        return {c: self.data[:, i] for i, c in enumerate(self.columns)}


def _read_bytes(path: str | Path) -> bytes:
    p = str(path)
    try:
        st = os.stat(p)
        if not stat.S_ISREG(st.st_mode):
            raise DataError("not a regular file (a recording is read from a file, not a pipe or directory)", p)
        with open(p, "rb") as fh:
            return fh.read()
    except OSError as exc:
        raise DataError(f"cannot read: {exc.strerror}", p) from exc


def parse_table(text: str, *, source: str = "<string>") -> Table:
    """Parse CSV text into a :class:`Table` (see the module's rules)."""
    cut_tail = text.startswith(RECORDING_MAGIC) and not text.endswith("\n")
    rows = list(csv.reader(io.StringIO(text)))
    truncated = False
    if cut_tail and rows:
        rows = rows[:-1]
        truncated = True
    start = 0
    while start < len(rows) and (not rows[start] or not "".join(rows[start]).strip()
                                 or rows[start][0].startswith("#")):
        start += 1
    if start >= len(rows):
        raise DataError("empty file: expected a header row of column names", source)
    header = tuple(h.strip() for h in rows[start])
    width = len(header)
    body: list[list[str]] = []
    lines: list[int] = []
    for i, row in enumerate(rows[start + 1:]):
        line = start + 2 + i
        if not row or (len(row) == 1 and not row[0].strip()) or row[0].startswith("#"):
            continue
        if len(row) != width:
            raise DataError(f"line {line}: {len(row)} fields, header (line {start + 1}) has {width}", source)
        body.append(row)
        lines.append(line)
    data = _to_float(body, width, header, lines, source)
    return Table(header, data, np.asarray(lines, dtype=np.int64), source, start + 1, truncated)


def _to_float(body: list[list[str]], width: int, header: tuple[str, ...], lines: list[int],
              source: str) -> np.ndarray:
    if not body:
        return np.empty((0, width))
    try:  # fast path: every cell a number
        return np.array(body, dtype=float).reshape(len(body), width)
    except ValueError:
        pass
    data = np.full((len(body), width), np.nan)
    for i, row in enumerate(body):
        for j, cell in enumerate(row):
            cell = cell.strip()
            if cell == "" or cell.lower() == "nan":
                continue
            try:
                data[i, j] = float(cell)
            except ValueError:
                raise DataError(f"line {lines[i]}, column {header[j]}: not a number: {cell!r}", source) from None
    return data


def read_f64(path: str | Path) -> Table:
    """A binary ``.f64`` recording: ``#`` header lines ending with ``# end`` (one of them
    ``# columns: a,b,...``), then little-endian float64 rows; a partial last row is dropped."""
    p = str(path)
    raw = _read_bytes(p)
    pos = 0
    cols: tuple[str, ...] = ()
    line_no = 0
    header_line = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise DataError(f"no '# end' header line (read {line_no} header lines)", p)
        line_no += 1
        try:
            s = raw[pos:nl].decode().strip()
        except UnicodeDecodeError:
            raise DataError(f"line {line_no}: header is not text (no '# end' line before the data)", p) from None
        pos = nl + 1
        if s.startswith("# columns:"):
            cols = tuple(c.strip() for c in s.split(":", 1)[1].split(","))
            header_line = line_no
        if s == "# end":
            break
        if not s.startswith("#"):
            raise DataError(f"line {line_no}: expected a '#' header line, got {s[:40]!r}", p)
    if not cols or not all(cols):
        raise DataError("no '# columns: ...' line in the header", p)
    w = len(cols)
    body = raw[pos:]
    n = len(body) // (8 * w)
    data = np.frombuffer(body[: n * 8 * w], dtype="<f8").reshape(n, w).astype(float)
    # "lines" of a binary file: the row index after the header, for messages ("row k")
    return Table(cols, data, np.arange(n, dtype=np.int64) + 1, p, header_line, len(body) != n * 8 * w, binary=True)


def read_table(path: str | Path) -> Table:
    """Read a ``.f64`` or CSV file (by suffix) into a :class:`Table`."""
    p = str(path)
    if p.endswith(".f64"):
        return read_f64(p)
    raw = _read_bytes(p)
    try:
        text = raw.decode()
    except UnicodeDecodeError as exc:
        raise DataError(f"not a text file (byte {exc.start} is not UTF-8); binary recordings end in .f64", p) from None
    return parse_table(text, source=p)


def read_recording(path: str | Path) -> dict[str, np.ndarray]:
    """A recording (``.csv`` or ``.f64``) as {column name: array}; a row cut by a kill is dropped."""
    return read_table(path).as_dict()
