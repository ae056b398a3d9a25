"""Compiled sample loops (numba), with the interpreted code as the documented fallback.

The recursions that cannot be vectorised over samples (the creep element's state feeds its own dead
zone) are written here once, as plain scalar Python. With numba installed (``pip install pzctl[fast]``,
included in ``[dev]``) they are compiled on first use and the machine code is cached on disk
(``cache=True``: next to this file, or numba's user-wide cache when the package directory is read-only),
so a later start loads them in milliseconds instead of compiling. Without numba, or with
``PZCTL_NO_NUMBA=1``, :func:`kernel` returns None and callers run their numpy reference, which
``tests/test_kernels.py`` checks equal to the compiled code (bit for bit for the min/max/blend
recursions; to 1e-12 for the state-space filter, whose dot products numpy may sum in another order).

The scalar code keeps numpy's operation order (clip as min(max(·)), then subtract, multiply, add) and
numba compiles without fastmath, so no operation is fused or reordered.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np


def creep_scan_py(x: np.ndarray, rr: np.ndarray, alpha: np.ndarray, z: np.ndarray, out: np.ndarray) -> None:
    """out[k, j] = z_j used at sample k; z_j ← z_j + α_j (e − clip(e, −r_j, r_j)), e = x[k] − z_j.

    ``z`` (m,) is advanced in place to the state after the last sample."""
    n = x.shape[0]
    m = z.shape[0]
    for k in range(n):
        xk = x[k]
        for j in range(m):
            zj = z[j]
            out[k, j] = zj
            e = xk - zj
            c = np.minimum(np.maximum(e, -rr[j]), rr[j])
            z[j] = zj + (e - c) * alpha[j]


def clamp_scan_py(lo: np.ndarray, hi: np.ndarray, z: np.ndarray, out: np.ndarray) -> None:
    """out[k] = z ← clip(z, lo[k], hi[k]) (the play recursion), z (m,) advanced in place."""
    n = lo.shape[0]
    m = z.shape[0]
    for k in range(n):
        for j in range(m):
            zj = np.minimum(np.maximum(z[j], lo[k, j]), hi[k, j])
            z[j] = zj
            out[k, j] = zj


def ss_run_py(M: np.ndarray, z: np.ndarray, n_out: int, U: np.ndarray, out: np.ndarray) -> None:
    """A state-space filter over a block: per sample r = M [x; u], y = r[:n_out], x ← r[n_out:].

    ``z`` = [x; u] (n + n_in,) is the filter's own buffer, left as after the last sample."""
    n_x = M.shape[0] - n_out
    n_in = U.shape[1]
    r = np.empty(M.shape[0])
    for k in range(U.shape[0]):
        for i in range(n_in):
            z[n_x + i] = U[k, i]
        for i in range(M.shape[0]):
            acc = 0.0
            for j in range(M.shape[1]):
                acc += M[i, j] * z[j]
            r[i] = acc
        for i in range(n_out):
            out[k, i] = r[i]
        for i in range(n_x):
            z[i] = r[n_out + i]


_PY: dict[str, Callable[..., Any]] = {"creep_scan": creep_scan_py, "clamp_scan": clamp_scan_py, "ss_run": ss_run_py}
_compiled: dict[str, Callable[..., Any] | None] = {}


def numba_enabled() -> bool:
    if os.environ.get("PZCTL_NO_NUMBA", "").strip() not in ("", "0"):
        return False
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def kernel(name: str) -> Callable[..., Any] | None:
    """The compiled kernel ``name``, or None (numba missing or disabled): the caller's numpy path runs."""
    if name in _compiled:
        return _compiled[name]
    fn = None
    if numba_enabled():
        from numba import njit

        fn = njit(cache=True, nogil=True)(_PY[name])
    _compiled[name] = fn
    return fn


class disabled:
    """``with disabled():`` the numpy reference paths run (benchmarks side by side, tests)."""

    def __enter__(self) -> disabled:
        self._saved = dict(_compiled)
        for name in _PY:
            _compiled[name] = None
        return self

    def __exit__(self, *exc: object) -> None:
        _compiled.clear()
        _compiled.update(self._saved)
