"""``pzctl config check FILE``: validate a daemon config exactly as the daemon does, without hardware."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("config", help="daemon configuration tools")
    csub = p.add_subparsers(dest="config_command", metavar="check|init")
    csub.required = True
    q = csub.add_parser("check", help="validate a daemon config (exit 2 naming key, value, file:line)")
    q.add_argument("file")
    q.set_defaults(func=cmd_check)
    from pzctl.commands import config_init

    config_init.register(csub)


def cmd_check(args) -> int:
    """Every check ``pzctl daemon`` runs before it starts (load_config's preflight: files, driver and
    ident options, group, directories), plus the initial model; warnings go to stderr."""
    import sys

    from pzctl.daemon.config import load_config, preflight
    from pzctl.daemon.model import build_initial

    cfg = load_config(args.file)
    for w in preflight(cfg, _lines(args.file)):
        print(f"warning: {w}", file=sys.stderr)
    build_initial(cfg)  # grids and the initial model must be buildable too
    _load_referenced(cfg)
    print(f"{args.file}: ok ({cfg.n_axes} axes {','.join(cfg.axis_names)}, {cfg.rate_hz:g} Hz, driver "
          f"{cfg.driver_name}, mode {cfg.mode}, socket {cfg.socket_path()})")
    return 0


def _load_referenced(cfg) -> None:
    """Load the files the running daemon would load, the way it loads them: the decoupler (as the loop
    does), the servo and the simulated stage's description (as the sim driver's activation does)."""
    from pzctl.daemon.loop import load_decoupler, load_servo

    load_decoupler(cfg)
    # checked at the loop's rate, as at start: refused if the mode uses it, else a warning (servo modes off)
    import sys

    load_servo(cfg, lambda why: print(f"warning: the servo modes are off at this rate: {why}", file=sys.stderr))
    if cfg.driver_name == "sim":
        from pzctl.hw.sim_driver import SimDriver
        from pzctl.sim.stage import load_stage

        o = SimDriver.check_options(cfg.driver_options, "driver.options", cfg.n_axes)
        load_stage(o.stage_config, seed=o.seed, ts=1.0 / cfg.rate_hz, overrides=o.overrides)


def _lines(path: str) -> dict[str, int]:
    from pathlib import Path

    from pzctl.daemon.config import load_yaml_lines, read_config_text

    return load_yaml_lines(read_config_text(Path(path)), path)[1]
