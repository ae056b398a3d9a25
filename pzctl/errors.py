"""Errors that name what went wrong and where.

Every error a user can cause (a bad config value, a malformed data file, a fault on an axis) carries
the location in words a person can act on: a config key path with file and line, a CSV file and row,
an axis name. The CLI maps them to exit status 2 (bad input) or 1 (runtime fault).
"""

from __future__ import annotations


class PzctlError(Exception):
    """Base of all pzctl errors."""

    exit_code = 1


#: the longest got-value an error message shows
MAX_SHOWN = 80


def shown(value: object) -> str:
    """``repr(value)`` for an error message, cut to one line of at most MAX_SHOWN characters: a value
    read from a wrong file (a whole /etc/passwd as one YAML scalar) must never be echoed."""
    if isinstance(value, str) and ("\n" in value or len(value) > MAX_SHOWN):
        return f"a text of {len(value)} characters (not shown)"
    r = repr(value)
    return r if len(r) <= MAX_SHOWN and "\n" not in r else r[: MAX_SHOWN - 1].split("\n")[0] + "…"


class ConfigError(PzctlError, ValueError):
    """A configuration value is missing, of the wrong type or out of range.

    `path` is the dotted key path (``loop.rate_hz``, ``axes[1].limits.v_max``); `where` is
    ``file:line`` when the value came from a YAML file whose position is known.
    """

    exit_code = 2

    def __init__(self, path: str, value: object, expected: str, where: str | None = None):
        self.path = path
        self.value = value
        self.expected = expected
        self.where = where
        loc = f"{where}: " if where else ""
        super().__init__(f"{loc}{path}: got {shown(value)}, expected {expected}")

    def __reduce__(self) -> tuple[type, tuple[object, ...]]:
        # pickled back from a worker process (sim table1 --jobs): keep its four fields
        return (type(self), (self.path, self.value, self.expected, self.where))


class DataError(PzctlError, ValueError):
    """A data file (CSV recording, parameter file) cannot be used as it is."""

    exit_code = 2

    def __init__(self, message: str, where: str | None = None):
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)


class ModelError(PzctlError, ValueError):
    """A parameter set violates the model's invariants (e.g. it is not invertible)."""

    exit_code = 2


class StartError(PzctlError):
    """The daemon cannot start (lock held, loop or solver failed to come up, unusable runtime dir)."""

    exit_code = 1


class AlreadyRunning(StartError):
    """Another daemon holds the instance or stage lock."""


class DaemonError(PzctlError):
    """The daemon refused a request or cannot be reached."""


class ProtocolError(PzctlError, ValueError):
    """A message on a control or device channel is malformed (bad framing, JSON, kind or field)."""

    exit_code = 2
