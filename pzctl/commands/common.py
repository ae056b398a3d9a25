"""What several commands' parsers share: a command group whose sub-commands each live in their own module,
and argument types that refuse NaN and infinities at the command line."""

from __future__ import annotations

import argparse
import importlib
import math
from collections.abc import Sequence
from typing import Any


def register_group(sub: Any, name: str, modules: Sequence[str], *, help: str, description: str,
                   metavar: str) -> argparse.ArgumentParser:
    """``pzctl NAME SUBCOMMAND``: each module of ``modules`` adds its sub-command with ``register(subparsers)``;
    the chosen one is ``args.<name>_command``."""
    p: argparse.ArgumentParser = sub.add_parser(name, help=help, description=description)
    group = p.add_subparsers(dest=f"{name}_command", metavar=metavar)
    group.required = True
    for module in modules:
        importlib.import_module(module).register(group)
    return p


def finite_float(text: str, what: str, unit: str = "") -> float:
    """``text`` as a finite float for an argparse ``type=``: NaN or inf would reach the code as a value.
    ``what``/``unit`` name it in the error (``'nan': a time must be a finite number of seconds``)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number{' of ' + unit if unit else ''}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r}: {what} must be a finite number{' of ' + unit if unit else ''}")
    return v
