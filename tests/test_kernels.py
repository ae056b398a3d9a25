"""The compiled sample loops (pzctl.mpi.kernels, numba) against their numpy reference paths.

Bit for bit where both do the same IEEE operations in the same order (play clamps, creep blend), 1e-12
for the state-space block filter (numpy's dot may sum in another order). Seeds: a fixed set in the
suite plus one drawn per run (printed on failure)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from pzctl.mpi import kernels
from pzctl.mpi.operators import clamp_scan, creep_bank, play_bank

pytestmark = pytest.mark.skipif(not kernels.numba_enabled(), reason="numba not installed: nothing compiled")

SEEDS = [0, 1, 7, int(np.random.SeedSequence().entropy % 2**31)]


def _signal(rng: np.random.Generator, n: int) -> np.ndarray:
    t = np.arange(n)
    x = 3 * np.sin(2 * np.pi * t / rng.uniform(50, 900)) + rng.normal(0, rng.uniform(0, 0.5), n)
    x[rng.integers(0, n, 5)] = rng.uniform(-1e6, 1e6, 5)  # huge jumps
    x[n // 3 : n // 3 + 20] = x[n // 3]  # repeated samples
    return x


@pytest.mark.parametrize("seed", SEEDS)
def test_creep_bank_compiled_equals_reference_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    x = _signal(rng, int(rng.integers(1, 3000)))
    r = np.array([0.0, rng.uniform(0.1, 2.0), 1e-300])
    lam = np.array([1.0, 10.0, 1e4, 0.0])
    z0 = rng.normal(0, 1, (r.size, lam.size))
    got = creep_bank(x, r, lam, 1e-4, z0)
    with kernels.disabled():
        ref = creep_bank(x, r, lam, 1e-4, z0)
    assert got.shape == ref.shape == (x.size, r.size, lam.size)
    assert np.array_equal(got, ref), f"seed {seed}"


def test_creep_bank_does_not_modify_the_callers_state():
    z0 = np.ones((2, 2))
    creep_bank(np.linspace(0, 5, 100), np.array([0.0, 0.5]), np.array([1.0, 100.0]), 1e-3, z0)
    assert np.array_equal(z0, np.ones((2, 2)))


@pytest.mark.parametrize("seed", SEEDS)
def test_clamp_scan_compiled_equals_reference_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    x = _signal(rng, int(rng.integers(1, 5000)))
    r = np.sort(rng.uniform(0, 4, 11))
    r[0] = 0.0
    z0 = rng.normal(0, 1, r.size)
    got = play_bank(x, r, z0)
    with kernels.disabled():
        ref = play_bank(x, r, z0)
    assert np.array_equal(got, ref), f"seed {seed}"


def test_clamp_scan_nan_and_inf_bounds_agree():
    lo = np.array([[0.0, -np.inf], [np.nan, 1.0], [2.0, -np.inf], [-1.0, 0.0]])
    hi = np.array([[1.0, np.inf], [np.nan, 2.0], [np.inf, 0.0], [-0.5, 0.5]])
    got = clamp_scan(lo, hi, np.zeros(2))
    with kernels.disabled():
        ref = clamp_scan(lo, hi, np.zeros(2))
    assert np.array_equal(got, ref, equal_nan=True)
    assert np.isnan(got[1, 0]) and np.isnan(got[2, 0])  # NaN propagates like numpy's max/min
    assert clamp_scan(np.empty((0, 3)), np.empty((0, 3))).shape == (0, 3)


@pytest.mark.parametrize("seed", SEEDS[:2])
def test_decoupler_block_filter_compiled_equals_reference(seed):
    from pzctl import resources
    from pzctl.control.decoupler import load_decoupler

    path = resources.shipped(resources.SIM_CONFIG).parent / "decoupler-xyz200m.yaml"
    rng = np.random.default_rng(seed)
    Y = rng.normal(0, 30, (4000, 3))
    a, b = load_decoupler(path), load_decoupler(path)
    got = np.vstack([a.decouple(Y[:1500]), a.decouple(Y[1500:])])  # state carried across blocks
    with kernels.disabled():
        ref = np.vstack([b.decouple(Y[:1500]), b.decouple(Y[1500:])])
    assert np.abs(got - ref).max() <= 1e-12 * max(1.0, np.abs(ref).max())
    assert np.abs(got - Y).max() > 1e-3  # it did filter something


@pytest.mark.parametrize("decoupled", [False, True])
def test_online_identification_unchanged_by_the_kernels(decoupled):
    """The daemon's identifier (sim config: 3 axes, default grids) over the same stream with and without
    the compiled kernels. Without the decoupler every step is bit for bit, so are the published models;
    with it, the block filter's 1e-12-level summation-order differences pass through the QP (an interior
    point method stopping at a tolerance): measured 3e-12 on weights of up to 100, so 1e-12 relative."""
    from pzctl.bench.solver import _config, _stream
    from pzctl.daemon.model import build_initial
    from pzctl.daemon.solver import make_identifier

    cfg = _config(1000.0, None)  # n_k = 500: a small, fast stream
    plumb = build_initial(cfg)
    fast, ref = make_identifier(cfg, plumb), make_identifier(cfg, plumb)
    if not decoupled:
        fast.decoupler = ref.decoupler = None
    n_db = fast.n_t + 2
    U, Y = _stream(cfg, n_db, fast.n_k, 3)
    ups_f = fast.push(U, Y)
    with kernels.disabled():
        ups_r = ref.push(U, Y)
    models = [(f.model, r.model) for f, r in zip(ups_f, ups_r, strict=True) if f.model is not None]
    assert len(models) >= 2 and all(r is not None for _, r in models)
    for f, r in models:
        vf, vr = f.to_vector(), r.to_vector()
        if decoupled:
            assert np.abs(vf - vr).max() <= 1e-12 * np.abs(vr).max()
        else:
            assert np.array_equal(vf, vr)
    assert fast.counters == ref.counters


def test_without_numba_the_reference_runs():
    """numba unavailable (import blocked): the kernels report None and the operators still work."""
    code = ("import sys; sys.modules['numba'] = None\n"
            "import numpy as np\n"
            "from pzctl.mpi import kernels\n"
            "from pzctl.mpi.operators import creep_bank, play_bank\n"
            "assert kernels.kernel('creep_scan') is None and not kernels.numba_enabled()\n"
            "z = creep_bank(np.linspace(0, 3, 50), np.array([0.0, 0.5]), np.array([1.0, 10.0]), 1e-3)\n"
            "p = play_bank(np.linspace(0, 3, 50), np.array([0.0, 0.5]))\n"
            "from pzctl.bench.tick import default_model\n"
            "from pzctl.mpi.compensator import Compensator\n"
            "c = Compensator(default_model()); u = np.empty(3); c.step(np.zeros(3), u); c.commit(u)\n"
            "assert not c._fast and np.isfinite(u).all()\n"
            "from pzctl import resources\n"
            "from pzctl.sim.stage import load_stage\n"
            "st = load_stage(resources.shipped(resources.SIM_CONFIG).parent / 'xyz200m-sim.yaml', ts=1e-4)\n"
            "assert st._fast_step is None and np.isfinite(st.step(np.full(3, 5.0))).all()\n"
            "from types import SimpleNamespace as NS\n"
            "from pzctl.control.law import ControlLaw\n"
            "ax = [NS(v_min=0, v_max=10, u_center=5, gain_um_per_v=20, slew_v_per_s=1e4, safe_v=5)] * 3\n"
            "law = ControlLaw(ax, 2e-4, Compensator(default_model()))\n"
            "assert law._tail is None and law.step(0.0, np.zeros(3), True) == 0\n"
            "from pzctl.ident.regressor import regressor_database\n"
            "from pzctl.ident.grids import grids_from_stroke\n"
            "g = grids_from_stroke(5.0, -100.0, 100.0, 1e-4, x0=5.0)\n"
            "db, _ = regressor_database(np.linspace(-2, 2, 300), np.linspace(-40, 40, 300), g)\n"
            "assert db.n == 300 and np.isfinite(db.A).all()\n"
            "print(z.shape, p.shape)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PZCTL_NO_NUMBA": ""})
    assert r.returncode == 0, r.stderr
    assert "(50, 2, 2) (50, 2)" in r.stdout


# ---- the simulated stage's compiled sample (kernels.stage_step_py) ----------------------------------------


def _stage_pair(overrides=None, seed=0, ts=1e-4):
    from pzctl.sim.stage import load_stage

    from pzctl import resources

    path = resources.shipped(resources.SIM_CONFIG).parent / "xyz200m-sim.yaml"
    fast = load_stage(path, seed=seed, ts=ts, overrides=overrides)
    with kernels.disabled():
        ref = load_stage(path, seed=seed, ts=ts, overrides=overrides)
    return fast, ref


def _stage_input(rng, n):
    t = np.arange(n)[:, None]
    U = 5 + 4.5 * np.sin(2 * np.pi * t / rng.uniform(200, 2000, 3)) + rng.normal(0, 0.3, (n, 3))
    U[n // 2 : n // 2 + 50] = 60.0  # beyond the rails (and a slew-limited jump)
    U[n // 3] = -1e6
    return U


@pytest.mark.parametrize("seed", SEEDS[:3])
def test_stage_step_compiled_equals_numpy_unquantised(seed):
    """Without quantisation: outputs and states to 1e-12 relative (the linear part is summed in another
    order: the numpy path folds the hysteresis weights into one dense matrix), through reset."""
    quiet = {"axes": {a: {"sensor": {"resolution_um": 0.0}} for a in "xyz"}}
    fast, ref = _stage_pair(quiet, seed=seed)
    assert fast._fast_step is not None and ref._fast_step is None
    rng = np.random.default_rng(seed)
    U = _stage_input(rng, 6000)
    for rep in range(2):
        yf = np.array([fast.step(u) for u in U])
        yr = np.array([ref.step(u) for u in U])
        scale = np.abs(yr).max()
        assert np.abs(yf - yr).max() <= 1e-12 * scale, (seed, rep)
        assert np.array_equal(fast._vprev, ref._vprev) and fast.k == ref.k
        assert np.abs(fast._w - ref._w).max() <= 1e-12 * max(1.0, np.abs(ref._w).max())
        fast.reset()
        ref.reset()
    out = np.empty(3)
    assert fast.step(np.full(3, 5.0), out) is out  # the allocation-free form


def test_stage_step_compiled_quantised_differs_by_at_most_one_lsb_rarely():
    fast, ref = _stage_pair(seed=4)
    assert fast._fast_step is not None
    U = _stage_input(np.random.default_rng(4), 20000)
    yf = np.array([fast.step(u) for u in U])
    yr = np.array([ref.step(u) for u in U])
    lsb = fast._lsb.max()
    assert np.mean(yf == yr) > 0.999  # as tests/test_stage.py accepts between step and simulate
    assert np.abs(yf - yr).max() <= lsb * 1.0000001


def test_stage_step_other_effects_keep_the_numpy_path():
    for eff in ({"rate_dependence": {"enabled": True}}, {"delay": {"enabled": True, "samples": 2}},
                {"drift": {"enabled": True}}, {"periodic_disturbance": {"enabled": True}}):
        fast, _ = _stage_pair({"effects": eff})
        assert fast._fast_step is None, eff
        assert np.isfinite(fast.step(np.full(3, 5.0))).all()


def test_daemon_runs_and_swaps_without_numba(tmp_path):
    """numba's import blocked in every process of the daemon (a sitecustomize on PYTHONPATH): the loop,
    the simulated stage and the solver run their numpy paths; the shipped sim config starts, tracks,
    identifies and installs new weights."""
    import time
    from pathlib import Path

    import yaml
    from daemon_helpers import TESTS_DIR, DaemonProc

    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text("import sys\nsys.modules['numba'] = None  # blocked: ImportError\n")
    probe = site / "probe.py"
    probe.write_text("from pzctl.mpi import kernels\nprint(kernels.numba_enabled())\n")
    env = {"PYTHONPATH": os.pathsep.join((str(site), TESTS_DIR, os.environ.get("PYTHONPATH", ""))),
           "PZCTL_NO_NUMBA": ""}
    r = subprocess.run([sys.executable, str(probe)], capture_output=True, text=True, timeout=60,
                       env={**os.environ, **env})
    assert r.stdout.strip() == "False", r.stderr  # the block works in a fresh interpreter
    root = Path(__file__).resolve().parents[1] / "config"
    raw = yaml.safe_load((root / "pzctl-sim.yaml").read_text())
    raw.update(name="nonumba", runtime_dir=str(tmp_path / "rt"), state_dir=str(tmp_path / "state"))
    raw["loop"].update(rate_hz=2000.0, max_missed_ms=3.6e6, cpu=None)
    raw["driver"]["options"]["stage_config"] = str(root / "xyz200m-sim.yaml")
    for key in ("decoupler", "servo"):
        if raw["control"].get(key):
            raw["control"][key] = str(root / raw["control"][key])
    raw["ident"].pop("database_s", None)
    raw["ident"].pop("window_s", None)
    raw["ident"].update(n_k=400, n_t=3)
    with DaemonProc(tmp_path, yaml.safe_dump(raw), name="nonumba", env=env) as d, d.client() as c:
        c.track("circle")
        deadline = time.monotonic() + 120
        st = c.status()
        while time.monotonic() < deadline and not st["weights"]["swaps"]:
            time.sleep(0.5)
            st = c.status()
        assert st["state"] == "running" and st["fault"] is None, st
        assert st["weights"]["swaps"] > 0 and st["solver"]["solves"] > 0, st["solver"]
    assert "Traceback" not in d.log_text()


@pytest.mark.parametrize("seed", [0, 1, int(np.random.SeedSequence().entropy % 2**31)])
def test_superposition_inverse_compiled_equals_numpy_bit_for_bit(seed):
    """params.superposition_inverse through kernels.sup_inverse (a process with numba loaded) and its
    numpy code give the same bits: zero threshold anywhere (also first and last), weights over 12 decades,
    negative partial weights, and the involution."""
    from pzctl.mpi.params import superposition_inverse

    assert kernels.kernel("sup_inverse") is not None
    rng = np.random.default_rng(seed)
    for _ in range(200):
        n = int(rng.integers(1, 16))
        i0 = int(rng.integers(0, n))
        r = np.zeros(n)
        r[i0 + 1 :] = np.cumsum(rng.uniform(0.01, 5, n - i0 - 1))
        r[:i0] = -np.cumsum(rng.uniform(0.01, 5, i0))[::-1]
        w = rng.uniform(-0.05, 1, n) * 10.0 ** rng.uniform(-6, 6)
        w[i0] = abs(w[i0]) + 1e-3
        a = superposition_inverse(r, w)
        with kernels.disabled():
            b = superposition_inverse(r, w)
            bb = superposition_inverse(*b)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        aa = superposition_inverse(*a)
        assert np.array_equal(aa[0], bb[0]) and np.array_equal(aa[1], bb[1])
