"""``pzctl demo``: the main job on a fresh machine — start the daemon on the simulated stage, let it run its
start-up identification (every axis, z included: an axis the trajectories hold still would otherwise
keep the start model's offset), track a trajectory in mode comp+dec with live status, and report the
tracking NRMSE and the mean absolute error of every axis from the recording.

It is a script of the public pieces (``pzctl start``, the client API, ``pzctl stop``, the recorder's
file), nothing the daemon does not also do for a user.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pzctl import resources
from pzctl.errors import PzctlError

DEFAULT_CONFIG = resources.shipped(resources.SIM_CONFIG)


def register(sub) -> None:
    p = sub.add_parser("demo", help="start the daemon on the simulated stage, track a trajectory, report NRMSE",
                       description="Starts the daemon detached on the simulated stage; after its start-up "
                       "identification it tracks a trajectory in mode comp+dec (the shipped decoupler) with "
                       "online re-identification, shows status live, stops it and reports from the recording "
                       "the tracking NRMSE (moving axes) and mean absolute error (every axis) over the "
                       "trajectory's first periods, beside the paper's Table 1 row.")
    p.add_argument("-c", "--config", default=str(DEFAULT_CONFIG), help="daemon config (default: the sim one)")
    p.add_argument("--trajectory", default="circle",
                   help="sinusoid_x, sinusoid_y, circle, rectangle, lissajous1, lissajous2")
    p.add_argument("--mode", default="comp+dec", choices=("open", "comp", "comp+dec"))
    p.add_argument("--periods", type=float, default=2.0,
                   help="measure over the trajectory's first PERIODS periods (default 2, as Table 1)")
    p.add_argument("--rate", type=float, default=2000.0,
                   help="loop rate for the demo [Hz] (default 2000: robust on a busy laptop; the config's own "
                   "rate is for a tuned lab PC)")
    p.add_argument("--record", default=None, help="keep the recording here (.csv or .f64)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def _pzctl(*args: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "pzctl", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise PzctlError(f"pzctl {' '.join(args)} failed: {proc.stderr.strip() or proc.stdout.strip()}")


def run(args) -> int:
    import yaml

    from pzctl.daemon.client import Client
    from pzctl.daemon.recorder import read_recording

    tmp = tempfile.TemporaryDirectory(prefix="pzctl-demo-")
    # the demo runs its own instance (own runtime dir and socket) from the given config at the demo rate,
    # so it never clashes with a daemon already running on this machine
    cfg_path = Path(args.config).resolve()
    raw = yaml.safe_load(cfg_path.read_text())
    raw["name"] = "pzctl-demo"
    raw["runtime_dir"] = str(Path(tmp.name) / "run")
    raw["state_dir"] = str(Path(tmp.name) / "state")
    # the daemon writes only inside recorder.directory: point this instance's at where the recording goes
    rec = Path(args.record).resolve() if args.record else Path(tmp.name) / "demo.f64"
    rec.unlink(missing_ok=True)  # (the daemon never overwrites; the user asked for this file)
    raw.setdefault("recorder", {})["directory"] = str(rec.parent)
    raw.setdefault("loop", {})["rate_hz"] = args.rate
    opts = raw.get("driver", {}).get("options", {})
    if isinstance(opts.get("stage_config"), str) and not Path(opts["stage_config"]).is_absolute():
        opts["stage_config"] = str(resources.find(opts["stage_config"], base=cfg_path.parent))
    ctl = raw.get("control") or {}
    for key in ("decoupler", "servo"):  # files named relative to the given config stay where they are
        if isinstance(ctl.get(key), str) and not Path(ctl[key]).is_absolute():
            ctl[key] = str(resources.find(ctl[key], base=cfg_path.parent))  # beside it, else shipped
    mdl = raw.get("model") or {}
    if isinstance(mdl.get("initial"), str) and mdl["initial"] != "linear" and not Path(mdl["initial"]).is_absolute():
        mdl["initial"] = str(resources.find(mdl["initial"], base=cfg_path.parent))
    demo_cfg = Path(tmp.name) / "demo.yaml"
    demo_cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    args.config = str(demo_cfg)
    from pzctl import reference as T
    from pzctl.daemon.config import load_config
    from pzctl.errors import ConfigError

    cfg = load_config(args.config)
    if args.mode == "comp+dec" and cfg.decoupler is None:
        raise ConfigError("control.decoupler", None, f"a decoupler in {cfg_path} for mode comp+dec")
    if not args.periods > 0:
        raise ConfigError("--periods", args.periods, "a number of periods > 0")
    traj = T.make_trajectory(args.trajectory, [a.gain_um_per_v for a in cfg.axes])
    period = float(traj.period)
    startup = cfg.ident_startup_s if cfg.ident_enabled else 0.0
    _pzctl("start", "-c", args.config)
    lat: list[float] = []
    last: dict = {}
    try:
        with Client.for_config(args.config) as c:
            c.record_start(rec.name)
            t0 = time.monotonic()
            live = sys.stdout.isatty() and not args.json
            phase = "start-up identification"
            tracking_since = None
            while True:
                s = c.status()
                if s.get("fault"):
                    raise PzctlError(f"daemon fault: {s['fault']}")
                loop_t = (s.get("ticks", 0) + s.get("missed", 0)) / args.rate
                if tracking_since is None and loop_t >= startup:
                    # the daemon's start-up excitation has ended (every axis identified, back at 0): track
                    c.mode(args.mode)
                    c.track(args.trajectory)
                    tracking_since = loop_t
                    phase = f"tracking {args.trajectory}"
                w = s.get("weights") or {}
                if w.get("last_swap_latency_ms") is not None:
                    lat.append(float(w["last_swap_latency_ms"]))
                last = s
                el = time.monotonic() - t0
                line = (f"t={el:5.1f}s {phase} {s['state']} mode={s.get('mode')} "
                        f"rate={s.get('rate_achieved_hz') or 0:7.1f} Hz missed={s.get('missed')} "
                        f"weights v{s['weights']['version']} err[µm]="
                        + " ".join(f"{a}:{v:+.3f}" for a, v in s.get("error_um", {}).items()))
                if live:
                    print("\r" + line, end="", flush=True)
                elif not args.json:
                    print(line, flush=True)
                # approach (< 0.5 s at the approach speed) + the measured periods + a margin
                if tracking_since is not None and loop_t >= tracking_since + 1.0 + args.periods * period:
                    break
                time.sleep(0.5)
            if live:
                print()
            c.record_stop()
    finally:
        _pzctl("stop", "-c", args.config)
    res = measure(read_recording(str(rec)), traj, args.periods, startup, cfg.approach_speed_um_s)
    res.update({"trajectory": args.trajectory, "mode": args.mode, "rate_hz": args.rate,
                "swap_latency_ms_median": float(np.median(lat)) if lat else None,
                # a loaded machine misses ticks (held outputs, the reference jumps): say so beside the figures
                "ticks": last.get("ticks"), "missed": last.get("missed"),
                "rate_achieved_hz": last.get("rate_achieved_hz")})
    # what the identification did (a loaded machine's databases span missed ticks and are not used: then no
    # model is ever published and the demo shows the linear start model; say so instead of a bare figure)
    sv = last.get("solver") or {}
    res["identification"] = {k: sv.get(k) for k in ("solves", "published", "failures", "rejected_missed_ticks",
                                                    "last_reason")}
    res["paper"] = paper_row(args.trajectory, args.mode)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{args.trajectory}, mode {args.mode}, first {args.periods:g} periods after the start-up "
              f"identification: NRMSE " + ", ".join(f"{a} {v:.4f}" for a, v in res["nrmse"].items())
              + "; mean |error| " + ", ".join(f"{a} {v:.3f} µm" for a, v in res["mean_abs_um"].items()))
        idn = res["identification"]
        if not idn.get("published") and idn.get("rejected_missed_ticks"):
            print(f"note: no identified model was published ({idn['rejected_missed_ticks']} databases spanned "
                  f"missed ticks: the loop ran at {res.get('rate_achieved_hz') or 0:.0f} of {args.rate:g} Hz); "
                  "these figures are the start model's, on a machine too loaded for this rate")
        if res["paper"]:
            print("paper's Table 1 (hardware, same column): " + ", ".join(
                f"{a} {v:.4f} (demo/paper {res['nrmse'].get(a, float('nan')) / v:.2f}×)"
                for a, v in res["paper"].items()) + "; the simulation's own row: pzctl sim table1 --form sequence")
    tmp.cleanup()
    return 0


def measure(data: dict, traj, periods: float, startup_s: float, approach_speed: float) -> dict:
    """NRMSE (axes whose reference moves) and mean |r − y| (every axis) over the trajectory's first
    ``periods`` periods: from the end of the daemon's approach ramp, which starts where the reference first
    leaves 0 after the start-up excitation."""
    from pzctl.metrics import nrmse_paper

    t = data["t"]
    axes = [k[2:] for k in data if k.startswith("r_")]
    R = np.stack([data[f"r_{a}"] for a in axes], axis=1)
    Y = np.stack([data[f"y_{a}"] for a in axes], axis=1)
    moving = np.flatnonzero((t >= startup_s) & (np.abs(R) > 0).any(axis=1))
    if moving.size == 0:
        raise PzctlError("demo: the recording has no tracking part (the reference never moved)")
    k_cmd = int(moving[0])
    first = np.zeros(len(axes))
    traj.value(0.0, first)
    ramp = float(np.max(np.abs(first - R[k_cmd - 1]))) / approach_speed if k_cmd > 0 else 0.0
    t_start = t[k_cmd] + ramp
    m = (t >= t_start) & (t < t_start + periods * float(traj.period))
    out: dict = {"window_s": [float(t_start), float(t_start + periods * traj.period)], "samples": int(m.sum()),
                 "periods": periods, "nrmse": {}, "mean_abs_um": {}}
    for i, a in enumerate(axes):
        e = R[m, i] - Y[m, i]
        out["mean_abs_um"][a] = float(np.mean(np.abs(e)))
        if np.ptp(R[m, i]) > 0:
            out["nrmse"][a] = nrmse_paper(R[m, i], Y[m, i])
    return out


def paper_row(trajectory: str, mode: str) -> dict:
    """The paper's Table 1 figure of this trajectory and mode per axis (empty if the table has none)."""
    from pzctl.experiments.table1 import PAPER, rows_of

    col = {"open": 0, "comp": 1, "comp+dec": 2}[mode]
    return {axis: PAPER[(row, axis)][col] for row, axis in rows_of(trajectory) if (row, axis) in PAPER}
