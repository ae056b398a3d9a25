"""The linear part of the stage: creep lags, x–y–z coupling, structural modes, extra resonance.

Every element is a discrete SISO transfer function (b, a) run in transposed direct form II — the
form ``scipy.signal.lfilter`` uses, so its ``zi``/``zf`` *are* the element's state. The batch path runs
the elements with lfilter; the per-sample path runs one combined state-space matrix built from the
same elements with the same state variables, so both paths share one state vector and can be mixed.

State vector order: [creep (axis-major, one per lag) | coupling (one per pair) | structure (2 per
axis) | extra resonance (2 per affected axis)].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import cont2discrete, lfilter


@dataclass
class SISO:
    b: np.ndarray
    a: np.ndarray

    @property
    def order(self) -> int:
        return self.a.size - 1

    def ss(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """DF2T realisation: y = z0 + b0 x; z_i ← z_{i+1} + (b_{i+1} − a_{i+1} b0) x − a_{i+1} z0."""
        n = self.order
        b, a = self.b, self.a
        A = np.zeros((n, n))
        A[:, 0] = -a[1:]
        A[np.arange(n - 1), np.arange(1, n)] = 1.0
        B = (b[1:] - a[1:] * b[0]).reshape(n, 1)
        C = np.zeros((1, n))
        C[0, 0] = 1.0
        D = np.array([[b[0]]])
        return A, B, C, D


def _norm(b, a) -> SISO:
    b = np.atleast_1d(np.asarray(b, dtype=float)).ravel()
    a = np.atleast_1d(np.asarray(a, dtype=float)).ravel()
    b, a = b / a[0], a / a[0]
    n = max(a.size, b.size)
    return SISO(np.pad(b, (0, n - b.size)), np.pad(a, (0, n - a.size)))


def lag(tau: float, ts: float) -> SISO:
    """Exact discretisation of 1/(τs + 1) on a held input: b/(1 − a z⁻¹), a = e^{−ts/τ}."""
    a = math.exp(-ts / tau)
    return _norm([-math.expm1(-ts / tau)], [1.0, -a])


def structural_mode(freq_hz: float, damping: float, ts: float) -> SISO:
    """ZOH discretisation of ω²/(s² + 2ζωs + ω²), advanced one sample so that the output of sample k is
    the position at the end of the interval in which the input of sample k was held (DC gain 1)."""
    w = 2 * math.pi * freq_hz
    num, den, _ = cont2discrete(([w * w], [1.0, 2 * damping * w, w * w]), ts, method="zoh")
    num = np.ravel(num)
    # num = [0, n1, n2] → advanced: [n1, n2, 0]
    b = np.array([num[1], num[2], 0.0])
    s = _norm(b, den)
    s.b *= s.a.sum() / s.b.sum()  # exact unit DC gain against rounding
    return s


def resonance_tustin(freq_hz: float, damping: float, ts: float) -> SISO:
    """Tustin (pre-warped at freq_hz) discretisation of ω²/(s² + 2ζωs + ω²)."""
    w = 2 * math.pi * freq_hz
    ww = 2.0 / ts * math.tan(w * ts / 2.0)
    num, den, _ = cont2discrete(([ww * ww], [1.0, 2 * damping * ww, ww * ww]), ts, method="bilinear")
    return _norm(np.ravel(num), den)


def lead_lag(zero_hz: float, pole_hz: float, ts: float) -> SISO:
    """Tustin discretisation of (1 + s/ω_z)/(1 + s/ω_p) (DC gain 1)."""
    wz, wp = 2 * math.pi * zero_hz, 2 * math.pi * pole_hz
    num, den, _ = cont2discrete(([1.0 / wz, 1.0], [1.0 / wp, 1.0]), ts, method="bilinear")
    return _norm(np.ravel(num), den)


def _series(s1, s2):
    """s2 ∘ s1 for (A, B, C, D) tuples."""
    A1, B1, C1, D1 = s1
    A2, B2, C2, D2 = s2
    n1, n2 = A1.shape[0], A2.shape[0]
    A = np.zeros((n1 + n2, n1 + n2))
    A[:n1, :n1] = A1
    A[n1:, :n1] = B2 @ C1
    A[n1:, n1:] = A2
    B = np.vstack([B1, B2 @ D1])
    C = np.hstack([D2 @ C1, C2])
    D = D2 @ D1
    return A, B, C, D


class LinearPart:
    """q = creep(h); e = q + coupling(q); p = resonance(structure(e)). Inputs/outputs (n_axes,)."""

    def __init__(self, n: int, ts: float, creep_taus: list[tuple[float, ...]], creep_gain: np.ndarray,
                 couplings: list[tuple[int, int, float]], zero_hz: float, pole_hz: float,
                 modes: list[tuple[float, float]], resonances: dict[int, tuple[float, float]]):
        self.n = n
        self.creep = [[lag(t, ts) for t in taus] if creep_gain[i] > 0 else [] for i, taus in enumerate(creep_taus)]
        self.creep_gain = np.asarray(creep_gain, dtype=float)
        self.pairs = [(i, j, g) for i, j, g in couplings if g != 0.0]
        self.ll = lead_lag(zero_hz, pole_hz, ts)
        self.modes = [structural_mode(f, z, ts) for f, z in modes]
        self.res = {i: resonance_tustin(f, z, ts) for i, (f, z) in resonances.items()}
        # state slices
        sl, k = {}, 0
        for i in range(n):
            for j in range(len(self.creep[i])):
                sl[("c", i, j)] = k
                k += 1
        for p in range(len(self.pairs)):
            sl[("k", p)] = k
            k += 1
        for i in range(n):
            sl[("s", i)] = k
            k += 2
        for i in sorted(self.res):
            sl[("r", i)] = k
            k += 2
        self.sl, self.ns = sl, k
        self.A, self.B, self.C, self.D = self._build()
        self.x = np.zeros(self.ns)

    def reset(self) -> None:
        self.x[:] = 0.0

    def _build(self):
        n = self.n
        # creep block (parallel lags per axis)
        nc = sum(len(c) for c in self.creep)
        A = np.zeros((nc, nc))
        B = np.zeros((nc, n))
        C = np.zeros((n, nc))
        D = np.eye(n)
        k = 0
        for i in range(n):
            g = self.creep_gain[i]
            for f in self.creep[i]:
                a, b, c, d = f.ss()
                A[k, k] = a[0, 0]
                B[k, i] = b[0, 0]
                C[i, k] = g * c[0, 0]
                D[i, i] += g * d[0, 0]
                k += 1
        creep = (A, B, C, D)
        # coupling block
        P = len(self.pairs)
        a, b, c, d = self.ll.ss()
        A = np.eye(P) * a[0, 0]
        B = np.zeros((P, n))
        C = np.zeros((n, P))
        D = np.eye(n)
        for p, (i, j, g) in enumerate(self.pairs):
            B[p, j] = b[0, 0]
            C[i, p] = g * c[0, 0]
            D[i, j] += g * d[0, 0]
        cpl = (A, B, C, D)
        # structure block
        A = np.zeros((2 * n, 2 * n))
        B = np.zeros((2 * n, n))
        C = np.zeros((n, 2 * n))
        D = np.zeros((n, n))
        for i, m in enumerate(self.modes):
            a, b, c, d = m.ss()
            A[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = a
            B[2 * i : 2 * i + 2, i] = b[:, 0]
            C[i, 2 * i : 2 * i + 2] = c[0]
            D[i, i] = d[0, 0]
        struct = (A, B, C, D)
        # resonance block
        nr = 2 * len(self.res)
        A = np.zeros((nr, nr))
        B = np.zeros((nr, n))
        C = np.zeros((n, nr))
        D = np.eye(n)
        for q, i in enumerate(sorted(self.res)):
            a, b, c, d = self.res[i].ss()
            A[2 * q : 2 * q + 2, 2 * q : 2 * q + 2] = a
            B[2 * q : 2 * q + 2, i] = b[:, 0]
            C[i, 2 * q : 2 * q + 2] = c[0]
            D[i, i] = d[0, 0]
        res = (A, B, C, D)
        s = _series(creep, cpl)
        s = _series(s, struct)
        return _series(s, res)

    def step_matrix(self) -> np.ndarray:
        """M with [p; x_next] = M @ [x; h]."""
        return np.block([[self.C, self.D], [self.A, self.B]])

    def batch(self, H: np.ndarray) -> np.ndarray:
        """H (N, n) → P (N, n) with lfilter, advancing ``self.x``."""
        x = self.x
        sl = self.sl
        Q = H.copy()
        for i in range(self.n):
            g = self.creep_gain[i]
            for j, f in enumerate(self.creep[i]):
                k = sl[("c", i, j)]
                y, zf = lfilter(f.b, f.a, H[:, i], zi=x[k : k + 1])
                x[k : k + 1] = zf
                Q[:, i] += g * y
        E = Q.copy()
        for p, (i, j, g) in enumerate(self.pairs):
            k = sl[("k", p)]
            y, zf = lfilter(self.ll.b, self.ll.a, Q[:, j], zi=x[k : k + 1])
            x[k : k + 1] = zf
            E[:, i] += g * y
        out = np.empty_like(E)
        for i, m in enumerate(self.modes):
            k = sl[("s", i)]
            out[:, i], x[k : k + 2] = lfilter(m.b, m.a, E[:, i], zi=x[k : k + 2])
        for i, f in self.res.items():
            k = sl[("r", i)]
            out[:, i], x[k : k + 2] = lfilter(f.b, f.a, out[:, i], zi=x[k : k + 2])
        return out
