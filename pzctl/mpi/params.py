"""Immutable mPI parameter sets, their closed-form inverses, validation and YAML form.

One axis's model (paper eq. 4, with an input centre and an inner offset):

    y = y0 + S[ H[x − x0] + K[x − x0] + offset ]

H: plays with thresholds r_h (r_h[0] = 0) and weights w_h; S: one-sided dead zones with thresholds r_s
(exactly one 0) and weights w_s; K: creep elements with thresholds r_k × eigenvalues lam and weights
w_k (n_k, m). x0 and y0 are the fixed operating point (input centre [V], output centre [µm]) the
grids were built around; offset is identified. ``delay`` is an input latency in samples, used by
forward simulation only (a feed-forward compensator cannot undo it). All arrays are read-only; a
new identification yields a new object.

Inverse (mpi-notes §1.3, §2.3), written through slopes, which makes the involution evident:
- H⁻¹: w'_0 = 1/w_0, Σ_{j≤i} w'_j = 1/S_i (S_i = Σ_{j≤i} w_j), r'_i = φ(r_i) (the loading curve at r_i);
- S⁻¹: same outward from the zero threshold on each side, r'_i = S(r_i);
- inverse play states: z'_i = S_i z_i + Σ_{j>i} w_j z_j (the z0' formula), the same map with the
  inverse weights goes back.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pzctl.errors import ModelError
from pzctl.mpi import kernels as _kernels

_EPS = 1e-12


def _ro(a: Any, ndim: int = 1) -> np.ndarray:
    arr = np.array(a, dtype=float, ndmin=ndim)
    arr.setflags(write=False)
    return arr


# ---- closed-form transforms (pure functions) -------------------------------------------------------------


def play_inverse(r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(r', w') of H⁻¹ from (r, w) of H. An involution: applying it twice returns (r, w)."""
    r = np.asarray(r, dtype=float)
    w = np.asarray(w, dtype=float)
    slopes = np.cumsum(w)
    inv_slopes = 1.0 / slopes
    w_inv = np.diff(inv_slopes, prepend=0.0)
    # r'_i = Σ_{j≤i} w_j (r_i − r_j) = S_i r_i − Σ_{j≤i} w_j r_j
    r_inv = slopes * r - np.cumsum(w * r)
    return r_inv, w_inv


def play_state_map(w: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Inverse-play states from forward-play states (z0' formula); with w' it maps back. Last axis = ops."""
    w = np.asarray(w, dtype=float)
    z = np.asarray(z, dtype=float)
    wz = w * z
    tail = np.cumsum(wz[..., ::-1], axis=-1)[..., ::-1] - wz  # Σ_{j>i} w_j z_j
    out: np.ndarray = np.cumsum(w) * z + tail
    return out


def play_state_matrix(w: np.ndarray) -> np.ndarray:
    """Matrix M with z' = M z (upper triangular): M_ii = S_i, M_ij = w_j for j > i."""
    w = np.asarray(w, dtype=float)
    n = w.size
    m = np.triu(np.broadcast_to(w, (n, n)), k=1)
    m[np.diag_indices(n)] = np.cumsum(w)
    return m


def superposition_inverse(r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(r', w') of S⁻¹ from (r, w) of S (thresholds sorted, exactly one zero). An involution."""
    r = np.asarray(r, dtype=float)
    w = np.asarray(w, dtype=float)
    i0 = int(np.flatnonzero(r == 0)[0])
    w_inv = np.empty_like(w)
    r_inv = np.empty_like(r)
    k = _kernels.kernel_if_loaded("sup_inverse") if r.ndim == w.ndim == 1 and r.shape == w.shape else None
    if k is not None:  # compiled, the same bits (one call instead of ~15 numpy calls; per axis per database)
        k(np.ascontiguousarray(r), np.ascontiguousarray(w), i0, r_inv, w_inv)
        return r_inv, w_inv
    w_inv[i0] = 1.0 / w[i0]
    r_inv[i0] = 0.0
    # positive side, outward: slopes σ_i = w_0 + Σ_{1..i} w_j
    pos = slice(i0 + 1, None)
    sp = w[i0] + np.cumsum(w[pos])
    w_inv[pos] = np.diff(1.0 / sp, prepend=1.0 / w[i0])
    # r'_i = S(r_i) = w_0 r_i + Σ_{1≤j≤i} w_j (r_i − r_j)
    rp, wp = r[pos], w[pos]
    r_inv[pos] = sp * rp - np.cumsum(wp * rp)
    # negative side, outward from zero (indices i0-1, i0-2, ...)
    neg = slice(i0 - 1, None, -1) if i0 > 0 else slice(0, 0)
    rn, wn = r[neg], w[neg]
    sn = w[i0] + np.cumsum(wn)
    w_inv[neg] = np.diff(1.0 / sn, prepend=1.0 / w[i0])
    r_inv[neg] = sn * rn - np.cumsum(wn * rn)
    return r_inv, w_inv


# ---- one axis ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class AxisParams:
    """mPI parameters of one axis. Construct, then ``validate()`` (done by ``ModelSet``)."""

    r_h: np.ndarray
    w_h: np.ndarray
    r_s: np.ndarray
    w_s: np.ndarray
    r_k: np.ndarray
    lam: np.ndarray
    w_k: np.ndarray  # (n_k, m)
    ts: float
    offset: float = 0.0
    x0: float = 0.0
    delay: int = 0
    y0: float = 0.0

    def __post_init__(self) -> None:
        for name in ("r_h", "w_h", "r_s", "w_s", "r_k", "lam"):
            object.__setattr__(self, name, _ro(getattr(self, name)))
        wk = np.array(self.w_k, dtype=float, ndmin=2)
        if wk.shape != (self.r_k.size, self.lam.size):
            if wk.size == self.r_k.size * self.lam.size:
                wk = wk.reshape(self.r_k.size, self.lam.size)
        wk.setflags(write=False)
        object.__setattr__(self, "w_k", wk)
        object.__setattr__(self, "ts", float(self.ts))
        object.__setattr__(self, "offset", float(self.offset))
        object.__setattr__(self, "x0", float(self.x0))
        object.__setattr__(self, "delay", int(self.delay))
        object.__setattr__(self, "y0", float(self.y0))

    # sizes
    @property
    def n_h(self) -> int:
        return self.r_h.size

    @property
    def n_s(self) -> int:
        return self.r_s.size

    @property
    def n_c(self) -> int:
        return self.w_k.size

    def validate(self, axis: str = "?") -> None:
        """Raise ModelError naming the axis and the violated condition."""

        ok = _kernels.kernel_if_loaded("params_ok")
        if ok is not None and self.w_k.shape == (self.r_k.size, self.lam.size):
            # the same conditions compiled (one call instead of ~25 numpy calls, run per axis per database
            # by the online identifier); a failure falls through to the checks below for the message
            scal = np.array([self.ts, self.offset, self.x0, self.y0, float(self.delay)])
            if ok(self.r_h, self.w_h, self.r_s, self.w_s, self.r_k, self.lam, np.ascontiguousarray(self.w_k).ravel(),
                  scal, _EPS):
                return

        def bad(msg: str) -> None:
            raise ModelError(f"axis {axis}: {msg}")

        for name in ("r_h", "w_h", "r_s", "w_s", "r_k", "lam"):
            if not np.isfinite(getattr(self, name)).all():
                bad(f"{name} has non-finite values")
        if not np.isfinite(self.w_k).all():
            bad("w_k has non-finite values")
        for name in ("offset", "x0", "y0", "ts"):
            if not np.isfinite(getattr(self, name)):
                bad(f"{name} is not finite")
        if self.ts <= 0:
            bad(f"ts must be > 0, got {self.ts}")
        if self.delay < 0:
            bad(f"delay must be >= 0 samples, got {self.delay}")
        if self.n_h < 1 or self.w_h.size != self.n_h:
            bad("r_h and w_h must be non-empty and of equal length")
        if self.r_h[0] != 0 or (np.diff(self.r_h) <= 0).any():
            bad(f"play thresholds must start at 0 and increase strictly, got {self.r_h.tolist()}")
        slopes = np.cumsum(self.w_h)
        if self.w_h[0] <= 0 or (slopes <= _EPS).any():
            i = int(np.argmax(slopes <= _EPS)) if (slopes <= _EPS).any() else 0
            bad(f"H not invertible: w_h[0] = {self.w_h[0]:.3g}, partial sum S_{i} = {slopes[i]:.3g} (need > 0)")
        if self.w_s.size != self.n_s or (np.diff(self.r_s) <= 0).any() or (self.r_s == 0).sum() != 1:
            bad(f"superposition thresholds must increase strictly and contain one 0, got {self.r_s.tolist()}")
        i0 = int(np.flatnonzero(self.r_s == 0)[0])
        if self.w_s[i0] <= 0:
            bad(f"S not invertible: w_s at r=0 is {self.w_s[i0]:.3g} (need > 0)")
        sp = self.w_s[i0] + np.cumsum(self.w_s[i0 + 1 :])
        sn = self.w_s[i0] + np.cumsum(self.w_s[:i0][::-1])
        if (sp <= _EPS).any() or (sn <= _EPS).any():
            bad("S not invertible: a partial sum of superposition weights is <= 0")
        if (self.r_k < 0).any() or (self.lam <= 0).any():
            bad("creep thresholds must be >= 0 and eigenvalues > 0")
        if self.w_k.shape != (self.r_k.size, self.lam.size):
            bad(f"w_k must have shape ({self.r_k.size}, {self.lam.size}), got {self.w_k.shape}")
        if (self.w_k < -1e-12).any():
            bad("creep weights must be >= 0")

    def inverse(self) -> InverseParams:
        r_hi, w_hi = play_inverse(self.r_h, self.w_h)
        r_si, w_si = superposition_inverse(self.r_s, self.w_s)
        return InverseParams(_ro(r_hi), _ro(w_hi), _ro(r_si), _ro(w_si))

    def with_weights(self, **kw: Any) -> AxisParams:
        return replace(self, **kw)

    # serialisation
    def to_dict(self) -> dict[str, Any]:
        return {
            "ts": self.ts,
            "x0": self.x0,
            "y0": self.y0,
            "offset": self.offset,
            "delay": self.delay,
            "hysteresis": {"r": self.r_h.tolist(), "w": self.w_h.tolist()},
            "superposition": {"r": self.r_s.tolist(), "w": self.w_s.tolist()},
            "creep": {"r": self.r_k.tolist(), "lam": self.lam.tolist(), "w": self.w_k.tolist()},
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "") -> AxisParams:
        def num(v: Any, key: str) -> np.ndarray:
            # each value converted where its key is known: the error names the key, never the value's text
            if isinstance(v, (str, bytes, bool)) or v is None:
                raise ModelError(f"{where}.{key}: expected numbers, got a {type(v).__name__}")
            try:
                arr = np.array(v, dtype=float)
            except (TypeError, ValueError):
                raise ModelError(f"{where}.{key}: expected a number or a list of numbers") from None
            if arr.dtype != float or any(isinstance(x, (str, bool)) for x in np.ravel(np.array(v, dtype=object))):
                raise ModelError(f"{where}.{key}: expected a number or a list of numbers")
            return arr

        if not isinstance(d, Mapping):
            raise ModelError(f"{where}: expected a mapping of axis parameters")
        try:
            cr = d.get("creep") or {"r": [0.0], "lam": [1.0], "w": [[0.0]]}
            delay = num(d.get("delay", 0), "delay")
            if delay.ndim or delay != np.round(delay):
                raise ModelError(f"{where}.delay: expected a whole number of samples")
            if not np.isfinite(delay) or abs(delay) > 2**31:
                raise ModelError(f"{where}.delay: not a usable number of samples")
            return cls(
                r_h=num(d["hysteresis"]["r"], "hysteresis.r"), w_h=num(d["hysteresis"]["w"], "hysteresis.w"),
                r_s=num(d["superposition"]["r"], "superposition.r"),
                w_s=num(d["superposition"]["w"], "superposition.w"),
                r_k=num(cr["r"], "creep.r"), lam=num(cr["lam"], "creep.lam"), w_k=num(cr["w"], "creep.w"),
                ts=float(num(d["ts"], "ts")), offset=float(num(d.get("offset", 0.0), "offset")),
                x0=float(num(d.get("x0", 0.0), "x0")), delay=int(delay), y0=float(num(d.get("y0", 0.0), "y0")),
            )
        except ModelError:
            raise
        except KeyError as exc:
            raise ModelError(f"{where}: malformed axis parameters (missing key {exc})") from None
        except (TypeError, ValueError) as exc:
            raise ModelError(f"{where}: malformed axis parameters ({type(exc).__name__})") from None

    def vector(self) -> np.ndarray:
        return np.concatenate(
            [self.r_h, self.w_h, self.r_s, self.w_s, self.r_k, self.lam, self.w_k.ravel(),
             [self.offset, self.x0, self.ts, self.delay, self.y0]]
        )


@dataclass(frozen=True, eq=False)
class InverseParams:
    r_h: np.ndarray
    w_h: np.ndarray
    r_s: np.ndarray
    w_s: np.ndarray


# ---- all axes ---------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ModelSet:
    """The model of every axis, with a version number that increases with each identification."""

    axes: tuple[str, ...]
    params: tuple[AxisParams, ...]
    version: int = 0
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "axes", tuple(self.axes))
        object.__setattr__(self, "params", tuple(self.params))
        if len(self.axes) != len(self.params):
            raise ModelError(f"{len(self.axes)} axes but {len(self.params)} parameter sets")
        for a, p in zip(self.axes, self.params, strict=True):
            p.validate(a)

    @classmethod
    def trusted(cls, axes: Sequence[str], params: Sequence[AxisParams], version: int = 0,
                meta: Mapping[str, Any] | None = None) -> ModelSet:
        """A ModelSet of parameter sets that were each validated already (the online identifier: the QP
        validated every accepted axis, the others come from the previous ModelSet): skips the second
        validation (~0.1 ms per axis). The axis/parameter counts are still checked."""
        self = object.__new__(cls)
        object.__setattr__(self, "axes", tuple(axes))
        object.__setattr__(self, "params", tuple(params))
        object.__setattr__(self, "version", version)
        object.__setattr__(self, "meta", {} if meta is None else meta)
        if len(self.axes) != len(self.params):
            raise ModelError(f"{len(self.axes)} axes but {len(self.params)} parameter sets")
        return self

    def __getitem__(self, axis: str) -> AxisParams:
        return self.params[self.axes.index(axis)]

    @property
    def n_axes(self) -> int:
        return len(self.axes)

    def replace_axis(self, axis: str, p: AxisParams, version: int | None = None) -> ModelSet:
        ps = list(self.params)
        ps[self.axes.index(axis)] = p
        return ModelSet(self.axes, tuple(ps), self.version + 1 if version is None else version, self.meta)

    # flat transport form (shared memory): shapes come from a template with the same sizes
    def to_vector(self) -> np.ndarray:
        return np.concatenate([p.vector() for p in self.params])

    @classmethod
    def from_vector(cls, template: ModelSet, vec: np.ndarray, version: int) -> ModelSet:
        vec = np.asarray(vec, dtype=float)
        ps, i = [], 0
        for p in template.params:
            sizes = [p.n_h, p.n_h, p.n_s, p.n_s, p.r_k.size, p.lam.size, p.n_c]
            parts = []
            for s in sizes:
                parts.append(vec[i : i + s])
                i += s
            offset, x0, ts, delay, y0 = vec[i : i + 5]
            i += 5
            r_h, w_h, r_s, w_s, r_k, lam, w_k = parts
            ps.append(AxisParams(r_h, w_h, r_s, w_s, r_k, lam, w_k=w_k, ts=float(ts), offset=float(offset),
                                 x0=float(x0), delay=int(delay), y0=float(y0)))
        if i != vec.size:
            raise ModelError(f"parameter vector has {vec.size} values, template needs {i}")
        return cls(template.axes, tuple(ps), version, template.meta)

    # YAML
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": "pzctl-mpi/1",
            "version": self.version,
            "meta": dict(self.meta),
            "axes": {a: p.to_dict() for a, p in zip(self.axes, self.params, strict=True)},
        }

    def to_yaml(self, path: str | Path | None = None) -> str:
        text = yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None, width=120)
        if path is not None:
            Path(path).write_text(text)
        return text

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "<dict>") -> ModelSet:
        if not isinstance(d, Mapping) or "axes" not in d:
            raise ModelError(f"{where}: not a pzctl model (no 'axes' mapping)")
        if not isinstance(d["axes"], Mapping):
            raise ModelError(f"{where}: axes: expected a mapping of axis name to parameters")
        axes = tuple(str(a) for a in d["axes"])
        params = tuple(AxisParams.from_dict(d["axes"][a], f"{where}: axes.{a}") for a in d["axes"])
        return cls(axes, params, int(d.get("version", 0)), dict(d.get("meta") or {}))

    @classmethod
    def from_yaml(cls, path: str | Path) -> ModelSet:
        from pzctl.validate import read_referenced_yaml

        d = read_referenced_yaml(path, "model.initial", "a parameter set",
                                 lambda at: ModelError(f"{path}: not YAML{at}"))
        return cls.from_dict(d, str(path))

    # constructors
    @classmethod
    def linear(
        cls,
        axes: Sequence[str],
        gain_um_per_v: Sequence[float],
        u_center: Sequence[float],
        grids: Sequence[Any] | Any,
        ts: float | None = None,
    ) -> ModelSet:
        """A purely linear model y = gain·(x − x0) on the given threshold grids (start before identification).

        ``grids``: one ``pzctl.ident.Grids`` per axis (or one for all).
        """
        gl = list(grids) if isinstance(grids, Sequence) else [grids] * len(axes)
        ps = []
        for a, g, u0, gr in zip(axes, gain_um_per_v, u_center, gl, strict=True):
            del a
            w_h = np.zeros(gr.r_h.size)
            w_h[0] = 1.0
            r_s = gr.r_s_forward_linear(g)
            w_s = np.zeros(r_s.size)
            w_s[int(np.flatnonzero(r_s == 0)[0])] = g
            ps.append(AxisParams(gr.r_h, w_h, r_s, w_s, gr.r_k, gr.lam, np.zeros((gr.r_k.size, gr.lam.size)),
                                 ts=gr.ts if ts is None else ts, x0=u0, y0=gr.y0))
        return cls(tuple(axes), tuple(ps), 0, {"kind": "linear"})
