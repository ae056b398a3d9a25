"""The compiled compensator tick (numba, pzctl.mpi.kernels) against the numpy path (the fallback, and
the reference): commands and states to 1e-12 (the two dot products may be summed in another order),
through limited ticks (follow-applied), swaps and prepared swaps, on other models too."""

from __future__ import annotations

import numpy as np
import pytest

from pzctl.bench.tick import default_model
from pzctl.daemon.swap import PreparedSwap, export_prepared
from pzctl.mpi import kernels
from pzctl.mpi.compensator import Compensator
from pzctl.mpi.params import ModelSet

pytestmark = pytest.mark.skipif(not kernels.numba_enabled(), reason="numba not installed: nothing compiled")

SEEDS = [0, 3, int(np.random.SeedSequence().entropy % 2**31)]


def _pair(model):
    fast = Compensator(model)
    with kernels.disabled():
        ref = Compensator(model)
    assert fast._fast and not ref._fast
    return fast, ref


def _perturbed(m: ModelSet, seed: int) -> ModelSet:
    rng = np.random.default_rng(seed)
    ps = []
    for p in m.params:
        w_h = np.asarray(p.w_h).copy()
        w_h[1:] = rng.uniform(0, 0.1, w_h.size - 1)
        ps.append(p.with_weights(w_h=w_h, w_s=np.asarray(p.w_s) * rng.uniform(0.9, 1.1),
                                 offset=float(rng.normal(0, 0.5)), x0=p.x0 + float(rng.normal(0, 0.3))))
    return ModelSet(m.axes, tuple(ps), m.version + 1, m.meta)


def _run(fast, ref, rng, n, limit):
    uf, ur = np.empty(fast._A), np.empty(fast._A)
    worst = 0.0
    for k in range(n):
        yd = 40 * np.sin(2 * np.pi * k / rng.uniform(100, 900) + np.arange(fast._A)) + rng.normal(0, 2, fast._A)
        fast.step(yd, uf)
        ref.step(yd, ur)
        worst = max(worst, float(np.abs(uf - ur).max()))
        # limited on some ticks (the follow-applied path), as applied on the others
        af = np.clip(uf, 0.0, limit) if k % 37 < 9 else uf.copy()
        ar = np.clip(ur, 0.0, limit) if k % 37 < 9 else ur.copy()
        fast.commit(af)
        ref.commit(ar)
    return worst


def _assert_states(fast, ref):
    assert np.abs(fast.forward_play_states() - ref.forward_play_states()).max() <= 1e-12 * 100
    assert np.abs(fast.creep_states() - ref.creep_states()).max() <= 1e-12 * 100


@pytest.mark.parametrize("seed", SEEDS)
def test_compiled_tick_equals_numpy_path(seed):
    rng = np.random.default_rng(seed)
    model = default_model(n_axes=int(rng.integers(1, 4)), seed=seed, scale=int(rng.integers(1, 3)))
    fast, ref = _pair(model)
    assert _run(fast, ref, rng, 3000, limit=8.0) <= 1e-12 * 10  # commands of ~10 V
    _assert_states(fast, ref)


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_compiled_tick_equals_numpy_path_across_swaps(seed):
    rng = np.random.default_rng(seed)
    m0 = default_model(seed=seed)
    m1 = _perturbed(m0, seed + 1)
    fast, ref = _pair(m0)
    _run(fast, ref, rng, 500, limit=8.5)
    fast.swap(m1)
    ref.swap(m1)
    assert _run(fast, ref, rng, 500, limit=8.5) <= 1e-11
    # a prepared swap (the daemon's way) on the compiled one, a plain swap on the reference
    m2 = _perturbed(m1, seed + 2)
    vec = export_prepared(Compensator(m2))
    buf = np.zeros(vec.size)
    PreparedSwap(fast, buf)
    inst = fast.param_installer(buf)
    np.copyto(buf, vec)
    inst()
    ref.swap(m2)
    assert _run(fast, ref, rng, 500, limit=8.5) <= 1e-11
    assert np.array_equal(export_prepared(fast), export_prepared(ref))  # the same parameters
    _assert_states(fast, ref)


def test_compiled_tick_takes_odd_arguments():
    """Lists, strided views and float32 work (converted) and give the same command as arrays."""
    model = default_model(seed=1)
    a, b = _pair(model)
    y = np.array([10.0, -5.0, 3.0])
    out_a, out_b = np.empty(3), np.empty(6)[::2]
    a.step(y, out_a)
    b.step(y.tolist(), out_b)
    assert np.abs(out_a - out_b).max() <= 1e-12
    a.commit(out_a.astype(np.float32).astype(float))
    b.commit(out_b.astype(np.float32))
    _assert_states(a, b)


def test_nan_demand_propagates_like_the_numpy_path():
    model = default_model(seed=2)
    fast, ref = _pair(model)
    uf, ur = np.empty(3), np.empty(3)
    y = np.array([np.nan, 1.0, 0.0])
    fast.step(y, uf)
    ref.step(y, ur)
    assert np.array_equal(np.isnan(uf), np.isnan(ur)) and np.isnan(uf[0])
    assert np.array_equal(uf[1:], ur[1:]) or np.abs(uf[1:] - ur[1:]).max() <= 1e-12
