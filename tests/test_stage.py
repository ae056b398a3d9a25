"""The simulated stage (pzctl.sim.stage): equivalence, determinism, physics, effects, config, twin mode."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from pzctl.sim.calibration import PAPER_NRMSE, calibration_table, run_open_loop
from pzctl.sim.stage import Stage, StageConfig, load_stage
from pzctl.sim.stage_config import merge

from pzctl.errors import ConfigError

CFG = Path(__file__).resolve().parent.parent / "config" / "xyz200m-sim.yaml"
QUIET = {"axes": {a: {"sensor": {"noise_rms_um": 0.0, "resolution_um": 0.0}} for a in "xyz"}}


def quiet(overrides=None, ts=1 / 5000, seed=0) -> Stage:
    """The default stage without sensor noise and quantisation (for exact effect checks)."""
    return load_stage(CFG, seed=seed, ts=ts, overrides=merge(QUIET, overrides or {}))


def rich_input(stage: Stage, n: int, seed: int = 3) -> np.ndarray:
    """Sines, a step, a ramp and a little random walk on every axis, within the input range."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * stage.ts
    U = np.empty((n, stage.n_axes))
    for i in range(stage.n_axes):
        u = 1.5 * np.sin(2 * np.pi * (3 + i) * t) + 0.7 * np.sin(2 * np.pi * 0.7 * t + i)
        u[n // 3 :] += 0.8  # a step
        u += 0.02 * np.cumsum(rng.standard_normal(n)) / np.sqrt(n)
        U[:, i] = stage.u_center[i] + u
    return U


def step_all(stage: Stage, U: np.ndarray) -> np.ndarray:
    return np.array([stage.step(u) for u in U])


ALL_EFFECTS = {
    "effects": {
        "delay": {"enabled": True, "samples": 3, "output_samples": 2, "axes": ["x", "y"]},
        "rate_dependence": {"enabled": True},
        "drift": {"enabled": True},
        "resonance": {"enabled": True},
        "cross_coupling": {"enabled": True},
        "sensor_nonlinearity": {"enabled": True},
        "periodic_disturbance": {"enabled": True},
        "saturation": {"enabled": True, "slew_v_per_s": 3000.0},
    }
}


# ---- equivalence and determinism --------------------------------------------------------------------


@pytest.mark.parametrize("overrides", [None, ALL_EFFECTS], ids=["default", "all-effects"])
def test_step_equals_simulate(overrides):
    s = load_stage(CFG, seed=5, overrides=overrides)
    U = rich_input(s, 3000)
    Y_batch = s.simulate(U)
    s.reset()
    Y_step = step_all(s, U)
    # plays are bit-identical; the linear part differs by rounding only (< 1e-9 µm), which can flip
    # a quantisation step in very rare samples
    assert np.mean(Y_batch == Y_step) > 0.999
    np.testing.assert_allclose(Y_batch, Y_step, rtol=0, atol=0.0021)


def test_step_and_simulate_share_state():
    """simulate() then step() (and back) continues exactly where the other stopped."""
    s = quiet(ALL_EFFECTS)
    U = rich_input(s, 4000)
    ref = s.simulate(U)
    s.reset()
    mixed = np.vstack([s.simulate(U[:1500]), step_all(s, U[1500:2500]), s.simulate(U[2500:])])
    np.testing.assert_allclose(mixed, ref, rtol=0, atol=1e-9)


def test_chunked_simulate_matches_long_run():
    s = quiet(ts=1 / 1000)
    U = rich_input(s, 20000)  # longer than one internal chunk
    ref = s.simulate(U)
    s.reset()
    parts = np.vstack([s.simulate(U[i : i + 777]) for i in range(0, 20000, 777)])
    np.testing.assert_allclose(parts, ref, rtol=0, atol=1e-9)


def test_deterministic_given_seed():
    a = load_stage(CFG, seed=11)
    b = load_stage(CFG, seed=11)
    U = rich_input(a, 2000)
    ya = a.simulate(U)
    np.testing.assert_array_equal(ya, b.simulate(U))
    a.reset()
    np.testing.assert_array_equal(ya, a.simulate(U))  # reset() is a true reset
    c = load_stage(CFG, seed=12)
    yc = c.simulate(U)
    assert not np.array_equal(ya, yc)
    assert np.max(np.abs(ya - yc)) < 0.02  # only the sensor noise differs


def test_contract_attributes():
    s = load_stage(CFG, seed=0, ts=1 / 5000)
    assert s.axes == ("x", "y", "z")
    assert s.ts == pytest.approx(2e-4)
    np.testing.assert_array_equal(s.v_min, [0, 0, 0])
    np.testing.assert_array_equal(s.v_max, [10, 10, 10])
    np.testing.assert_array_equal(s.u_center, [5, 5, 5])
    assert s.gain_um_per_v.shape == (3,) and (s.gain_um_per_v > 10).all()
    assert isinstance(s.config, StageConfig)
    y = s.step(s.u_center)
    assert y.shape == (3,) and y.dtype == np.float64
    assert np.all(np.abs(y) < 0.01)  # 0 µm at the operating point (noise only)


# ---- physics ----------------------------------------------------------------------------------------


def test_gain_is_the_low_frequency_fit_slope_and_stroke_is_200um():
    s = quiet(ts=1 / 1000)
    t, R, _U, Y, traj = run_open_loop(s, "sinusoid_x")
    m = t >= traj.period
    slope = (R[m, 0] @ Y[m, 0]) / (R[m, 0] @ R[m, 0])
    # gain_um_per_v lies between the fitted slope of the ±2 V, 0.3 Hz loop (6 % below it) and the
    # full-stroke secant (≈ 20 µm/V, below)
    assert 0.9 < slope < 1.0
    # hysteresis loop opening at mid-range: 5-20 % of the peak-to-peak
    r, y = R[m, 0], Y[m, 0]
    up = np.flatnonzero((r[:-1] < 0) & (r[1:] >= 0))[0]
    dn = np.flatnonzero((r[:-1] > 0) & (r[1:] <= 0))[0]
    assert 0.05 < (y[dn] - y[up]) / np.ptp(y) < 0.2
    # full-stroke major loop 0..10 V ≈ 200 µm
    s.reset()
    tt = np.arange(40000) * s.ts
    tri = 5 + 5 * (2 / np.pi) * np.arcsin(np.sin(2 * np.pi * 0.05 * tt))
    Y = s.simulate(np.column_stack([tri, np.full_like(tt, 5.0), np.full_like(tt, 5.0)]))
    stroke = np.ptp(Y[tt > 20, 0])
    assert 180 < stroke < 220
    assert stroke / 10.0 > s.gain_um_per_v[0]


def test_coupling_y_on_x_is_antiphase_and_about_one_percent():
    s = quiet(ts=1 / 1000)
    t, R, _U, Y, traj = run_open_loop(s, "sinusoid_y", periods=3)
    m = t >= traj.period
    w = 2 * np.pi * 0.3
    basis = np.column_stack([np.sin(w * t[m]), np.cos(w * t[m])])

    def phasor(v):
        c = np.linalg.lstsq(basis, v - v.mean(), rcond=None)[0]
        return complex(c[0], c[1])

    py, px, pz = phasor(Y[m, 1]), phasor(Y[m, 0]), phasor(Y[m, 2])
    ratio = px / py
    assert abs(np.degrees(np.angle(ratio))) > 170  # ≈ 180°
    assert 0.007 < abs(ratio) < 0.02  # ~1 % (config: g_xy = −0.0126)
    assert abs(pz / py) < 0.006  # z weakly coupled
    # frequency dependent: much larger near the lead-lag corner than at 0.3 Hz
    s2 = quiet()
    n = 5000
    tt = np.arange(n) * s2.ts
    U = np.tile(s2.u_center, (n, 1))
    U[:, 1] += 0.05 * np.sin(2 * np.pi * 150 * tt)
    Y2 = s2.simulate(U)[n // 2 :]
    assert np.ptp(Y2[:, 0]) / np.ptp(Y2[:, 1]) > 2.5 * abs(ratio)


def test_creep_is_log_t_at_the_configured_rate_per_decade():
    s = quiet(ts=1 / 1000)
    n = 20000
    U = np.tile(s.u_center, (n, 1))
    U[:, 0] += 1.0
    y = s.simulate(U)[:, 0]
    t = (np.arange(n) + 1) * s.ts

    def at(tt):
        return y[round(tt / s.ts) - 1]

    h0 = at(0.2)  # the structural ringing (τ = 1/(ζω) ≈ 12 ms) is gone
    steps = [at(2.0) - at(0.2), at(20.0) - at(2.0)]
    gamma = s.config.axis("x").creep.per_decade
    for d in steps:
        assert d / h0 == pytest.approx(gamma, rel=0.2)
    assert steps[1] == pytest.approx(steps[0], rel=0.15)  # equal per decade: log(t)
    assert t[-1] == pytest.approx(20.0)


def test_structural_resonance_frequency_from_step_response():
    s = quiet(ts=1 / 20000)
    n = 2000
    U = np.tile(s.u_center, (n, 1))
    U[:, 0] += 0.05
    U[:, 2] += 0.05
    Y = s.simulate(U)
    for i, axis in ((0, "x"), (2, "z")):
        dyn = s.config.axis(axis).dynamics
        e = Y[:, i] - Y[-200:, i].mean()
        # zero crossings of the ringing → damped frequency
        zc = np.flatnonzero(np.signbit(e[:-1]) != np.signbit(e[1:]))[:8]
        f_d = 1.0 / (2 * np.mean(np.diff(zc)) * s.ts)
        assert f_d == pytest.approx(dyn.freq_hz * math.sqrt(1 - dyn.damping**2), rel=0.03)


def test_amplifier_rails_and_slew():
    s = quiet()
    n = 200
    U = np.tile(s.u_center, (n, 1))
    U[10:, 0] = 10.0  # a 5 V (75 V_amp) step: slew 50 V/ms → 1.5 ms = 7.5 samples
    U[10:, 1] = 12.0  # beyond the input range: the amplifier clips at its 150 V rail
    s.simulate(U)
    assert s._vprev[1] == pytest.approx(150.0)
    s.reset()
    v = []
    for u in U[:30]:
        s.step(u)
        v.append(s._vprev[0])
    dv = np.diff(v)
    assert dv.max() == pytest.approx(50e3 * s.ts)  # exactly the slew limit while slewing
    assert v[-1] == pytest.approx(150.0)


# ---- effects ----------------------------------------------------------------------------------------


def _const_run(stage, n, du=(0.0, 0.0, 0.0)):
    U = np.tile(stage.u_center + np.asarray(du), (n, 1))
    return stage.simulate(U)


def test_effect_delay_shifts_input_and_output():
    base = quiet()
    U = rich_input(base, 1000)
    y0 = base.simulate(U)
    d = quiet({"effects": {"delay": {"enabled": True, "samples": 3, "output_samples": 0}}})
    y3 = d.simulate(U)
    np.testing.assert_allclose(y3[3:], y0[:-3], atol=1e-9)
    np.testing.assert_allclose(y3[:3], 0.0, atol=1e-12)
    o = quiet({"effects": {"delay": {"enabled": True, "samples": 0, "output_samples": 2, "axes": ["y"]}}})
    y2 = o.simulate(U)
    np.testing.assert_allclose(y2[2:, 1], y0[:-2, 1], atol=1e-9)
    np.testing.assert_allclose(y2[:, 0], y0[:, 0], atol=1e-12)  # only on the listed axis


def _loop_opening(stage, freq, periods=2):
    n = round((periods + 1) / freq / stage.ts)
    t = np.arange(n) * stage.ts
    U = np.tile(stage.u_center, (n, 1))
    U[:, 0] += 2.0 * np.sin(2 * np.pi * freq * t)
    y = stage.simulate(U)[:, 0]
    m = t >= 1 / freq
    r = np.sin(2 * np.pi * freq * t[m])
    up = np.flatnonzero((r[:-1] < 0) & (r[1:] >= 0))[0]
    dn = np.flatnonzero((r[:-1] > 0) & (r[1:] <= 0))[0]
    return y[m][dn] - y[m][up]


def test_effect_rate_dependence_widens_fast_loops_only():
    base, rd = quiet(ts=1 / 2000), quiet({"effects": {"rate_dependence": {"enabled": True}}}, ts=1 / 2000)
    assert _loop_opening(rd, 0.05) / _loop_opening(base, 0.05) < 1.05
    assert _loop_opening(rd, 2.0) / _loop_opening(base, 2.0) > 1.2


def test_effect_drift():
    base = quiet(ts=1 / 500)
    dr = quiet({"effects": {"drift": {"enabled": True, "axes": ["x"]}}}, ts=1 / 500)
    n = 5000
    diff = _const_run(dr, n) - _const_run(base, n)
    t = np.arange(n) * dr.ts
    cfg = dr.config.effects.drift
    expected = cfg.rate_um_per_s * t + cfg.exp_amplitude_um * (1 - np.exp(-t / cfg.tau_s))
    np.testing.assert_allclose(diff[:, 0], expected, atol=1e-9)
    np.testing.assert_allclose(diff[:, 1:], 0.0, atol=1e-12)


def test_effect_extra_resonance_appears_in_the_spectrum():
    def spectrum(stage):
        n = 8192
        U = np.tile(stage.u_center, (n, 1))
        U[1:, 0] += 0.02  # step → broadband
        y = np.diff(stage.simulate(U)[:, 0])
        f = np.fft.rfftfreq(y.size, stage.ts)
        return f, np.abs(np.fft.rfft(y))

    f, a0 = spectrum(quiet())
    _, a1 = spectrum(quiet({"effects": {"resonance": {"enabled": True, "freq_hz": 120.0, "damping": 0.02}}}))
    band = (f > 60) & (f < 200)
    f_peak = f[band][np.argmax(a1[band] / a0[band])]
    assert f_peak == pytest.approx(120.0, rel=0.05)
    k = np.argmin(np.abs(f - 120))
    assert a1[k] > 5 * a0[k]


def test_effect_nonlinear_cross_coupling():
    base = quiet()
    cc = quiet({"effects": {"cross_coupling": {"enabled": True, "coefficients_per_um": {"xy": 3.0e-4, "yx": 0.0}}}})
    yb = _const_run(base, 3000, (0, 1.5, 0))
    yc = _const_run(cc, 3000, (0, 1.5, 0))
    np.testing.assert_allclose(yc[:, 0] - yb[:, 0], 3.0e-4 * yb[:, 1] ** 2, atol=1e-9)
    assert (yc[-1, 0] - yb[-1, 0]) > 0.1  # ≈ 0.3 µm at y ≈ 30 µm
    np.testing.assert_allclose(yc[:, 1], yb[:, 1], atol=1e-12)


def test_effect_sensor_nonlinearity():
    base = quiet()
    sn = quiet({"effects": {"sensor_nonlinearity": {"enabled": True}}})
    p = _const_run(base, 2000, (2.0, -2.0, 0))
    y = _const_run(sn, 2000, (2.0, -2.0, 0))
    c = sn.config.effects.sensor_nonlinearity
    np.testing.assert_allclose(y, p + c.quadratic * p**2 / c.range_um + c.cubic * p**3 / c.range_um**2,
                               atol=1e-9)


def test_effect_periodic_disturbance():
    base = quiet()
    hum = quiet({"effects": {"periodic_disturbance": {"enabled": True, "amplitude_um": 0.02}}})
    d = _const_run(hum, 1000) - _const_run(base, 1000)
    t = np.arange(1000) * hum.ts
    np.testing.assert_allclose(d, 0.02 * np.sin(2 * np.pi * 50 * t)[:, None] * np.ones(3), atol=1e-12)


def test_effect_saturation_rails_and_slew():
    base = quiet()
    sat = quiet({"effects": {"saturation": {"enabled": True, "axes": ["x"]}}})
    # rails: 10 V input would be 150 V_amp; limited to 120 V_amp = the 8 V input position
    y_sat = _const_run(sat, 500, (5.0, 0, 0))
    y_8v = _const_run(base, 500, (3.0, 0, 0))
    assert y_sat[-1, 0] == pytest.approx(y_8v[-1, 0], rel=2e-3)  # (creep: the slower rise is later)
    assert sat._vprev[0] == pytest.approx(120.0)
    # slew: a 30 V_amp step at 2000 V/s needs 15 ms
    sat.reset()
    base.reset()
    ys = _const_run(sat, 1000, (2.0, 0, 0))
    yb = _const_run(base, 1000, (2.0, 0, 0))
    k = int(0.005 / sat.ts)
    assert ys[k, 0] < 0.5 * yb[k, 0]
    assert ys[-1, 0] == pytest.approx(yb[-1, 0], rel=0.01)  # same end point once the ringing is gone


def test_effects_off_by_default():
    s = load_stage(CFG)
    assert not any(getattr(s.config.effects, f).enabled for f in (
        "delay", "rate_dependence", "drift", "resonance", "cross_coupling", "sensor_nonlinearity",
        "periodic_disturbance", "saturation"))


# ---- configuration ----------------------------------------------------------------------------------


def test_yaml_round_trip(tmp_path):
    s = load_stage(CFG, overrides=ALL_EFFECTS)
    text = s.config.to_yaml()
    again = StageConfig.from_dict(yaml.safe_load(text))
    assert again.to_dict() == s.config.to_dict()
    p = tmp_path / "stage.yaml"
    s.config.to_yaml(p)
    s2 = load_stage(p, seed=0)
    U = rich_input(s, 500)
    s.reset(0)
    np.testing.assert_array_equal(s.simulate(U), s2.simulate(U))


def test_overrides_merge():
    s = load_stage(CFG, overrides={"effects": {"delay": {"enabled": True, "samples": 3}}})
    assert s.config.effects.delay.enabled and s.config.effects.delay.samples == 3
    assert s.config.axis("x").hysteresis.width == pytest.approx(0.355)  # rest untouched


@pytest.mark.parametrize(
    ("overrides", "path"),
    [
        ({"axes": {"x": {"hysteresis": {"width": 1.5}}}}, "axes.x.hysteresis.width"),
        ({"axes": {"y": {"hysteresis": {"width": "wide"}}}}, "axes.y.hysteresis.width"),
        ({"axes": {"x": {"hysteresis": {"kind": "bouc-wen"}}}}, "axes.x.hysteresis.kind"),
        ({"axes": {"x": {"dynamics": {"freq_hz": -3}}}}, "axes.x.dynamics.freq_hz"),
        ({"axes": {"z": {"amplifier": {"u_center_v": 11}}}}, "axes.z.amplifier.u_center_v"),
        ({"axes": {"x": {"creep": {"per_decad": 0.01}}}}, "axes.x.creep.per_decad"),
        ({"effects": {"delay": {"samples": -1}}}, "effects.delay.samples"),
        ({"effects": {"drift": {"enabled": "yes"}}}, "effects.drift.enabled"),
        ({"effects": {"resonance": {"axes": ["q"]}}}, "effects.resonance.axes"),
        ({"effects": {"wobble": {}}}, "effects.wobble"),
        ({"coupling": {"gains": {"xx": 0.1}}}, "coupling.gains.xx"),
        ({"axes": {"x": {"hysteresis": {"kind": "twin"}}}}, "axes.x.hysteresis.mpi"),
    ],
)
def test_bad_values_raise_config_error_with_key_path(overrides, path):
    with pytest.raises(ConfigError) as exc:
        load_stage(CFG, overrides=overrides)
    assert exc.value.path == path
    assert path in str(exc.value)


def test_bad_yaml_file_names_the_file(tmp_path):
    raw = yaml.safe_load(CFG.read_text())
    raw["axes"]["x"]["hysteresis"]["width"] = -0.2
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(raw))
    with pytest.raises(ConfigError) as exc:
        load_stage(p)
    line = next(i for i, ln in enumerate(p.read_text().splitlines(), 1) if "width: -0.2" in ln)
    assert exc.value.path == "axes.x.hysteresis.width" and exc.value.where == f"{p}:{line}"  # file and line


def test_resonance_above_nyquist_rejected():
    with pytest.raises(ConfigError) as exc:
        load_stage(CFG, ts=1 / 200, overrides={"effects": {"resonance": {"enabled": True, "freq_hz": 120}}})
    assert exc.value.path == "effects.resonance.freq_hz"


# ---- twin mode --------------------------------------------------------------------------------------

TWIN_MPI = {
    "r_h": [0.0, 0.5, 1.0, 1.5, 2.0],
    "w_h": [10.0, 2.0, 1.5, 1.0, 0.5],
    "r_s": [-20.0, 0.0, 20.0],
    "w_s": [0.05, 1.0, 0.1],
    "r_k": [0.0, 0.2],
    "lam": [10.0, 1.0, 0.1],
    "w_k": [[0.2, 0.2, 0.2], [0.1, 0.1, 0.1]],
    "offset": 0.0,
}


def twin_stage(ts=1 / 2000, **kw) -> Stage:
    over = {"axes": {a: {"hysteresis": {"kind": "twin", "mpi": TWIN_MPI}} for a in "xy"}}
    return load_stage(CFG, ts=ts, overrides=merge(merge(QUIET, over), kw))


def test_twin_mode_runs_and_matches_the_mpi_model():
    from pzctl.mpi.model import forward_axis

    s = twin_stage(coupling={"gains": {"xy": 0.0, "yx": 0.0, "xz": 0.0, "yz": 0.0, "zx": 0.0, "zy": 0.0}})
    n = 6000
    t = np.arange(n) * s.ts
    U = np.tile(s.u_center, (n, 1))
    U[:, 0] += 2.0 * np.sin(2 * np.pi * 0.5 * t)
    Y = s.simulate(U)
    p = s.config.axis("x").hysteresis.mpi.axis_params(s.ts, 5.0)
    y_model, _ = forward_axis(p, U[:, 0], apply_delay=False)
    # only the structural mode (DC gain 1, ~ms lag) separates the twin from its mPI model
    assert np.max(np.abs(Y[:, 0] - y_model)) < 0.01 * np.ptp(y_model)
    # step/simulate equivalence in twin mode, mixed with a rich z axis
    s.reset()
    Y_step = step_all(s, U[:1500])
    np.testing.assert_allclose(Y_step, Y[:1500], rtol=0, atol=1e-8)


def test_twin_mode_keeps_coupling():
    s = twin_stage()
    n = 4000
    t = np.arange(n) * s.ts
    U = np.tile(s.u_center, (n, 1))
    U[:, 1] += 2.0 * np.sin(2 * np.pi * 0.5 * t)
    Y = s.simulate(U)
    c = np.corrcoef(Y[n // 2 :, 0], Y[n // 2 :, 1])[0, 1]
    assert c < -0.9  # x follows y with opposite sign


# ---- speed ------------------------------------------------------------------------------------------


def test_batch_and_step_agree_on_a_long_input():
    """(Speed is a benchmark figure, not a unit-test assertion: docs/sim-stage.md "Speed" quotes it with the
    machine's load; a timed assertion here failed on the shared 2-core machine at load 10.)"""
    s = load_stage(CFG, ts=1 / 5000)
    U = rich_input(s, 3000)
    Yb = s.simulate(U)
    s.reset()
    Ys = np.array([s.step(u) for u in U])
    assert np.allclose(Yb, Ys, atol=1e-9)


# ---- calibration against Table 1 --------------------------------------------------------------------


def test_uncompensated_nrmse_within_25_percent_of_table1():
    """All ten rows within ±25 % of the paper (1 kHz: rate-independent to < 0.5 %, see docs)."""
    s = load_stage(CFG, seed=0, ts=1 / 1000)
    rows = calibration_table(s)
    assert len(rows) == len(PAPER_NRMSE) == 10
    bad = [(r["trajectory"], r["axis"], round(r["nrmse"], 4), r["paper"]) for r in rows
           if not 0.75 <= r["ratio"] <= 1.25]
    assert not bad, bad
    for r in rows:
        if r["trajectory"].startswith("sinusoid"):
            assert 0.3 < r["crosstalk_pp_um"] < 2.0  # the still axis moves ~1 µm p-p


def test_twin_from_an_identified_model_set():
    from pzctl.sim.stage import twin_overrides

    from pzctl.mpi.params import AxisParams, ModelSet

    p = StageConfig.from_dict(
        {"axes": {"x": {"hysteresis": {"kind": "twin", "mpi": TWIN_MPI}}}}
    ).axis("x").hysteresis.mpi.axis_params(1e-3, 5.0)
    ms = ModelSet(("x", "y"), (p, AxisParams(**{**p.__dict__, "offset": 0.5})))
    over = twin_overrides(ms, coupling={"xy": -0.01, "yx": -0.01}, dynamics={"x": {"freq_hz": 250.0}})
    s = load_stage(CFG, ts=1e-3, overrides=merge(QUIET, over))
    assert s.config.axis("x").hysteresis.kind == "twin" and s.config.axis("z").hysteresis.kind == "preisach"
    assert s.config.axis("x").dynamics.freq_hz == 250.0
    y = s.simulate(np.tile(s.u_center, (200, 1)))
    assert y[-1, 1] == pytest.approx(0.5 * 1.0, abs=0.02)  # the y model's offset, through S (w_s0 = 1)


def test_step_into_out_and_empty_simulate():
    s = load_stage(CFG, seed=2)
    ref = load_stage(CFG, seed=2)
    out = np.empty(3)
    U = rich_input(s, 50)
    for u in U:
        r = s.step(u, out)
        assert r is out
        np.testing.assert_array_equal(out, ref.step(u))
    assert s.simulate(np.empty((0, 3))).shape == (0, 3)
    with pytest.raises(ValueError):
        s.simulate(np.zeros((10, 2)))


def test_clamp_scan_equals_the_sequential_play_loop():
    from hypothesis import given, settings
    from hypothesis import strategies as st
    from pzctl.sim.hysteresis import clamp_scan

    @settings(max_examples=40, deadline=None)
    @given(n=st.integers(1, 300), m=st.integers(1, 5), seed=st.integers(0, 10_000),
           block=st.one_of(st.none(), st.integers(1, 40)))
    def check(n, m, seed, block):
        rng = np.random.default_rng(seed)
        x = np.cumsum(rng.standard_normal((n, m)), axis=0)
        r = rng.uniform(0, 2, (n, m)) * (rng.random((n, m)) < 0.9)  # time-varying, some zero
        lo, hi = x - r, x + r
        z0 = rng.standard_normal(m)
        Z = clamp_scan(lo, hi, z0, block=block)
        z = z0.copy()
        for k in range(n):
            z = np.clip(z, lo[k], hi[k])
            np.testing.assert_array_equal(Z[k], z)  # bit for bit

    check()


def test_sensor_quantisation_per_axis():
    s = load_stage(CFG, overrides={"axes": {"z": {"sensor": {"resolution_um": 0.0}}}})
    U = rich_input(s, 400)
    Y = s.simulate(U)
    lsb = 0.002
    np.testing.assert_allclose(Y[:, :2] / lsb, np.rint(Y[:, :2] / lsb), atol=1e-6)  # on the 2 nm grid
    assert np.mean(np.abs(Y[:, 2] / lsb - np.rint(Y[:, 2] / lsb)) > 1e-3) > 0.5  # z is not
    s.reset()
    np.testing.assert_allclose(step_all(s, U), Y, atol=1e-9)


def test_twin_overrides_refuse_a_model_with_an_output_centre():
    """A model from `pzctl fit` carries y0; the twin cannot represent it, so it must not be dropped silently."""
    import numpy as np
    import pytest
    from pzctl.sim.stage import twin_overrides

    from pzctl.errors import ConfigError
    from pzctl.mpi import AxisParams, ModelSet

    p = AxisParams([0.0, 0.5], [1.0, 0.2], [0.0], [20.0], [0.0], [1.0], [[0.0]], ts=1e-3, x0=5.0, y0=3.0)
    with pytest.raises(ConfigError, match=r"model\.axes\.x\.y0"):
        twin_overrides(ModelSet(("x",), (p,)))
    ok = twin_overrides(ModelSet(("x",), (p.with_weights(y0=0.0),)))
    assert ok["axes"]["x"]["hysteresis"]["kind"] == "twin"
    assert np.isclose(ok["axes"]["x"]["hysteresis"]["mpi"]["x0"], 5.0)


@pytest.mark.parametrize("seed", [3, 17, 2024])
def test_preisach_inverse_is_exact_from_any_state(seed):
    """PreisachBank.inverse (the oracle of issue 10's decomposition): from a state left by a random input
    history, the x it returns makes the next play step give the asked output, in the compiled and the
    numpy path alike; a target beyond the reachable range gives the range's end."""
    from pzctl.sim.hysteresis import PreisachBank

    rng = np.random.default_rng(seed)
    cfg = load_stage(ts=1e-3).config
    bank = PreisachBank([a.hysteresis for a in cfg.axes])
    bank.batch(np.cumsum(rng.normal(0, 4.0, (3000, 3)), axis=0).clip(-90, 70), None)
    lo, hi = np.full(3, -95.0), np.full(3, 75.0)
    for _ in range(20):
        h = rng.uniform(-60, 60, 3)
        x = bank.inverse(h, lo, hi)
        np.testing.assert_allclose(x, bank._inverse_np(h, lo, hi), atol=1e-9)
        z0 = bank.z.copy()
        out = np.empty(3)
        bank.step(x, None, out)
        np.testing.assert_allclose(out, h, atol=1e-9)
        bank.z[:] = z0  # inverse() itself did not move the state
    x = bank.inverse(np.array([1e4, -1e4, 0.0]), lo, hi)
    assert x[0] == hi[0] and x[1] == lo[1]


def test_ideal_input_tracks_to_the_dynamics_left():
    """Stage.ideal_input inverts hysteresis + creep: on a stage without coupling and sensor noise, a ±2 V
    0.3 Hz circle is tracked to what the structural mode leaves (half a sample of ZOH lag ≈ 0.012 µm rms),
    ~400× better than the static inverse of the uncompensated column."""
    ov = {"coupling": {"gains": {"xy": 0.0, "yx": 0.0, "xz": 0.0, "yz": 0.0, "zx": 0.0, "zy": 0.0}},
          "axes": {a: {"sensor": {"noise_rms_um": 0.0, "resolution_um": 0.0}} for a in "xyz"}}
    st = load_stage(ts=1 / 2000, overrides=ov)
    t = np.arange(8000) / 2000
    R = np.stack([37.56 * np.sin(2 * np.pi * 0.3 * t), 37.56 * np.cos(2 * np.pi * 0.3 * t), 0 * t], 1)
    Y = np.array([st.step(st.ideal_input(r)) for r in R])
    static = load_stage(ts=1 / 2000, overrides=ov)
    Ys = np.array([static.step(static.static_input(r)) for r in R])
    e, es = (R - Y)[4000:, :2], (R - Ys)[4000:, :2]
    assert float(np.sqrt(np.mean(e ** 2))) < 0.02
    assert float(np.sqrt(np.mean(es ** 2))) > 100 * float(np.sqrt(np.mean(e ** 2)))
