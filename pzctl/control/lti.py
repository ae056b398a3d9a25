"""Small state-space toolkit: build, combine, discretise, check, and run MIMO LTI systems.

``SS`` is an immutable (A, B, C, D) system, continuous (``ts is None``) or discrete (``ts`` [s]);
``LTIFilter`` runs a discrete one per tick without allocating.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import cont2discrete, tf2ss

from pzctl.control.lti_fit import TF


def _m(a: Any, shape: tuple[int, int] | None = None) -> np.ndarray:
    m: np.ndarray = np.array(a, dtype=float, ndmin=2)
    if shape is not None:
        m = m.reshape(shape)
    return m


@dataclass(frozen=True, eq=False)
class SS:
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    ts: float | None = None

    def __post_init__(self) -> None:
        n = np.asarray(self.A).shape[0] if np.asarray(self.A).size else 0
        D = _m(self.D)
        ny, nu = D.shape
        object.__setattr__(self, "A", _m(self.A, (n, n)))
        object.__setattr__(self, "B", _m(self.B, (n, nu)))
        object.__setattr__(self, "C", _m(self.C, (ny, n)))
        object.__setattr__(self, "D", D)

    # ---- shape ----
    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_in(self) -> int:
        return int(self.D.shape[1])

    @property
    def n_out(self) -> int:
        return int(self.D.shape[0])

    # ---- constructors ----
    @classmethod
    def static(cls, D: Any, ts: float | None = None) -> SS:
        D = _m(D)
        return cls(np.zeros((0, 0)), np.zeros((0, D.shape[1])), np.zeros((D.shape[0], 0)), D, ts)

    @classmethod
    def from_tf(cls, tf: TF) -> SS:
        """Continuous realisation of k·N(s)/D(s) (the delay is *not* included)."""
        num = tf.k * np.asarray(tf.num)[::-1]
        den = np.asarray(tf.den)[::-1]
        if num.size > den.size:
            raise ValueError(f"improper transfer function {tf.describe()}")
        if den.size == 1:
            return cls.static([[num[-1] / den[0]]])
        A, B, C, D = tf2ss(num, den)
        return cls(A, B, C, D)

    @classmethod
    def delay(cls, d: int, ts: float, n_ch: int = 1) -> SS:
        """z^{−d} on each of n_ch channels."""
        if d <= 0:
            return cls.static(np.eye(n_ch), ts)
        n = d * n_ch
        A = np.zeros((n, n))
        A[n_ch:, :-n_ch] = np.eye(n - n_ch)
        B = np.zeros((n, n_ch))
        B[:n_ch] = np.eye(n_ch)
        C = np.zeros((n_ch, n))
        C[:, -n_ch:] = np.eye(n_ch)
        return cls(A, B, C, np.zeros((n_ch, n_ch)), ts)

    @classmethod
    def from_elements(cls, elems: list[list[SS]]) -> SS:
        """MIMO system y_i = Σ_j G_ij u_j from SISO elements (all continuous or all with the same ts)."""
        ny, nu = len(elems), len(elems[0])
        flat = [e for row in elems for e in row]
        ts = flat[0].ts
        n = sum(e.n for e in flat)
        A = np.zeros((n, n))
        B = np.zeros((n, nu))
        C = np.zeros((ny, n))
        D = np.zeros((ny, nu))
        k = 0
        for i, row in enumerate(elems):
            for j, e in enumerate(row):
                if e.n_in != 1 or e.n_out != 1:
                    raise ValueError("elements must be SISO")
                A[k : k + e.n, k : k + e.n] = e.A
                B[k : k + e.n, j] = e.B[:, 0]
                C[i, k : k + e.n] = e.C[0]
                D[i, j] = e.D[0, 0]
                k += e.n
        return cls(A, B, C, D, ts)

    # ---- algebra ----
    def _same(self, other: SS) -> None:
        if (self.ts is None) != (other.ts is None) or (self.ts is not None and other.ts is not None
                                                        and abs(self.ts - other.ts) > 1e-15):
            raise ValueError(f"sample times differ: {self.ts} vs {other.ts}")

    def then(self, other: SS) -> SS:
        """Series connection: other ∘ self (self's output feeds other)."""
        self._same(other)
        n1, n2 = self.n, other.n
        A = np.block([[self.A, np.zeros((n1, n2))], [other.B @ self.C, other.A]])
        B = np.vstack([self.B, other.B @ self.D])
        C = np.hstack([other.D @ self.C, other.C])
        return SS(A, B, C, other.D @ self.D, self.ts)

    def __add__(self, other: SS) -> SS:
        self._same(other)
        A = _blkdiag(self.A, other.A)
        return SS(A, np.vstack([self.B, other.B]), np.hstack([self.C, other.C]), self.D + other.D, self.ts)

    def __neg__(self) -> SS:
        return SS(self.A, self.B, -self.C, -self.D, self.ts)

    def __sub__(self, other: SS) -> SS:
        return self + (-other)

    def hstack(self, other: SS) -> SS:
        """[self, other]: inputs stacked, outputs summed."""
        self._same(other)
        A = _blkdiag(self.A, other.A)
        return SS(A, _blkdiag(self.B, other.B), np.hstack([self.C, other.C]),
                  np.hstack([self.D, other.D]), self.ts)

    def inv(self) -> SS:
        """The inverse system (needs D invertible): poles of the inverse = zeros of the system."""
        Di = np.linalg.inv(self.D)
        return SS(self.A - self.B @ Di @ self.C, self.B @ Di, -Di @ self.C, Di, self.ts)

    def discretise(self, ts: float, method: str = "tustin") -> SS:
        """Tustin (bilinear) or exact zero-order-hold discretisation of a continuous system."""
        if self.ts is not None:
            raise ValueError("already discrete")
        if self.n == 0:
            return SS(self.A, self.B, self.C, self.D, ts)
        m = {"tustin": "bilinear", "bilinear": "bilinear", "zoh": "zoh", "exact": "zoh"}.get(method)
        if m is None:
            raise ValueError(f"discretisation must be tustin or zoh/exact, got {method!r}")
        Ad, Bd, Cd, Dd, _ = cont2discrete((self.A, self.B, self.C, self.D), ts, method=m)
        return SS(Ad, Bd, Cd, Dd, ts)

    # ---- analysis ----
    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.A) if self.n else np.zeros(0, dtype=complex)

    def stable(self, margin: float = 0.0) -> bool:
        p = self.poles()
        if p.size == 0:
            return True
        return bool(np.all(np.abs(p) < 1 - margin)) if self.ts is not None else bool(np.all(p.real < -margin))

    def freqresp(self, freqs: np.ndarray) -> np.ndarray:
        freqs = np.asarray(freqs, dtype=float)
        out = np.empty((freqs.size, self.n_out, self.n_in), dtype=complex)
        eye = np.eye(self.n)
        for i, f in enumerate(freqs):
            s = np.exp(2j * np.pi * f * self.ts) if self.ts is not None else 2j * np.pi * f
            out[i] = (self.C @ np.linalg.solve(s * eye - self.A, self.B) + self.D) if self.n else self.D
        return out

    def dc_gain(self) -> np.ndarray:
        if self.n == 0:
            return self.D.copy()
        one = np.eye(self.n) if self.ts is not None else 0.0
        g: np.ndarray = self.C @ np.linalg.solve(one - self.A, self.B) + self.D
        return g

    def to_dict(self) -> dict[str, Any]:
        return {"A": self.A.tolist(), "B": self.B.tolist(), "C": self.C.tolist(), "D": self.D.tolist(),
                "ts": self.ts}


def _blkdiag(*ms: np.ndarray) -> np.ndarray:
    r = sum(m.shape[0] for m in ms)
    c = sum(m.shape[1] for m in ms)
    out = np.zeros((r, c))
    i = j = 0
    for m in ms:
        out[i : i + m.shape[0], j : j + m.shape[1]] = m
        i += m.shape[0]
        j += m.shape[1]
    return out


def block_diag(*systems: SS) -> SS:
    s0 = systems[0]
    for s in systems[1:]:
        s0._same(s)
    return SS(_blkdiag(*[s.A for s in systems]), _blkdiag(*[s.B for s in systems]),
              _blkdiag(*[s.C for s in systems]), _blkdiag(*[s.D for s in systems]), s0.ts)


def feedback_poles(plant: SS, ctrl: SS) -> np.ndarray:
    """Poles of the loop u = ctrl·y, y = plant·u (positive feedback convention: put the minus sign into
    ``ctrl``). Discrete or continuous, with direct feedthroughs handled (I − Dp·Dk must be invertible)."""
    plant._same(ctrl)
    Ap, Bp, Cp, Dp = plant.A, plant.B, plant.C, plant.D
    Ak, Bk, Ck, Dk = ctrl.A, ctrl.B, ctrl.C, ctrl.D
    W = np.linalg.inv(np.eye(Dp.shape[0]) - Dp @ Dk)  # y = W (Cp xp + Dp Ck xk)
    Cy = W @ np.hstack([Cp, Dp @ Ck])
    # u = Ck xk + Dk y
    Cu = np.hstack([np.zeros((Ck.shape[0], Ap.shape[0])), Ck]) + Dk @ Cy
    A = np.block([[Ap, np.zeros((Ap.shape[0], Ak.shape[0]))], [np.zeros((Ak.shape[0], Ap.shape[0])), Ak]])
    A = A + np.vstack([Bp @ Cu, Bk @ Cy])
    return np.linalg.eigvals(A) if A.size else np.zeros(0, dtype=complex)


class LTIFilter:
    """A discrete state-space filter run per tick: ``step(u, out)`` writes y = C x + D u, then x ← A x + B u.

    One matrix product per tick on a preallocated [x; u] buffer; no allocation after construction.
    """

    def __init__(self, sys: SS):
        if sys.ts is None:
            raise ValueError("LTIFilter needs a discrete system")
        self.sys = sys
        self.n, self.n_in, self.n_out = sys.n, sys.n_in, sys.n_out
        self._M = np.block([[sys.C, sys.D], [sys.A, sys.B]]) if sys.n else sys.D.copy()
        self._z = np.zeros(self.n + self.n_in)
        self._r = np.zeros(self.n_out + self.n)
        self._x = self._z[: self.n]
        self._u = self._z[self.n :]

    def reset(self, u0: np.ndarray | None = None) -> None:
        """Zero state, or the steady state for a constant input u0 (bumpless start on a held signal)."""
        if u0 is None or self.n == 0:
            self._x[:] = 0.0
            return
        A, B = self.sys.A, self.sys.B
        self._x[:] = np.linalg.solve(np.eye(self.n) - A, B @ np.asarray(u0, dtype=float))

    def step(self, u: np.ndarray, out: np.ndarray) -> None:
        self._u[:] = u
        np.dot(self._M, self._z, out=self._r)
        out[:] = self._r[: self.n_out]
        self._x[:] = self._r[self.n_out :]

    def run(self, U: np.ndarray) -> np.ndarray:
        """``step`` over a block U (N, n_in): returns Y (N, n_out), state advanced (not real time;
        compiled when numba is there, pzctl.mpi.kernels, else the per-sample loop)."""
        from pzctl.mpi.kernels import kernel

        U = np.ascontiguousarray(U, dtype=float).reshape(-1, self.n_in)
        out = np.empty((U.shape[0], self.n_out))
        run = kernel("ss_run") if self.n else None
        if run is not None:
            run(self._M, self._z, self.n_out, U, out)
            return out
        for k in range(U.shape[0]):
            self.step(U[k], out[k])
        return out

    @property
    def state(self) -> np.ndarray:
        return self._x.copy()
