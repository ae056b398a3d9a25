"""`pzctl fit` selects delay and size inside the training part and generalises to another recording."""

import json
import subprocess
import sys

import numpy as np

from pzctl.data import write_csv
from pzctl.ident import grids_from_stroke, params_from_weights
from pzctl.mpi import forward_axis

TS = 1e-3


def actuator(delay: int):
    g = grids_from_stroke(5.0, -80.0, 80.0, TS, x0=5.0, y0=3.0, n_play=8, n_sup_pos=2, n_sup_neg=2,
                          creep_r_frac=())
    w = mpi_weights(g, 42, play=(0.05, 0.3), sup=0.004, sup0=0.06, offset=0.3)
    return params_from_weights(g, w, delay=delay)


def recording(path, p, seed: int, n: int = 9000):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    f1, f2 = rng.uniform(0.4, 1.2, 2)
    # every part of the record visits most of the range (so the inner split can validate the large plays)
    u = 5 + 3.5 * np.sin(2 * np.pi * f1 * t) * (0.75 + 0.25 * np.cos(2 * np.pi * 0.9 * f2 * t)) \
        + 0.6 * np.sin(2 * np.pi * 2.7 * f2 * t)
    y = forward_axis(p, u)[0] + rng.normal(0, 0.02, n)
    write_csv(path, t, {"u_x": u, "y_x": y})


def test_fit_generalises_to_another_recording(tmp_path):
    p = actuator(delay=4)
    recording(tmp_path / "train.csv", p, 1)
    recording(tmp_path / "other.csv", p, 2)
    proc = subprocess.run([sys.executable, "-m", "pzctl", "fit", str(tmp_path / "train.csv"), "--holdout",
                           str(tmp_path / "other.csv"), "--max-delay", "10", "--json", "-q"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    ax = json.loads(proc.stdout)["axes"]["x"]
    # the fit's grids come from the data, not the generator's, so a one-sample trade between delay and
    # hysteresis phase is possible
    assert abs(ax["delay_samples"] - 4) <= 1
    assert ax["model"] in ("mpi", "mpi+creep")
    # the generator's thresholds are not on the fit's grid, so the fit is an approximation; it must still
    # predict an unseen record to within 1 % of its motion
    assert ax["nrmse_holdout"] < 1e-2
    assert ax["kinds"]["linear"]["nrmse_holdout"] > 10 * ax["nrmse_holdout"]


# ---- the pipeline's parts on data it did not generate ------------------------------------------------------

import pytest  # noqa: E402
from ident_plants import bouc_wen, lab_pair, mpi_weights  # noqa: E402

from pzctl.data import Record, read_csv  # noqa: E402
from pzctl.ident import offline  # noqa: E402

SEEDS = [1, 2, 3, int(np.random.default_rng().integers(10, 10_000))]  # a fixed set plus one drawn per run


def _excitation(seed: int, n: int = 9000):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    f1, f2 = rng.uniform(0.4, 1.2, 2)
    return 5 + 3.5 * np.sin(2 * np.pi * f1 * t) * (0.75 + 0.25 * np.cos(2 * np.pi * 0.9 * f2 * t)) \
        + 0.6 * np.sin(2 * np.pi * 2.7 * f2 * t)


@pytest.mark.parametrize("seed", SEEDS)
def test_turning_point_latency_finds_the_true_delay_of_an_mpi_actuator(seed):
    p = actuator(delay=4)
    u = _excitation(seed)
    y = forward_axis(p, u)[0] + np.random.default_rng(seed).normal(0, 0.02, u.size)
    d, turns = offline.turning_point_latency(u, y, 0, u.size, 12)
    assert turns >= 3 and d == 4, (seed, d, turns)


@pytest.mark.parametrize("delay", [0, 3, 7])
def test_turning_point_latency_on_a_bouc_wen_actuator(delay):
    # another hysteresis class: the loop shape is not a superposition of plays, the latency still shows
    t = np.arange(20000) * 1e-3
    u = 50 + 45 * np.sin(2 * np.pi * 0.5 * t) * (0.8 + 0.2 * np.sin(2 * np.pi * 0.07 * t))
    y = bouc_wen(u)
    y = np.concatenate((np.full(delay, y[0]), y[: y.size - delay]))
    y = y + np.random.default_rng(delay).normal(0, 0.01, u.size)
    d, turns = offline.turning_point_latency(u, y, 0, u.size, 15)
    assert turns >= 3 and abs(d - delay) <= 1, (d, turns)


def test_too_few_turning_points_give_none():
    u = np.linspace(0, 10, 2000)
    assert offline.turning_point_latency(u, u.copy(), 0, u.size, 10)[0] is None


def test_segments_burn_in_rest_weights_and_folds():
    ts = 1e-3
    n_rest, n = 3000, 12000
    k = np.arange(n - n_rest)
    u = np.concatenate((np.zeros(n_rest), -60 + 150 * np.sin(2 * np.pi * 0.5 * k * ts + np.arcsin(-0.4))))
    seg = offline.segments(u, ts, 0, n, detect_burn_in=True, n_folds=5)
    # the burn-in ends after both extremes (the first −150 V comes after the first +90 V...)
    lo_i = int(np.flatnonzero(u <= u.min() + 0.02 * np.ptp(u))[0])
    hi_i = int(np.flatnonzero(u >= u.max() - 0.02 * np.ptp(u))[0])
    assert seg.burn_in_detected and seg.b0 == max(lo_i, hi_i) + 1
    assert seg.rest[: n_rest - 30].all() and not seg.rest[n_rest + 200 :].any()
    assert (seg.weights[: seg.b0] == 0).all() and (seg.weights[seg.b0 :] == 1).all()
    assert len(seg.folds) == 5 and seg.folds[0].start == seg.b0 and seg.folds[-1].stop == n
    # a rest after the burn-in enters with capped weight (10 % of the moving samples in all)
    u2 = np.concatenate((u, np.full(20000, u[-1])))
    seg2 = offline.segments(u2, ts, 0, u2.size, detect_burn_in=True, n_folds=5)
    r = seg2.rest & (seg2.weights > 0)
    assert r.sum() > 19000
    assert seg2.weights[r].sum() == pytest.approx(offline.REST_WEIGHT * ((seg2.weights > 0) & ~seg2.rest).sum())
    # a record that reaches its extremes only at the end: no burn-in, said so
    u3 = np.linspace(0, 1, 5000) * np.sin(2 * np.pi * 0.5 * np.arange(5000) * ts) * 100
    seg3 = offline.segments(u3, ts, 0, u3.size, detect_burn_in=True, n_folds=5)
    assert not seg3.burn_in_detected and seg3.b0 == 0 and "late" in seg3.note


def test_creep_lags_only_where_the_record_moves_them():
    ts = 5e-3
    t = np.arange(12000) * ts
    sine = 50 + 45 * np.sin(2 * np.pi * 0.3 * t)
    seg = offline.segments(sine, ts, 0, t.size, detect_burn_in=False, n_folds=5)
    assert offline.excited_taus(sine, ts, seg) == (0.01, 0.1, 1.0)  # 10 s is a constant under a 0.3 Hz sine
    steps = 50 + 40 * np.sign(np.sin(2 * np.pi * t / 40.0))  # 20 s plateaus move the 10 s lag
    seg = offline.segments(steps, ts, 0, t.size, detect_burn_in=False, n_folds=5)
    assert 10.0 in offline.excited_taus(steps, ts, seg)


def test_lab_pair_proxy_through_the_cli(tmp_path):
    """The held-back pair's situation: 200 Hz, a Bouc-Wen actuator with lag, delay and creep (not in the
    mPI class), identification on a slow sine, test on triangles and a chirp up to 3× the input rate, each
    record starting where the previous motion left the actuator. Target (issue 11): ≤ 0.045."""
    a, b = lab_pair(0)
    for r, name in ((a, "A.csv"), (b, "B.csv")):
        write_csv(tmp_path / name, r.t, {"u_x": r.u["x"], "y_x": r.y["x"]})
    proc = subprocess.run([sys.executable, "-m", "pzctl", "fit", str(tmp_path / "A.csv"), "--holdout",
                           str(tmp_path / "B.csv"), "--predict", str(tmp_path / "P.csv"), "--json", "-q"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    ax = json.loads(proc.stdout)["axes"]["x"]
    assert ax["nrmse_holdout"] <= 0.045, ax["structure"]
    assert ax["segments"]["delay_from"].startswith("turning points")
    pred = np.loadtxt(tmp_path / "P.csv", delimiter=",", skiprows=2)  # '# comment', 't,y_x', rows
    assert pred.shape == (b.n, 2) and np.allclose(pred[:, 0], b.t)
    y = b.y["x"]
    assert abs(np.linalg.norm(y - pred[:, 1]) / np.linalg.norm(y - y.mean()) - ax["nrmse_holdout"]) < 1e-6
    # the linear model, fitted the same way, is far worse: the figure measures hysteresis, not an offset
    assert ax["kinds"]["linear"]["nrmse_holdout"] > 3 * ax["nrmse_holdout"]


def test_fit_refuses_bad_options_with_one_line(tmp_path):
    p = actuator(delay=0)
    recording(tmp_path / "r.csv", p, 3, n=3000)
    rec = read_csv(tmp_path / "r.csv")
    with pytest.raises(Exception, match="folds"):
        offline.fit_record(rec, folds=1)
    with pytest.raises(Exception, match="max-delay"):
        offline.fit_record(rec, max_delay=-1)
    flat = Record(t=rec.t, u=rec.u, y={"x": np.full(rec.n, 2.0)}, source="flat.csv")
    with pytest.raises(Exception, match=r"flat\.csv: axis x: y_x is constant"):
        offline.fit_record(flat)
    bad = rec.y["x"].copy()
    bad[1234] = np.nan
    with pytest.raises(Exception, match=r"axis x: y_x is not finite at t = 1.234 s"):
        offline.fit_record(Record(t=rec.t, u=rec.u, y={"x": bad}, source="nan.csv"))
    proc = subprocess.run([sys.executable, "-m", "pzctl", "fit", str(tmp_path / "r.csv"), "--predict",
                           str(tmp_path / "p.csv")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--predict writes the hold-out" in proc.stderr
    assert len(proc.stderr.splitlines()) == 1
    assert not (tmp_path / "p.csv").exists()
    short = Record(t=rec.t[:150], u={"x": rec.u["x"][:150]}, y={"x": rec.y["x"][:150]}, source="short")
    with pytest.raises(Exception, match="training part has 150 samples"):
        offline.fit_record(short)


def test_stage_identify_one_trajectory_predict_another_and_3x_faster():
    """The project's stage (Preisach hysteresis with amplitude-dependent gain, log(t) creep, rate
    dependence and input latency on): identify on the circle at 0.3 Hz (rest first), predict Lissajous 1
    (another shape; y at 0.6 Hz) and the circle at 3× the rate after a rest."""
    from ident_plants import stage_record

    from pzctl.ident.offline import fit_record, simulate
    from pzctl.metrics import nrmse_centred

    ident = stage_record("circle", 3, seed=1)
    other = stage_record("lissajous1", 3, seed=2)
    fast = stage_record("circle", 6, seed=3, speed=3.0, rest_s=2.0)
    model, fits = fit_record(ident, max_delay=30)
    for a, f in fits.items():
        seg = f.segments
        assert seg["burn_in_detected"] and seg["burn_in_s"] >= 1.0, seg  # the rest and fade-in are burn-in
        assert f.structure.kind in ("mpi", "mpi+creep"), f.structure  # the stage's loop is asymmetric
        lin = f.per_kind["linear"]["nrmse_train"]
        e_other = nrmse_centred(other.y[a], simulate(model[a], other.u[a]))
        e_fast = nrmse_centred(fast.y[a], simulate(model[a], fast.u[a]))
        # another shape at the same amplitude: hysteresis is what generalises (3× better than no hysteresis)
        assert 3 * e_other < lin, (a, e_other, lin)
        # 3× the rate: the stage's loop widens with the rate, which no rate-independent model follows
        # (x ≈ 9× the CV figure, measured; see docs/core.md) — still better than no hysteresis model
        assert e_fast < lin, (a, e_fast, lin)
