"""The CSV reader parses a chunk of lines at a time (bounded memory on 2-million-row files): whatever the
chunk size, the table, its line numbers, truncation and error messages are those of a one-chunk parse."""

from __future__ import annotations

import re

import numpy as np
import pytest

import pzctl.recording as R
from pzctl.errors import DataError

USER = ("# a comment\n\n t , u_x,y_x\r\n0,1,2\r\n# mid comment\n\n0.1,,nan\n0.2,3,\"4\"\n0.3,1e-3,-2.5\n"
        "0.4,5,6")  # CRLF lines, blanks, comments, empty cells, a quoted cell, no final newline
RECORDER = R.RECORDING_MAGIC + " v1\n# x\nt,y_x\n" + "".join(f"{i / 10},{i * i}\n" for i in range(40)) + "4.0,1"


def _parse(text, chunk, monkeypatch):
    monkeypatch.setattr(R, "CHUNK_CHARS", chunk)
    return R.parse_table(text, source="s.csv")


@pytest.mark.parametrize("text", [USER, RECORDER], ids=["user", "recorder-cut"])
def test_any_chunk_size_gives_the_same_table(text, monkeypatch):
    ref = _parse(text, 1 << 30, monkeypatch)
    rng = np.random.default_rng(77)
    for chunk in [1, 2, 3, *rng.integers(4, len(text), 12).tolist()]:
        t = _parse(text, int(chunk), monkeypatch)
        assert t.columns == ref.columns and t.header_line == ref.header_line and t.truncated == ref.truncated
        np.testing.assert_array_equal(t.data, ref.data)
        np.testing.assert_array_equal(t.lines, ref.lines)
    if text is USER:
        assert ref.columns == ("t", "u_x", "y_x") and ref.header_line == 3 and not ref.truncated
        assert ref.data.shape == (5, 3) and np.isnan(ref.data[1, 1:]).all() and ref.data[2, 2] == 4.0
        assert ref.lines.tolist() == [4, 7, 8, 9, 10]
    else:
        assert ref.truncated and ref.data.shape == (40, 2)


@pytest.mark.parametrize("bad, msg", [("0.5,1,x\n", "line 11, column y_x: not a number: 'x'"),
                                      ("0.5,1\n", "line 11: 2 fields, header (line 3) has 3")])
def test_errors_name_the_same_line_whatever_the_chunk(bad, msg, monkeypatch):
    text = USER + "\n" + bad
    for chunk in (1, 7, 50, 1 << 30):
        with pytest.raises(DataError, match=re.escape(msg)):
            _parse(text, chunk, monkeypatch)
