"""End to end on the simulated stage: start the daemon, track the circle, check status, compare the
recorded NRMSE with the offline simulation's figure (pzctl.experiment, same stage, same identification
settings), stop it, read the recording."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from daemon_helpers import DaemonProc, wait_for

from pzctl.daemon.recorder import read_recording

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "config" / "xyz200m-sim.yaml"
RATE = 2000.0

pytestmark = pytest.mark.slow


def _nrmse(r, y):
    return float(np.linalg.norm(r - y) / np.linalg.norm(r))


@pytest.fixture(scope="module")
def offline():
    from pzctl.experiment import ExperimentSettings, run_trajectory
    from pzctl.sim.stage import load_stage

    if not STAGE.exists():
        pytest.skip("config/xyz200m-sim.yaml not there")
    stage = load_stage(STAGE, seed=0, ts=1.0 / RATE)
    s = ExperimentSettings(rate_hz=RATE, warmup_periods=2.0, periods=2.0)
    res = run_trajectory(stage, "circle", None, s, modes=("none", "c"))
    return {m: {a: res["modes"][m]["axes"][a]["nrmse"] for a in ("x", "y")} for m in ("none", "c")}, s


def test_daemon_tracks_the_circle_on_the_simulated_stage_like_the_offline_simulation(tmp_path, offline):
    figures, settings = offline
    raw = yaml.safe_load((ROOT / "config" / "pzctl-sim.yaml").read_text())
    raw["name"] = "e2e"
    raw["runtime_dir"] = str(tmp_path / "rt")
    raw["state_dir"] = str(tmp_path / "state")
    raw["loop"]["rate_hz"] = RATE
    raw["loop"]["max_missed_ms"] = 3.6e6  # a loaded CI machine must not fault the run
    raw["loop"]["cpu"] = None
    ident = settings.ident_settings()
    raw["ident"].update({"n_k": ident.n_k, "n_t": ident.n_t})
    raw["driver"]["options"]["stage_config"] = str(STAGE)
    with DaemonProc(tmp_path, yaml.safe_dump(raw), name="e2e") as d, d.client() as c:
        s = c.status()
        assert s["state"] == "running" and s["driver"]["name"] == "sim" and "simulated" in s["driver"]["identity"]
        rec = tmp_path / "state" / "recordings" / "circle.csv"
        c.record_start(rec.name)
        c.track("circle")
        period = 1.0 / 0.3
        t_total = (settings.warmup_periods + settings.periods) * period + 0.5  # + the approach ramp
        wait_for(lambda: c.status()["recording"]["rows"] >= t_total * RATE, timeout=600, step=0.5)
        s = c.status()
        assert s["state"] == "running" and s["fault"] is None and s["reference"] == "track"
        assert s["solver"]["solves"] > 0 and s["weights"]["swaps"] > 0 and s["weights"]["version"] > 0
        assert abs(s["error_um"]["x"]) < 10.0
        out = c.record_stop()
        c.stop()
        assert d.wait() == 0
    data = read_recording(rec)
    assert data["t"].size == out["rows"]
    # the last two periods, by tick index (skipped ticks, if any, are gaps in k)
    k = data["k"]
    m = k >= k[-1] - settings.periods * period * RATE
    got = {a: _nrmse(data[f"r_{a}"][m], data[f"y_{a}"][m]) for a in ("x", "y")}
    for a in ("x", "y"):
        # compensated: far better than open loop, and close to the offline run, which swaps each new model
        # in within the tick and never misses one (measured here: daemon 0.018/0.016 on a loaded machine,
        # offline 0.006/0.009, open loop 0.15/0.14, paper's compensated figure 0.025/0.028)
        assert got[a] < 0.2 * figures["none"][a], (a, got, figures)
        assert got[a] <= 3.0 * figures["c"][a] + 0.005, (a, got, figures)
    print(f"\nNRMSE daemon {got}, offline {figures['c']}, open loop {figures['none']}")
