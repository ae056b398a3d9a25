"""``pzctl sim table1``: the paper's Table 1 on the simulated stage (three modes × five trajectories)."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def register(simsub) -> None:
    p = simsub.add_parser("table1", help="the paper's Table 1: NRMSE without/with compensation and decoupling",
                          description="Run sinusoid, circle, rectangle and both Lissajous figures without "
                          "compensation, with compensation (online identification) and with compensation + "
                          "decoupling; print the NRMSE beside the paper's.")
    p.add_argument("--config", default="config/xyz200m-sim.yaml", help="simulated stage YAML")
    p.add_argument("--decoupler", default="config/decoupler-xyz200m.yaml",
                   help="decoupler YAML (identified now if the file does not exist)")
    p.add_argument("--rate", type=float, default=2000.0, help="simulation rate [Hz] (default 2000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--warmup", type=float, default=3.0, help="warm-up periods before measuring (default 3)")
    p.add_argument("--periods", type=float, default=2.0, help="measured periods (default 2)")
    p.add_argument("--rows", default=None, help="comma-separated subset of rows (sinusoid, circle, rectangle, "
                   "lissajous1, lissajous2), for a quick run")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plots", default=None, metavar="DIR", help="write Fig. 6 and Fig. 7 as PNG into DIR")
    p.set_defaults(func=run)


def run(args) -> int:
    from pzctl.errors import ConfigError
    from pzctl.experiment import ROW_ORDER, ExperimentSettings, format_table, run_table1, targets

    rows = ROW_ORDER
    if args.rows:
        rows = tuple(r.strip() for r in args.rows.split(",") if r.strip())
        bad = [r for r in rows if r not in ROW_ORDER]
        if bad or not rows:
            raise ConfigError("--rows", args.rows, f"a comma-separated subset of {', '.join(ROW_ORDER)}")
    if args.rate <= 0 or args.warmup < 0 or args.periods <= 0:
        raise ConfigError("--rate/--warmup/--periods", (args.rate, args.warmup, args.periods),
                          "rate > 0, warm-up >= 0, periods > 0")
    s = ExperimentSettings(rate_hz=args.rate, seed=args.seed, warmup_periods=args.warmup, periods=args.periods)
    from pzctl.progress import progress_for

    with progress_for(args, "sim table1") as log:
        res = run_table1(args.config, decoupler=args.decoupler, settings=s, rows=rows,
                         keep_signals=bool(args.plots), log=log if log.enabled else None)
    if args.plots:
        from pzctl.plots import table1_figures

        res["plots"] = table1_figures(res, Path(args.plots))
    res.pop("signals", None)
    res["targets"] = targets(res)
    if args.json:
        json.dump(res, sys.stdout, indent=1)
        print()
    else:
        print(format_table(res))
        for p in res.get("plots", []):
            print(f"wrote {p}")
    return 0
