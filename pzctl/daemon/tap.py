"""The sample tap: the last few seconds of loop samples (t, r, u, y per axis) for clients' ``stream``
requests (``pzctl scope``, notebooks), fed by the supervisor's drain thread beside the recorder.

Not in the real-time path: the drain thread already copies every row out of the ring; the tap keeps a
bounded ring buffer of (t, r, u, y) columns with a running sample counter. A client polls with the
counter it last saw (``since``) and gets what came after, as one little-endian float64 block (base64 in
the JSON reply: ~1/3 the size of JSON numbers and exact). A client that polls too slowly gets the newest
``keep_s`` seconds and a ``lost`` count, never an unbounded reply. Decimation is by the absolute sample
counter, so consecutive polls join seamlessly.
"""

from __future__ import annotations

import base64
import threading

import numpy as np

from pzctl.daemon import loop as L

MAX_ROWS_PER_REPLY = 20_000  # at 5 kHz: 4 s undecimated; ~1.4 MB of base64 for 3 axes


class SampleTap:
    def __init__(self, n_axes: int, rate_hz: float, keep_s: float = 10.0):
        self.n = n_axes
        self.width = 1 + 3 * n_axes  # t, r…, u…, y…
        self.cap = max(16, int(keep_s * rate_hz))
        self.buf = np.zeros((self.cap, self.width))
        self.seq = 0  # samples ever added; row i of the stream sits at buf[i % cap] while i >= seq - cap
        self.lock = threading.Lock()
        self.cols = [L.ROW_T, *range(L.ROW_FIXED, L.ROW_FIXED + 3 * n_axes)]

    def add(self, rows: np.ndarray) -> None:
        m = rows.shape[0]
        if m == 0:
            return
        sel = rows[-self.cap:, self.cols]
        with self.lock:
            start = self.seq + (m - sel.shape[0])
            idx = np.arange(start, start + sel.shape[0]) % self.cap
            self.buf[idx] = sel
            self.seq += m

    def since(self, since: int | None, decimate: int = 1, max_rows: int = MAX_ROWS_PER_REPLY) -> dict:
        """Samples after counter ``since`` (None: only the current counter, to start from now), every
        ``decimate``-th by absolute index, at most ``max_rows`` (the newest)."""
        with self.lock:
            seq = self.seq
            if since is None or since > seq:
                since = seq
            oldest = max(0, seq - self.cap)
            lost = max(0, oldest - since)
            first = max(since, oldest)
            # absolute indices first..seq-1 that are multiples of decimate
            i0 = -(-first // decimate) * decimate
            ids = np.arange(i0, seq, decimate, dtype=np.int64)
            if ids.size > max_rows:
                lost += int(ids.size - max_rows) * decimate
                ids = ids[-max_rows:]
            block = self.buf[ids % self.cap].copy()
        return {"seq": int(seq), "rows": int(ids.size), "lost": int(lost), "width": self.width,
                "data": base64.b64encode(np.ascontiguousarray(block, dtype="<f8").tobytes()).decode()}
