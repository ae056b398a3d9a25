"""``pzctl demo``: the main job on a fresh machine — start the daemon on the simulated stage, track a
trajectory with live status, and report the tracking NRMSE from the recording.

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
                       description="Starts the daemon detached on the simulated stage, records while it tracks a "
                       "trajectory with online re-identification, shows status live, stops it and prints "
                       "the tracking NRMSE of the last periods from the recording.")
    p.add_argument("-c", "--config", default=str(DEFAULT_CONFIG), help="daemon config (default: the sim one)")
    p.add_argument("--trajectory", default="circle",
                   help="sinusoid_x, sinusoid_y, circle, rectangle, lissajous1, lissajous2")
    p.add_argument("--mode", default="comp", choices=("open", "comp", "comp+dec"))
    p.add_argument("--duration", type=float, default=20.0, help="seconds of tracking (default 20)")
    p.add_argument("--last", type=float, default=6.67, help="NRMSE over the last SECONDS (default 2 circle periods)")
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
    demo_cfg = Path(tmp.name) / "demo.yaml"
    demo_cfg.write_text(yaml.safe_dump(raw, sort_keys=False))
    args.config = str(demo_cfg)
    _pzctl("start", "-c", args.config)
    try:
        with Client.for_config(args.config) as c:
            c.mode(args.mode)
            c.record_start(rec.name)
            c.track(args.trajectory)
            t0 = time.monotonic()
            live = sys.stdout.isatty() and not args.json
            while (el := time.monotonic() - t0) < args.duration:
                s = c.status()
                if s.get("fault"):
                    raise PzctlError(f"daemon fault: {s['fault']}")
                line = (f"t={el:5.1f}s {s['state']} mode={s.get('mode')} rate={s.get('rate_achieved_hz') or 0:7.1f}"
                        f" Hz missed={s.get('missed')} weights v{s['weights']['version']} "
                        f"err[µm]=" + " ".join(f"{a}:{v:+.3f}" for a, v in s.get("error_um", {}).items()))
                if live:
                    print("\r" + line, end="", flush=True)
                elif not args.json and int(el) % 5 == 0:
                    print(line, flush=True)
                time.sleep(0.5)
            if live:
                print()
            c.record_stop()
    finally:
        _pzctl("stop", "-c", args.config)
    data = read_recording(str(rec))
    axes = [k[2:] for k in data if k.startswith("r_")]
    t = data["t"]
    m = t >= t[-1] - args.last
    res = {"trajectory": args.trajectory, "mode": args.mode, "samples": int(t.size), "window_s": args.last,
           "nrmse": {}}
    for a in axes:
        r, y = data[f"r_{a}"][m], data[f"y_{a}"][m]
        if np.linalg.norm(r) > 0:
            res["nrmse"][a] = float(np.linalg.norm(r - y) / np.linalg.norm(r))
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"tracking NRMSE over the last {args.last:g} s ({args.trajectory}, mode {args.mode}): "
              + ", ".join(f"{a} {v:.4f}" for a, v in res["nrmse"].items()))
    tmp.cleanup()
    return 0
