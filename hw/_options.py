"""Function-style getters for drivers' ``check_options``, kept for drivers written against them (the NI
driver); they are :class:`pzctl.validate.Validator` calls without a file. New code uses a Validator:
``check_options`` receives one and so names file:line too."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN, REQUIRED

__all__ = ["ConfigError", "get_bool", "get_list", "get_num", "get_str", "mapping", "no_unknown", "per_axis_num"]


def mapping(options: Any, path: str) -> Mapping[str, Any]:
    return PLAIN.mapping(options, path, none_is_empty=False)


def no_unknown(options: Mapping[str, Any], path: str, known: Sequence[str]) -> None:
    PLAIN.no_unknown(options, path, known)


def get_str(o: Mapping[str, Any], key: str, path: str, default: Any = REQUIRED,
            choices: Sequence[str] | None = None) -> Any:
    return PLAIN.string(o, key, path, default, choices=choices)


def get_num(o: Mapping[str, Any], key: str, path: str, default: Any = REQUIRED, *, lo: float | None = None,
            hi: float | None = None, integer: bool = False, lo_open: bool = False) -> Any:
    if integer:
        return PLAIN.integer(o, key, path, default, lo=None if lo is None else int(lo),
                             hi=None if hi is None else int(hi))
    return PLAIN.num(o, key, path, default, lo=lo, hi=hi, lo_open=lo_open)


def get_bool(o: Mapping[str, Any], key: str, path: str, default: bool) -> bool:
    return bool(PLAIN.boolean(o, key, path, default))


def get_list(o: Mapping[str, Any], key: str, path: str, n: int | None = None, default: Any = REQUIRED) -> Any:
    return PLAIN.seq(o, key, path, n, default)


def per_axis_num(o: Mapping[str, Any], key: str, path: str, n: int, default: float, **kw: Any) -> list[float]:
    return list(PLAIN.per_axis_num(o, key, path, n, default, **kw))
