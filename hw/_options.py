"""Small helpers for drivers' ``check_options``: every bad value raises ConfigError naming its key path."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from pzctl.errors import ConfigError


def mapping(options: Any, path: str) -> Mapping[str, Any]:
    if not isinstance(options, Mapping):
        raise ConfigError(path, options, "a mapping")
    return options


def no_unknown(options: Mapping[str, Any], path: str, known: Sequence[str]) -> None:
    for key in options:
        if key not in known:
            raise ConfigError(f"{path}.{key}", options[key], "one of the known keys: " + ", ".join(known))


def get_str(o: Mapping[str, Any], key: str, path: str, default: Any = ...,
            choices: Sequence[str] | None = None):
    if key not in o:
        if default is ...:
            raise ConfigError(f"{path}.{key}", None, "a string (required)")
        return default
    v = o[key]
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{path}.{key}", v, "a non-empty string")
    if choices is not None and v not in choices:
        raise ConfigError(f"{path}.{key}", v, "one of " + ", ".join(repr(c) for c in choices))
    return v


def get_num(o: Mapping[str, Any], key: str, path: str, default: Any = ..., *, lo: float | None = None,
            hi: float | None = None, integer: bool = False, lo_open: bool = False):
    if key not in o:
        if default is ...:
            raise ConfigError(f"{path}.{key}", None, "a number (required)")
        return default
    v = o[key]
    kind = "an integer" if integer else "a number"
    if isinstance(v, bool) or not isinstance(v, int | float) or (integer and not isinstance(v, int)):
        raise ConfigError(f"{path}.{key}", v, kind)
    if v != v:  # NaN
        raise ConfigError(f"{path}.{key}", v, kind)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise ConfigError(f"{path}.{key}", v, f"{kind} {'>' if lo_open else '>='} {lo}")
    if hi is not None and v > hi:
        raise ConfigError(f"{path}.{key}", v, f"{kind} <= {hi}")
    return v


def get_bool(o: Mapping[str, Any], key: str, path: str, default: bool) -> bool:
    if key not in o:
        return default
    v = o[key]
    if not isinstance(v, bool):
        raise ConfigError(f"{path}.{key}", v, "true or false")
    return v


def get_list(o: Mapping[str, Any], key: str, path: str, n: int | None = None, default: Any = ...) -> list:
    if key not in o:
        if default is ...:
            raise ConfigError(f"{path}.{key}", None, "a list (required)")
        return default
    v = o[key]
    if isinstance(v, str | bytes) or not isinstance(v, Sequence):
        raise ConfigError(f"{path}.{key}", v, "a list" + (f" of {n} entries (one per axis)" if n else ""))
    if n is not None and len(v) != n:
        raise ConfigError(f"{path}.{key}", v, f"a list of {n} entries (one per axis)")
    return list(v)


def per_axis_num(o: Mapping[str, Any], key: str, path: str, n: int, default: float, **kw) -> list[float]:
    """A number applied to every axis, or a list with one number per axis."""
    if key not in o:
        return [float(default)] * n
    v = o[key]
    if isinstance(v, int | float) and not isinstance(v, bool):
        get_num(o, key, path, **kw)
        return [float(v)] * n
    vals = get_list(o, key, path, n)
    out = []
    for i, x in enumerate(vals):
        try:
            get_num({"v": x}, "v", "", **kw)
        except ConfigError as exc:
            raise ConfigError(f"{path}.{key}[{i}]", x, exc.expected) from None
        out.append(float(x))
    return out
