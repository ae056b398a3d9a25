"""The scripting client (pzctl.scripting.Stage) against a real daemon: moves with wait / on-target,
trajectories as arrays and tables (a 60 s, 5 kHz, 3-axis one), the live stream, typed errors, and the
notebook example in docs/scripting.md run as written."""

from __future__ import annotations

import itertools
import re
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import DaemonProc, config_text

from pzctl.errors import DaemonError
from pzctl.scripting import OnTargetTimeout, Stage, StreamBlock, TrajectoryError

REPO = Path(__file__).resolve().parents[1]
RATE = 1000


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    """One daemon for the module: the linear test stage (y = 2 µm/V · (u − 5 V), the config's gain), so in
    comp mode the position follows the reference exactly, one tick late; identification off."""
    tmp = tmp_path_factory.mktemp("scripting")
    text = config_text(rate=RATE, driver="daemon_helpers:LinearDriver", runtime_dir=tmp / "rt", ident=False)
    with DaemonProc(tmp, text) as d:
        yield d


@pytest.fixture
def stage(daemon):
    with Stage(daemon.sock, timeout=60.0) as s:
        s.move(0.0, 0.0, 0.0, speed=1000.0, wait=True, tolerance_um=1e-6)
        yield s


def test_move_wait_returns_on_target_and_on_target_tracks_the_move(stage):
    rng = np.random.default_rng(20261215)
    for _ in range(3):
        tgt = rng.uniform(-10, 10, 3)
        stage.move(*tgt, speed=500.0, wait=True, tolerance_um=1e-3)
        assert stage.on_target(1e-3)
        pos = stage.status()["position_um"]
        np.testing.assert_allclose([pos[a] for a in "xyz"], tgt, atol=1e-3)
    # a slow move is not on target while the reference still ramps; a short wait names the axes off
    stage.move(10.0, 0.0, 0.0, speed=2.0)
    assert not stage.on_target(0.1)
    with pytest.raises(OnTargetTimeout) as ei:
        stage.wait_on_target(0.1, timeout_s=0.05)
    assert "x" in str(ei.value) and abs(ei.value.errors_um["x"]) > 0.1
    assert isinstance(ei.value, DaemonError)


def test_move_of_the_first_axes_waits_for_the_others_at_zero(stage):
    """move(x, y) on a 3-axis stage: the daemon moves z to 0; wait=True used to wait for ever on z (its
    error was taken as inf, the target having no z)."""
    stage.move(0.0, 0.0, 4.0, speed=1000.0, wait=True, tolerance_um=1e-3)
    stage.move(3.0, -2.0, speed=1000.0, wait=True, tolerance_um=1e-3, timeout_s=20)
    pos = stage.status()["position_um"]
    np.testing.assert_allclose([pos[a] for a in "xyz"], [3.0, -2.0, 0.0], atol=1e-3)
    assert stage.on_target(1e-3)


def test_a_60_s_5_khz_3_axis_trajectory_goes_through_as_data(stage):
    rate = 5000.0
    t = np.arange(int(60 * rate)) / rate
    r = np.column_stack([10 * np.sin(2 * np.pi * 0.5 * t), 10 * np.cos(2 * np.pi * 0.5 * t) - 0.0,
                         5 * np.sin(2 * np.pi * 0.2 * t)]) * np.minimum(1.0, t / 1.0)[:, None]
    rep = stage.track(r, rate_hz=rate)
    assert rep["ok"] and rep["rows"] == 300_000
    assert stage.status()["reference"] == "track"
    # what the loop follows is that trajectory: the streamed reference lies on it
    blk = next(stage.stream(decimate=1, block_s=0.2))
    assert blk.t.size > 50
    assert np.all(np.abs(blk.r) <= 10 + 1e-9)
    stage.hold()


def test_track_a_table_with_t_column_and_a_mapping(stage):
    t = np.linspace(0, 1.0, 201)
    table = {"t": t, "r_x": 4 * np.sin(2 * np.pi * t), "y": -3 * t}  # r_y given as 'y'; z absent: 0
    rep = stage.track(table)
    assert rep["rows"] == 201
    pd = pytest.importorskip("pandas")
    df = pd.DataFrame({"x": 2 * np.sin(2 * np.pi * t), "r_y": np.zeros_like(t), "r_z": t})
    assert stage.track(df, rate_hz=200.0)["rows"] == 201
    stage.hold()


def test_stream_blocks_join_seamlessly_and_follow_the_reference(stage):
    rate = 1000.0
    t = np.arange(3000) / rate
    r = np.column_stack([5 * np.sin(2 * np.pi * 2 * t), np.zeros_like(t), np.zeros_like(t)])
    stage.track(r, rate_hz=rate, repeat=True)
    blocks = list(stage.stream(decimate=4, block_s=0.05, max_blocks=12))
    assert len(blocks) == 12 and all(isinstance(b, StreamBlock) for b in blocks)
    tt = np.concatenate([b.t for b in blocks])
    assert tt.size > 100
    dk = np.round(np.diff(tt) * RATE).astype(int)
    assert (dk > 0).all()  # strictly increasing across blocks: no sample twice
    # every 4th sample by the tap's counter: at least 4 ticks apart (more where the loop skipped ticks under
    # load), and each block holds exactly the multiples of 4 between the counters of consecutive polls
    assert (dk >= 4).all()
    for prev, b in itertools.pairwise(blocks):
        assert b.t.size == -(-b.seq // 4) + (prev.seq // -4)  # ceil(seq/4) - ceil(prev/4)
    assert sum(b.lost for b in blocks) == 0
    y = np.concatenate([b.y for b in blocks])
    rr = np.concatenate([b.r for b in blocks])
    u = np.concatenate([b.u for b in blocks])
    assert y.shape == rr.shape == u.shape == (tt.size, 3)
    # the linear stage: y = 2 µm/V · (u − 5 V) of the previous tick; comp mode inverts it exactly
    np.testing.assert_allclose(2.0 * (u[:, 0] - 5.0), rr[:, 0], atol=1e-9)
    assert np.ptp(rr[:, 0]) > 5
    stage.hold()


def test_bad_requests_are_typed_one_line_errors(stage):
    with pytest.raises(TrajectoryError, match="not finite"):
        stage.track(np.array([[0.0, 0, 0], [np.nan, 0, 0]]), rate_hz=10)
    with pytest.raises(TrajectoryError, match="shape"):
        stage.track(np.zeros((5, 7)), rate_hz=10)
    with pytest.raises(TrajectoryError, match="rate_hz"):
        stage.track(np.zeros((5, 3)))
    # a rate that puts the knots beyond 10⁶ s (1e-300 was accepted: the stage sat still), or finer than 10 MHz
    for bad in (1e-300, 0, -5.0, float("nan"), float("inf"), 1e300, 1e8, True, "5000"):
        with pytest.raises(TrajectoryError, match=r"rate_hz = .*a sample rate in \[4e-06, 1e\+07\] Hz for 5 knots"):
            stage.track(np.zeros((5, 3)), rate_hz=bad)
    with pytest.raises(TrajectoryError, match="beyond 1e\\+06 s"):
        stage.track({"t": [0, 1e300], "x": [0, 1]})
    # the daemon holds the same bound for any client's knots, and names it
    rep = stage.request("track_data", rows=[[0.0, 0.0, 0.0, 0.0], [2e6, 1.0, 0.0, 0.0]])
    assert not rep["ok"] and "[0, 1e+06] s" in rep["error"], rep
    assert stage.track(np.zeros((2, 3)), rate_hz=1e-6)["ok"]  # 10⁶ s between two knots: the longest allowed
    stage.hold()
    with pytest.raises(TrajectoryError, match="columns"):
        stage.track({"a": [1, 2]})
    with pytest.raises(TrajectoryError, match="strictly"):
        stage.track({"t": [0, 0, 1], "x": [0, 1, 2]})
    with pytest.raises(DaemonError, match="range"):
        stage.track(np.full((10, 3), 1e6), rate_hz=10)
    with pytest.raises(ValueError):
        next(stage.stream(decimate=0))
    for kw, msg in (({"since": -1}, "since"), ({"since": "x"}, "since"), ({"decimate": 0}, "decimate"),
                    ({"decimate": 1.5}, "whole"), ({"max_rows": 10**9}, "max_rows")):
        with pytest.raises(DaemonError, match=msg) as ei:
            stage.call("stream", **kw)
        assert "\n" not in str(ei.value) and str(ei.value).startswith("stream:")
    with pytest.raises(DaemonError, match="move"):
        stage.move(1e6, 0, 0, wait=True)
    with pytest.raises(DaemonError, match="no daemon"):
        Stage("/nonexistent/pzctl.sock").status()


def test_the_notebook_example_in_the_docs_runs(daemon, monkeypatch, capsys):
    """docs/scripting.md's python cells, executed in order in one namespace, as a notebook would."""
    text = (REPO / "docs" / "scripting.md").read_text()
    cells = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(cells) >= 5
    monkeypatch.setenv("PZCTL_SOCKET", daemon.sock)
    ns: dict = {}
    for i, code in enumerate(cells):
        exec(compile(code, f"docs/scripting.md cell {i + 1}", "exec"), ns)
    assert "not within 0.1 µm" in capsys.readouterr().out  # the timeout cell printed its message
    assert ns["rep"]["rows"] == 10_000
    assert ns["t"].size > 50 and ns["err_rms"] < 0.5  # comp mode on the linear stage: reference followed
    assert ns["worst"] > 0.1
