"""`pzctl fit` on the measured SmartHysteresis actuator record (Chandra et al., APL 2023; MIT licence).

The record is converted at run time to pzctl's CSV format (t,u_x,y_x) in a temporary folder; it is
never copied into the repository.
"""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import shared_file

from pzctl.data import read_csv, write_csv
from pzctl.mpi import ModelSet


@pytest.fixture(scope="module")
def real_csv(tmp_path_factory):
    raw = np.genfromtxt(shared_file("smarthysteresis_piezo", "hysteresis_v_150_1hz.csv"), delimiter=",")
    t, y, u = raw[:, 1], raw[:, 2], raw[:, 3]
    path = tmp_path_factory.mktemp("real") / "actuator.csv"
    write_csv(path, t, {"u_x": u, "y_x": y}, comments=["SmartHysteresis hysteresis_v_150_1hz (MIT)"])
    return path


@pytest.fixture(scope="module")
def fit_json(real_csv, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    proc = subprocess.run(
        [sys.executable, "-m", "pzctl", "fit", str(real_csv), "--train-from", "3.5", "--train-until", "7",
         "--json", "-q", "--predict", str(out / "pred.csv"), "--save", str(out / "params.yaml")],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), out


def test_held_out_nrmse_on_measured_actuator(fit_json):
    res, _ = fit_json
    ax = res["axes"]["x"]
    kinds = ax["kinds"]
    # the target: held-out NRMSE <= 0.005 for the model chosen inside the training part
    assert ax["nrmse_holdout"] <= 0.005, ax
    # hysteresis matters: a linear model is an order of magnitude worse; asymmetry helps over PI
    assert kinds["linear"]["nrmse_holdout"] > 10 * ax["nrmse_holdout"]
    assert kinds["mpi"]["nrmse_holdout"] < kinds["pi"]["nrmse_holdout"]
    # a real I/O latency was found (the loop opening is partly phase lag)
    assert ax["delay_samples"] >= 1


@pytest.fixture(scope="module")
def fit_whole_json(real_csv):
    """Trained on everything before 7 s with no other option, as a user would hand the record over:
    3.26 s of rest from an unknown history, then the sine starting with a step to −87 V."""
    proc = subprocess.run([sys.executable, "-m", "pzctl", "fit", str(real_csv), "--train-until", "7", "--json", "-q"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_held_out_nrmse_trained_on_the_whole_record_before_7s(fit_whole_json):
    ax = fit_whole_json["axes"]["x"]
    assert ax["nrmse_holdout"] <= 0.005, ax
    seg = ax["segments"]
    # the burn-in ends once the input has reached both ends of its range (+150 V at ≈3.5 s, −150 V at ≈4.0 s)
    assert seg["burn_in_detected"] and 3.9 <= seg["burn_in_s"] <= 4.3, seg
    assert 3.0 <= seg["rest_s"] <= 3.5, seg
    # the rest carries the sensor noise (σ ≈ 0.05 µm on a ±19.7 µm sine): a floor the fit cannot beat
    assert 0.002 <= seg["noise_floor_nrmse"] <= 0.005 and ax["nrmse_holdout"] >= seg["noise_floor_nrmse"], seg
    # the expected error the CV reports is the hold-out's to within its spread (the record is stationary)
    gap = abs(ax["expected_nrmse"] - ax["nrmse_holdout"])
    assert gap <= max(3 * ax["expected_nrmse_se"], 0.1 * ax["nrmse_holdout"])
    assert ax["expected_nrmse_se"] > 0


def test_prediction_and_parameters_written(fit_json, real_csv):
    res, out = fit_json
    lines = (out / "pred.csv").read_text().splitlines()
    assert lines[0].startswith("#") and lines[1] == "t,y_x"
    arr = np.loadtxt(out / "pred.csv", delimiter=",", skiprows=2)
    pred = {"t": arr[:, 0], "y_x": arr[:, 1]}
    rec = read_csv(real_csv)
    hold = rec.t >= 7.0
    assert pred["t"].size == hold.sum()
    y = rec.y["x"][hold]
    err = np.linalg.norm(y - pred["y_x"]) / np.linalg.norm(y - y.mean())
    assert abs(err - res["axes"]["x"]["nrmse_holdout"]) < 1e-6
    model = ModelSet.from_yaml(out / "params.yaml")
    assert model.axes == ("x",) and model["x"].delay == res["axes"]["x"]["delay_samples"]


def test_bad_csv_is_a_clear_error_with_exit_2(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("t,u_x,y_x\n0,1,2\n0.001,1,oops\n")
    proc = subprocess.run([sys.executable, "-m", "pzctl", "fit", str(bad)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "bad.csv: line 3, column y_x: not a number: 'oops'" in proc.stderr
