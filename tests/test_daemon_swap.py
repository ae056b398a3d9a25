"""Prepared weight swaps (solver builds, loop copies) are exactly Compensator.swap."""

from __future__ import annotations

import numpy as np
from daemon_helpers import config_text

from pzctl.daemon.config import load_yaml_lines, parse_config
from pzctl.daemon.model import W_HDR, build_initial, pack_weights, unpack_model
from pzctl.daemon.swap import PreparedSwap, export_prepared, prepared_layout
from pzctl.mpi.compensator import Compensator
from pzctl.mpi.params import ModelSet


def _cfg():
    d, lines = load_yaml_lines(config_text(), "t.yaml")
    return parse_config(d, lines, "t.yaml", ".")


def _perturbed(m, seed, version):
    rng = np.random.default_rng(seed)
    ps = []
    for p in m.params:
        w_h = np.asarray(p.w_h).copy()
        w_h[1:] = rng.uniform(0, 0.05, w_h.size - 1)
        w_s = np.asarray(p.w_s) * rng.uniform(0.9, 1.1)
        ps.append(p.with_weights(w_h=w_h, w_s=w_s, offset=float(rng.normal(0, 0.5))))
    return ModelSet(m.axes, tuple(ps), version, m.meta)


def test_the_current_compensator_supports_prepared_swaps():
    plumb = build_initial(_cfg())
    comp = Compensator(plumb.model)
    lay = prepared_layout(comp)
    assert lay is not None, (
        "pzctl.mpi.Compensator's buffers changed: update pzctl/daemon/swap.py (the daemon now falls back "
        "to slow swaps that cost a tick)")
    # the layout covers exactly the model-dependent buffers, contiguously, with their real shapes, and the
    # vector the solver ships is that long and holds those buffers' values
    assert [name for name, *_ in lay] == list(Compensator.PARAM_FIELDS)
    off = 0
    vec = export_prepared(comp)
    for name, shape, o, size in lay:
        buf = getattr(comp, name)
        assert o == off and shape == buf.shape and size == buf.size > 0, name
        assert np.array_equal(vec[o : o + size].reshape(shape), buf), name
        off += size
    assert off == plumb.n_prepared == vec.size


def test_prepared_install_is_bit_for_bit_compensator_swap():
    plumb = build_initial(_cfg())
    m0 = plumb.model
    m1 = _perturbed(m0, 1, 1)
    a, b = Compensator(m0), Compensator(m0)
    rng = np.random.default_rng(0)
    oa, ob = np.zeros(3), np.zeros(3)
    for _ in range(300):
        yd = rng.normal(0, 20, 3)
        a.step(yd, oa)
        b.step(yd, ob)
        lim = np.clip(oa, 1.0, 9.0)  # some ticks are limited: exercises the follow-applied path
        a.commit(lim)
        b.commit(lim)
    buf = pack_weights(plumb, m1, 1, 0.0, 0.0)
    wbuf = np.zeros(buf.size)
    ps = PreparedSwap(b, wbuf[W_HDR + plumb.n_model :])
    np.copyto(wbuf, buf)
    a.swap(m1)
    ps.install()
    for _ in range(300):
        yd = rng.normal(0, 20, 3)
        a.step(yd, oa)
        b.step(yd, ob)
        assert np.array_equal(oa, ob)
        lim = np.clip(oa, 1.0, 9.0)
        a.commit(lim)
        b.commit(lim)
    assert np.array_equal(export_prepared(a), export_prepared(b))


def test_weight_buffer_round_trip_keeps_the_model():
    plumb = build_initial(_cfg())
    m1 = _perturbed(plumb.model, 2, 5)
    buf = pack_weights(plumb, m1, 5, 1.5, 0.002)
    assert buf.size == plumb.buffer_size
    back = unpack_model(plumb, buf)
    assert back.version == 5 and np.array_equal(back.to_vector(), m1.to_vector())
