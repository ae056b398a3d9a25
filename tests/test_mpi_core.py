"""The mPI model, its closed-form inverse and the real-time compensator."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pzctl.errors import ModelError
from pzctl.mpi import AxisParams, Compensator, ModelSet, forward_axis, inverse_axis
from pzctl.mpi.params import play_inverse, play_state_map, superposition_inverse


def random_axis(seed: int, n_h: int = 8, n_neg: int = 3, n_pos: int = 3, creep: bool = True) -> AxisParams:
    rng = np.random.default_rng(seed)
    r_h = np.concatenate(([0.0], np.cumsum(rng.uniform(0.05, 0.4, n_h - 1))))
    w_h = np.concatenate(([rng.uniform(0.3, 2.0)], rng.uniform(-0.05, 0.5, n_h - 1)))
    if (np.cumsum(w_h) <= 0.05).any():
        w_h[1:] = np.abs(w_h[1:])
    r_s = np.concatenate((-np.cumsum(rng.uniform(0.2, 1.0, n_neg))[::-1], [0.0],
                          np.cumsum(rng.uniform(0.2, 1.0, n_pos))))
    w_s = rng.uniform(-0.15, 0.3, r_s.size)
    i0 = n_neg
    w_s[i0] = rng.uniform(0.5, 2.0)
    r_k = np.array([0.0, 0.3]) if creep else np.zeros(0)
    lam = np.array([2.0, 20.0, 200.0]) if creep else np.zeros(0)
    w_k = rng.uniform(0, 0.1, (r_k.size, lam.size))
    return AxisParams(r_h, w_h, r_s, w_s, r_k, lam, w_k, ts=1e-3, offset=rng.normal(0, 0.2),
                      x0=rng.uniform(0, 5), y0=rng.normal(0, 0.5))


def rich_input(seed: int, n: int = 1500, scale: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, scale / 10, n)
    return scale * np.tanh(np.cumsum(steps) / (scale * 3)) + 0.3 * np.sin(np.arange(n) / 17.0)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(2, 12))
def test_inverse_parameter_map_is_an_involution(seed, n):
    rng = np.random.default_rng(seed)
    r = np.concatenate(([0.0], np.cumsum(rng.uniform(0.01, 1, n - 1))))
    w = np.concatenate(([rng.uniform(0.1, 3)], rng.uniform(0, 1, n - 1)))
    r2, w2 = play_inverse(*play_inverse(r, w))
    np.testing.assert_allclose(r2, r, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(w2, w, rtol=1e-12, atol=1e-12)
    p = random_axis(seed)
    rs2, ws2 = superposition_inverse(*superposition_inverse(p.r_s, p.w_s))
    np.testing.assert_allclose(rs2, p.r_s, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ws2, p.w_s, rtol=1e-12, atol=1e-12)
    # the state map with the inverse weights goes back
    z = rng.normal(size=n)
    np.testing.assert_allclose(play_state_map(play_inverse(r, w)[1], play_state_map(w, z)), z, atol=1e-11)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.booleans())
def test_forward_of_inverse_is_identity(seed, creep):
    """Γ(Γ⁻¹(y)) = y to 1e-9 relative, with creep, from consistent (history-produced) states."""
    p = random_axis(seed, creep=creep)
    # consistent, non-zero initial states: produced by a real input history
    hist = p.x0 + rich_input(seed + 1, 300)
    _, st0 = forward_axis(p, hist)
    y_d = rich_input(seed + 2, 1200, scale=1.5)
    x, _ = inverse_axis(p, y_d, st0)
    y, _ = forward_axis(p, x, st0)
    assert np.max(np.abs(y - y_d)) <= 1e-9 * np.max(np.abs(y_d))


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000))
def test_realtime_compensator_matches_reference_and_tracks_plant_to_machine_precision(seed):
    axes = ("x", "y", "z")
    m = ModelSet(axes, tuple(random_axis(seed + i) for i in range(3)))
    n = 1500
    YD = np.column_stack([rich_input(seed + 10 + i, n) for i in range(3)])
    comp = Compensator(m)
    u = np.empty(3)
    X = np.empty((n, 3))
    for k in range(n):
        comp.step(YD[k], u)
        comp.commit(u)
        X[k] = u
    for i, p in enumerate(m.params):
        x_ref, _ = inverse_axis(p, YD[:, i])
        np.testing.assert_allclose(X[:, i], x_ref, atol=1e-12 * (1 + np.abs(x_ref).max()))
        y, _ = forward_axis(p, X[:, i])
        assert np.max(np.abs(y - YD[:, i])) < 1e-11 * np.abs(YD[:, i]).max()


def _run(comp: Compensator, YD: np.ndarray, swap_at: int | None = None, new: ModelSet | None = None,
         limits: tuple[float, float] | None = None) -> np.ndarray:
    u = np.empty(YD.shape[1])
    X = np.empty_like(YD)
    for k in range(YD.shape[0]):
        if k == swap_at:
            comp.swap(new)
        comp.step(YD[k], u)
        if limits is not None:
            np.clip(u, *limits, out=u)
        comp.commit(u)
        X[k] = u
    return X


def test_swap_to_identical_weights_changes_nothing():
    m = ModelSet(("x",), (random_axis(3),))
    YD = rich_input(5, 2000)[:, None]
    a = _run(Compensator(m), YD)
    same = ModelSet.from_dict(m.to_dict())  # a fresh, equal parameter set
    b = _run(Compensator(m), YD, swap_at=900, new=same)
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_swap_mid_trajectory_is_continuous_and_exact_for_the_new_model():
    """After a swap the output is what the new model needs from the *current* actuator state:
    no jump beyond the model change itself, unlike resetting the inverse states."""
    p_old = random_axis(7, creep=False)
    w_h = p_old.w_h.copy()
    w_h[1:] *= 1.05  # the next identification differs slightly
    p_new = p_old.with_weights(w_h=w_h)
    old, new = ModelSet(("x",), (p_old,)), ModelSet(("x",), (p_new,), version=1)
    YD = (1.5 * np.sin(np.arange(3000) * 2 * np.pi / 1000))[:, None]
    k = 1510  # just after a descending zero crossing: far from the virgin loading curve
    X = _run(Compensator(old), YD, swap_at=k, new=new)
    X_old = _run(Compensator(old), YD)  # what the old weights would have commanded
    typical = np.max(np.abs(np.diff(X[:k, 0])))
    assert abs(X[k, 0] - X[k - 1, 0]) < 3 * typical
    # from the swap on, the new model driven by the applied history reproduces y_d exactly
    y_new, _ = forward_axis(p_new, X[:, 0])
    np.testing.assert_allclose(y_new[k:], YD[k:, 0], atol=1e-9)
    # the naive swap (inverse states restarted from zero) is off by the order of the hysteresis width
    naive = Compensator(new)
    u = np.empty(1)
    naive.step(YD[k], u)
    excess = abs(X[k, 0] - X_old[k, 0])
    excess_naive = abs(u[0] - X_old[k, 0])
    assert excess_naive > 5 * excess


def test_saturated_output_states_follow_applied_value():
    p = random_axis(11, creep=True)
    m = ModelSet(("x",), (p,))
    YD = (4.0 * np.sin(np.arange(4000) * 2 * np.pi / 1000))[:, None]
    lo, hi = p.x0 - 1.0, p.x0 + 1.0
    X = _run(Compensator(m), YD, limits=(lo, hi))
    assert X.min() >= lo and X.max() <= hi
    assert (X == hi).any() and (X == lo).any()
    # the states stayed consistent with what was applied: the model driven by the applied voltages
    # gives y_d wherever the command was not clipped
    y, _ = forward_axis(p, X[:, 0])
    free = (X[:, 0] > lo) & (X[:, 0] < hi)
    assert free.sum() > 500
    np.testing.assert_allclose(y[free], YD[free, 0], atol=1e-9)


def test_open_loop_commit_keeps_states_tracking_for_bumpless_switch():
    p = random_axis(13)
    m = ModelSet(("x",), (p,))
    comp = Compensator(m)
    u = np.empty(1)
    applied = p.x0 + rich_input(2, 800)
    for v in applied:  # open loop: nobody calls step, the applied voltage is committed
        comp.commit(np.array([v]))
    _, st = forward_axis(p, applied)
    np.testing.assert_allclose(comp.forward_play_states()[0], st.z_h, atol=1e-12)
    np.testing.assert_allclose(comp.creep_states()[0], st.z_k.ravel(), atol=1e-12)
    y_here, _ = forward_axis(p, applied)
    comp.step(np.array([y_here[-1]]), u)  # asking for where we are gives (about) the current voltage
    assert abs(u[0] - applied[-1]) < 0.05


def test_validation_names_axis_and_condition():
    p = random_axis(1)
    bad = p.with_weights(w_h=np.concatenate(([-0.1], p.w_h[1:])))
    with pytest.raises(ModelError, match=r"axis y: H not invertible"):
        ModelSet(("x", "y"), (p, bad))
    w_s = p.w_s.copy()
    w_s[np.flatnonzero(p.r_s == 0)[0]] = 0.0
    with pytest.raises(ModelError, match="S not invertible"):
        p.with_weights(w_s=w_s).validate("x")


def test_yaml_round_trip(tmp_path):
    m = ModelSet(("x", "y"), (random_axis(1), random_axis(2)), version=7, meta={"source": "test"})
    path = tmp_path / "m.yaml"
    m.to_yaml(path)
    m2 = ModelSet.from_yaml(path)
    assert m2.version == 7 and m2.axes == ("x", "y")
    np.testing.assert_array_equal(m.to_vector(), m2.to_vector())
    m3 = ModelSet.from_vector(m, m.to_vector(), version=8)
    np.testing.assert_array_equal(m3.to_vector(), m.to_vector())
    (tmp_path / "bad.yaml").write_text("axes: {x: {hysteresis: {r: [0, 1]}}}\n")
    with pytest.raises(ModelError, match=r"bad\.yaml: axes\.x: malformed"):
        ModelSet.from_yaml(tmp_path / "bad.yaml")
