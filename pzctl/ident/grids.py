"""Fixed threshold grids for identification.

Databases can only be summed if every window used the *same* operator grids (mpi-notes §4.5, pitfall 4),
so the grids come from the configured stroke, never from a particular window's data.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from pzctl.errors import ConfigError


@dataclass(frozen=True, eq=False)
class Grids:
    """Operator grids of one axis.

    r_h: play thresholds in centred input units [V] (r_h[0] = 0, the identity play whose weight is fixed to 1);
    r_s_inv: thresholds of the *inverse* superposition operator in output units [µm], containing 0;
    r_k × lam: creep thresholds [V] × eigenvalues [1/s] (empty r_k: no creep); ts: sample time [s];
    x0, y0: the operating point the grids are centred on (input [V], output [µm]).
    """

    r_h: np.ndarray
    r_s_inv: np.ndarray
    r_k: np.ndarray
    lam: np.ndarray
    ts: float
    x0: float = 0.0
    y0: float = 0.0

    def __post_init__(self) -> None:
        for name in ("r_h", "r_s_inv", "r_k", "lam"):
            a = np.array(getattr(self, name), dtype=float, ndmin=1)
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def n_h(self) -> int:
        return self.r_h.size

    @property
    def n_s(self) -> int:
        return self.r_s_inv.size

    @property
    def n_c(self) -> int:
        return self.r_k.size * self.lam.size if self.r_k.size else 0

    @property
    def n_params(self) -> int:
        """Free weights: plays but the first, inverse superposition, creep, offset."""
        return (self.n_h - 1) + self.n_s + self.n_c + 1

    def blocks(self) -> dict[str, slice]:
        i1 = self.n_h - 1
        i2 = i1 + self.n_s
        i3 = i2 + self.n_c
        return {"play": slice(0, i1), "sup": slice(i1, i2), "creep": slice(i2, i3), "offset": slice(i3, i3 + 1)}

    @property
    def i0(self) -> int:
        return int(np.flatnonzero(self.r_s_inv == 0)[0])

    def r_s_forward_linear(self, gain: float) -> np.ndarray:
        """Forward superposition thresholds of a linear S with slope ``gain`` (S⁻¹ thresholds / gain)."""
        return self.r_s_inv / gain

    def same_as(self, other: Grids) -> bool:
        return all(
            np.array_equal(getattr(self, n), getattr(other, n)) for n in ("r_h", "r_s_inv", "r_k", "lam")
        ) and (self.ts, self.x0, self.y0) == (other.ts, other.x0, other.y0)


def grids_from_stroke(
    x_half_range: float,
    y_min: float,
    y_max: float,
    ts: float,
    *,
    x0: float = 0.0,
    y0: float = 0.0,
    n_play: int = 12,
    n_sup_pos: int = 3,
    n_sup_neg: int = 3,
    creep_r_frac: Sequence[float] = (0.0, 1.0 / 3.0),
    creep_taus: Sequence[float] = (0.01, 0.1, 1.0, 10.0),
    path: str = "identification",
) -> Grids:
    """Grids from the actuator's stroke (y_min, y_max relative to the output centre y0).

    Plays: r_i = R·i/n for i = 0..n−1 with R the half range of the centred input (a play with 2r beyond
    the peak-to-peak range only ever acts on the initial loading). Inverse superposition: zero plus
    thresholds evenly inside (0, y_max) and (y_min, 0). Creep: thresholds as fractions of R times
    eigenvalues 1/τ, τ log-spaced (equal weights over decades give log(t) creep, mpi-notes §3.2).
    """
    if not x_half_range > 0:
        raise ConfigError(f"{path}.x_half_range", x_half_range, "a positive input half range [V]")
    if not y_min < 0 < y_max:
        raise ConfigError(f"{path}.stroke", (y_min, y_max), "y_min < 0 < y_max [µm] around the operating point")
    if n_play < 1:
        raise ConfigError(f"{path}.n_play", n_play, "an integer >= 1")
    if ts <= 0:
        raise ConfigError(f"{path}.ts", ts, "a positive sample time [s]")
    r_h = x_half_range * np.arange(n_play) / n_play
    pos = y_max * np.arange(1, n_sup_pos + 1) / (n_sup_pos + 1)
    neg = y_min * np.arange(n_sup_neg, 0, -1) / (n_sup_neg + 1)
    r_s = np.concatenate((neg, [0.0], pos))
    r_k = x_half_range * np.asarray(creep_r_frac, dtype=float)
    lam = 1.0 / np.asarray(creep_taus, dtype=float) if len(r_k) else np.zeros(0)
    if len(r_k) == 0:
        lam = np.zeros(0)
    return Grids(r_h, r_s, r_k, lam, ts, x0, y0)
