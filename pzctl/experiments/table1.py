"""The paper's experiment (Table 1) through the daemon's own code: the shipped config, the daemon's loop
(:mod:`pzctl.experiments.session`), its identifier and its prepared-swap path.

Columns: ``nrmse`` (mode open: u = u_center + r/gain, the stage's calibration convention), ``nrmse_c``
(mode comp: inverse-mPI compensator with online identification over recursive databases) and
``nrmse_cd`` (mode comp+dec: plus the decoupling controller of paper Fig. 4, the config's
``control.decoupler``). Each column is one daemon session in that mode, started like the daemon starts
(its start-up identification, ``ident.startup_s``), at ``rate_hz`` (default 2 kHz, the demo's rate; the
identification window is set in seconds, so the rate does not change what the identifier sees).

Two forms:

- **sequence** (the paper's setting: non-periodic tracking): one session runs sinusoid x, sinusoid y,
  circle, rectangle, Lissajous 1, Lissajous 2 back to back (each after the daemon's approach ramp from
  where the previous one ended); each row is measured over the first ``periods`` periods of its
  trajectory, with no warm-up on it; the recursive databases carry over from one trajectory to the next;
- **warm-up** (per row): the same session order, but each trajectory first runs ``warmup_periods``
  periods (identification running, nothing measured), then ``periods`` measured periods.

NRMSE = ‖r − y‖₂/‖r‖₂ (``pzctl.metrics.nrmse_paper``) per axis over the measured samples, as the daemon
records them (a row's y is the position read at the start of its tick). The "Sinusoid" rows are the
driven axis of ``sinusoid_x`` (x row) and ``sinusoid_y`` (y row); the still axis of those gives the
cross-talk figure (µm rms).
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pzctl import resources
from pzctl.metrics import nrmse_paper

#: Table 1 of the paper: (row, axis) → (NRMSE, NRMSE_c, NRMSE_cd)
PAPER: dict[tuple[str, str], tuple[float, float, float]] = {
    ("sinusoid", "x"): (0.1299, 0.0263, 0.0163),
    ("circle", "x"): (0.1597, 0.0251, 0.0171),
    ("rectangle", "x"): (0.1256, 0.0154, 0.0112),
    ("lissajous1", "x"): (0.1356, 0.0224, 0.0131),
    ("lissajous2", "x"): (0.2082, 0.0310, 0.0116),
    ("sinusoid", "y"): (0.1201, 0.0331, 0.0198),
    ("circle", "y"): (0.1495, 0.0283, 0.0146),
    ("rectangle", "y"): (0.1961, 0.0170, 0.0165),
    ("lissajous1", "y"): (0.1389, 0.0322, 0.0145),
    ("lissajous2", "y"): (0.1851, 0.0243, 0.0095),
}
ROW_ORDER = ("sinusoid", "circle", "rectangle", "lissajous1", "lissajous2")
#: the session's trajectory order (the paper's list), and which rows each one gives
SEQUENCE = ("sinusoid_x", "sinusoid_y", "circle", "rectangle", "lissajous1", "lissajous2")
MODES = {"none": "open", "c": "comp", "cd": "comp+dec"}
COLUMNS = {"none": "nrmse", "c": "nrmse_c", "cd": "nrmse_cd"}
DEFAULT_CONFIG = resources.shipped(resources.SIM_CONFIG)  # package data: works after a wheel install
DEFAULT_RATE_HZ = 2000.0


def trajectory_for(row: str, axis: str) -> str:
    return f"sinusoid_{axis}" if row == "sinusoid" else row


def rows_of(name: str) -> list[tuple[str, str]]:
    """(row, axis) pairs a trajectory of the sequence measures."""
    if name.startswith("sinusoid_"):
        return [("sinusoid", name[-1])]
    return [(name, "x"), (name, "y")]


def experiment_config(path: str | Path = DEFAULT_CONFIG, rate_hz: float | None = DEFAULT_RATE_HZ,
                      patch: dict | None = None):
    """The daemon config at ``path`` (relative paths stay relative to its directory), with loop.rate_hz
    set to ``rate_hz`` (None: the file's) and nested ``patch`` applied, validated like the daemon's."""
    from pzctl.daemon.config import check_driver_options, load_yaml_lines, parse_config
    from pzctl.errors import ConfigError

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError("--config", str(path), f"a readable daemon config ({exc.strerror})") from None
    data, lines = load_yaml_lines(text, str(path))
    if rate_hz is not None:
        data.setdefault("loop", {})["rate_hz"] = float(rate_hz)
    for key, val in (patch or {}).items():
        d = data
        parts = key.split(".")
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = val
    cfg = parse_config(data, lines, str(path), str(path.resolve().parent))
    check_driver_options(cfg, lines)
    return cfg


def _nrmse(r: np.ndarray, y: np.ndarray) -> float | None:
    """The paper's NRMSE; None where the reference does not move (a still axis: see rms/mean |e|)."""
    return nrmse_paper(r, y) if float(np.ptp(r)) > 0.0 else None


def run_session(cfg, mode: str, names: Sequence[str] = SEQUENCE, *, periods: float = 2.0,
                warmup_periods: float = 0.0, seed: int | None = None, solve_latency_s: float | None = None,
                keep_signals: bool = False, overrides: dict | None = None) -> dict[str, Any]:
    """One daemon session in ``mode`` (open, comp, comp+dec): start-up, then each trajectory of ``names``
    back to back, measured over ``periods`` periods after ``warmup_periods``. Returns per trajectory the
    per-axis NRMSE, rms error and mean |error| (µm)."""
    from pzctl.experiments.session import SOLVE_LATENCY_S, Session

    t0 = time.perf_counter()
    lat = SOLVE_LATENCY_S if solve_latency_s is None else solve_latency_s
    out: dict[str, Any] = {"mode": mode, "trajectories": {}}
    # the open column does not use the model: that session skips the identification (cheaper, same output)
    with Session(cfg, seed=seed, solve_latency_s=lat, overrides=overrides, adapt=mode != "open") as s:
        out["startup_s"] = s.startup()  # in the config's mode, as the daemon starts
        if mode != cfg.mode:
            s.mode(mode)  # what a user does next: pzctl mode MODE
        for name in names:
            t_start, T = s.track(name)
            a = t_start + warmup_periods * T
            b = a + periods * T
            s.run(b - s.t)
            rec = s.recording().window(a, b)
            axes = {}
            for i, ax in enumerate(cfg.axis_names):
                e = rec.r[:, i] - rec.y[:, i]
                axes[ax] = {"nrmse": _nrmse(rec.r[:, i], rec.y[:, i]), "rms_um": float(np.sqrt(np.mean(e * e))),
                            "mean_abs_um": float(np.mean(np.abs(e)))}
            tr: dict[str, Any] = {"period_s": T, "t_start": a, "samples": int(rec.t.size), "axes": axes}
            if keep_signals:
                tr["t"], tr["R"], tr["Y"] = rec.t, rec.r, rec.y
            out["trajectories"][name] = tr
        st = s.stats
        out["databases"] = st.databases
        out["published"] = st.published
        out["swaps"] = s.loop.swaps
        out["solve_ms_median"] = float(np.median(st.solve_s) * 1e3) if st.solve_s else None
        out["ticks"] = st.ticks
    out["seconds"] = time.perf_counter() - t0
    return out


def _table(sessions: dict[str, dict[str, Any]], names: Sequence[str]) -> list[dict[str, Any]]:
    rows = []
    for name in names:
        for row, axis in rows_of(name):
            v = {col: sessions[m]["trajectories"][name]["axes"][axis]["nrmse"] for m, col in COLUMNS.items()
                 if m in sessions}
            c, cd = v.get("nrmse_c"), v.get("nrmse_cd")
            p = PAPER[(row, axis)]
            rows.append({
                "trajectory": row, "axis": axis, "run": name,
                "nrmse": v.get("nrmse"), "nrmse_c": c, "nrmse_cd": cd,
                "improvement": (1.0 - cd / c) if c and cd is not None else None,
                "paper": {"nrmse": p[0], "nrmse_c": p[1], "nrmse_cd": p[2], "improvement": 1.0 - p[2] / p[1]},
            })
    rows.sort(key=lambda r: (r["axis"], ROW_ORDER.index(r["trajectory"])))
    return rows


def _cross_talk(sessions: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
    out = {}
    for axis, other in (("x", "y"), ("y", "x")):
        name = f"sinusoid_{axis}"
        if all(name in s["trajectories"] for s in sessions.values()):
            out[f"{other} while {axis} moves"] = {m: s["trajectories"][name]["axes"][other]["rms_um"]
                                                   for m, s in sessions.items()}
    return out


def _warm(form: str, warmup_periods: float) -> float:
    return 0.0 if form == "sequence" else warmup_periods


def run_table1(config_path: str | Path = DEFAULT_CONFIG, *, rate_hz: float | None = DEFAULT_RATE_HZ,
               seed: int | None = None, periods: float = 2.0, warmup_periods: float = 3.0,
               forms: Sequence[str] = ("sequence", "warmup"), names: Sequence[str] = SEQUENCE,
               solve_latency_s: float | None = None, keep_signals: bool = False, overrides: dict | None = None,
               jobs: int | None = None, log=None) -> dict[str, Any]:
    """Both forms of the table. Returns ``{"rows": warm-up form rows, "sequence": sequence form rows,
    "cross_talk_rms_um", "settings", "sessions", "seconds"}`` (a form not run is absent)."""
    from pzctl.experiments.session import SOLVE_LATENCY_S

    t0 = time.perf_counter()
    cfg = experiment_config(config_path, rate_hz)
    if cfg.decoupler is None:
        from pzctl.errors import ConfigError

        raise ConfigError("control.decoupler", None, f"a decoupler file in {config_path} (column NRMSE_cd)")
    result: dict[str, Any] = {}
    sessions_all: dict[str, Any] = {}
    jobs_list = [(form, m, mode) for form in forms for m, mode in MODES.items()]
    kw: dict[str, Any] = {"periods": periods, "seed": seed, "solve_latency_s": solve_latency_s,
                          "keep_signals": keep_signals, "overrides": overrides}
    done: dict[tuple[str, str], dict[str, Any]] = {}
    n_jobs = max(1, min(int(jobs or os.cpu_count() or 1), len(jobs_list)))
    if n_jobs == 1:
        for form, m, mode in jobs_list:
            if log:
                log(f"{form} form: session in mode {mode} …")
            done[(form, m)] = run_session(cfg, mode, names, warmup_periods=_warm(form, warmup_periods), **kw)
    else:
        # the six sessions are independent (each its own loop, stage, shared memory): one process each
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if log:
            log(f"{len(jobs_list)} sessions (2 forms × 3 modes) in {n_jobs} processes …")
        with ProcessPoolExecutor(n_jobs, mp_context=mp.get_context("spawn")) as ex:
            futs = {(form, m): ex.submit(run_session, cfg, mode, names, warmup_periods=_warm(form, warmup_periods),
                                         **kw) for form, m, mode in jobs_list}
            for job, f in futs.items():
                done[job] = f.result()
    for form in forms:
        sessions = {m: done[(form, m)] for m in MODES}
        result["sequence" if form == "sequence" else "rows"] = _table(sessions, names)
        result["cross_talk_rms_um" if form == "warmup" else "sequence_cross_talk_rms_um"] = _cross_talk(sessions)
        sessions_all[form] = sessions
    id_opts = cfg.ident_options
    result["settings"] = {
        "config": str(config_path), "rate_hz": cfg.rate_hz, "seed": seed, "periods": periods,
        "warmup_periods": warmup_periods, "forms": list(forms),
        "ident": {"n_k": id_opts.get("n_k"), "n_t": id_opts.get("n_t"),
                  "database_s": id_opts.get("n_k", 0) / cfg.rate_hz, "startup_s": cfg.ident_startup_s,
                  "grid": cfg.model_options.get("grid")},
        "jobs": n_jobs, "decoupler": cfg.decoupler,
        "solve_latency_s": SOLVE_LATENCY_S if solve_latency_s is None else solve_latency_s,
        "initial_model": cfg.model_initial, "stage": cfg.driver_options.get("stage_config"),
    }
    result["sessions"] = {form: {m: {k: v for k, v in s.items() if k != "trajectories"} for m, s in ss.items()}
                          for form, ss in sessions_all.items()}
    if keep_signals:
        result["signals"] = sessions_all
    result["seconds"] = time.perf_counter() - t0
    return result


def checks(result: dict[str, Any]) -> dict[str, Any]:
    """The issue's calibration and prediction checks, per form and row.

    Calibration: NRMSE within ±25 % of the paper's, NRMSE_c within ±30 %. Prediction (not tuned for):
    NRMSE_cd ≤ the paper's; improvement c→cd ≥ the paper's (the issue asks it in ≥ 7 of 10 rows)."""
    out: dict[str, Any] = {}
    for key in ("sequence", "rows"):
        if key not in result:
            continue
        rows = []
        for r in result[key]:
            p = r["paper"]
            rows.append({
                "trajectory": r["trajectory"], "axis": r["axis"],
                "nrmse_within_25pct": abs(r["nrmse"] / p["nrmse"] - 1.0) <= 0.25,
                "nrmse_c_within_30pct": abs(r["nrmse_c"] / p["nrmse_c"] - 1.0) <= 0.30,
                "cd_le_paper": r["nrmse_cd"] <= p["nrmse_cd"],
                "improvement_ge_paper": r["improvement"] >= p["improvement"],
            })
        out["sequence" if key == "sequence" else "warmup"] = {
            "rows": rows,
            "calibrated_rows": sum(x["nrmse_within_25pct"] and x["nrmse_c_within_30pct"] for x in rows),
            "cd_le_paper_rows": sum(x["cd_le_paper"] for x in rows),
            "improvement_ge_paper_rows": sum(x["improvement_ge_paper"] for x in rows),
            "n_rows": len(rows),
        }
    return out


def _fmt_rows(rows: list[dict[str, Any]]) -> list[str]:
    lines = []
    hdr = (f"{'':12s} {'NRMSE':>7s} {'paper':>7s} | {'NRMSE_c':>7s} {'paper':>7s} | {'NRMSE_cd':>8s} {'paper':>7s} |"
           f" {'Impr c→cd':>9s} {'paper':>7s}")
    for axis in ("x", "y"):
        lines.append(f"{axis}-Axis")
        lines.append(hdr)
        for r in rows:
            if r["axis"] != axis:
                continue
            p = r["paper"]
            lines.append(
                f"{r['trajectory']:12s} {r['nrmse']:7.4f} {p['nrmse']:7.4f} | {r['nrmse_c']:7.4f} {p['nrmse_c']:7.4f} |"
                f" {r['nrmse_cd']:8.4f} {p['nrmse_cd']:7.4f} |"
                f" {100 * r['improvement']:8.2f}% {100 * p['improvement']:6.2f}%")
    return lines


def format_table(result: dict[str, Any]) -> str:
    lines: list[str] = []
    for key, title in (("sequence", "Sequence form (first 2 periods of each trajectory, no warm-up on it)"),
                       ("rows", "Warm-up form (measured after the warm-up periods on the same trajectory)")):
        if key in result:
            lines.append(title)
            lines += _fmt_rows(result[key])
            ct = result.get("sequence_cross_talk_rms_um" if key == "sequence" else "cross_talk_rms_um") or {}
            if ct:
                lines.append("cross-talk on the still axis (sinusoid runs), µm rms: " + "; ".join(
                    f"{k}: none {v['none']:.3f}, c {v['c']:.3f}, cd {v['cd']:.3f}" for k, v in ct.items()))
            lines.append("")
    s = result["settings"]
    lines.append(f"config {s['config']} at {s['rate_hz']:g} Hz (stage {s['stage']}), seed {s['seed']}; "
                 f"start-up identification {s['ident']['startup_s']:g} s; databases {s['ident']['database_s']:g} s "
                 f"× {s['ident']['n_t']}; solve latency {s['solve_latency_s'] * 1e3:g} ms; decoupler {s['decoupler']};"
                 f" {result['seconds']:.1f} s")
    return "\n".join(lines)
