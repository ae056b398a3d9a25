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
    rng = np.random.default_rng(42)
    b = g.blocks()
    w = np.zeros(g.n_params)
    w[b["play"]] = rng.uniform(0.05, 0.3, g.n_h - 1)
    ws = rng.uniform(-0.004, 0.004, g.n_s)
    ws[g.i0] = 0.06
    w[b["sup"]] = ws
    w[b["offset"]] = 0.3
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
