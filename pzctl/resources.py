"""The files pzctl ships: daemon configs, driver examples, the stage description, the identified decoupler.

They live in ``config/`` at the top of the repository and install as package data ``pzctl.config`` (see
pyproject's ``package-dir``), so a wheel install has them too. Everything that names a shipped file by
default goes through :func:`find`, which is why ``pzctl demo`` and the other commands work from any
directory, after a wheel install as after an editable one.

Rule of :func:`find`: a path that exists (absolute, or relative to ``base`` / the working directory) is
used as given, so a user's own file always wins; otherwise a shipped file of the same name (a leading
``config/`` is dropped: the literal defaults name files as they sit in the repository) is used;
otherwise the path is returned unchanged and the caller's open reports it as missing.
"""

from __future__ import annotations

import importlib.resources
import os
from pathlib import Path

#: the shipped daemon config for the simulated stage, and the stage description
SIM_CONFIG = "pzctl-sim.yaml"
STAGE = "xyz200m-sim.yaml"
DECOUPLER = "decoupler-xyz200m.yaml"
#: driver name (``pzctl config init --driver``) → shipped file with its ``driver:`` section
DRIVER_EXAMPLES = {"sim": SIM_CONFIG, "ni": "driver-ni.yaml", "serial": "driver-serial.yaml",
                   "modbus": "driver-modbus.yaml"}


def config_dir() -> Path:
    """The directory of the shipped configs (inside site-packages after a wheel install)."""
    try:
        d = importlib.resources.files("pzctl.config")
    except ModuleNotFoundError:
        # an editable install made before config/ became package data has no mapping for pzctl.config;
        # the source tree's config/ is the same directory it would map to
        return Path(__file__).resolve().parents[1] / "config"
    # wheels install unzipped, so the package data is a real directory (a zipped install would need as_file)
    return Path(str(d))


def shipped(name: str) -> Path:
    """The path of a shipped file by name (``pzctl-sim.yaml``); FileNotFoundError naming the choices."""
    p = config_dir() / Path(name).name
    if not p.is_file():
        raise FileNotFoundError(f"no shipped config {name!r} (shipped: {', '.join(names())})")
    return p


def names() -> list[str]:
    """The shipped YAML files."""
    return sorted(p.name for p in config_dir().glob("*.yaml"))


def find(path: str | os.PathLike, base: str | os.PathLike | None = None) -> Path:
    """A config path as the user means it: the file if it exists, else the shipped one of that name."""
    p = Path(path)
    cand = p if p.is_absolute() or base is None else Path(base) / p
    if cand.exists() or p.is_absolute():
        return cand
    parts = p.parts
    if (len(parts) == 2 and parts[0] == "config") or len(parts) == 1:
        s = config_dir() / parts[-1]
        if s.is_file():
            return s
    return cand
