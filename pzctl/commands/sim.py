"""``pzctl sim ...``: the simulated stage (experiments, emulated devices).

Each sub-command lives in its own module with ``register(sim_subparsers)``.
"""

from __future__ import annotations

from pzctl.commands.common import register_group

SIM_MODULES: tuple[str, ...] = ("pzctl.commands.sim_serve", "pzctl.commands.sim_table1")


def register(sub) -> None:
    register_group(sub, "sim", SIM_MODULES, help="simulated stage: experiments and emulated devices",
                   description="Simulated stage: the paper's experiment, emulated serial/Modbus devices.",
                   metavar="SIM_COMMAND")
