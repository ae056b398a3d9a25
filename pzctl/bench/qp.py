"""Benchmark of the identification QP: PIQP re-solve time at 1×, 2×, 4× the default operator count,
beside OSQP and scipy (where installed) on the same problems, with the answers' agreement.

The problems are real identification QPs: the database of a simulated actuator of the model's own
structure driven by a rich input with sensor noise, so the constraints are partly active.
PIQP is timed as the daemon uses it: ``update`` with a new database, then ``solve`` (warm, no
reallocation); the scaling, conditioning check and active-set polish of ``IdentQP`` are included in
``identqp_*`` and excluded from ``piqp_*``.
"""

from __future__ import annotations

import time

import numpy as np
import piqp

from pzctl.bench.stats import summarize_us
from pzctl.bench.tick import default_model
from pzctl.ident.database import Database
from pzctl.ident.grids import grids_from_stroke
from pzctl.ident.qp import IdentQP, QPSettings, constraint_matrix
from pzctl.ident.regressor import regressor
from pzctl.mpi.model import forward_axis


def problem(scale: int, n: int = 10000, seed: int = 0, ts: float = 1e-3):
    model = default_model(1, ts=ts, seed=seed, scale=scale)
    p = model.params[0]
    g = grids_from_stroke(5.0, -100.0, 100.0, ts, x0=5.0, n_play=12 * scale, n_sup_pos=3 * scale,
                          n_sup_neg=3 * scale)
    rng = np.random.default_rng(seed)
    t = np.arange(n) * ts
    u = 5 + 4.5 * np.sin(2 * np.pi * 0.9 * t) * np.sin(2 * np.pi * 0.11 * t + 0.4) + 0.2 * rng.standard_normal(n)
    u = np.clip(u, 0.0, 10.0)
    y = forward_axis(p, u)[0] + rng.normal(0, 0.05, n)
    phi, _ = regressor(u - g.x0, y, g)
    half = n // 2
    dbs = [Database.from_regressor(phi[:half], u[:half] - g.x0), Database.from_regressor(phi, u - g.x0)]
    return g, dbs


def _scaled(g, db, ridge=1e-12):
    diag = np.diag(db.A).copy()
    diag[diag <= 0] = 1.0  # never-excited columns: same rule as IdentQP
    d = 1.0 / np.sqrt(diag)
    P = db.A * d[:, None] * d[None, :] + ridge * np.eye(d.size)
    return P, db.b * d, d


def time_piqp(g, dbs, reps: int) -> tuple[dict, np.ndarray]:
    G, x_l, x_u = constraint_matrix(g)
    eps = IdentQP(g).settings.eps_sup * (g.r_h[-1] / np.abs(g.r_s_inv).max())
    h = np.full(G.shape[0], eps)
    P, c, d = _scaled(g, dbs[0])
    s = piqp.DenseSolver()
    st = QPSettings()  # the identifier's own settings
    s.settings.eps_abs, s.settings.eps_rel = st.eps_abs, st.eps_rel
    s.settings.preconditioner_reuse_on_update = True
    s.setup(np.asfortranarray(P), c, None, None, np.asfortranarray(G * d), h, np.full(h.size, np.inf), x_l / d, x_u / d)
    s.solve()
    ns = np.empty(reps, dtype=np.int64)
    for k in range(reps):
        P, c, d = _scaled(g, dbs[k % 2])
        Pf, Gd, xl, xu = np.asfortranarray(P), np.asfortranarray(G * d), x_l / d, x_u / d
        t0 = time.perf_counter_ns()
        s.update(P=Pf, c=c, G=Gd, x_l=xl, x_u=xu)
        status = s.solve()
        ns[k] = time.perf_counter_ns() - t0
        if status != piqp.PIQP_SOLVED:
            raise RuntimeError(f"PIQP failed: {status}")
    P, c, d = _scaled(g, dbs[1])
    s.update(P=np.asfortranarray(P), c=c, G=np.asfortranarray(G * d), x_l=x_l / d, x_u=x_u / d)
    s.solve()
    return summarize_us(ns), s.result.x * d


def time_osqp(g, dbs, reps: int):
    try:
        import osqp
        from scipy import sparse
    except ImportError:
        return None, None
    G, x_l, x_u = constraint_matrix(g)
    eps = IdentQP(g).settings.eps_sup * (g.r_h[-1] / np.abs(g.r_s_inv).max())
    l = np.concatenate((np.full(G.shape[0], eps), x_l))
    u = np.concatenate((np.full(G.shape[0], np.inf), x_u))
    ns = np.empty(reps, dtype=np.int64)
    x = None
    for k in range(reps + 1):
        db = dbs[k % 2] if k < reps else dbs[1]
        P, c, d = _scaled(g, db)
        Ad = sparse.csc_matrix(np.vstack((G * d, np.diag(d))))
        s = osqp.OSQP()
        t0 = time.perf_counter_ns()
        s.setup(sparse.triu(sparse.csc_matrix(P), format="csc"), c, Ad, l, u, verbose=False, eps_abs=1e-9,
                eps_rel=1e-9, max_iter=200000, polishing=False)
        r = s.solve()
        if k < reps:
            ns[k] = time.perf_counter_ns() - t0
        x = r.x * d
    return summarize_us(ns), x


def time_scipy(g, dbs, reps: int):
    from scipy.optimize import LinearConstraint, minimize

    G, x_l, _ = constraint_matrix(g)
    eps = IdentQP(g).settings.eps_sup * (g.r_h[-1] / np.abs(g.r_s_inv).max())
    ns = np.empty(reps, dtype=np.int64)
    x = None
    for k in range(reps + 1):
        db = dbs[k % 2] if k < reps else dbs[1]
        P, c, d = _scaled(g, db)
        Gd = G * d
        lin = [LinearConstraint(Gd, eps, np.inf)]
        bounds = [(lo / di if np.isfinite(lo) else None, None) for lo, di in zip(x_l, d, strict=True)]
        t0 = time.perf_counter_ns()
        def f(w, P=P, c=c):
            return 0.5 * w @ P @ w + c @ w

        def jac(w, P=P, c=c):
            return P @ w + c

        r = minimize(f, np.zeros(d.size), jac=jac,
                     method="SLSQP", constraints=lin, bounds=bounds, options={"maxiter": 1000, "ftol": 1e-14})
        if k < reps:
            ns[k] = time.perf_counter_ns() - t0
        x = r.x * d
    return summarize_us(ns), x


def run(reps: int = 300, scales=(1, 2, 4), others: bool = True) -> dict:
    rows = []
    for scale in scales:
        g, dbs = problem(scale)
        row = {"scale": scale, "n_weights": g.n_params, "n_constraints": int(constraint_matrix(g)[0].shape[0])}
        row["piqp"], x_piqp = time_piqp(g, dbs, reps)
        # the 4x problem is ill-conditioned enough that the daemon's cond check would refuse it;
        # the benchmark solves it anyway to measure scaling (cond reported)
        q = IdentQP(g, QPSettings(max_cond=np.inf))
        ns = np.empty(max(reps // 3, 20), dtype=np.int64)
        for k in range(ns.size):
            t0 = time.perf_counter_ns()
            res = q.solve(dbs[k % 2])
            ns[k] = time.perf_counter_ns() - t0
        row["identqp"] = summarize_us(ns)
        res = q.solve(dbs[1])
        ref = res.w
        assert ref is not None, f"IdentQP found no solution at scale {scale}"
        row["cond_scaled"] = res.cond
        db = dbs[1]

        def cost(w, db=db):
            return float(0.5 * w @ db.A @ w + db.b @ w + 0.5 * db.c)

        j_ref = cost(ref)
        row["cost_identqp"] = j_ref
        row["piqp_vs_identqp_w_max_rel"] = float(np.abs(x_piqp - ref).max() / np.abs(ref).max())
        row["piqp_cost_rel_gap"] = (cost(x_piqp) - j_ref) / abs(j_ref)
        if others:
            for name, fn, n_rep in (("osqp", time_osqp, max(reps // 10, 5)), ("scipy_slsqp", time_scipy, 5)):
                stats, x = fn(g, dbs, n_rep)
                if stats is None or x is None:
                    continue
                row[name] = stats
                row[f"{name}_vs_identqp_w_max_rel"] = float(np.abs(x - ref).max() / np.abs(ref).max())
                row[f"{name}_cost_rel_gap"] = (cost(x) - j_ref) / abs(j_ref)
                row[f"{name}_over_piqp_p50"] = stats["p50_us"] / row["piqp"]["p50_us"]
        rows.append(row)
    base = rows[0]["piqp"]["p50_us"]
    for r in rows:
        r["piqp_p50_vs_1x"] = r["piqp"]["p50_us"] / base
    return {"rows": rows, "target": {"piqp_p50_us": 100.0, "met": rows[0]["piqp"]["p50_us"] <= 100.0}}
