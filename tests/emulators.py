"""Test support: ``pzctl sim serve`` (a device emulator) in its own process, as a lab would start it."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def sim_serve(*args: str) -> Iterator[dict[str, Any]]:
    """Run ``pzctl sim serve --json ARGS``; yield the emulator's announcement (port, axes, …). On exit it is
    stopped with SIGTERM and must exit 0 (killed if it does not stop within 30 s)."""
    proc = subprocess.Popen([sys.executable, "-m", "pzctl", "sim", "serve", "--json", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stderr is not None
        line = proc.stdout.readline()
        assert line, proc.stderr.read()
        yield json.loads(line)
        proc.terminate()
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
