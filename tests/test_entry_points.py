"""Driver discovery through the ``pzctl.drivers`` entry-point group, with a real registration.

A tiny third-party package is written to tmp_path with an installed-distribution record
(``thirdparty_pzdrv-0.1.dist-info`` with METADATA and entry_points.txt) and put on sys.path: that is what
``pip install`` leaves in site-packages, and importlib.metadata finds it the same way. No mock of
entry_points() is involved.
"""

from __future__ import annotations

import importlib
import sys
import textwrap

import numpy as np
import pytest
from pzctl.hw import Driver, DriverSpec, available_drivers, load_driver

from pzctl.errors import ConfigError

DRIVER_SRC = '''
import numpy as np
from pzctl.hw.base import DeviceInfo, Driver


class ThirdPartyDriver(Driver):
    """Echoes the written volts times two."""

    def on_activate(self):
        self.u = np.zeros(self.spec.n_axes)
        return DeviceInfo(identity="third-party echo", axes=self.spec.axes, paced=False)

    def on_deactivate(self):
        self.u[:] = self.spec.safe_volts

    def read(self, out):
        out[:] = 2.0 * self.u

    def write(self, volts):
        self.u[:] = volts


NOT_A_DRIVER = object()
'''


@pytest.fixture
def thirdparty(tmp_path, monkeypatch):
    pkg = tmp_path / "thirdparty_pzdrv"
    pkg.mkdir()
    (pkg / "__init__.py").write_text(DRIVER_SRC)
    dist = tmp_path / "thirdparty_pzdrv-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: thirdparty-pzdrv\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(textwrap.dedent("""\
        [pzctl.drivers]
        thirdparty = thirdparty_pzdrv:ThirdPartyDriver
        thirdparty-broken = thirdparty_pzdrv:NOT_A_DRIVER
        """))
    (dist / "RECORD").write_text("")
    monkeypatch.syspath_prepend(str(tmp_path))
    importlib.invalidate_caches()
    yield
    sys.modules.pop("thirdparty_pzdrv", None)


def test_builtin_drivers_are_registered_and_load():
    eps = available_drivers()
    for name in ("sim", "serial", "serial-ascii", "modbus", "ni"):
        assert name in eps
        assert issubclass(load_driver(name), Driver)


def test_a_third_party_driver_is_found_and_runs(thirdparty):
    assert "thirdparty" in available_drivers()
    cls = load_driver("thirdparty")
    assert cls.__module__ == "thirdparty_pzdrv" and issubclass(cls, Driver)
    d = cls()
    d.configure(DriverSpec(axes=("x", "y"), rate_hz=100.0, v_min=(0.0, 0.0), v_max=(10.0, 10.0),
                           safe_volts=(0.0, 0.0)))
    assert d.activate().identity == "third-party echo"
    d.write(np.array([1.0, 3.0]))
    out = np.zeros(2)
    d.read(out)
    np.testing.assert_array_equal(out, [2.0, 6.0])
    d.shutdown()


def test_a_bad_registration_is_a_clear_error(thirdparty):
    with pytest.raises(ConfigError, match="Driver subclass"):
        load_driver("thirdparty-broken")


def test_unknown_driver_lists_the_available_ones():
    with pytest.raises(ConfigError) as ei:
        load_driver("nope")
    assert ei.value.path == "driver.name" and "modbus" in ei.value.expected


@pytest.mark.parametrize("name", ["serial", "modbus", "ni"])
def test_example_driver_sections_pass_their_drivers_config_check(name):
    from pathlib import Path

    import yaml

    f = Path(__file__).resolve().parents[1] / "config" / f"driver-{name}.yaml"
    sect = yaml.safe_load(f.read_text())["driver"]
    assert set(sect) == {"name", "options"}
    load_driver(sect["name"]).check_options(sect["options"], "driver.options", 3)


def test_modbus_example_map_is_the_emulators_default():
    from pathlib import Path

    import yaml
    from pzctl.hw.modbus_map import load_map, parse_map

    from pzctl.commands.sim_serve import DEFAULT_MAP

    f = Path(__file__).resolve().parents[1] / "config" / "driver-modbus.yaml"
    opts = yaml.safe_load(f.read_text())["driver"]["options"]
    assert load_map(opts, "driver.options", 3) == parse_map(DEFAULT_MAP, "driver.options.registers", 3)


def test_identify_through_a_driver_that_fails_to_activate_shows_one_line_and_closes_the_port(tmp_path):
    """``pzctl identify -d CFG`` against a 'device' that accepts the connection but never answers: the user
    sees one line naming the driver and the port (no traceback), and the driver is shut down (its
    connection closed, seen by the server as EOF)."""
    import socket
    import subprocess
    import threading

    from daemon_helpers import config_text

    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(60)
    port = srv.getsockname()[1]
    seen: dict[str, object] = {}

    def serve():
        conn, _ = srv.accept()
        conn.settimeout(60)
        n = 0
        while chunk := conn.recv(4096):  # HELLO frames arrive, nothing is answered; b"" = closed by the client
            n += len(chunk)
        seen["bytes"] = n
        seen["eof"] = True
        conn.close()

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    cfg = tmp_path / "d.yaml"
    cfg.write_text(config_text(driver="serial", options={"port": f"socket://127.0.0.1:{port}",
                                                          "handshake_timeout_s": 0.05}))
    p = subprocess.run([sys.executable, "-m", "pzctl.cli", "identify", "--daemon-config", str(cfg)],
                       capture_output=True, text=True, timeout=120)
    th.join(60)
    srv.close()
    assert p.returncode == 1, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert lines[0].startswith("pzctl identify: error: ") and f"127.0.0.1:{port}" in lines[0], lines[0]
    assert seen.get("eof") and seen["bytes"] > 0  # it spoke, then closed the connection
