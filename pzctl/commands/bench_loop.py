"""``pzctl bench loop``: the real-time loop's timing under full background load, as the lab runs it.

Starts the real daemon (``pzctl daemon``, separate processes for supervisor, loop and solver) on the
simulated stage (or ``--driver``), tracks the circle, records every sample to a file, polls status from
a separate client at ``--poll-hz``, and with the solver re-solving at every database. Reports ticks,
missed ticks, lateness p50/p99/p99.9/max, the tick's own compute time, solves, swaps and swap latency
(database complete in the solver → new weights in use), and optionally RSS at given times.
``--compare`` runs the same with the solver disabled, side by side.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import yaml

from pzctl import resources


def register(bsub) -> None:
    p = bsub.add_parser("loop", help="loop timing with solver, recorder and status polling running",
                        description=__doc__.split("\n\n")[1])
    p.add_argument("-c", "--config", help="base daemon config (default config/pzctl-sim.yaml)")
    p.add_argument("--rate", type=float, default=5000.0, help="loop rate [Hz] (default 5000)")
    p.add_argument("--duration", type=float, default=20.0, help="measured seconds (default 20)")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds before measuring (default 2)")
    p.add_argument("--driver", help="driver name (entry point or module:Class) instead of the config's")
    p.add_argument("--driver-options", help="driver options as JSON (with --driver)")
    p.add_argument("--no-solver", action="store_true", help="identification disabled")
    p.add_argument("--compare", action="store_true", help="run with and without the solver, side by side")
    p.add_argument("--no-record", action="store_true", help="do not record")
    p.add_argument("--poll-hz", type=float, default=10.0, help="status polling rate (default 10)")
    p.add_argument("--trajectory", default="circle")
    p.add_argument("--sched-fifo", action="store_true", help="run the tick SCHED_FIFO")
    p.add_argument("--cpu", type=int, help="pin the loop to this CPU (default: the config's)")
    p.add_argument("--spin-us", type=float, help="software pacing spin window [µs]")
    p.add_argument("--n-k", type=int, help="samples per database (default: the config's)")
    p.add_argument("--rss-at", help="comma-separated times [s] at which to sample RSS, e.g. 60,600")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench_loop)


def _default_config() -> Path:
    here = resources.shipped(resources.SIM_CONFIG)
    return here


def _rss_kb(pid) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, TypeError):
        return None
    return None


def run_once(args, solver: bool, workdir: Path) -> dict:
    from pzctl.commands.daemon import _tail, spawn_daemon
    from pzctl.daemon.client import Client

    base = Path(args.config) if args.config else _default_config()
    raw = yaml.safe_load(base.read_text())
    name = f"bench{os.getpid()}{'s' if solver else 'n'}"
    raw["name"] = name
    raw["runtime_dir"] = str(workdir / "rt")
    raw["state_dir"] = str(workdir / "state")
    raw.setdefault("loop", {})["rate_hz"] = args.rate
    raw["loop"]["max_missed_ms"] = 3.6e6  # measure, do not fault
    if args.sched_fifo:
        raw["loop"]["sched_fifo"] = True
    if args.cpu is not None:
        raw["loop"]["cpu"] = args.cpu
    if args.spin_us is not None:
        raw["loop"]["spin_us"] = args.spin_us
    raw.setdefault("ident", {})["enabled"] = solver
    if args.n_k:
        raw["ident"]["n_k"] = args.n_k
    raw.setdefault("log", {})["format"] = "json"
    if args.driver:
        raw["driver"] = {"name": args.driver, "options": json.loads(args.driver_options or "{}")}
    else:
        opts = raw.get("driver", {}).get("options") or {}
        for k, v in list(opts.items()):  # keep relative files relative to the base config
            if isinstance(v, str) and v.endswith((".yaml", ".yml")) and not os.path.isabs(v):
                cand = (base.parent / v).resolve()
                if cand.exists():
                    opts[k] = str(cand)
    cfg_path = workdir / f"{name}.yaml"
    cfg_path.write_text(yaml.safe_dump(raw, sort_keys=False))
    log_path = workdir / f"{name}.log"
    proc, ready = spawn_daemon(str(cfg_path), log_path, 120.0)
    if not ready:
        with contextlib.suppress(Exception):
            proc.kill()
        raise RuntimeError(f"daemon did not start:\n{_tail(log_path, 20)}")
    sock = Path(raw["runtime_dir"]) / f"{name}.sock"
    out: dict = {"solver": solver, "rate_hz": args.rate, "duration_s": args.duration}
    stop_poll = threading.Event()
    polls = {"n": 0, "errors": 0}

    def poller():
        with Client(sock, timeout=10) as pc:
            while not stop_poll.is_set():
                try:
                    pc.status()
                    polls["n"] += 1
                except Exception:
                    polls["errors"] += 1
                stop_poll.wait(1.0 / args.poll_hz)

    try:
        with Client(sock, timeout=30) as c:
            c.track(args.trajectory)
            if not args.no_record:
                c.record_start(f"{name}.csv")
            th = threading.Thread(target=poller, daemon=True)
            th.start()
            time.sleep(args.warmup)
            c.call("stats_reset")
            t0 = time.monotonic()
            st = c.status()
            pids = st["pids"]
            rss_at = sorted(float(x) for x in args.rss_at.split(",")) if args.rss_at else []
            rss = []
            for ta in rss_at:
                while time.monotonic() - t0 < ta:
                    time.sleep(min(1.0, max(0.0, ta - (time.monotonic() - t0))))
                    c.ping()  # keep the connection busy (the server drops connections idle for 60 s)
                rss.append({"t_s": ta, **{k: _rss_kb(v) for k, v in pids.items()}})
            while time.monotonic() - t0 < args.duration:
                time.sleep(min(0.5, max(0.0, args.duration - (time.monotonic() - t0))))
                c.ping()
            s = c.stats()
            stop_poll.set()
            th.join(5)
            if not args.no_record:
                r = c.record_stop()
                out["recorded_rows"] = r.get("rows")
            c.stop()
        proc.wait(120)
    finally:
        stop_poll.set()
        if proc.poll() is None:
            proc.terminate()
            proc.wait(30)
    since = s["since_reset"]
    ticks = since["ticks"]
    out.update({
        "ticks": ticks, "missed": since["missed"], "miss_events": since["miss_events"],
        "missed_pct": 100.0 * since["missed"] / max(1, ticks + since["missed"]),
        "lateness_us": s["lateness_us"], "compute_us": s["compute_us"],
        "solves": s["status"]["solver"].get("solves"), "databases": s["status"]["solver"].get("runs"),
        "solver_failures": s["status"]["solver"].get("failures"),
        "swaps": len(s["swap_log"]), "status_polls": polls["n"], "status_poll_errors": polls["errors"],
        "daemon_exit_code": proc.returncode, "realtime": s["status"]["driver"].get("realtime"),
    })
    # swap latency: join the loop's swap events with the solver's published sets by version
    pub = {m["version"]: m for m in s["solver_log"] if m.get("published")}
    lat, over = [], []
    ts = 1.0 / args.rate
    for ev in s["swap_log"]:
        m = pub.get(ev["version"])
        if m is None:
            continue
        lat.append(ev["latency_s"])
        over.append(ev["latency_s"] - m["wall_s"])  # beyond the solver's own compute (QP + model build)
    if lat:
        import numpy as np

        lat_a, over_a = np.array(lat) * 1e3, np.array(over) / ts
        qp = np.array([m["solve_s"] for m in pub.values()]) * 1e3
        wall = np.array([m["wall_s"] for m in pub.values()]) * 1e3
        out["swap_latency_ms"] = {"n": int(lat_a.size), "p50": float(np.median(lat_a)),
                                  "max": float(lat_a.max())}
        out["solver_compute_ms"] = {"qp_p50": float(np.median(qp)), "qp_max": float(qp.max()),
                                    "wall_p50": float(np.median(wall)), "wall_max": float(wall.max())}
        out["swap_latency_minus_solver_ticks"] = {"p50": float(np.median(over_a)), "max": float(over_a.max())}
        out["swap_install_us_max"] = max(ev["install_us"] for ev in s["swap_log"])
    if rss:
        out["rss_kb"] = rss
    return out


def cmd_bench_loop(args) -> int:
    work = Path(tempfile.mkdtemp(prefix="pzctl-bench-"))
    try:
        runs = []
        modes = [True, False] if args.compare else [not args.no_solver]
        for solver in modes:
            runs.append(run_once(args, solver, work))
    except Exception:
        import sys

        for log in sorted(work.glob("*.log")):  # why the daemon went away
            print(f"--- {log.name} (last lines)", file=sys.stderr)
            print("\n".join(log.read_text(errors="replace").splitlines()[-15:]), file=sys.stderr)
        raise
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(runs if len(runs) > 1 else runs[0], indent=2))
        return 0
    rows = [
        ("solver", lambda r: "on" if r["solver"] else "off"),
        ("ticks", lambda r: r["ticks"]),
        ("missed", lambda r: f"{r['missed']} ({r['missed_pct']:.3f} %)"),
        ("lateness p50 µs", lambda r: f"{r['lateness_us']['p50']:.1f}"),
        ("lateness p99 µs", lambda r: f"{r['lateness_us']['p99']:.1f}"),
        ("lateness p99.9 µs", lambda r: f"{r['lateness_us']['p99.9']:.1f}"),
        ("lateness max µs", lambda r: f"{r['lateness_us']['max']:.1f}"),
        ("compute p50 µs", lambda r: f"{r['compute_us']['p50']:.1f}"),
        ("compute p99 µs", lambda r: f"{r['compute_us']['p99']:.1f}"),
        ("compute max µs", lambda r: f"{r['compute_us']['max']:.1f}"),
        ("databases/solves", lambda r: f"{r['databases']}/{r['solves']}"),
        ("swaps", lambda r: r["swaps"]),
        ("swap latency p50/max ms", lambda r: (f"{r['swap_latency_ms']['p50']:.2f}/{r['swap_latency_ms']['max']:.2f}"
                                                if "swap_latency_ms" in r else "-")),
        ("solver wall p50/max ms", lambda r: (f"{r['solver_compute_ms']['wall_p50']:.2f}/"
                                               f"{r['solver_compute_ms']['wall_max']:.2f}"
                                               if "solver_compute_ms" in r else "-")),
        ("latency - solver, ticks", lambda r: (f"{r['swap_latency_minus_solver_ticks']['p50']:.2f}/"
                                                f"{r['swap_latency_minus_solver_ticks']['max']:.2f}"
                                                if "swap_latency_minus_solver_ticks" in r else "-")),
        ("status polls", lambda r: r["status_polls"]),
    ]
    print(f"pzctl bench loop: {args.rate:g} Hz, {args.duration:g} s, trajectory {args.trajectory}, "
          f"recording {'off' if args.no_record else 'on'}, status polled at {args.poll_hz:g} Hz")
    for label, fn in rows:
        print(f"  {label:<26}" + "".join(f"{fn(r)!s:>22}" for r in runs))
    for r in runs:
        for x in r.get("rss_kb", []):
            print(f"  RSS at {x['t_s']:g} s (kB): " + ", ".join(f"{k} {v}" for k, v in x.items() if k != "t_s"))
    return 0
