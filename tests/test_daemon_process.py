"""The daemon as a process tree (supervisor, loop, solver) driven through its socket and signals.

Functional assertions only; timing figures live in ``pzctl bench loop``.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from daemon_helpers import DaemonProc, config_text, daemon_env, pids_alive, wait_for

from pzctl.daemon.recorder import read_recording

LIN = "daemon_helpers:LinearDriver"


def _cfg(tmp_path, **kw):
    kw.setdefault("rate", 1000)
    kw.setdefault("driver", LIN)
    return config_text(runtime_dir=tmp_path / "rt", **kw)


def test_daemon_runs_tracks_records_reports_status_and_stops_cleanly(tmp_path):
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d:
        st0 = os.stat(d.sock)
        assert oct(st0.st_mode & 0o777) == "0o660"
        with d.client() as c:
            s = c.status()
            for key in ("state", "driver", "rate_hz", "ticks", "missed", "timing", "solver", "weights",
                        "position_um", "error_um", "fault", "mode"):
                assert key in s, key
            assert s["state"] == "running" and s["fault"] is None
            assert s["driver"]["identity"] == "linear-test"
            pids = list(s["pids"].values())
            assert len(pids_alive(pids)) == 3  # supervisor, loop, solver
            rec = tmp_path / "rec.csv"
            c.record_start(str(rec))
            c.move(10.0, -5.0, 2.5)
            wait_for(lambda: abs(c.status()["position_um"]["x"] - 10.0) < 1e-3)
            c.track("circle")
            wait_for(lambda: c.status()["reference"] == "track")
            wait_for(lambda: c.status()["ticks"] > s["ticks"] + 1500)
            out = c.record_stop()
            assert out["rows"] > 1000
            s2 = c.status()
            assert s2["ticks"] > s["ticks"]
        data = read_recording(rec)
        assert data["t"].size == out["rows"]
        assert np.isfinite(data["y_x"]).all() and np.isfinite(data["u_x"]).all()
        assert data["r_x"].max() > 9.9  # the move
        assert (np.diff(data["k"]) >= 1).all()
        with d.client() as c:
            c.stop()
        assert d.wait() == 0
        assert not os.path.exists(d.sock)
        wait_for(lambda: not pids_alive(pids), timeout=30)
    assert "daemon stopped" in d.log_text()


def test_malformed_unknown_and_oversized_requests_get_errors_and_change_nothing(tmp_path):
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d, d.client() as c:
        c.move(3.0, 0.0, 0.0)
        wait_for(lambda: abs(c.status()["reference_um"]["x"] - 3.0) < 1e-9)
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        raw.settimeout(30)
        raw.connect(d.sock)
        f = raw.makefile("rwb")
        for line in (b"this is not json", b"[1, 2, 3]", b'{"cmd": 5}', b'{"cmd": "launch_missiles"}',
                     b'{"cmd": "move", "target": "far away"}', b'{"cmd": "move", "target": [1e9, 0, 0]}',
                     b'{"cmd": "mode", "mode": "turbo"}', b'{"cmd": "mode", "mode": "comp+dec"}',
                     b'{"cmd": "adapt", "on": "maybe"}'):
            f.write(line + b"\n")
            f.flush()
            rep = json.loads(f.readline())
            assert rep["ok"] is False and rep["error"], line
        f.write(b'{"cmd": "move", "target": [' + b"1," * 40000 + b"1]}\n")
        f.flush()
        rep = json.loads(f.readline())
        assert rep["ok"] is False and "too large" in rep["error"]
        raw.close()
        s = c.status()
        assert s["reference_um"]["x"] == 3.0 and s["mode"] == "comp" and s["state"] == "running"
        assert c.request("ping")["ok"]


def test_sigterm_ramps_down_flushes_the_recording_and_exits_0(tmp_path):
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d:
        rec = tmp_path / "term.csv"
        with d.client() as c:
            c.move(10.0, 10.0, 10.0, speed=2000.0)
            wait_for(lambda: abs(c.status()["position_um"]["x"] - 10.0) < 1e-3)
            c.record_start(str(rec))
            wait_for(lambda: c.status()["recording"]["rows"] > 500)
        os.kill(d.proc.pid, signal.SIGTERM)
        assert d.wait() == 0
        data = read_recording(rec)
        # the recording holds the ramp down to the safe value (0 V) at the slew limit (2000 V/s)
        assert data["u_x"][0] == pytest.approx(10.0, abs=1e-6)  # 5 V + 10 µm / 2 µm/V
        assert data["u_x"][-1] == pytest.approx(0.0, abs=1e-9)
        du = np.abs(np.diff(data["u_x"]))
        assert du.max() <= 2000.0 / 1000 + 1e-9
        assert "stopping: ramping outputs to the safe value" in d.log_text()


def test_sigkill_mid_recording_leaves_a_readable_file(tmp_path):
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d:
        rec = tmp_path / "kill.csv"
        with d.client() as c:
            c.track("circle")
            c.record_start(str(rec))
            wait_for(lambda: c.status()["recording"]["rows"] > 1200)
        d.kill()  # SIGKILL to the whole process group
    data = read_recording(rec)
    assert data["t"].size >= 250  # at least one chunk (chunk_s 0.25 s at 1 kHz)
    assert np.isfinite(data["y_x"]).all()


def test_a_second_daemon_on_the_same_socket_refuses_to_start(tmp_path):
    text = _cfg(tmp_path)
    with DaemonProc(tmp_path, text) as d:
        cfg2 = tmp_path / "second.yaml"
        cfg2.write_text(text)
        p = subprocess.run([sys.executable, "-m", "pzctl", "daemon", "-c", str(cfg2)], capture_output=True,
                           text=True, timeout=120, env=daemon_env())
        assert p.returncode == 1
        assert "already running" in (p.stdout + p.stderr)
        # and the first one is unharmed
        with d.client() as c:
            assert c.status()["state"] == "running"
        # a second daemon with another name on the same stage (driver + options) is refused too
        cfg3 = tmp_path / "third.yaml"
        cfg3.write_text(text.replace("name: test", "name: other"))
        p = subprocess.run([sys.executable, "-m", "pzctl", "daemon", "-c", str(cfg3)], capture_output=True,
                           text=True, timeout=120, env=daemon_env())
        assert p.returncode == 1 and "same stage" in (p.stdout + p.stderr)


def test_a_bad_config_exits_2_naming_key_value_and_line_before_touching_hardware(tmp_path):
    text = _cfg(tmp_path).replace("v_max: 12.0", "v_max: -7.0", 1)
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(text)
    p = subprocess.run([sys.executable, "-m", "pzctl", "daemon", "-c", str(cfg)], capture_output=True, text=True,
                       timeout=120, env=daemon_env())
    assert p.returncode == 2
    line = next(i + 1 for i, t in enumerate(text.splitlines()) if "v_max: -7.0" in t)
    assert f"bad.yaml:{line}" in p.stderr and "axes[0].v_max" in p.stderr and "-7.0" in p.stderr
    assert not (tmp_path / "rt").exists()  # nothing was started


def test_a_sensor_fault_is_latched_shown_in_status_and_cleared_by_reset(tmp_path):
    text = _cfg(tmp_path, options={"nan_after": 3000, "nan_count": 20})
    with DaemonProc(tmp_path, text) as d, d.client() as c:
        c.move(10.0, 0.0, 0.0)
        s = wait_for(lambda: (lambda s: s if s["fault"] else None)(c.status()), timeout=90)
        assert s["state"] == "fault" and "NaN" in s["fault"] and "axis x" in s["fault"]
        rep = c.request("move", target=[1.0, 1.0, 1.0])
        assert not rep["ok"] and "reset" in rep["error"]
        # fault_action hold (the default): the outputs stay where the fault found them, not at safe_v
        v1 = c.status()["volts"]
        time.sleep(0.2)
        assert c.status()["volts"] == v1 and v1["x"] != 0.0
        wait_for(lambda: c.request("reset")["ok"], timeout=30, step=0.1)
        s = c.status()
        assert s["state"] == "running" and s["fault"] is None
        c.move(2.0, 0.0, 0.0)


def test_start_and_stop_commands(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(_cfg(tmp_path))
    env = daemon_env()
    p = subprocess.run([sys.executable, "-m", "pzctl", "start", "-c", str(cfg)], capture_output=True, text=True,
                       timeout=180, env=env)
    try:
        assert p.returncode == 0, p.stderr
        assert "daemon ready" in p.stdout
        q = subprocess.run([sys.executable, "-m", "pzctl", "status", "-c", str(cfg), "--json"], capture_output=True,
                           text=True, timeout=60, env=env)
        assert q.returncode == 0 and json.loads(q.stdout)["state"] == "running"
        q = subprocess.run([sys.executable, "-m", "pzctl", "status", "-c", str(cfg)], capture_output=True,
                           text=True, timeout=60, env=env)
        assert "lateness" in q.stdout and "position" in q.stdout
        q = subprocess.run([sys.executable, "-m", "pzctl", "start", "-c", str(cfg)], capture_output=True, text=True,
                           timeout=60, env=env)
        assert q.returncode != 0 and "already running" in q.stderr
    finally:
        r = subprocess.run([sys.executable, "-m", "pzctl", "stop", "-c", str(cfg)], capture_output=True, text=True,
                           timeout=120, env=env)
    assert r.returncode == 0 and "stopped" in r.stdout
    q = subprocess.run([sys.executable, "-m", "pzctl", "status", "-c", str(cfg)], capture_output=True, text=True,
                       timeout=60, env=env)
    assert q.returncode == 1 and "no daemon" in q.stderr


def test_start_reports_why_the_daemon_failed(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(_cfg(tmp_path, options={"fault_after": 0}).replace(LIN, "daemon_helpers:BrokenDriver"))
    p = subprocess.run([sys.executable, "-m", "pzctl", "start", "-c", str(cfg)], capture_output=True, text=True,
                       timeout=180, env=daemon_env())
    assert p.returncode != 0
    assert "did not become ready" in p.stderr and "cannot open the stage" in p.stderr
