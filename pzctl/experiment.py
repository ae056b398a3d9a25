"""The paper's experiment (Table 1): five trajectories × three modes on the simulated stage.

Modes, each from the stage's virgin state (``stage.reset()``, same noise seed):

- ``none``: no compensation, u = u_center + r/gain (the stage's calibration convention);
- ``c``: the inverse-mPI compensator, starting from the linear model, with online identification over
  recursive databases during the whole run (``OnlineIdentifier``; every new model is swapped in right
  after the database that produced it — deterministic, as if the solver answered within the tick);
- ``cd``: the same, plus the decoupling controller of paper Fig. 4 around the compensated plant
  (y_d = C(G_a r − G_f y), y = the measurement of the previous tick).

Warm-up: every run first executes ``warmup_periods`` periods of the same trajectory (identification
running, nothing measured), then ``periods`` measured periods; the identification keeps running while
measuring. NRMSE = ‖r − y‖₂/‖r‖₂ per axis over the measured periods. The "Sinusoid" rows are the driven
axis of ``sinusoid_x`` (x row) and ``sinusoid_y`` (y row); the still axis of those runs gives the
coupling-suppression figure (Fig. 6), reported as cross-talk in µm rms.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pzctl import resources
from pzctl.control.decoupler import Decoupler
from pzctl.control.loop import CompensatedLoop, IdentSettings, default_ident, open_loop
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
MODES = ("none", "c", "cd")
DEFAULT_DECOUPLER = "config/decoupler-xyz200m.yaml"


def trajectory_for(row: str, axis: str) -> str:
    return f"sinusoid_{axis}" if row == "sinusoid" else row


@dataclass
class ExperimentSettings:
    rate_hz: float = 2000.0
    seed: int = 0
    warmup_periods: float = 3.0
    periods: float = 2.0
    ident: IdentSettings | None = None
    decoupler_on_periods: float = 1.0  # cd: the decoupler's output is used from this many periods on

    def ident_settings(self) -> IdentSettings:
        if self.ident is not None:
            return self.ident
        return default_ident(self.rate_hz)


_nrmse = nrmse_paper  # Table 1 uses the paper's (uncentred) definition


def run_trajectory(stage, name: str, decoupler: Decoupler, s: ExperimentSettings,
                   modes: Sequence[str] = MODES, keep_signals: bool = False) -> dict[str, Any]:
    from pzctl.trajectories import make_trajectory

    traj = make_trajectory(name, stage.gain_um_per_v)
    T = traj.period
    n = round((s.warmup_periods + s.periods) * T / stage.ts)
    t = np.arange(n) * stage.ts
    R = traj.sample(t)
    m = t >= s.warmup_periods * T - 0.5 * stage.ts
    out: dict[str, Any] = {"trajectory": name, "period_s": T, "samples": n, "modes": {}}
    for mode in modes:
        stage.reset(s.seed)
        t0 = time.perf_counter()
        if mode == "none":
            _, Y = open_loop(stage, R)
            info: dict[str, Any] = {}
        else:
            loop = CompensatedLoop(stage, ident=s.ident_settings())
            if mode == "cd":
                decoupler.reset()
            on = round(s.decoupler_on_periods * T / stage.ts)
            res = loop.run(R, decoupler if mode == "cd" else None, decoupler_on=on)
            Y = res.Y
            info = {"swaps": res.swaps, "databases": int(res.counters.get("databases", 0)),
                    "solve_failures": int(res.counters.get("solve_failures", 0))}
        el = time.perf_counter() - t0
        axes = {}
        for i, a in enumerate(stage.axes):
            e = R[m, i] - Y[m, i]
            axes[a] = {"nrmse": _nrmse(R[m, i], Y[m, i]), "rms_um": float(np.sqrt(np.mean(e * e))),
                       "pp_um": float(np.ptp(Y[m, i]))}
        out["modes"][mode] = {"axes": axes, "seconds": el, **info}
        if keep_signals:
            out["modes"][mode]["Y"] = Y
    if keep_signals:
        out["t"] = t
        out["R"] = R
        out["measured"] = m
    return out


def load_or_identify_decoupler(stage, decoupler: str | Path | Decoupler | None, log=None) -> tuple[Decoupler, str]:
    if isinstance(decoupler, Decoupler):
        return decoupler, "given"
    path = resources.find(decoupler) if decoupler is not None else None
    if path is not None and not path.exists() and not path.is_absolute():
        alt = Path(__file__).resolve().parent.parent / path
        path = alt if alt.exists() else path
    if path is not None and path.exists():
        return Decoupler.from_yaml(path, axes=stage.axes, ts=stage.ts), str(path)
    from pzctl.control.identify import identify

    if log:
        log(f"no decoupler file {decoupler}: identifying one (multisine sweep)")
    res = identify(stage, ident=default_ident(1.0 / stage.ts))
    return res.decoupler, "identified in this run"


def run_table1(config_path: str | Path = "config/xyz200m-sim.yaml", *, decoupler: str | Path | Decoupler | None =
               DEFAULT_DECOUPLER, settings: ExperimentSettings | None = None, rows: Sequence[str] = ROW_ORDER,
               keep_signals: bool = False, log=None) -> dict[str, Any]:
    """Run the table; returns ``{"rows": [...], "settings": ..., "decoupler": ..., "seconds": ...}``."""
    from pzctl.sim.stage import load_stage

    t0 = time.perf_counter()
    s = settings or ExperimentSettings()
    stage = load_stage(config_path, seed=s.seed, ts=1.0 / s.rate_hz)
    dec, dec_src = load_or_identify_decoupler(stage, decoupler, log)
    runs: dict[str, dict[str, Any]] = {}
    table = []
    for row in rows:
        for axis in ("x", "y"):
            name = trajectory_for(row, axis)
            if name not in runs:
                if log:
                    log(f"running {name} …")
                runs[name] = run_trajectory(stage, name, dec, s, keep_signals=keep_signals)
            md = runs[name]["modes"]
            v = {mode: md[mode]["axes"][axis]["nrmse"] for mode in MODES}
            impr = (1.0 - v["cd"] / v["c"]) if v["c"] else None
            p = PAPER[(row, axis)]
            table.append({
                "trajectory": row, "axis": axis, "run": name,
                "nrmse": v["none"], "nrmse_c": v["c"], "nrmse_cd": v["cd"], "improvement": impr,
                "paper": {"nrmse": p[0], "nrmse_c": p[1], "nrmse_cd": p[2], "improvement": 1.0 - p[2] / p[1]},
            })
    # table order: x rows then y rows, as the paper
    table.sort(key=lambda r: (r["axis"], ROW_ORDER.index(r["trajectory"])))
    coupling = {}
    for axis, other in (("x", "y"), ("y", "x")):
        name = f"sinusoid_{axis}"
        if name in runs:
            coupling[f"{other} while {axis} moves"] = {
                mode: runs[name]["modes"][mode]["axes"][other]["rms_um"] for mode in MODES}
    ident = s.ident_settings()
    result = {
        "rows": table,
        "cross_talk_rms_um": coupling,
        "settings": {"config": str(config_path), "rate_hz": s.rate_hz, "seed": s.seed,
                     "warmup_periods": s.warmup_periods, "periods": s.periods, "ident": ident.to_dict(),
                     "decoupler": dec_src, "initial_model": "linear (gain_um_per_v, u_center)"},
        "decoupler": dec.summary(),
        "runs": {k: {"period_s": v["period_s"], "samples": v["samples"],
                     "seconds": {mo: v["modes"][mo]["seconds"] for mo in MODES},
                     "swaps": {mo: v["modes"][mo].get("swaps") for mo in ("c", "cd")}}
                 for k, v in runs.items()},
        "seconds": time.perf_counter() - t0,
    }
    if keep_signals:
        result["signals"] = runs
    return result


def targets(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets per row: c ≤ paper c, cd ≤ paper cd, improvement ≥ 25 % (circle, Lissajous)."""
    out = []
    for r in result["rows"]:
        need_impr = r["trajectory"] in ("circle", "lissajous1", "lissajous2")
        out.append({
            "trajectory": r["trajectory"], "axis": r["axis"],
            "c_le_paper": r["nrmse_c"] <= r["paper"]["nrmse_c"],
            "cd_le_paper": r["nrmse_cd"] <= r["paper"]["nrmse_cd"],
            "improvement_ge_25": (r["improvement"] >= 0.25) if need_impr else None,
        })
    return out


def format_table(result: dict[str, Any]) -> str:
    lines = []
    hdr = (f"{'':12s} {'NRMSE':>7s} {'paper':>7s} | {'NRMSE_c':>7s} {'paper':>7s} | {'NRMSE_cd':>8s} {'paper':>7s} |"
           f" {'Impr c→cd':>9s} {'paper':>7s}")
    for axis in ("x", "y"):
        lines.append(f"{axis}-Axis")
        lines.append(hdr)
        for r in result["rows"]:
            if r["axis"] != axis:
                continue
            p = r["paper"]
            lines.append(
                f"{r['trajectory']:12s} {r['nrmse']:7.4f} {p['nrmse']:7.4f} | {r['nrmse_c']:7.4f} {p['nrmse_c']:7.4f} |"
                f" {r['nrmse_cd']:8.4f} {p['nrmse_cd']:7.4f} |"
                f" {100 * r['improvement']:8.2f}% {100 * p['improvement']:6.2f}%")
    ct = result.get("cross_talk_rms_um") or {}
    if ct:
        lines.append("cross-talk on the still axis (sinusoid runs), µm rms: " + "; ".join(
            f"{k}: none {v['none']:.3f}, c {v['c']:.3f}, cd {v['cd']:.3f}" for k, v in ct.items()))
    s = result["settings"]
    d = result["decoupler"]
    lines.append(f"stage {s['config']} at {s['rate_hz']:g} Hz, seed {s['seed']}; warm-up {s['warmup_periods']:g} "
                 f"periods, measured {s['periods']:g}; ident n_k={s['ident']['n_k']} n_t={s['ident']['n_t']}; "
                 f"decoupler: {s['decoupler']} (closed-loop max |z| = {d['closed_loop_max_abs_pole']:.4f}); "
                 f"{result['seconds']:.1f} s")
    return "\n".join(lines)
