"""Hysteresis building blocks of the simulated stage.

- :func:`clamp_scan`: the play recursion z(k) = clip(z(k−1), lo(k), hi(k)) over a whole signal for many
  operators at once, with O(√N) Python iterations. Clamps compose into clamps
  (clip(clip(z, a, b), c, d) = clip(z, clip(a, c, d), clip(b, c, d))), so each block of B samples is
  reduced to one clamp, the block start states are chained, and the blocks are then replayed side by
  side. Every value is produced by the same min/max selections as the sample-by-sample loop, so the
  result is bit-identical to it.
- :class:`PreisachBank`: the rich hysteresis (a discrete Preisach model written as plays with
  per-play quadratic output functions, i.e. a density depending on the loop centre; see
  ``HysteresisConfig``), vectorised over axes × plays.
- :class:`TwinBank`: the identified mPI models (``pzctl.mpi``) of the digital-twin axes.
"""

from __future__ import annotations

import math

import numpy as np

# the play recursion over a signal lives in the core; re-exported here for the stage's users
from pzctl.mpi.operators import clamp_scan as clamp_scan


class PreisachBank:
    """Plays with per-play quadratic outputs for a group of axes; state ``z`` (n_axes, P)."""

    def __init__(self, hyst_cfgs) -> None:
        n = len(hyst_cfgs)
        p = max(h.n_plays for h in hyst_cfgs)
        self.R = np.zeros((n, p))
        self.W1 = np.zeros((n, p))
        self.W2 = np.zeros((n, p))
        for i, h in enumerate(hyst_cfgs):
            r, w = preisach_weights(h)
            self.R[i, : r.size] = r
            self.W1[i, : r.size] = w
            self.W2[i, : r.size] = w * h.asymmetry / (2.0 * h.r_max_v)
        self.n, self.p = n, p
        self.z = np.zeros((n, p))
        self._lo = np.empty((n, p))
        self._hi = np.empty((n, p))
        self._t = np.empty((n, p))
        self._rs = np.empty((n, p))

    def reset(self) -> None:
        self.z[:] = 0.0

    def step(self, x: np.ndarray, scale: np.ndarray | None, out: np.ndarray) -> None:
        """x (n,) centred amplifier output [V]; dr (n,) threshold increments [V] or None; h → out (n,)."""
        xc = x[:, None]
        if scale is None:
            r = self.R
        else:
            r = np.add(self.R, scale[:, None], out=self._rs)
        np.subtract(xc, r, out=self._lo)
        np.add(xc, r, out=self._hi)
        np.maximum(self.z, self._lo, out=self.z)  # = clip(z, lo, hi), bit for bit, but cheaper
        np.minimum(self.z, self._hi, out=self.z)
        t = np.multiply(self.W2, self.z, out=self._t)
        t += self.W1
        t *= self.z
        np.sum(t, axis=1, out=out)

    def inverse(self, h: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray) -> np.ndarray:
        """The centred amplifier output x (n,) [V] whose :meth:`step` would give the output ``h`` (n,)
        [µm] from the present state (which is not changed), clipped to [x_lo, x_hi]; exact.

        An analysis oracle (the stage's own inverse, which no compensator knows). x ↦ h is increasing
        (each play output g_i(z) = w_i (z + a z²/2r_max) rises on |z| ≤ r_max/|a|) and piecewise
        quadratic between the breakpoints z_i ± r_i, where a play starts to be dragged: locate the
        piece, then solve its quadratic in closed form."""
        fast = _inverse_kernel()
        if fast is not None:
            out = np.empty(self.n)
            fast(self.z, self.R, self.W1, self.W2, np.ascontiguousarray(h, dtype=float),
                 np.ascontiguousarray(x_lo, dtype=float), np.ascontiguousarray(x_hi, dtype=float), out)
            return out
        return self._inverse_np(h, x_lo, x_hi)

    def _inverse_np(self, h: np.ndarray, x_lo: np.ndarray, x_hi: np.ndarray) -> np.ndarray:
        """:meth:`inverse` in numpy (the reference; ≈ 0.5 ms a call, the compiled bisection ≈ 10 µs)."""
        n = self.n
        z, R, W1, W2 = self.z, self.R, self.W1, self.W2
        bp = np.sort(np.concatenate((z - R, z + R, x_lo[:, None], x_hi[:, None]), axis=1), axis=1)
        bp = np.clip(bp, x_lo[:, None], x_hi[:, None])
        zc = np.clip(z[:, None, :], bp[:, :, None] - R[:, None, :], bp[:, :, None] + R[:, None, :])
        hb = (zc * (W1[:, None, :] + W2[:, None, :] * zc)).sum(axis=2)
        k = bp.shape[1]
        j = np.clip((hb < h[:, None]).sum(axis=1), 1, k - 1)  # the piece [bp[j−1], bp[j]] holding h
        rows = np.arange(n)
        xa, xb = bp[rows, j - 1], bp[rows, j]
        m = (0.5 * (xa + xb))[:, None]
        lo = z < m - R  # dragged up on this piece: z' = x − r
        up = z > m + R  # dragged down: z' = x + r
        fr = ~(lo | up)  # free: z' = z
        s = lo.astype(float) - up.astype(float)  # z' = x − s·r on a dragged play
        d = ~fr
        a2 = (W2 * d).sum(axis=1)
        a1 = ((W1 - 2.0 * s * W2 * R) * d).sum(axis=1)
        a0 = ((W1 + W2 * z) * z * fr).sum(axis=1) + ((W2 * R - s * W1) * R * d).sum(axis=1)
        c = h - a0  # a2 x² + a1 x = c on the rising branch (a1 + 2 a2 x > 0): its numerically stable root
        den = a1 + np.sqrt(np.maximum(a1 * a1 + 4.0 * a2 * c, 0.0))
        x = np.where(den > 0, 2.0 * c / np.where(den > 0, den, 1.0), xa)
        x = np.clip(x, xa, xb)
        x[hb[:, 0] >= h] = x_lo[hb[:, 0] >= h]
        x[hb[:, -1] <= h] = x_hi[hb[:, -1] <= h]
        return x

    def batch(self, X: np.ndarray, scale: np.ndarray | None) -> np.ndarray:
        """X (N, n) → H (N, n), with optional threshold increments ``scale`` (N, n); advances the state.

        The two-level clamp scan of :func:`clamp_scan`, fused with the play-output sum so that no
        (N, n, P) array is ever built: blocks of b samples are reduced to one clamp each, chained,
        then replayed side by side. The chunk is padded by repeating its last sample, which leaves
        every play unchanged (a play already inside [x − r, x + r] stays put)."""
        n_s = X.shape[0]
        if n_s == 0:
            return np.empty((0, self.n))
        b = max(1, int(math.sqrt(n_s / 2.0)))
        nb = -(-n_s // b)
        pad = nb * b - n_s
        if pad:
            X = np.concatenate((X, np.repeat(X[-1:], pad, axis=0)))
            if scale is not None:
                scale = np.concatenate((scale, np.repeat(scale[-1:], pad, axis=0)))
        X3 = X.reshape(nb, b, self.n)[:, :, :, None]
        S3 = None if scale is None else scale.reshape(nb, b, self.n)[:, :, :, None]
        R = self.R
        lo = np.empty((nb, self.n, self.p))
        hi = np.empty_like(lo)
        rr = np.empty_like(lo)
        cl = np.full_like(lo, -np.inf)
        ch = np.full_like(lo, np.inf)
        mx, mn = np.maximum, np.minimum

        def bounds(j: int) -> None:
            r = R if S3 is None else np.add(R, S3[:, j], out=rr)
            np.subtract(X3[:, j], r, out=lo)
            np.add(X3[:, j], r, out=hi)

        for j in range(b):
            bounds(j)
            mn(mx(cl, lo, out=cl), hi, out=cl)
            mn(mx(ch, lo, out=ch), hi, out=ch)
        z = np.empty_like(lo)
        cur = self.z.copy()
        for i in range(nb):
            z[i] = cur
            cur = mn(mx(cur, cl[i]), ch[i])
        H = np.empty((nb, b, self.n))
        t = np.empty_like(lo)
        for j in range(b):
            bounds(j)
            mn(mx(z, lo, out=z), hi, out=z)
            np.multiply(self.W2, z, out=t)
            t += self.W1
            t *= z
            t.sum(axis=2, out=H[:, j])
        self.z[:] = z[-1]
        return H.reshape(nb * b, self.n)[:n_s]


def _inverse_py(z, R, W1, W2, h, x_lo, x_hi, out):  # pragma: no cover - run compiled
    """Bisection of x ↦ Σ_i g_i(clip(z_i, x − r_i, x + r_i)) = h per axis, to the last bit (64 halvings
    of the range); the numpy path :meth:`PreisachBank._inverse_np` is the exact piecewise solution."""
    n, p = z.shape
    for i in range(n):
        a, b = x_lo[i], x_hi[i]
        for _ in range(64):
            m = 0.5 * (a + b)
            if m <= a or m >= b:
                break
            acc = 0.0
            for k in range(p):
                zz = min(max(z[i, k], m - R[i, k]), m + R[i, k])
                acc += (W1[i, k] + W2[i, k] * zz) * zz
            if acc < h[i]:
                a = m
            else:
                b = m
        out[i] = 0.5 * (a + b)


_INV: list = []


def _inverse_kernel():
    """The compiled bisection (numba), or None: the numpy path runs."""
    if not _INV:
        fn = None
        try:
            from pzctl.mpi.kernels import numba_enabled

            if numba_enabled():
                from numba import njit

                fn = njit(cache=True, nogil=True)(_inverse_py)
        except ImportError:
            fn = None
        _INV.append(fn)
    return _INV[0]


def preisach_weights(h) -> tuple[np.ndarray, np.ndarray]:
    """Thresholds [V] and weights [µm/V] of the play bank described by a HysteresisConfig."""
    r = np.linspace(0.0, h.r_max_v, h.n_plays)
    dens = np.exp(-r[1:] / h.decay_v)
    w = np.empty(h.n_plays)
    w[0] = (1.0 - h.width) * h.scale_um_per_v
    w[1:] = h.width * h.scale_um_per_v * dens / dens.sum()
    return r, w


class TwinBank:
    """The identified mPI models y = S[H[x − x0] + K[x − x0] + offset] of a group of axes (pzctl.mpi
    conventions: the creep elements use the previous sample's input). Input: amplifier-input volts.

    The per-sample path runs all axes at once on zero-weight-padded arrays (a padded play or creep
    element has weight 0, a padded dead zone is r = 0 with weight 0, so padding changes nothing);
    the batch path is ``pzctl.mpi.model.forward_axis`` per axis on the same states."""

    def __init__(self, params: list) -> None:
        from pzctl.mpi.operators import creep_alpha, deadzone_bounds

        self.params = params
        n = self.n = len(params)
        ph = max(p.n_h for p in params)
        ps = max(p.n_s for p in params)
        pk = max(p.w_k.size for p in params)
        self.Rh, self.Wh = np.zeros((n, ph)), np.zeros((n, ph))
        self.Rs, self.Ws = np.zeros((n, ps)), np.zeros((n, ps))
        self.Rk, self.Wk, self.Ak = np.zeros((n, pk)), np.zeros((n, pk)), np.zeros((n, pk))
        self.x0 = np.array([p.x0 for p in params])
        self.offset = np.array([p.offset for p in params])
        for i, p in enumerate(params):
            self.Rh[i, : p.n_h], self.Wh[i, : p.n_h] = p.r_h, p.w_h
            self.Rs[i, : p.n_s], self.Ws[i, : p.n_s] = p.r_s, p.w_s
            k = p.w_k.size
            self.Rk[i, :k] = np.broadcast_to(p.r_k[:, None], p.w_k.shape).ravel()
            self.Ak[i, :k] = np.broadcast_to(creep_alpha(p.lam, p.ts)[None, :], p.w_k.shape).ravel()
            self.Wk[i, :k] = p.w_k.ravel()
        self.Slo, self.Shi = deadzone_bounds(self.Rs)
        self.nRk = -self.Rk
        self.zh = np.zeros((n, ph))
        self.zk = np.zeros((n, pk))
        self._x = np.empty(n)
        self._v = np.empty(n)
        self._h = [np.empty((n, ph)) for _ in range(3)]
        self._s = [np.empty((n, ps)) for _ in range(2)]
        self._k = [np.empty((n, pk)) for _ in range(2)]

    def reset(self) -> None:
        self.zh[:] = 0.0
        self.zk[:] = 0.0

    def step(self, u: np.ndarray, out: np.ndarray) -> None:
        """u (n,) amplifier-input volts → out (n,) µm."""
        mx, mn = np.maximum, np.minimum
        x = np.subtract(u, self.x0, out=self._x)
        xc = x[:, None]
        lo, hi, t = self._h
        zh = self.zh
        mn(mx(zh, np.subtract(xc, self.Rh, out=lo), out=zh), np.add(xc, self.Rh, out=hi), out=zh)
        v = np.einsum("ij,ij->i", zh, self.Wh, out=self._v)
        v += np.einsum("ij,ij->i", self.zk, self.Wk)
        v += self.offset
        sv, _ = self._s
        np.subtract(v[:, None], self.Rs, out=sv)
        mn(mx(sv, self.Slo, out=sv), self.Shi, out=sv)
        np.einsum("ij,ij->i", sv, self.Ws, out=out)
        e, c = self._k
        np.subtract(xc, self.zk, out=e)
        mn(mx(e, self.nRk, out=c), self.Rk, out=c)
        e -= c
        e *= self.Ak
        self.zk += e

    def batch(self, U: np.ndarray) -> np.ndarray:
        """U (N, n) amplifier-input volts → (N, n) µm; advances the states."""
        from pzctl.mpi.model import AxisState, forward_axis

        out = np.empty_like(U)
        for i, p in enumerate(self.params):
            k = p.w_k.size
            st = AxisState(self.zh[i, : p.n_h].copy(), self.zk[i, :k].reshape(p.w_k.shape).copy())
            out[:, i], st = forward_axis(p, U[:, i], st, apply_delay=False)
            if U.shape[0]:
                self.zh[i, : p.n_h] = st.z_h
                self.zk[i, :k] = np.asarray(st.z_k).ravel()
        return out
