"""Daemon config: the shipped examples pass; every error names key path, value, expectation, file:line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from daemon_helpers import config_text

from pzctl.daemon.config import load_config
from pzctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_shipped_daemon_config_is_valid():
    cfg = load_config(ROOT / "config" / "pzctl-sim.yaml")
    assert cfg.driver_name == "sim" and cfg.axis_names == ("x", "y", "z") and cfg.rate_hz == 5000
    assert cfg.socket_path().name == "pzctl.sock"


def _write(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def _line_of(text, needle):
    return next(i + 1 for i, t in enumerate(text.splitlines()) if needle in t)


@pytest.mark.parametrize("old,new,path,needle", [
    ("rate_hz: 2000", "rate_hz: -5", "loop.rate_hz", "rate_hz: -5"),
    ("rate_hz: 2000", "rate_hz: fast", "loop.rate_hz", "rate_hz: fast"),
    ("v_max: 12.0", "v_max: -7.0", "axes[0].v_max", "v_max: -7.0"),
    ("slew_v_per_s: 2000.0", "slew_v_per_s: 0", "axes[0].slew_v_per_s", "slew_v_per_s: 0"),
    ("{mode: comp}", "{mode: comp+dec}", "control.mode", "mode: comp+dec"),
    ("{mode: comp}", "{mode: turbo}", "control.mode", "mode: turbo"),
    ("name: test", "name: test\nbogus_key: 1", "bogus_key", "bogus_key"),
    ("  max_missed_ms: 3600000", "  max_missed_ms: 3600000\n  spinn_us: 3", "loop.spinn_us",
     "spinn_us"),
    ("name: sim", "name: no-such-driver", "driver.name", "no-such-driver"),
])
def test_config_errors_name_key_value_expectation_and_line(tmp_path, old, new, path, needle):
    text = config_text(rate=2000)
    assert old in text
    text = text.replace(old, new, 1)
    p = _write(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    e = ei.value
    assert e.path == path
    assert e.where == f"{p}:{_line_of(text, needle)}"
    assert e.expected


def test_config_check_command_exits_2_with_a_one_line_error(tmp_path):
    text = config_text(rate=2000).replace("v_max: 12.0", "v_max: -7.0", 1)
    p = _write(tmp_path, text)
    r = subprocess.run([sys.executable, "-m", "pzctl", "config", "check", str(p)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    assert f"c.yaml:{_line_of(text, 'v_max: -7.0')}: axes[0].v_max: got -7.0, expected" in r.stderr
    ok = subprocess.run([sys.executable, "-m", "pzctl", "config", "check", str(ROOT / "config" / "pzctl-sim.yaml")],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and "ok" in ok.stdout


def test_unparsable_yaml_names_the_line(tmp_path):
    p = _write(tmp_path, "name: x\nloop: [1, 2\n")
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    assert ei.value.where.startswith(str(p))
