"""A fake NI-DAQmx C library for the NI driver's tests: see lib.py for what it checks and models (every
public name of lib.py is importable from here)."""

from .lib import *  # noqa: F403
