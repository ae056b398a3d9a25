"""The one validator: one error form (file:line: key.path: got X, expected Y) for every checked value."""

from __future__ import annotations

import math

import pytest

from pzctl.errors import ConfigError
from pzctl.validate import PLAIN, Validator, load_yaml_lines

TEXT = """\
loop:
  rate_hz: 5000
  cpu: 2
driver:
  name: serial
  options:
    port: /dev/ttyACM0
    reconnect:
      attempts: -1
axes:
  - {name: x, v_max: 10}
  - name: y
    v_max: .nan
"""


def v() -> tuple[Validator, dict]:
    data, lines = load_yaml_lines(TEXT, "c.yaml")
    return Validator("c.yaml", lines), data


def test_errors_name_file_line_and_key_path():
    val, d = v()
    rc = val.section(d["driver"]["options"], "reconnect", "driver.options")
    with pytest.raises(ConfigError) as ei:
        val.integer(rc, "attempts", "driver.options.reconnect", 0, lo=0)
    assert str(ei.value) == "c.yaml:9: driver.options.reconnect.attempts: got -1, expected an integer >= 0"
    with pytest.raises(ConfigError, match=r"^c\.yaml:13: axes\[1\]\.v_max: got nan, expected a finite number$"):
        val.num(d["axes"][1], "v_max", "axes[1]")
    # a missing key is located at its enclosing section
    with pytest.raises(ConfigError, match=r"^c\.yaml:1: loop\.period: got None, expected a number \(key is req"):
        val.num(d["loop"], "period", "loop")
    with pytest.raises(ConfigError, match=r"^c\.yaml:3: loop\.cpu: got 2, expected one of 'a', 'b'$"):
        val.string(d["loop"], "cpu", "loop", choices=("a", "b"))


def test_unknown_keys_and_non_mappings():
    val, d = v()
    with pytest.raises(ConfigError, match=r"^c\.yaml:2: loop\.rate_hz: .*one of the known keys: cpu$"):
        val.mapping(d["loop"], "loop", ("cpu",))
    with pytest.raises(ConfigError, match=r"axes: got \[.*expected a mapping"):
        val.section(d, "axes", "")
    assert val.section(d, "absent", "") == {}
    with pytest.raises(ConfigError, match="section is required"):
        val.section(d, "absent", "", required=True)


@pytest.mark.parametrize(("value", "kw", "expected"), [
    (True, {}, "a number"), ("5", {}, "a number"), (math.inf, {}, "a finite number"),
    (0.0, {"lo": 0, "lo_open": True}, "a number > 0"), (61, {"hi": 60}, "a number <= 60"),
    (1e308 * 10, {}, "a finite number"), (None, {}, "a number"),
])
def test_numbers_refused_with_what_was_expected(value, kw, expected):
    with pytest.raises(ConfigError) as ei:
        PLAIN.num({"k": value}, "k", "p", **kw)
    assert ei.value.expected == expected and ei.value.path == "p.k" and ei.value.where is None


def test_numbers_accepted_and_yaml_text_numbers():
    assert PLAIN.num({"k": 3}, "k", "p") == 3.0 and isinstance(PLAIN.num({"k": 3}, "k", "p"), float)
    assert PLAIN.num({}, "k", "p", 7) == 7
    assert PLAIN.num({"k": "5e4"}, "k", "p", yaml_text=True) == 5e4
    assert PLAIN.num({"k": None}, "k", "p", allow_none=True) is None
    assert PLAIN.integer({"k": 3.0}, "k", "p", whole_floats=True) == 3
    with pytest.raises(ConfigError, match="an integer"):
        PLAIN.integer({"k": 3.5}, "k", "p", whole_floats=True)
    with pytest.raises(ConfigError, match="an integer"):
        PLAIN.integer({"k": False}, "k", "p")


def test_lists_and_per_axis_values():
    assert PLAIN.per_axis_num({"k": 2}, "k", "p", 3, 0.0) == (2.0, 2.0, 2.0)
    assert PLAIN.per_axis_num({}, "k", "p", 2, 1.5) == (1.5, 1.5)
    assert PLAIN.per_axis_num({"k": [1, 2]}, "k", "p", 2, 0.0) == (1.0, 2.0)
    with pytest.raises(ConfigError) as ei:
        PLAIN.per_axis_num({"k": [1, "x"]}, "k", "p", 2, 0.0)
    assert ei.value.path == "p.k[1]"
    with pytest.raises(ConfigError, match="a list of 3 entries"):
        PLAIN.per_axis_num({"k": [1, 2]}, "k", "p", 3, 0.0)
    with pytest.raises(ConfigError, match="a list of 2 entries"):
        PLAIN.seq({"k": "ab"}, "k", "p", 2)  # a string is not a list of characters
    assert PLAIN.numlist({"k": 4}, "k", "p") == (4.0,)
    with pytest.raises(ConfigError) as ei:
        PLAIN.numlist({"k": [1, -1]}, "k", "p", lo=0)
    assert ei.value.path == "p.k[1]"


def test_locate_adds_file_and_line_to_an_error_raised_without_them():
    val, d = v()
    try:
        PLAIN.integer(d["driver"]["options"]["reconnect"], "attempts", "driver.options.reconnect", lo=0)
    except ConfigError as exc:
        located = val.locate(exc)
    assert str(located).startswith("c.yaml:9: driver.options.reconnect.attempts:")
    assert val.locate(located) is located


def test_unparsable_yaml_names_its_line():
    with pytest.raises(ConfigError, match=r"^bad\.yaml:2: "):
        load_yaml_lines("a: 1\n  b: 2\n", "bad.yaml")
    assert load_yaml_lines("", "e.yaml") == ({}, {})


def test_hostile_yaml_is_refused_at_its_line():
    with pytest.raises(ConfigError, match=r"^d\.yaml:3: a\.b: .*each key once \(also at line 2\)"):
        load_yaml_lines("a:\n  b: 1\n  b: 2\n", "d.yaml")
    bomb = "a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1, 1]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefg", "bcdefgh", strict=True))
    with pytest.raises(ConfigError, match="at most 100000 YAML nodes"):
        load_yaml_lines(bomb, "bomb.yaml")
    with pytest.raises(ConfigError, match="plain scalar keys"):
        load_yaml_lines("? [1, 2]\n: 3\n", "k.yaml")


def test_a_referenced_file_that_is_not_yaml_is_named_with_its_key_and_line_never_its_text(tmp_path):
    """Decoupler, servo and initial model files: one reader (read_referenced_yaml); the error names the
    config key, the file and the YAML error's line, and echoes nothing of the file."""
    from pzctl.control.decoupler import load_decoupler
    from pzctl.control.servo import load_servo
    from pzctl.errors import ModelError
    from pzctl.mpi.params import ModelSet

    bad = tmp_path / "bad.yaml"
    bad.write_text("axes: [x, y]\nsecret: {a: [1, 2\nb: 3\n")
    for load, key in ((lambda: load_decoupler(bad, ("x",), 1e-3), "control.decoupler"),
                      (lambda: load_servo(bad, ("x",), 1e-3), "control.servo")):
        with pytest.raises(ConfigError) as ei:
            load()
        assert ei.value.path == key and str(bad) in str(ei.value), str(ei.value)
        assert "YAML error at line 3" in str(ei.value) and "secret" not in str(ei.value)
    with pytest.raises(ModelError, match=r"bad\.yaml: not YAML at line 3$"):
        ModelSet.from_yaml(bad)
