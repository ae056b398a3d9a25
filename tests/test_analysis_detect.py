"""Detection rules of the model-discrepancy analysis that come from the record itself (issue 15, round 4).

- the placebo null (``diagnose.placebo_gains``): shifted/reversed copies of the twin's own output absorb a
  mismatch that repeats with a periodic input, not a cause aligned with the input in time;
- tones on a repeating input are searched on the period-differenced residual: the plant's answer to the
  input cancels, a disturbance stays (``effects.period_difference``, ``fit_periodic``);
- the suite's sample of the benchmark: effect-free records of the two written-for-the-purpose families,
  fixed evaluation seeds (never used to set anything; ``pzctl bench analyze`` draws fresh ones).
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from pzctl.sim.scenarios import Case, case_record

from pzctl.analysis.diagnose import PLACEBO_DRAWS, placebo_gains

FS = 2000.0
#: evaluation seeds (docs/analysis.md: thresholds were set on stage seeds 0–12 and noise seeds 0–99)
EVAL_SEEDS = (47, 48, 2024)


def _rows(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.arange(200, int(0.6 * n)), np.arange(int(0.6 * n), int(0.8 * n))


def test_placebo_null_absorbs_a_mismatch_that_repeats_with_the_input():
    """A 0.3 Hz circle: the twin's mismatch is a 3rd harmonic of the input (a hysteresis class the twin
    does not reach; it repeats every period). The saturation cause's placebo columns (clipped ends and
    rate of shifted/reversed copies of the twin's own output) are periodic with the same period and
    explain much of it: the null is high, a cause must beat it."""
    ts = 1.0 / FS
    t = np.arange(int(20 * FS)) * ts
    w = 2 * np.pi * 0.3
    Yh = np.column_stack([20 * np.sin(w * t), 20 * np.cos(w * t)])
    rng = np.random.default_rng(EVAL_SEEDS[2])
    r = 0.5 * np.sin(3 * w * t + 1.1) + 0.01 * rng.standard_normal(t.size)
    fit, ch = _rows(t.size)
    null = placebo_gains("saturation", Yh, r, fit, ch, 0, ts, seed=EVAL_SEEDS[0])
    assert null.size == PLACEBO_DRAWS
    assert float(np.max(null)) > 0.1, null  # (measured 0.19; a cause aligned in time gains ~1)
    # a 2nd harmonic (an even mismatch) is what the cross-coupling term's columns (the other axis's
    # output and its square: a cosine squared on a circle) span: its placebos absorb most of it
    r2 = 0.5 * np.sin(2 * w * t + 0.4) + 0.01 * rng.standard_normal(t.size)
    assert float(np.max(placebo_gains("cross_coupling", Yh, r2, fit, ch, 0, ts, seed=EVAL_SEEDS[0]))) > 0.5


def test_placebo_null_does_not_absorb_a_cause_aligned_with_the_input():
    """A random multisine: the residual is a latency's signature (the output's rate × 3 samples) — the
    delay's column aligned with the input explains ~all of it; its placebos (the same rate, shifted in
    time) explain almost nothing, so the null stays far below."""
    ts = 1.0 / FS
    n = int(20 * FS)
    t = np.arange(n) * ts
    rng = np.random.default_rng(EVAL_SEEDS[1])
    f = rng.uniform(0.1, 20.0, 12)
    Yh = np.column_stack([sum(np.sin(2 * np.pi * fk * t + rng.uniform(0, 6)) for fk in f) for _ in range(2)])
    r = -3 * ts * np.gradient(Yh[:, 0]) / ts + 1e-4 * rng.standard_normal(n)
    fit, ch = _rows(n)
    null = placebo_gains("delay", Yh, r, fit, ch, 0, ts, seed=EVAL_SEEDS[0])
    aligned = np.column_stack([np.gradient(Yh[:, 0]), np.ones(n)])
    c, *_ = np.linalg.lstsq(aligned[fit], r[fit], rcond=None)
    g_aligned = 1 - np.linalg.norm(r[ch] - aligned[ch] @ c) / np.linalg.norm(r[ch])
    assert g_aligned > 0.9
    assert float(np.max(null)) < 0.2, null
    assert placebo_gains("drift", Yh, r, fit, ch, 0, ts).size == 0  # drift: its cross-prediction instead


@cache
def _tone_only(family: str, seed: int, tone: float | None, seconds: float = 20.0):
    """A periodic-trajectory record of ``family`` (effect-free, or with a hidden tone on x), analysed for
    the tone candidate only (the nominal twin in full)."""
    from pzctl.analysis.diagnose import analyze

    causes: dict = {}
    params: dict = {}
    if tone is not None:
        causes = {"periodic_disturbance": "x"}
        params = {"periodic_disturbance": {"freq_hz": tone, "amplitude_um": 0.6, "phase_deg": 40.0}}
    rec = case_record(Case(family, "periodic", causes, params, seed), seconds=seconds, fs=FS)
    return analyze(rec, None, causes=("periodic_disturbance",))


def test_effect_free_relay_plant_on_a_circle_names_no_disturbance():
    """preisach_lag on the paper's circle (0.3 Hz; seed 47 draws it): the relay grid's staircase
    leaves lines at 23 × 0.3 Hz and beyond, which main named periodic_disturbance (6.9 Hz, 0.44 µm). On the
    period-differenced residual the staircase cancels; what does not (creep still settling) is refused as
    leakage of the harmonic."""
    res = _tone_only("preisach_lag", EVAL_SEEDS[0], None)
    assert res.to_dict()["excitation"]["repeats_at_hz"] == pytest.approx(0.3, abs=1e-3)
    assert res.cause == "none", [(r.cause, r.axis, r.evidence.get("peak_hz")) for r in res.ranked]


def test_disturbance_on_a_circle_is_found_on_the_differenced_residual():
    """The positive control on the same plant and input: a 0.6 µm tone at 137.33 Hz on x (not a multiple
    of 0.3 Hz) is named on x, at its frequency (±0.05 Hz) and amplitude (±30 %)."""
    res = _tone_only("preisach_lag", EVAL_SEEDS[0], 137.33)
    assert res.cause == "periodic_disturbance" and res.axis == ("x",), [
        (r.cause, r.axis, r.significant, r.evidence.get("not_significant_because")) for r in res.ranked]
    assert abs(res.params["freq_hz"] - 137.33) < 0.05
    assert 0.7 * 0.6 <= res.params["amplitude_um"] <= 1.3 * 0.6
    assert res.ranked[0].evidence["period_lag_samples"] == pytest.approx(FS / 0.3, abs=0.5)


def test_bench_sample_on_evaluation_seeds(capsys):
    """The suite's sample of ``pzctl bench analyze`` (short records, fixed evaluation seeds 2024018–20:
    effect-free stage and boucwen_wiener on multisine + steps, and a gauge error on a preisach_lag
    triangle): no false alarm on the two effect-free records, and the gauge error on a record without
    steps is answered "not identifiable" (with why), not named as something else."""
    import json

    from pzctl.cli import main

    rc = main(["bench", "analyze", "--cases", "3", "--seed-base", "2024018", "--seconds", "6", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    rows = {r["seed"]: r for r in out["rows"]}
    assert all("error" not in r for r in rows.values()), [r.get("error") for r in rows.values()]
    assert [rows[s]["kind"] for s in (2024018, 2024019, 2024020)] == ["null", "null", "single"]
    assert out["false_alarm_rate"] == {"n": 2, "k": 0, "rate": 0.0}, [(r["named"], r["axis"]) for r in out["rows"]]
    single = rows[2024020]
    assert single["causes"] == {"sensor_nonlinearity": "y"}
    assert single["declared_not_identifiable"] == ["sensor_nonlinearity"]
    assert single["named"] != "sensor_nonlinearity"
    assert out["singles_declared_not_identifiable"] == 1


def test_bench_stopped_by_sigterm_still_writes_its_result():
    """A benchmark cut by a `timeout` (SIGTERM) writes the JSON of the cases it finished, says so, and
    exits 0: a real subprocess, a real signal sent after the first case's verdict line."""
    import json
    import signal
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "pzctl", "bench", "analyze", "--cases", "40", "--seed-base",
                          "2024019", "--seconds", "2.5", "--families", "boucwen_wiener", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert p.stderr is not None
        line = p.stderr.readline()  # blocks until the first case is finished (or the process died)
        assert line.startswith("seed 2024019"), line
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=300)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    d = json.loads(out)
    assert d["stopped_early"]["cases_requested"] == 40
    assert 1 <= d["stopped_early"]["cases_finished"] == d["cases"] == len(d["rows"]) < 40
