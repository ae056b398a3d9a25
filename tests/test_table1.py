"""``pzctl sim table1``, reduced: the circle only, short warm-up, one measured period."""

import json
from pathlib import Path

import pytest

from pzctl.cli import main
from pzctl.experiment import PAPER, targets

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def circle(tmp_path_factory):
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["sim", "table1", "--config", str(ROOT / "config" / "xyz200m-sim.yaml"),
                   "--decoupler", str(ROOT / "config" / "decoupler-xyz200m.yaml"),
                   "--rows", "circle", "--warmup", "2", "--periods", "1", "--json"])
    assert rc == 0
    return json.loads(buf.getvalue())


def test_json_shape(circle):
    rows = circle["rows"]
    assert [(r["trajectory"], r["axis"]) for r in rows] == [("circle", "x"), ("circle", "y")]
    for r in rows:
        assert set(r) >= {"trajectory", "axis", "nrmse", "nrmse_c", "nrmse_cd", "improvement", "paper"}
        assert set(r["paper"]) >= {"nrmse", "nrmse_c", "nrmse_cd"}
        assert r["paper"]["nrmse_cd"] == PAPER[(r["trajectory"], r["axis"])][2]
        assert r["improvement"] == pytest.approx(1 - r["nrmse_cd"] / r["nrmse_c"])
    assert circle["settings"]["warmup_periods"] == 2 and circle["settings"]["periods"] == 1
    assert circle["decoupler"]["closed_loop_max_abs_pole"] < 1.0
    assert len(circle["targets"]) == 2


def test_mode_ordering_and_decoupling_gain_on_the_circle(circle):
    for r in circle["rows"]:
        assert r["nrmse"] > 5 * r["nrmse_c"]  # compensation: the stage's ~15 % down to ~1-2 %
        assert r["nrmse_cd"] < r["nrmse_c"]
        assert r["improvement"] >= 0.25  # the target for the circle (measured here ≈ 40-65 %)
    t = targets(circle)
    assert all(x["c_le_paper"] and x["cd_le_paper"] and x["improvement_ge_25"] for x in t)


def test_bad_rows_is_a_user_error(capsys):
    rc = main(["sim", "table1", "--rows", "square", "--json"])
    assert rc == 2
    assert "--rows" in capsys.readouterr().err
