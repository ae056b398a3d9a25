"""Modbus register map: parsing and validation (no I/O), value encoding, and the per-tick batching plan.

A map (``driver.options.registers``, or a YAML file named by ``driver.options.register_map``)::

    word_order: big            # 32-bit values: big = high word first (Modbus convention), little = low first
    setpoint:                  # amplifier input volts, one value per axis
      table: holding           # setpoints are always holding registers
      address: 0               # first axis; the others follow (stride = the type's width) ...
      # addresses: [0, 10, 20] # ... or one address per axis
      type: float32            # float32 | int16 | uint16 | int32 | uint32
      scale: 1.0               # register value = volts * scale + offset
      offset: 0.0
    position:                  # measured positions [µm]
      table: input             # input (FC 04) | holding (FC 03; lets one FC 23 read/write serve the tick)
      address: 0
      type: float32
      scale: 1.0               # µm = register value * scale + offset
      offset: 0.0

Batching: the setpoints are written with as few FC 16 requests as their addresses allow (contiguous runs),
the positions read with as few FC 04/03 requests as allowed (runs merged across gaps of up to
``max_read_gap`` registers, at most 125 registers per request). When the positions live in holding
registers and both sides are a single run, one FC 23 (read/write multiple registers) carries the whole
tick: the device applies the write before it serves the read.
"""

from __future__ import annotations

import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN, Validator, load_yaml_lines

#: the register map of config/driver-modbus.yaml (float32 setpoints in holding, positions in input registers);
#: what ``pzctl sim serve --modbus`` serves by default
DEFAULT_MAP: dict[str, Any] = {
    "word_order": "big",
    "setpoint": {"table": "holding", "address": 0, "type": "float32", "scale": 1.0, "offset": 0.0},
    "position": {"table": "input", "address": 0, "type": "float32", "scale": 1.0, "offset": 0.0},
}

TYPES: dict[str, tuple[str, int, bool]] = {  # name -> (struct code, registers, is_integer)
    "float32": ("f", 2, False),
    "int16": ("h", 1, True),
    "uint16": ("H", 1, True),
    "int32": ("i", 2, True),
    "uint32": ("I", 2, True),
}
TYPE_RANGE = {"int16": (-32768, 32767), "uint16": (0, 65535), "int32": (-(2**31), 2**31 - 1),
              "uint32": (0, 2**32 - 1)}
MAX_READ = 125
MAX_WRITE = 123
MAX_RW_WRITE = 121


@dataclass(frozen=True)
class Field:
    """One side of the map (setpoint or position)."""

    table: str  # "holding" | "input"
    addresses: tuple[int, ...]  # first register of each axis
    type: str
    scale: float
    offset: float

    @property
    def width(self) -> int:
        return TYPES[self.type][1]

    def registers(self) -> set[int]:
        return {a + k for a in self.addresses for k in range(self.width)}


@dataclass(frozen=True)
class Run:
    """A contiguous register span served by one request, and which axes live where in it."""

    start: int
    count: int
    axes: tuple[tuple[int, int], ...]  # (axis index, register offset inside the run)


@dataclass(frozen=True)
class RegisterMap:
    word_order: str
    setpoint: Field
    position: Field
    max_read_gap: int = 8

    @property
    def n_axes(self) -> int:
        return len(self.setpoint.addresses)

    # ---- batching plan -----------------------------------------------------------------------------
    def write_runs(self) -> list[Run]:
        return _runs(self.setpoint, gap=0, limit=MAX_WRITE)

    def read_runs(self) -> list[Run]:
        return _runs(self.position, gap=self.max_read_gap, limit=MAX_READ)

    def fc23_possible(self) -> bool:
        w, r = self.write_runs(), self.read_runs()
        return (self.position.table == "holding" and len(w) == 1 and len(r) == 1
                and w[0].count <= MAX_RW_WRITE)

    # ---- value codec (pure; used by the driver with preallocated lists) ------------------------------
    def encode_value(self, f: Field, eng: float) -> tuple[int, ...]:
        return encode_raw(f.type, self.word_order, eng * f.scale + f.offset)

    def decode_value(self, f: Field, regs: Sequence[int]) -> float:
        return decode_raw(f.type, self.word_order, regs) * f.scale + f.offset

    def check_range(self, f: Field, eng_lo: float, eng_hi: float, path: str) -> None:
        """Raise ConfigError if engineering values in [lo, hi] do not fit the field's integer type."""
        if f.type not in TYPE_RANGE:
            return
        lo, hi = TYPE_RANGE[f.type]
        a, b = eng_lo * f.scale + f.offset, eng_hi * f.scale + f.offset
        if min(a, b) < lo or max(a, b) > hi:
            raise ConfigError(f"{path}.scale", f.scale,
                              f"a scale/offset that maps [{eng_lo:g}, {eng_hi:g}] into the {f.type} range "
                              f"[{lo}, {hi}] (got [{min(a, b):g}, {max(a, b):g}])")


def _runs(f: Field, gap: int, limit: int) -> list[Run]:
    w = f.width
    order = sorted(range(len(f.addresses)), key=lambda i: f.addresses[i])
    runs: list[list[tuple[int, int]]] = []  # lists of (axis, address)
    for i in order:
        a = f.addresses[i]
        if runs:
            start = runs[-1][0][1]
            last = runs[-1][-1][1]
            if a - (last + w) <= gap and a + w - start <= limit:
                runs[-1].append((i, a))
                continue
        runs.append([(i, a)])
    out = []
    for r in runs:
        start = r[0][1]
        out.append(Run(start=start, count=r[-1][1] + w - start, axes=tuple((i, a - start) for i, a in r)))
    return out


def encode_raw(type_: str, word_order: str, value: float) -> tuple[int, ...]:
    code, width, integer = TYPES[type_]
    if integer:
        lo, hi = TYPE_RANGE[type_]
        value = min(max(round(value), lo), hi)
    if width == 1:
        return struct.unpack(">H", struct.pack(">" + code, value))
    hi_w, lo_w = struct.unpack(">HH", struct.pack(">" + code, value))
    return (hi_w, lo_w) if word_order == "big" else (lo_w, hi_w)


def decode_raw(type_: str, word_order: str, regs: Sequence[int]) -> float:
    code, width, _ = TYPES[type_]
    if width == 1:
        return float(struct.unpack(">" + code, struct.pack(">H", regs[0]))[0])
    a, b = regs[0], regs[1]
    hi_w, lo_w = (a, b) if word_order == "big" else (b, a)
    return float(struct.unpack(">" + code, struct.pack(">HH", hi_w, lo_w))[0])


# ---- parsing -----------------------------------------------------------------------------------------
_FIELD_KEYS = ("table", "address", "addresses", "type", "scale", "offset")


def _parse_field(o: Any, path: str, n_axes: int, tables: Sequence[str], default_table: str,
                 v: Validator) -> Field:
    o = v.mapping(o, path, none_is_empty=False)
    v.no_unknown(o, path, _FIELD_KEYS)
    table = v.string(o, "table", path, default_table, choices=tables)
    type_ = v.string(o, "type", path, "float32", choices=tuple(TYPES))
    width = TYPES[type_][1]
    if "address" in o and "addresses" in o:
        raise v.err(f"{path}.addresses", o["addresses"], "either address or addresses, not both")
    if "addresses" in o:
        lst = v.seq(o, "addresses", path, n_axes)
        addrs = []
        for i, a in enumerate(lst):
            if isinstance(a, bool) or not isinstance(a, int) or not 0 <= a <= 65536 - width:
                raise v.err(f"{path}.addresses[{i}]", a, f"a register address 0..{65536 - width}")
            addrs.append(a)
    elif "address" in o:
        a0 = v.integer(o, "address", path, lo=0)
        if a0 + n_axes * width > 65536:
            raise v.err(f"{path}.address", a0,
                              f"an address with room for {n_axes} {type_} values below 65536")
        addrs = [a0 + i * width for i in range(n_axes)]
    else:
        raise v.err(f"{path}.address", None, "a register address (required; or addresses: [...])")
    scale = float(v.num(o, "scale", path, 1.0))
    if scale == 0.0:
        raise v.err(f"{path}.scale", o["scale"], "a non-zero number")
    offset = float(v.num(o, "offset", path, 0.0))
    f = Field(table=table, addresses=tuple(addrs), type=type_, scale=scale, offset=offset)
    seen: dict[int, int] = {}
    for i, a in enumerate(f.addresses):
        for k in range(width):
            if a + k in seen:
                key = f"{path}.addresses[{i}]" if "addresses" in o else f"{path}.address"
                raise v.err(key, a, f"registers that do not overlap (axis {i} overlaps axis "
                                  f"{seen[a + k]} at register {a + k})")
            seen[a + k] = i
    return f


def parse_map(o: Any, path: str, n_axes: int, v: Validator = PLAIN) -> RegisterMap:
    """Parse and validate a register map; every error names its key path (and file:line with ``v``)."""
    o = v.mapping(o, path, none_is_empty=False)
    v.no_unknown(o, path, ("word_order", "setpoint", "position", "max_read_gap"))
    word_order = v.string(o, "word_order", path, "big", choices=("big", "little"))
    gap = v.integer(o, "max_read_gap", path, 8, lo=0, hi=MAX_READ)
    for key in ("setpoint", "position"):
        if key not in o:
            raise v.err(f"{path}.{key}", None, f"a {key} register block (required)")
    sp = _parse_field(o["setpoint"], f"{path}.setpoint", n_axes, ("holding",), "holding", v)
    pos = _parse_field(o["position"], f"{path}.position", n_axes, ("input", "holding"), "input", v)
    if pos.table == "holding":
        both = sp.registers() & pos.registers()
        if both:
            raise v.err(f"{path}.position.address", pos.addresses[0],
                              f"position registers apart from the setpoint registers (both use holding "
                              f"register {min(both)})")
    return RegisterMap(word_order=word_order, setpoint=sp, position=pos, max_read_gap=gap)


def load_map(options: Mapping[str, Any], path: str, n_axes: int) -> RegisterMap:
    """The map from ``options.registers`` (inline) or ``options.register_map`` (a YAML file, whose errors
    name the file and line)."""
    if "registers" in options and "register_map" in options:
        raise ConfigError(f"{path}.register_map", options["register_map"], "either registers or register_map")
    if "registers" in options:
        return parse_map(options["registers"], f"{path}.registers", n_axes)
    if "register_map" in options:
        fn = options["register_map"]
        if not isinstance(fn, str):
            raise ConfigError(f"{path}.register_map", fn, "a path to a YAML register map")
        try:
            with open(fn, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as exc:
            raise ConfigError(f"{path}.register_map", fn, f"a readable YAML file ({exc.strerror})") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path}.register_map", fn, "a YAML text file") from None
        data, lines = load_yaml_lines(text, fn)
        key = "registers"
        if not (isinstance(data, Mapping) and "registers" in data and len(data) == 1):
            key, lines = "", {f"registers.{k}" if k else "registers": n for k, n in lines.items()}
        v = Validator(fn, lines)
        return parse_map(data[key] if key else data, "registers", n_axes, v)
    raise ConfigError(f"{path}.registers", None, "a register map (registers: {...} or register_map: FILE)")
