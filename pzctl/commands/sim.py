"""``pzctl sim ...``: the simulated stage (experiments, emulated devices).

Each sub-command lives in its own module with ``register(sim_subparsers)``.
"""

from __future__ import annotations

import importlib

SIM_MODULES: tuple[str, ...] = ("pzctl.commands.sim_serve", "pzctl.commands.sim_table1")


def register(sub) -> None:
    p = sub.add_parser("sim", help="simulated stage: experiments and emulated devices",
                       description="Simulated stage: the paper's experiment, emulated serial/Modbus devices.")
    simsub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    simsub.required = True
    for name in SIM_MODULES:
        importlib.import_module(name).register(simsub)
