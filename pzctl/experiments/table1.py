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

Servo columns (issue 16, ``modes``): ``nrmse_servo`` (mode servo: the linear open-loop command plus the
strain-gauge servo, PI + notch on the measured position, :mod:`pzctl.control.servo`), ``nrmse_comp_servo``
(comp+servo: the inverse-mPI feed-forward, the servo correcting what remains) and
``nrmse_comp_dec_servo`` (comp+dec+servo). ``speeds``: the same sessions with every trajectory frequency
multiplied (1, 5, 20: where a servo's bandwidth runs out and feed-forward matters); each row carries its
``speed`` and ``freq_hz`` (its axis's trajectory frequency at that speed).

NRMSE = ‖r − y‖₂/‖r‖₂ (``pzctl.metrics.nrmse_paper``) per axis over the measured samples, as the daemon
records them (a row's y is the position read at the start of its tick). The "Sinusoid" rows are the
driven axis of ``sinusoid_x`` (x row) and ``sinusoid_y`` (y row); the still axis of those gives the
cross-talk figure (µm rms).
"""

from __future__ import annotations

import inspect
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
#: column key → daemon mode, and the row field of each (the first three are the paper's Table 1)
MODES = {"none": "open", "c": "comp", "cd": "comp+dec", "s": "servo", "cs": "comp+servo", "cds": "comp+dec+servo"}
COLUMNS = {"none": "nrmse", "c": "nrmse_c", "cd": "nrmse_cd", "s": "nrmse_servo", "cs": "nrmse_comp_servo",
           "cds": "nrmse_comp_dec_servo"}
PAPER_MODES = ("none", "c", "cd")
MODE_KEYS = {v: k for k, v in MODES.items()}


def parse_modes(text: str) -> tuple[str, ...]:
    """``all`` or a comma list of mode names (open, comp, comp+dec, servo, comp+servo, comp+dec+servo) →
    column keys, in table order; ConfigError naming the option otherwise."""
    from pzctl.errors import ConfigError

    if text.strip() == "all":
        return tuple(MODES)
    names = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in names if t not in MODE_KEYS]
    if not names or bad:
        raise ConfigError("--modes", bad[0] if bad else text, "all, or a comma list of " + ", ".join(MODES.values()))
    return tuple(k for k in MODES if MODES[k] in names)


def parse_speeds(text: str) -> tuple[float, ...]:
    """A comma list of trajectory speed factors (> 0, at most 100, e.g. 1,5,20)."""
    import math

    from pzctl.errors import ConfigError

    out = []
    for t in text.split(","):
        try:
            v = float(t)
        except ValueError:
            raise ConfigError("--speeds", t.strip(), "a comma list of speed factors such as 1,5,20") from None
        if not (math.isfinite(v) and 0 < v <= 100):
            raise ConfigError("--speeds", t.strip(), "speed factors > 0 and <= 100 (1 = the paper's frequencies)")
        if v not in out:
            out.append(v)
    return tuple(sorted(out))


def speed_options(name: str, speed: float) -> dict[str, Any]:
    """Trajectory options that run ``name`` at ``speed`` × its default frequencies (same amplitudes)."""
    from pzctl.reference import trajectories as T

    if speed == 1.0:
        return {}
    sig = inspect.signature(T.TRAJECTORIES[name])
    return {k: float(p.default) * speed for k, p in sig.parameters.items()
            if k.startswith("freq") and k.endswith("_hz") and isinstance(p.default, int | float)}


def axis_freqs(name: str, speed: float, cfg) -> list[float]:
    """Per axis, the trajectory's frequency [Hz] at ``speed`` (0 for an axis held still)."""
    from pzctl.reference import trajectories as T

    tr = T.make_trajectory(name, [a.gain_um_per_v for a in cfg.axes], **speed_options(name, speed))
    f = getattr(tr, "freq", None)
    if f is None:  # the rectangle: both axes at its frequency
        return [1.0 / tr.period if i < 2 else 0.0 for i in range(cfg.n_axes)]
    amp = getattr(tr, "amp", [1.0] * len(f))
    return [float(fi) if a != 0.0 else 0.0 for fi, a in zip(f, amp, strict=False)]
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
                keep_signals: bool = False, overrides: dict | None = None, speed: float = 1.0,
                keep_session: bool = False) -> dict[str, Any]:
    """One daemon session in ``mode`` (a name of :data:`MODES`): start-up, then each trajectory of ``names``
    back to back at ``speed`` × its frequencies, measured over ``periods`` periods after ``warmup_periods``.
    Returns per trajectory the per-axis NRMSE, rms error and mean |error| (µm). ``keep_session``: also the
    whole recording (``recording``, from tick 0), the simulated stage object (``stage``), the driver's
    safe volts (``safe_v``) and the loop time of each track command (``track_t``), for a replay
    (:mod:`pzctl.experiments.decompose`; in-process only)."""
    from pzctl.experiments.session import SOLVE_LATENCY_S, Session

    t0 = time.perf_counter()
    lat = SOLVE_LATENCY_S if solve_latency_s is None else solve_latency_s
    out: dict[str, Any] = {"mode": mode, "speed": speed, "trajectories": {}}
    # the open column does not use the model: that session skips the identification (cheaper, same output)
    with Session(cfg, seed=seed, solve_latency_s=lat, overrides=overrides, adapt=mode != "open") as s:
        out["startup_s"] = s.startup()  # in the config's mode, as the daemon starts
        if mode != cfg.mode:
            s.mode(mode)  # what a user does next: pzctl mode MODE
        track_t = []
        for name in names:
            track_t.append(s.t)
            t_start, T = s.track(name, True, **speed_options(name, speed))
            a = t_start + warmup_periods * T
            b = a + periods * T
            s.run(b - s.t)
            rec = s.recording().window(a, b)
            axes = {}
            for i, ax in enumerate(cfg.axis_names):
                e = rec.r[:, i] - rec.y[:, i]
                axes[ax] = {"nrmse": _nrmse(rec.r[:, i], rec.y[:, i]), "rms_um": float(np.sqrt(np.mean(e * e))),
                            "mean_abs_um": float(np.mean(np.abs(e)))}
            tr: dict[str, Any] = {"period_s": T, "t_start": a, "samples": int(rec.t.size), "axes": axes,
                                  "freq_hz": dict(zip(cfg.axis_names, axis_freqs(name, speed, cfg), strict=True))}
            if keep_signals:
                tr["t"], tr["R"], tr["Y"] = rec.t, rec.r, rec.y
            out["trajectories"][name] = tr
        if keep_session:
            out["recording"] = s.recording()
            out["stage"] = getattr(s.driver, "stage", None)
            out["safe_v"] = np.array(s.driver._safe) if hasattr(s.driver, "_safe") else None
            out["track_t"] = track_t
        st = s.stats
        out["databases"] = st.databases
        out["published"] = st.published
        out["swaps"] = s.loop.swaps
        out["solve_ms_median"] = float(np.median(st.solve_s) * 1e3) if st.solve_s else None
        out["ticks"] = st.ticks
    out["seconds"] = time.perf_counter() - t0
    return out


def _table(sessions: dict[str, dict[str, Any]], names: Sequence[str], speed: float = 1.0,
           with_speed: bool = False) -> list[dict[str, Any]]:
    rows = []
    for name in names:
        for row, axis in rows_of(name):
            v = {col: sessions[m]["trajectories"][name]["axes"][axis]["nrmse"] for m, col in COLUMNS.items()
                 if m in sessions}
            c, cd = v.get("nrmse_c"), v.get("nrmse_cd")
            p = PAPER[(row, axis)]
            r: dict[str, Any] = {"trajectory": row, "axis": axis, "run": name}
            if with_speed:
                some = next(iter(sessions.values()))["trajectories"][name]
                r["speed"] = speed
                r["freq_hz"] = some["freq_hz"][axis]
            r.update({"nrmse": v.get("nrmse"), "nrmse_c": c, "nrmse_cd": cd,
                      "improvement": (1.0 - cd / c) if c and cd is not None else None})
            for m in ("s", "cs", "cds"):
                if m in sessions:
                    r[COLUMNS[m]] = v[COLUMNS[m]]
            r["paper"] = {"nrmse": p[0], "nrmse_c": p[1], "nrmse_cd": p[2], "improvement": 1.0 - p[2] / p[1]}
            rows.append(r)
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
               jobs: int | None = None, log=None, modes: Sequence[str] = PAPER_MODES,
               speeds: Sequence[float] | None = None) -> dict[str, Any]:
    """Both forms of the table. Returns ``{"rows": warm-up form rows, "sequence": sequence form rows,
    "cross_talk_rms_um", "settings", "sessions", "seconds"}`` (a form not run is absent). ``modes``: column
    keys of :data:`MODES` (default the paper's three); ``speeds``: trajectory speed factors (None: the
    paper's frequencies only, rows without a ``speed`` field, as issue 10's table; given, every row carries
    its ``speed`` and the rows of every speed are in one list, speed by speed)."""
    from pzctl.experiments.session import SOLVE_LATENCY_S

    t0 = time.perf_counter()
    cfg = experiment_config(config_path, rate_hz)
    if cfg.decoupler is None:
        from pzctl.errors import ConfigError

        raise ConfigError("control.decoupler", None, f"a decoupler file in {config_path} (column NRMSE_cd)")
    if any("servo" in MODES[m] for m in modes) and getattr(cfg, "servo", None) is None:
        from pzctl.errors import ConfigError

        raise ConfigError("control.servo", None, f"a servo file in {config_path} (the servo columns)")
    modes = tuple(m for m in MODES if m in modes)
    with_speed = speeds is not None
    speed_list = tuple(speeds) if speeds is not None else (1.0,)
    result: dict[str, Any] = {}
    sessions_all: dict[str, Any] = {}
    jobs_list = [(form, sp, m, MODES[m]) for form in forms for sp in speed_list for m in modes]
    kw: dict[str, Any] = {"periods": periods, "seed": seed, "solve_latency_s": solve_latency_s,
                          "keep_signals": keep_signals, "overrides": overrides}
    done: dict[tuple[str, float, str], dict[str, Any]] = {}
    n_jobs = max(1, min(int(jobs or os.cpu_count() or 1), len(jobs_list)))
    if n_jobs == 1:
        for form, sp, m, mode in jobs_list:
            if log:
                log(f"{form} form, speed {sp:g}: session in mode {mode} …")
            done[(form, sp, m)] = run_session(cfg, mode, names, warmup_periods=_warm(form, warmup_periods),
                                              speed=sp, **kw)
    else:
        # the sessions are independent (each its own loop, stage, shared memory): one process each
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        if log:
            log(f"{len(jobs_list)} sessions ({len(forms)} forms × {len(speed_list)} speeds × {len(modes)} modes) "
                f"in {n_jobs} processes …")
        with ProcessPoolExecutor(n_jobs, mp_context=mp.get_context("spawn")) as ex:
            futs = {(form, sp, m): ex.submit(run_session, cfg, mode, names,
                                             warmup_periods=_warm(form, warmup_periods), speed=sp, **kw)
                    for form, sp, m, mode in jobs_list}
            for job, f in futs.items():
                done[job] = f.result()
    for form in forms:
        rows: list[dict[str, Any]] = []
        for sp in speed_list:
            sessions = {m: done[(form, sp, m)] for m in modes}
            rows += _table(sessions, names, sp, with_speed)
            if sp == 1.0 and all(m in sessions for m in PAPER_MODES):
                ct_key = "cross_talk_rms_um" if form == "warmup" else "sequence_cross_talk_rms_um"
                result[ct_key] = _cross_talk(sessions)
        result["sequence" if form == "sequence" else "rows"] = rows
        sessions_all[form] = {m if not with_speed else f"{m}@{sp:g}": done[(form, sp, m)]
                              for sp in speed_list for m in modes}
    id_opts = cfg.ident_options
    result["settings"] = {
        "config": str(config_path), "rate_hz": cfg.rate_hz, "seed": seed, "periods": periods,
        "warmup_periods": warmup_periods, "forms": list(forms),
        "ident": {"n_k": id_opts.get("n_k"), "n_t": id_opts.get("n_t"),
                  "database_s": id_opts.get("n_k", 0) / cfg.rate_hz, "startup_s": cfg.ident_startup_s,
                  "grid": cfg.model_options.get("grid")},
        "jobs": n_jobs, "decoupler": cfg.decoupler, "servo": getattr(cfg, "servo", None),
        "modes": [MODES[m] for m in modes], "speeds": list(speed_list) if with_speed else None,
        "solve_latency_s": SOLVE_LATENCY_S if solve_latency_s is None else solve_latency_s,
        "initial_model": cfg.model_initial, "stage": cfg.driver_options.get("stage_config"),
    }
    result["sessions"] = {form: {m: {k: v for k, v in s.items() if k != "trajectories"} for m, s in ss.items()}
                          for form, ss in sessions_all.items()}
    if keep_signals:
        result["signals"] = sessions_all
    result["seconds"] = time.perf_counter() - t0
    return result


def figure_runs(result: dict[str, Any], form: str = "warmup", speed: float = 1.0) -> dict[str, Any]:
    """The kept signals of one form (``keep_signals``) as :func:`pzctl.plots.table1_figures` takes them:
    per trajectory t, R, the measured mask and every mode's Y."""
    ss = result["signals"][form]
    if result["settings"].get("speeds") is not None:
        ss = {k.split("@")[0]: v for k, v in ss.items() if float(k.split("@")[1]) == speed}
    runs: dict[str, Any] = {}
    first = next(iter(ss.values()))
    for name, tr in first["trajectories"].items():
        n = min(s["trajectories"][name]["t"].size for s in ss.values())
        runs[name] = {"t": tr["t"][:n], "R": tr["R"][:n], "measured": np.ones(n, dtype=bool),
                      "modes": {m: {"Y": s["trajectories"][name]["Y"][:n]} for m, s in ss.items()}}
    return runs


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
            if r.get("speed", 1.0) != 1.0 or any(r.get(c) is None for c in ("nrmse", "nrmse_c", "nrmse_cd")):
                continue  # the paper's checks: its frequencies and its three columns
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


SHORT = {"nrmse": "open", "nrmse_c": "comp", "nrmse_cd": "comp+dec", "nrmse_servo": "servo",
         "nrmse_comp_servo": "comp+servo", "nrmse_comp_dec_servo": "c+d+servo"}


def _fmt_rows(rows: list[dict[str, Any]]) -> list[str]:
    lines = []
    cols = [c for c in COLUMNS.values() if any(r.get(c) is not None for r in rows)]
    paper = {"nrmse", "nrmse_c", "nrmse_cd"}
    hdr = f"{'':12s}" + "".join(f" {SHORT[c]:>9s}" + (f" {'paper':>7s} |" if c in paper else " |") for c in cols)
    if "nrmse_c" in cols and "nrmse_cd" in cols:
        hdr += f" {'Impr c→cd':>9s} {'paper':>7s}"
    speeds = sorted({r.get("speed", 1.0) for r in rows})
    for sp in speeds:
        for axis in ("x", "y"):
            lines.append(f"{axis}-Axis" + (f", speed {sp:g}×" if "speed" in rows[0] else ""))
            lines.append(hdr)
            for r in rows:
                if r["axis"] != axis or r.get("speed", 1.0) != sp:
                    continue
                p = r["paper"]
                line = f"{r['trajectory']:12s}"
                for c in cols:
                    v = r.get(c)
                    line += f" {v:9.4f}" if v is not None else f" {'-':>9s}"
                    line += f" {p[c]:7.4f} |" if c in paper else " |"
                if r.get("improvement") is not None:
                    line += f" {100 * r['improvement']:8.2f}% {100 * p['improvement']:6.2f}%"
                lines.append(line)
    return lines


def winners(result: dict[str, Any]) -> dict[str, Any]:
    """Per form and speed: for every row the mode with the lowest NRMSE and its margin over the next best
    (ratio next/best), and how many rows each mode wins."""
    out: dict[str, Any] = {}
    for key in ("sequence", "rows"):
        if key not in result:
            continue
        per: dict[str, Any] = {}
        for r in result[key]:
            vals = sorted((r[c], SHORT[c]) for c in COLUMNS.values() if r.get(c) is not None)
            if len(vals) < 2:
                continue
            sp = f"{r.get('speed', 1.0):g}"
            d = per.setdefault(sp, {"wins": {}, "rows": []})
            d["wins"][vals[0][1]] = d["wins"].get(vals[0][1], 0) + 1
            d["rows"].append({"trajectory": r["trajectory"], "axis": r["axis"], "best": vals[0][1],
                              "nrmse": vals[0][0], "next": vals[1][1], "ratio_next_to_best": vals[1][0] / vals[0][0]})
        out["sequence" if key == "sequence" else "warmup"] = per
    return out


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
                    f"{k}: " + ", ".join(f"{m} {x:.3f}" for m, x in v.items()) for k, v in ct.items()))
            lines.append("")
    s = result["settings"]
    lines.append(f"config {s['config']} at {s['rate_hz']:g} Hz (stage {s['stage']}), seed {s['seed']}; "
                 f"start-up identification {s['ident']['startup_s']:g} s; databases {s['ident']['database_s']:g} s "
                 f"× {s['ident']['n_t']}; solve latency {s['solve_latency_s'] * 1e3:g} ms; decoupler {s['decoupler']};"
                 f" {result['seconds']:.1f} s")
    return "\n".join(lines)
