"""The core benchmarks run and report their figures (no timing assertions: these machines are shared)."""

import json
import subprocess
import sys


def _bench(*args):
    proc = subprocess.run([sys.executable, "-m", "pzctl", "bench", *args, "--json"], capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_bench_tick_reports_percentiles_and_reference():
    res = _bench("tick", "--ticks", "3000")
    for key in ("tick", "reference"):
        s = res[key]
        assert s["n"] == 3000 and 0 < s["p50_us"] <= s["p99_us"] <= s["p99_9_us"] <= s["max_us"]
    # the ratio is what it says: the reference tick's median over the product tick's, from the same run
    assert res["ratio_p50"] == res["reference"]["p50_us"] / res["tick"]["p50_us"]
    assert res["sizes"]["weights_per_axis"] == 27
    assert res["targets"]["p50_met"] == (res["tick"]["p50_us"] <= res["targets"]["p50_us"])


def test_bench_qp_solvers_agree():
    res = _bench("qp", "--reps", "20")
    rows = res["rows"]
    assert [r["scale"] for r in rows] == [1, 2, 4]
    assert rows[0]["n_weights"] == 27
    for r in rows:
        # PIQP's answer is as good as the polished one: cost within 1e-4 relative
        assert abs(r["piqp_cost_rel_gap"]) < 1e-4
        if "osqp" in r:
            assert abs(r["osqp_cost_rel_gap"]) < 1e-4
