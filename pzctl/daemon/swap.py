"""Weight swaps that fit in a tick's idle time.

Building a ``ModelSet`` from a vector and installing it with ``Compensator.swap`` costs about 0.5 ms
in CPython (validation, closed-form inverses, state matrices), more than a 5–10 kHz tick's spare time.
So the expensive part runs in the solver process: it builds a ``Compensator`` for the new model and
exports the compensator's parameter buffers as one flat float64 vector ("prepared weights"). The loop
copies that vector into its live compensator's buffers and carries the play states over with the same
state map ``Compensator.swap`` uses (two small matmuls), all into preallocated arrays: ~15 µs, no
allocation. ``tests/test_daemon_swap.py`` checks it is bit-for-bit the same as ``Compensator.swap``.

If the compensator class does not expose the expected buffers (a future refactor of ``pzctl.mpi``),
:func:`prepared_layout` returns None and the daemon falls back to the slow path (build the model and
``swap`` in the idle time, accepting a missed tick per swap), which the status reports.
"""

from __future__ import annotations

import numpy as np

#: compensator buffers that depend only on the model (what ``Compensator._load`` writes)
PARAM_FIELDS = ("_rhi", "_whi", "_x0", "_mf", "_mi", "_rh", "_rsi", "_slo", "_shi", "_wv", "_pm_rk", "_alpha",
                "_pm_rhi")
#: operator states and scratch buffers (not copied; states are carried over as Compensator.swap does)
OTHER_FIELDS = ("_chi", "_clo", "_clohi", "_col", "_col0", "_ds", "_e", "_hi", "_lo", "_lohi", "_pred", "_sk",
                "_sk_s", "_v", "_xrel", "_zc", "_zf", "_zf2", "_zi", "_zi_pred")


def prepared_layout(comp) -> list[tuple[str, tuple[int, ...], int, int]] | None:
    """[(field, shape, offset, size)] of the prepared vector for this compensator, or None when the
    compensator's buffers are not exactly the known set (then the daemon uses the slow path)."""
    arrays = {k for k, v in vars(comp).items() if isinstance(v, np.ndarray)}
    if arrays != set(PARAM_FIELDS) | set(OTHER_FIELDS):
        return None
    if any(getattr(comp, f).dtype != np.float64 for f in PARAM_FIELDS):
        return None
    out, off = [], 0
    for f in PARAM_FIELDS:
        a = getattr(comp, f)
        out.append((f, a.shape, off, a.size))
        off += a.size
    return out


def prepared_size(comp) -> int:
    lay = prepared_layout(comp)
    return 0 if lay is None else sum(s for *_, s in lay)


def export_prepared(comp) -> np.ndarray:
    """Flat vector of a (freshly built) compensator's parameter buffers. Solver side, allocates."""
    lay = prepared_layout(comp)
    if lay is None:
        raise TypeError("compensator does not expose the buffers a prepared swap needs")
    return np.concatenate([getattr(comp, f).ravel() for f, *_ in lay])


class PreparedSwap:
    """Installs prepared vectors into one live compensator without allocating (loop side)."""

    def __init__(self, comp, buf: np.ndarray):
        """``buf``: the preallocated array the prepared vector is read into (its views are made here)."""
        lay = prepared_layout(comp)
        if lay is None:
            raise TypeError("compensator does not expose the buffers a prepared swap needs")
        self.comp = comp
        self.size = sum(s for *_, s in lay)
        if buf.size < self.size:
            raise ValueError(f"buffer holds {buf.size} values, prepared vector needs {self.size}")
        views = {f: buf[off : off + n].reshape(shape) for f, shape, off, n in lay}
        self.pairs = [(f, views[f]) for f, *_ in lay]
        self.new_x0 = views["_x0"]
        self._zf_old = np.empty_like(comp._zf)
        self._zin = np.empty_like(comp._zf)
        self._dx0col = np.empty((comp._x0.size, 1))
        self._dx0 = self._dx0col[:, 0]

    def install(self) -> None:
        """Swap at a tick boundary: same result as ``Compensator.swap(model)``; no allocation."""
        c = self.comp
        zin = self._zin
        zin[:, :, 0] = c._zi[:, :-1]
        np.matmul(c._mi, zin, out=self._zf_old)  # forward play states under the old model
        np.subtract(self.new_x0, c._x0, out=self._dx0)
        np.add(c._zc, self._dx0col, out=c._zc)  # creep states are absolute: re-centre on a new x0
        for f, src in self.pairs:
            np.copyto(getattr(c, f), src)
        np.matmul(c._mf, self._zf_old, out=c._zf2)  # inverse play states under the new model
        c._zi[:, :-1] = c._zf2[:, :, 0]
