"""Progress of a long command, on one terminal line; nothing when it would get in the way.

One helper for every long command (``identify``, ``sim table1``, ``fit``, ``analyze``, ``convert`` of a
big file): ``progress_for(args)`` gives a :class:`Progress` that draws on stderr only when stderr is a
terminal and the command is not asked for ``--json`` or ``--quiet`` output, so pipes, logs and JSON
consumers see exactly what they saw before.

A :class:`Progress` is a callable taking a message (the shape the algorithms' ``progress=``/``log=`` hooks
already have), plus :meth:`Progress.fraction` for a bar when the amount of work is known::

    prog = progress_for(args, "fit")
    fit_record(rec, progress=prog)     # messages
    prog.fraction(k / n, "reading")    # or a bar
    prog.close()
"""

from __future__ import annotations

import sys
import time
from typing import IO, Any

BAR = 24


class Progress:
    """Draws ``[  3.2 s] label: message [#####....] 41%`` on one line of a terminal; a no-op when disabled."""

    def __init__(self, label: str, *, stream: IO[str] | None = None, enabled: bool | None = None,
                 min_interval_s: float = 0.1):
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = _is_tty(self.stream) if enabled is None else bool(enabled)
        self.min_interval_s = min_interval_s
        self.t0 = time.perf_counter()
        self._last = -1.0
        self._msg = ""
        self._drawn = False

    def __call__(self, msg: str) -> None:
        """A message step (draws immediately; a message starting with 'done' ends the line)."""
        self._msg = str(msg).strip()
        self._draw(None, force=True)
        if self._msg.startswith("done"):
            self.close()

    def fraction(self, f: float, msg: str | None = None) -> None:
        """A bar at fraction ``f`` (0..1) of the work; redrawn at most every ``min_interval_s``."""
        if msg is not None:
            self._msg = msg
        self._draw(min(max(float(f), 0.0), 1.0))

    def _draw(self, f: float | None, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < self.min_interval_s and f not in (0.0, 1.0):
            return
        self._last = now
        bar = "" if f is None else f" [{'#' * round(f * BAR):{BAR}s}] {f * 100:3.0f}%"
        line = f"[{now - self.t0:6.1f} s] {self.label}: {self._msg}{bar}"
        self.stream.write("\r\x1b[K" + line)
        self.stream.flush()
        self._drawn = True

    def close(self) -> None:
        """End the progress line (the terminal's next output starts on a fresh line)."""
        if self.enabled and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
        self._drawn = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _is_tty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or not a file
        return False


def progress_for(args: Any, label: str, *, stream: IO[str] | None = None) -> Progress:
    """The progress display of a command: on only for a terminal, off under ``--json`` / ``-q``."""
    quiet = bool(getattr(args, "json", False) or getattr(args, "quiet", False))
    s = stream if stream is not None else sys.stderr
    return Progress(label, stream=s, enabled=False if quiet else None)
