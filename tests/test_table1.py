"""``pzctl sim table1`` through the daemon's code, reduced (the full table is the benchmark-sized run of
the CLI): one daemon session per mode on two trajectories of the sequence, then the JSON shape."""

import json
from pathlib import Path

import numpy as np
import pytest

from pzctl.cli import main
from pzctl.experiments.table1 import PAPER, _table, checks, experiment_config, run_session

ROOT = Path(__file__).resolve().parents[1]
NAMES = ("sinusoid_x", "circle")


@pytest.fixture(scope="module")
def sessions():
    cfg = experiment_config()
    return {m: run_session(cfg, mode, NAMES, periods=1.0) for m, mode in (("none", "open"), ("c", "comp"),
                                                                          ("cd", "comp+dec"))}


def test_sequence_rows_shape_and_paper_values(sessions):
    rows = _table(sessions, NAMES)
    assert [(r["trajectory"], r["axis"]) for r in rows] == [("sinusoid", "x"), ("circle", "x"), ("circle", "y")]
    for r in rows:
        assert set(r) >= {"trajectory", "axis", "nrmse", "nrmse_c", "nrmse_cd", "improvement", "paper"}
        assert r["paper"]["nrmse_cd"] == PAPER[(r["trajectory"], r["axis"])][2]
        assert r["improvement"] == pytest.approx(1 - r["nrmse_cd"] / r["nrmse_c"])
    c = checks({"sequence": rows})["sequence"]
    assert c["n_rows"] == 3 and 0 <= c["calibrated_rows"] <= 3


def test_compensation_beats_open_loop_through_the_daemon_code(sessions):
    for name in NAMES:
        for ax in ("x", "y") if name == "circle" else ("x",):
            none = sessions["none"]["trajectories"][name]["axes"][ax]["nrmse"]
            c = sessions["c"]["trajectories"][name]["axes"][ax]["nrmse"]
            cd = sessions["cd"]["trajectories"][name]["axes"][ax]["nrmse"]
            assert none > 0.08  # the stage's hysteresis and creep, uncompensated
            assert c < 0.3 * none and cd < 0.3 * none, (name, ax, none, c, cd)
    # the identification really ran in the compensated sessions (models were published and swapped in)
    assert sessions["c"]["swaps"] > 5 and sessions["cd"]["swaps"] > 5 and sessions["none"]["swaps"] == 0


def test_still_axes_keep_no_constant_error(sessions):
    """z is never driven by the paper's trajectories: the start-up identification gives it a model."""
    for m in ("c", "cd"):
        for name in NAMES:
            assert sessions[m]["trajectories"][name]["axes"]["z"]["mean_abs_um"] <= 0.5, (m, name)


def test_sessions_are_deterministic():
    cfg = experiment_config()
    a = run_session(cfg, "comp", ("sinusoid_x",), periods=0.5)
    b = run_session(cfg, "comp", ("sinusoid_x",), periods=0.5)
    assert a["trajectories"]["sinusoid_x"]["axes"] == b["trajectories"]["sinusoid_x"]["axes"]


def test_bad_options_are_user_errors(capsys):
    assert main(["sim", "table1", "--periods", "0", "--json"]) == 2
    assert "--periods" in capsys.readouterr().err
    assert main(["sim", "table1", "--latency", "nan", "--json"]) == 2
    assert "--latency" in capsys.readouterr().err
    assert main(["sim", "table1", "--jobs", "0", "--json"]) == 2
    assert "--jobs" in capsys.readouterr().err


def test_a_config_without_decoupler_is_refused_by_name(tmp_path, capsys):
    p = tmp_path / "c.yaml"
    p.write_text((ROOT / "config" / "pzctl-sim.yaml").read_text().replace(
        "decoupler: decoupler-xyz200m.yaml", "decoupler: null").replace(
        "stage_config: xyz200m-sim.yaml", f"stage_config: {ROOT / 'config' / 'xyz200m-sim.yaml'}"))
    assert main(["sim", "table1", "--config", str(p), "--form", "sequence", "--jobs", "1", "--json"]) == 2
    assert "control.decoupler" in capsys.readouterr().err


def test_json_of_the_cli_has_both_forms(tmp_path, monkeypatch, capsys):
    """The CLI's JSON carries ``rows`` and ``sequence`` (run on a stub of the session runner: the real
    runner is exercised above; this checks the wiring and the keys only)."""
    import pzctl.experiments.table1 as t1

    def fake_session(cfg, mode, names, **kw):
        val = {"open": 0.15, "comp": 0.02, "comp+dec": 0.012}[mode]
        return {"mode": mode, "trajectories": {n: {"axes": {a: {"nrmse": val, "rms_um": 0.1, "mean_abs_um": 0.1}
                                                            for a in "xyz"}} for n in names},
                "swaps": 0, "databases": 0, "published": 0, "ticks": 0, "seconds": 0.0}

    monkeypatch.setattr(t1, "run_session", fake_session)
    assert main(["sim", "table1", "--jobs", "1", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert len(res["sequence"]) == 10 and len(res["rows"]) == 10
    assert {"calibrated_rows", "cd_le_paper_rows", "improvement_ge_paper_rows"} <= set(res["checks"]["sequence"])
    assert np.isclose(res["sequence"][0]["improvement"], 1 - 0.012 / 0.02)
