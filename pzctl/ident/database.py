"""Recursive databases: (A, b, c) sums over windows of N_k samples, kept FIFO (last N_t).

A_i = Σ ΦΦᵀ, b_i = Σ xΦ, c_i = Σ x² over one window (paper §3.2). The QP at update time uses the sums
over the last N_t databases. A window whose input barely moved carries no hysteresis information and
would let the stationary phase overwrite what large motions taught (Schindlbeck 2017): such a window is
rejected when its input peak-to-peak is below ``min_excitation`` times the grid's full input range.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Database:
    A: np.ndarray
    b: np.ndarray
    c: float
    n: int
    x_ptp: float  # input peak-to-peak in the window [V]

    @classmethod
    def from_regressor(cls, phi: np.ndarray, x: np.ndarray) -> Database:
        """One matrix product per window (not per sample)."""
        return cls(phi.T @ phi, phi.T @ x, float(x @ x), int(x.size), float(np.ptp(x)) if x.size else 0.0)

    def __add__(self, other: Database) -> Database:
        return Database(self.A + other.A, self.b + other.b, self.c + other.c, self.n + other.n,
                        max(self.x_ptp, other.x_ptp))


class DatabaseWindow:
    """The last ``n_t`` accepted databases and their running sum."""

    def __init__(self, n_t: int):
        if n_t < 1:
            raise ValueError("n_t must be >= 1")
        self.n_t = n_t
        self._dbs: deque[Database] = deque()

    def push(self, db: Database) -> None:
        self._dbs.append(db)
        while len(self._dbs) > self.n_t:
            self._dbs.popleft()

    def __len__(self) -> int:
        return len(self._dbs)

    def total(self) -> Database:
        # re-summed from the stored windows (not a running add/subtract) so rounding never accumulates
        it = iter(self._dbs)
        tot = next(it)
        for d in it:
            tot = tot + d
        return tot
