"""The strain-gauge servo (pzctl.control.servo) and its modes in the one control law (issue 16): the
discretisation against scipy.signal, anti-windup, bumpless switching, the stability check, the tuning rule
on a random plant family, tracking on the simulated stage, and the table's --modes/--speeds options."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.signal as sig
import yaml
from law_helpers import LinComp, axis

from pzctl.cli import main
from pzctl.control import servo as sv
from pzctl.control.decoupler import plant_ss
from pzctl.control.law import RUN, ControlLaw, Mode
from pzctl.control.lti import LTIFilter
from pzctl.control.lti_fit import TF
from pzctl.errors import ConfigError, ModelError

ROOT = Path(__file__).resolve().parents[1]
TS = 5e-4  # 2 kHz, the experiments' rate
#: a random seed drawn for this run beside the fixed ones (printed in every assertion that uses it)
DRAWN = int(np.random.SeedSequence().entropy % 2**31)


def mode_tf(k=1.0, f_m=330.0, zeta=0.04, delay=2.3e-4, f_z=None, f_p=None) -> TF:
    """A compensated-stage-like model: k · (1 + s/ω_z)/(1 + s/ω_p) · ω_m²/(s² + 2ζω_m s + ω_m²) · e^{−sT}."""
    wm = 2 * np.pi * f_m
    num = np.array([1.0]) if f_z is None else np.array([1.0, 1 / (2 * np.pi * f_z)])
    den2 = np.array([1.0, 2 * zeta / wm, 1 / wm**2])
    den = den2 if f_p is None else np.polymul(den2[::-1], [1 / (2 * np.pi * f_p), 1.0])[::-1]
    return TF(k, num, den, delay, "test")


def random_params(rng) -> sv.AxisServo:
    return sv.AxisServo(kp=float(rng.uniform(0, 1)), ki=float(rng.uniform(50, 2000)), kd=float(rng.uniform(0, 1e-4)),
                        tau_d=float(rng.uniform(2e-4, 2e-3)), notch_hz=float(rng.uniform(50, 900)),
                        zeta_z=float(rng.uniform(0.01, 0.1)), zeta_p=float(rng.uniform(0.3, 0.9)))


# ---- discretisation against scipy.signal ----------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, DRAWN])
def test_discrete_controller_matches_scipy_signal(seed):
    rng = np.random.default_rng(seed)
    p = random_params(rng)
    fs = 1 / TS
    # the notch: scipy's bilinear transform of N(s) with ω_n pre-warped (scipy.signal convention)
    wn = 2 * np.pi * p.notch_hz
    wp = 2 * fs * np.tan(wn / (2 * fs))
    bn, an = sig.bilinear([1, 2 * p.zeta_z * wp, wp**2], [1, 2 * p.zeta_p * wp, wp**2], fs=fs)
    b, a = sv.notch_biquad(p, TS)
    assert np.allclose(b, bn / an[0]) and np.allclose(a, an / an[0]), seed
    # centred exactly: |N(e^{jω_n T})| = ζ_z/ζ_p, and unit gain at DC
    _, h = sig.freqz(b, a, worN=[p.notch_hz, 1e-6], fs=fs)
    assert abs(h[0]) == pytest.approx(p.zeta_z / p.zeta_p, rel=1e-6) and abs(h[1]) == pytest.approx(1.0, abs=1e-9)
    # PI + filtered D: scipy's Tustin ('bilinear') of K_p + K_i/s + K_d s/(1 + τ s)
    num_c = np.polyadd(np.polymul([p.kp, p.ki], [p.tau_d, 1.0]), np.polymul([p.kd, 0.0], [1.0, 0.0]))
    den_c = np.polymul([1.0, 0.0], [p.tau_d, 1.0])
    bd, ad, _ = sig.cont2discrete((num_c, den_c), TS, method="bilinear")
    bp, ap = sv.pid_dtf(p, TS)
    f = np.geomspace(0.1, 0.49 * fs, 200)
    _, h_ref = sig.freqz(np.ravel(bd), ad, worN=f, fs=fs)
    _, h_pid = sig.freqz(bp, ap, worN=f, fs=fs)
    assert np.allclose(h_pid, h_ref, rtol=1e-8), seed
    # the whole controller's response against scipy's, and the per-tick implementation's impulse response
    _, h_all = sig.freqz(*sv.controller_dtf(p, TS), worN=f, fs=fs)
    assert np.allclose(sv.controller_freqresp(p, TS, f), h_ref * sig.freqz(b, a, worN=f, fs=fs)[1], rtol=1e-8)
    assert np.allclose(h_all, sv.controller_freqresp(p, TS, f), rtol=1e-8)
    des = sv.ServoDesign(("x",), (p,), (None,), TS)
    s = sv.Servo(des, TS, check=False)
    x = rng.normal(size=400)
    out = np.zeros(1)
    got = np.empty_like(x)
    for k, e in enumerate(x):
        s.output(np.array([e]), np.zeros(1), out)
        s.commit(out, out)  # nothing clipped: always integrates
        got[k] = out[0]
    ref = sig.lfilter(*sv.controller_dtf(p, TS), x)
    assert np.allclose(got, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max()), seed


# ---- the tuning rule on a random identified-plant family -----------------------------------------------------


def _independent_margins(p: sv.AxisServo, g: TF, ts: float):
    """PM/GM computed here from scipy.signal alone (dense grid), not by pzctl's margin code."""
    fs = 1 / ts
    f = np.geomspace(0.01, 0.4999 * fs, 40000)
    wn = 2 * np.pi * p.notch_hz
    wp = 2 * fs * np.tan(wn / (2 * fs))
    bn, an = sig.bilinear([1, 2 * p.zeta_z * wp, wp**2], [1, 2 * p.zeta_p * wp, wp**2], fs=fs)
    bi, ai, _ = sig.cont2discrete(([p.kp, p.ki], [1.0, 0.0]), ts, method="bilinear")
    C = sig.freqz(bn, an, worN=f, fs=fs)[1] * sig.freqz(np.ravel(bi), ai, worN=f, fs=fs)[1]
    s = 2j * np.pi * f
    G = g.k * np.polyval(g.num[::-1], s) / np.polyval(g.den[::-1], s) * np.exp(-s * g.delay)
    L = C * G
    mag, ph = np.abs(L), np.degrees(np.unwrap(np.angle(L)))
    i = np.flatnonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    pm = 180 + ((ph[i] + 360) % 360 - 360)
    k = np.floor((ph + 180) / 360)
    cross = np.flatnonzero(k[:-1] != k[1:])
    gm_db = -20 * np.log10(mag[cross].max()) if cross.size else np.inf
    return pm, gm_db


@pytest.mark.filterwarnings("ignore:Badly conditioned filter coefficients")
@pytest.mark.parametrize("seed", [0, 1, 2, DRAWN])
def test_tuning_rule_meets_its_margins_on_a_random_plant_family(seed):
    rng = np.random.default_rng(seed)
    f_m = float(rng.uniform(200, 800))
    g = mode_tf(k=float(rng.uniform(0.8, 1.2)), f_m=f_m, zeta=float(rng.uniform(0.01, 0.1)),
                delay=float(rng.uniform(1e-4, 6e-4)), f_z=float(rng.uniform(20, 200)), f_p=float(rng.uniform(20, 200)))
    p, rec = sv.tune(g, TS)
    msg = f"seed {seed}: {g.describe()} → {p}, {rec}"
    # the notch sits on the plant's mode, its zeros on the mode's damping
    assert p.notch_hz == pytest.approx(f_m, rel=1e-6), msg
    pm, gm = _independent_margins(p, g, TS)
    assert pm >= sv.PM_MIN_DEG - 0.5 and gm >= sv.GM_MIN_DB - 0.1, (pm, gm, msg)
    assert rec["closed_loop_max_abs_pole"] < 1.0
    # as high as the margins allow: 30 % more integral gain breaks one of them (or the loop)
    q = replace(p, kp=1.3 * p.kp, ki=1.3 * p.ki)
    m2 = sv.margins(q, g, TS)
    assert (m2["phase_margin_deg"] < sv.PM_MIN_DEG or m2["gain_margin_db"] < sv.GM_MIN_DB
            or m2["closed_loop_max_abs_pole"] >= 1.0), msg
    # the closed loop, simulated on the discretised plant with scipy (no pzctl code): a step settles
    P = plant_ss([[g]], TS)
    bc, ac = sv.controller_dtf(p, TS)
    A, B, C = P.A, P.B, P.C
    x = np.zeros(A.shape[0])
    zi = np.zeros(max(len(ac), len(bc)) - 1)
    y = np.zeros(4000)
    for k in range(4000):
        y[k] = (C @ x).item()  # the model has no feedthrough
        v, zi = sig.lfilter(bc, ac, [1.0 - y[k]], zi=zi)
        x = A @ x + B[:, 0] * v[0]
    assert abs(y[-500:] - 1).max() < 1e-3 and np.abs(y).max() < 2.0, msg


def test_rule_refuses_a_plant_it_cannot_serve():
    with pytest.raises(ModelError, match="not positive"):
        sv.tune(mode_tf(k=-1.0), TS, where="servo axis x")
    # margins no PI gain can give (89.9° and 60 dB on a 20-sample loop delay)
    with pytest.raises(ModelError, match="no PI gain"):
        sv.tune(mode_tf(delay=0.01), TS, pm_min_deg=89.9, gm_min_db=60.0)


# ---- per tick, in the law ---------------------------------------------------------------------------------------


def Ax(**changes):  # the shared axis, its safe output at mid-range (5 V)
    return axis(**{"safe_v": 5.0, **changes})


class Const:
    def __init__(self, v):
        self.v = v

    def value(self, t, out):
        out[:] = self.v(t) if callable(self.v) else self.v


class Plant:
    """The servo's design model as the stage: y = G·(gain·(u − u_center)) + d, y read one tick late."""

    def __init__(self, g: TF, n: int, d: float = 0.0):
        self.f = [LTIFilter(plant_ss([[g]], TS)) for _ in range(n)]
        self.y = np.zeros(n)
        self.d = d
        self.o = np.zeros(1)

    def __call__(self, u):
        for i, f in enumerate(self.f):
            f.step(np.array([20.0 * (u[i] - 5.0)]), self.o)
            self.y[i] = self.o[0] + self.d
        return self.y


def shipped_servo(n=3) -> sv.Servo:
    return sv.load_servo(ROOT / "config" / "servo-xyz200m.yaml", ("x", "y", "z")[:n], TS)


def test_servo_modes_allocate_nothing_per_tick():
    import tracemalloc

    lw = ControlLaw([Ax()] * 3, TS, LinComp(record=False), None, Mode.COMPSERVO, 0.01, servo=shipped_servo())
    lw.set_reference(Const(lambda t: 10 * np.sin(t)), 0.0)
    y = np.full(3, 0.3)
    for k in range(20):
        lw.step(k * TS, y, True, RUN)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(3000):
        lw.step(k * TS, y, k % 7 != 0, RUN)
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    assert sum(s.size_diff for s in after.compare_to(before, "filename") if s.size_diff > 0) < 4096


class WindingServo(sv.Servo):
    """The same servo without anti-windup (always integrates): the comparison the anti-windup must beat."""

    def commit(self, u_want, u, integrate=True):
        if integrate:
            self.xi += 2 * self.inc


def _saturating_run(cls, v_max: float):
    """The servo holds 60 µm against a −15 µm offset (its integrator learns it), then 95 µm for 1 s (needs
    10.5 V: beyond v_max = 10 V), then 60 µm again. Ramps of 50 ms (smooth enough not to ring the 330 Hz
    mode: what overshoots is the servo, not the plant)."""
    g = mode_tf()
    s = sv.load_servo(ROOT / "config" / "servo-xyz200m.yaml", ("x",), TS)
    servo = cls(s.design, TS)
    lw = ControlLaw([Ax(v_max=v_max)], TS, LinComp(record=False), None, Mode.SERVO, 0.01, servo=servo)
    plant = Plant(g, 1, d=-15.0)

    def ref(t):
        up = min(1.0, max(0.0, (t - 0.5) / 0.05))
        down = min(1.0, max(0.0, (t - 1.5) / 0.05))
        return 60.0 + 35.0 * (up - down)

    lw.set_reference(Const(ref), 0.0)
    y = np.zeros(1)
    Y, XI, U = [], [], []
    for k in range(int(2.5 / TS)):
        lw.step(k * TS, y, True, RUN)
        U.append(lw.u[0])
        XI.append(servo.xi[0])
        y = plant(lw.u).copy()
        Y.append(y[0])
    return map(np.array, (Y, XI, U))


@pytest.mark.parametrize("cls", [sv.Servo, WindingServo])
def test_anti_windup_bounds_the_integrator_and_recovers_without_overshoot(cls):
    """Saturated for 1 s, the integrator stays bounded and the way back overshoots no more than the same
    servo's on a stage with room (v_max 12 V, never saturated) + 0.2 µm; without anti-windup it winds up
    and overshoots by tens of µm."""
    Y, XI, U = _saturating_run(cls, 10.0)
    Y0, _, U0 = _saturating_run(cls, 12.0)
    learned = XI[int(0.49 / TS)]
    assert learned == pytest.approx(15.0, abs=0.1)  # the offset, integrated while reachable
    sat = slice(int(0.7 / TS), int(1.5 / TS))
    assert (U[sat] == 10.0).all()  # saturated here
    assert U0[int(0.4 / TS):].max() < 12.0  # never there (after the start from 0 µm)
    back = slice(int(1.55 / TS), None)  # the reference is back at 60 µm from here on
    overshoot, overshoot0 = 60.0 - Y[back].min(), 60.0 - Y0[back].min()  # below 60 µm on the way down
    if cls is sv.Servo:
        assert XI[sat].max() - learned < 1.0  # bounded: it kept what it had when the output saturated
        assert overshoot < overshoot0 + 0.2, (overshoot, overshoot0)
        assert abs(Y[-200:] - 60.0).max() < 0.05
    else:
        assert XI[sat].max() - learned > 100.0  # winds up by ~ki·10 µm·0.8 s
        assert overshoot > overshoot0 + 5.0, (overshoot, overshoot0)


def test_bumpless_switch_on_and_off():
    """Switching open → servo → open: no output jump beyond the ramp's share of the servo output per tick."""
    g = mode_tf()
    servo = shipped_servo(1)
    lw = ControlLaw([Ax()], TS, LinComp(record=False), None, Mode.OPEN, 0.05, servo=servo)
    plant = Plant(g, 1, d=3.0)  # a 3 µm offset the open loop leaves
    lw.set_reference(Const(lambda t: 20 * np.sin(2 * np.pi * 0.3 * t)), 0.0)
    y = np.zeros(1)
    U, Y = [], []
    for k in range(4000):
        if k == 1000:
            lw.set_mode(Mode.SERVO)
        if k == 3000:
            lw.set_mode(Mode.OPEN)
        lw.step(k * TS, y, True, RUN)
        U.append(lw.u[0])
        y = plant(lw.u).copy()
        Y.append(y[0])
    du = np.abs(np.diff(U))
    base = du[900:1000].max()  # the reference's own motion per tick
    ramp = 1.0 / (0.05 / TS)
    # the servo's output is at most the 3 µm offset (+ tracking residue): per tick ≤ its ramp share in volts
    assert du[1000:1200].max() <= base + ramp * 4.0 / 20.0 + 0.02, du[1000:1200].max()
    assert du[3000:3200].max() <= base + ramp * 4.0 / 20.0 + 0.02, du[3000:3200].max()
    assert lw.w_servo == 0.0 and abs(np.mean(np.array(Y[2500:3000]) - 20 * np.sin(2 * np.pi * 0.3 * np.arange(
        2500, 3000) * TS))) < 0.1  # in servo mode the offset is gone
    # switched on instantly (no ramp) the first tick would jump by the whole proportional + integral term
    lw2 = ControlLaw([Ax()], TS, LinComp(record=False), None, Mode.SERVO, 0.0, servo=shipped_servo(1))
    assert lw2.w_servo == 1.0


def test_a_servo_mode_needs_a_servo_and_an_unstable_file_is_refused(tmp_path, capsys):
    lw = ControlLaw([Ax()], TS, LinComp(record=False), None, Mode.COMP, 0.01)
    for m in (Mode.SERVO, Mode.COMPSERVO):
        with pytest.raises(ValueError, match="needs a servo"):
            lw.set_mode(m)
    d = yaml.safe_load((ROOT / "config" / "servo-xyz200m.yaml").read_text())
    d["axes"]["y"]["ki"] = 40000.0  # 40× the rule's: beyond the delay's limit
    bad = tmp_path / "servo-bad.yaml"
    bad.write_text(yaml.safe_dump(d))
    with pytest.raises(ModelError, match=r"servo axis y: closed loop unstable"):
        sv.load_servo(bad, ("x", "y", "z"), TS)
    cfg = tmp_path / "c.yaml"
    cfg.write_text((ROOT / "config" / "pzctl-sim.yaml").read_text()
                   .replace("servo: servo-xyz200m.yaml", f"servo: {bad}")
                   .replace("decoupler: decoupler-xyz200m.yaml",
                            f"decoupler: {ROOT / 'config' / 'decoupler-xyz200m.yaml'}")
                   .replace("stage_config: xyz200m-sim.yaml", f"stage_config: {ROOT / 'config' / 'xyz200m-sim.yaml'}"))
    assert main(["config", "check", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert "servo axis y" in err and "unstable" in err
    # hostile files: wrong format, a negative gain, a FIFO
    d2 = dict(d, format="nope")
    (tmp_path / "f.yaml").write_text(yaml.safe_dump(d2))
    with pytest.raises(ConfigError, match="format"):
        sv.load_servo(tmp_path / "f.yaml", ("x",), TS)
    d3 = yaml.safe_load((ROOT / "config" / "servo-xyz200m.yaml").read_text())
    d3["axes"]["x"]["kp"] = -1.0
    (tmp_path / "n.yaml").write_text(yaml.safe_dump(d3))
    with pytest.raises(ConfigError, match=r"axes\.x\.kp"):
        sv.load_servo(tmp_path / "n.yaml", ("x",), TS)
    import os

    os.mkfifo(tmp_path / "fifo.yaml")
    with pytest.raises(ConfigError):
        sv.load_servo(tmp_path / "fifo.yaml", ("x",), TS)


def test_config_keys_for_the_servo(tmp_path):
    from pzctl.experiments.table1 import experiment_config

    with pytest.raises(ConfigError, match=r"control\.servo"):
        experiment_config(patch={"control.servo": "missing-servo.yaml"})
    with pytest.raises(ConfigError, match=r"control\.mode"):
        experiment_config(patch={"control.servo": None, "control.mode": "comp+servo"})
    cfg = experiment_config(patch={"control.mode": "comp+dec+servo"})
    assert cfg.mode == "comp+dec+servo" and cfg.servo == "servo-xyz200m.yaml"


def test_combined_loop_with_the_decoupler_is_checked():
    from pzctl.control.decoupler import load_decoupler

    dec = load_decoupler(ROOT / "config" / "decoupler-xyz200m.yaml", ts=TS)
    p = np.abs(sv.poles_with_decoupler(shipped_servo(), dec))
    assert p.max() < 1.0
    lw = ControlLaw([Ax()] * 3, TS, LinComp(record=False), dec, Mode.COMPDECSERVO, 0.01, servo=shipped_servo())
    assert lw.servo_dec_error is None
    # a servo that is stable alone at its margins but made 3× hotter: the combined check must catch what it
    # can (either alone or together) — the law refuses the mode when the pair is unstable
    s = shipped_servo()
    hot = sv.ServoDesign(s.design.axes, tuple(replace(q, ki=6 * q.ki, kp=6 * q.kp) for q in s.design.params),
                         s.design.plant, TS)
    hs = sv.Servo(hot, TS, check=False)
    if np.abs(sv.poles_with_decoupler(hs, dec)).max() >= 1.0:
        with pytest.raises(ValueError, match="unstable"):
            ControlLaw([Ax()] * 3, TS, LinComp(record=False), dec, Mode.COMPDECSERVO, 0.01, servo=hs)
    else:  # pragma: no cover - the pair happens to be stable: then the law accepts it
        ControlLaw([Ax()] * 3, TS, LinComp(record=False), dec, Mode.COMPDECSERVO, 0.01, servo=hs)


# ---- on the simulated stage, through the daemon's code ------------------------------------------------------------


@pytest.fixture(scope="module")
def stage_sessions():
    from pzctl.experiments.table1 import experiment_config, run_session

    cfg = experiment_config()
    return {m: run_session(cfg, m, ("circle",), periods=1.0) for m in ("open", "servo", "comp+servo")}


def test_servo_tracking_beats_open_loop_on_the_simulated_stage(stage_sessions):
    for ax in ("x", "y"):
        none = stage_sessions["open"]["trajectories"]["circle"]["axes"][ax]["nrmse"]
        for m in ("servo", "comp+servo"):
            v = stage_sessions[m]["trajectories"]["circle"]["axes"][ax]["nrmse"]
            assert v < 0.1 * none, (m, ax, v, none)
        # the still z axis is held by the servo too
        assert stage_sessions["servo"]["trajectories"]["circle"]["axes"]["z"]["mean_abs_um"] < 0.1


def test_mode_switch_through_the_loop_and_refusal_without_servo():
    from pzctl.experiments.session import Session
    from pzctl.experiments.table1 import experiment_config

    cfg = experiment_config(patch={"ident.startup_s": 0.0})
    with Session(cfg, adapt=False) as s:
        for m in ("servo", "comp+servo", "comp+dec+servo", "comp"):
            s.mode(m)
            s.run(0.02)
            assert s.status()["mode"] == m
    cfg2 = experiment_config(patch={"ident.startup_s": 0.0, "control.servo": None})
    with Session(cfg2, adapt=False) as s:
        with pytest.raises(ValueError, match="needs a servo"):
            s.mode("servo")


# ---- the table's options ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("opts,name", [(["--modes", "bogus"], "--modes"), (["--modes", "comp,,servo+x"], "--modes"),
                                       (["--modes", ""], "--modes"), (["--speeds", "0"], "--speeds"),
                                       (["--speeds", "1,x"], "--speeds"), (["--speeds", "nan"], "--speeds"),
                                       (["--speeds", "1e9"], "--speeds"),
                                       (["--plot", "/nonexistent/d/x.png"], "--plot"),
                                       (["--plot", "out.txt"], "--plot")])
def test_modes_and_speeds_validation(opts, name, capsys):
    assert main(["sim", "table1", *opts, "--json"]) == 2
    err = capsys.readouterr().err
    assert name in err and err.count("\n") <= 2


def test_all_modes_and_speeds_wiring(monkeypatch, capsys, tmp_path):
    """--modes all --speeds 1,5,20: every row carries speed, freq_hz and the servo columns (a stub of the
    session runner: the real one runs above; this checks the wiring, the keys and the plot)."""
    import pzctl.experiments.table1 as t1

    seen = []

    def fake_session(cfg, mode, names, speed=1.0, **kw):
        seen.append((mode, speed))
        val = {"open": 0.15, "comp": 0.02, "comp+dec": 0.012, "servo": 0.001 * speed,
               "comp+servo": 0.0015 * speed ** 0.5, "comp+dec+servo": 0.0016 * speed ** 0.5}[mode]
        return {"mode": mode, "speed": speed, "trajectories": {
            n: {"axes": {a: {"nrmse": val, "rms_um": 0.1, "mean_abs_um": 0.1} for a in "xyz"},
                "freq_hz": dict(zip("xyz", t1.axis_freqs(n, speed, cfg), strict=True))} for n in names},
            "swaps": 0, "databases": 0, "published": 0, "ticks": 0, "seconds": 0.0}

    monkeypatch.setattr(t1, "run_session", fake_session)
    png = tmp_path / "speed.png"
    assert main(["sim", "table1", "--jobs", "1", "--modes", "all", "--speeds", "20,1,5", "--plot", str(png),
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert sorted(set(seen)) == sorted({(m, s) for m in t1.MODES.values() for s in (1.0, 5.0, 20.0)})
    for form in ("sequence", "rows"):
        assert len(res[form]) == 30 and [r["speed"] for r in res[form][::10]] == [1.0, 5.0, 20.0]
        for r in res[form]:
            assert {"speed", "freq_hz", "nrmse_servo", "nrmse_comp_servo", "nrmse_comp_dec_servo"} <= set(r)
        liss = [r for r in res[form] if r["trajectory"] == "lissajous1" and r["axis"] == "y"]
        assert [r["freq_hz"] for r in liss] == pytest.approx([0.6, 3.0, 12.0])
    assert res["checks"]["sequence"]["n_rows"] == 10  # the paper's checks: speed 1 only
    assert res["winners"]["sequence"]["1"]["wins"] == {"servo": 10}
    assert res["winners"]["sequence"]["20"]["wins"] == {"comp+servo": 10}
    assert png.stat().st_size > 10_000
    # without the options the table is issue 10's: three modes, speed 1, no speed field
    seen.clear()
    assert main(["sim", "table1", "--jobs", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {m for m, _ in seen} == {"open", "comp", "comp+dec"} and {s for _, s in seen} == {1.0}
    assert "speed" not in res["sequence"][0] and "nrmse_servo" not in res["sequence"][0]


# ---- pzctl identify writes the servo ------------------------------------------------------------------------------


def test_identify_designs_the_servo_on_the_measured_plant(tmp_path):
    """The whole procedure (reduced sweep) through the daemon's loop: the servo's notch lands on the stage's
    own mode (config/xyz200m-sim.yaml: x 330 Hz), the margins meet the rule on the fit and on the measured
    lines, and the file it writes loads at 2 and 5 kHz."""
    from pzctl.control.servo import to_yaml
    from pzctl.experiments.identify import SweepSettings, identify
    from pzctl.experiments.table1 import experiment_config

    stage = yaml.safe_load((ROOT / "config" / "xyz200m-sim.yaml").read_text())
    cfg = experiment_config(patch={"control.decoupler": None, "control.servo": None, "control.mode": "comp"})
    res = identify(cfg, sweep_settings=SweepSettings(n_period=2048, f_lo=1.0, n_lines=40, skip=1, periods=1,
                                                     pre_s=8.0))
    assert res.servo is not None, res.report["servo"]
    for i, a in enumerate(res.servo.axes):
        f_mode = stage["axes"][a]["dynamics"]["freq_hz"]
        p, rec = res.servo.params[i], res.report["servo"][a]
        assert p.notch_hz == pytest.approx(f_mode, rel=0.05), (a, p.notch_hz, f_mode)
        assert rec["phase_margin_deg"] >= 45.0 and rec["gain_margin_db"] >= 6.0 and rec["closed_loop_max_abs_pole"] < 1
        # the measured FRF lines (what the fit approximates) agree within a few degrees / a dB
        m = rec["measured_frf"]
        assert m["phase_margin_deg"] > 40.0 and m["gain_margin_db"] > 5.0, (a, m)
    path = tmp_path / "servo.yaml"
    to_yaml(res.servo, path)
    for ts in (5e-4, 2e-4):
        assert sv.load_servo(path, ("x", "y", "z"), ts).margins[0]["closed_loop_max_abs_pole"] < 1.0


def test_identify_servo_from_a_decoupler_file(tmp_path, capsys):
    out = tmp_path / "s.yaml"
    assert main(["identify", "--servo-from", str(ROOT / "config" / "decoupler-xyz200m.yaml"), "--rate", "2000",
                 "--servo-out", str(out), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert set(rep["servo"]) == {"x", "y", "z"}
    # the shipped file is what this command writes (committed output of the same rule)
    shipped = yaml.safe_load((ROOT / "config" / "servo-xyz200m.yaml").read_text())
    new = yaml.safe_load(out.read_text())
    for a in "xyz":
        for k in ("kp", "ki", "notch"):
            assert new["axes"][a][k] == pytest.approx(shipped["axes"][a][k]), (a, k)
    assert main(["identify", "--servo-from", str(ROOT / "config" / "decoupler-xyz200m.yaml")]) == 2
    assert "--servo-out" in capsys.readouterr().err


def test_a_large_command_reaches_the_session_loop():
    """pzctl identify's multisine is a ~0.6 MB Samples message: larger than the socket buffer, so a send
    from the thread that also runs the loop (its only reader) blocked forever. Run in a thread with a
    bounded wait, so a regression fails instead of hanging."""
    import threading

    from pzctl.experiments.session import Session
    from pzctl.experiments.table1 import experiment_config
    from pzctl.reference import sources as S

    cfg = experiment_config(patch={"ident.startup_s": 0.0})
    R = np.zeros((30_000, 3))
    R[:, 0] = np.linspace(0, 5, R.shape[0])
    out: list = []
    with Session(cfg, adapt=False) as s:
        th = threading.Thread(target=lambda: out.append(s.play(S.Samples(1 / cfg.rate_hz, R, name="big"))),
                              daemon=True)
        th.start()
        th.join(60)
        assert out and np.isfinite(out[0]), "the Samples command never reached the loop"


def test_a_session_whose_loop_cannot_be_built_leaves_no_shared_memory_behind():
    """The shipped servo's 329 Hz notch is refused at 500 Hz in mode comp+servo (above Nyquist): the constructor
    raises that one error and unlinks the shared memory it had created (``pzctl identify --rate 500``
    warned of 3 leaked objects)."""
    import dataclasses
    import os

    from pzctl import resources
    from pzctl.daemon.config import load_config
    from pzctl.errors import ConfigError
    from pzctl.experiments.session import Session

    # in a servo mode (in mode comp a servo unusable at the rate is only left out: tests/test_table1.py)
    cfg = dataclasses.replace(load_config(str(resources.shipped(resources.SIM_CONFIG))), rate_hz=500.0,
                              mode="comp+servo")
    before = set(os.listdir("/dev/shm"))
    with pytest.raises(ConfigError, match="Nyquist"):
        Session(cfg)
    assert set(os.listdir("/dev/shm")) - before == set()
