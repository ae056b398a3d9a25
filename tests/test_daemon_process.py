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
from daemon_helpers import DaemonProc, config_text, daemon_env, pids_alive, record_then_sigkill, wait_for

from pzctl.daemon.config import MAX_SPEED_UM_S, MIN_SPEED_UM_S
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
            rec = tmp_path / "state" / "recordings" / "rec.csv"
            c.record_start(rec.name)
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
        for line in (b"this is not json", b"[1, 2, 3]", b'{"kind": 5}', b'{"kind": "launch_missiles"}',
                     b'{"kind": "move", "target": "far away"}', b'{"kind": "move", "target": [1e9, 0, 0]}',
                     b'{"kind": "mode", "mode": "turbo"}', b'{"kind": "mode", "mode": "comp+dec"}',
                     b'{"kind": "adapt", "on": "maybe"}', b'{"kind": "move", "target": [NaN, 0, 0]}',
                     b'{"kind": "move", "target": [1, 0, 0], "speed": Infinity}',
                     b'{"kind": "move", "target": [1, 0, 0], "speed": true}',
                     b'{"kind": "move", "target": [true, 0, 0]}', b'{"cmd": "status"}'):
            f.write(line + b"\n")
            f.flush()
            rep = json.loads(f.readline())
            assert rep["ok"] is False and rep["error"], line
        f.write(b'{"kind": "move", "target": [' + b"1," * 40000 + b"1]}\n")
        f.flush()
        rep = json.loads(f.readline())
        assert rep["ok"] is False and "too large" in rep["error"]
        raw.close()
        s = c.status()
        assert s["reference_um"]["x"] == 3.0 and s["mode"] == "comp" and s["state"] == "running"
        assert c.request("ping")["ok"]


def test_sigterm_ramps_down_flushes_the_recording_and_exits_0(tmp_path):
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d:
        rec = tmp_path / "state" / "recordings" / "term.csv"
        with d.client() as c:
            c.move(10.0, 10.0, 10.0, speed=2000.0)
            wait_for(lambda: abs(c.status()["position_um"]["x"] - 10.0) < 1e-3)
            c.record_start(rec.name)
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
        rec = tmp_path / "state" / "recordings" / "kill.csv"
        record_then_sigkill(d, rec.name)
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


# ---- issue 9: each case of "What was measured", against a real daemon process ------------------------------
def _pzctl(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "pzctl", *args], capture_output=True, text=True, timeout=timeout,
                          env=daemon_env())


def test_zero_length_repeated_at_rest_and_infinite_speed_moves_neither_crash_nor_step_the_outputs(tmp_path):
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d, d.client() as c:
        pids = c.status()["pids"]
        c.record_start("moves.f64")
        assert c.move(0.0, 0.0, 0.0)["ok"]  # at rest: a zero-length move
        for _ in range(2):  # the same move twice: the second is zero-length
            p = _pzctl("move", "--socket", d.sock, "5", "0", "0")
            assert p.returncode == 0, p.stderr
        wait_for(lambda: abs(c.status()["reference_um"]["x"] - 5.0) < 1e-9)
        p = _pzctl("move", "--socket", d.sock, "1", "0", "0", "--speed", "Infinity")
        # refused by the CLI's argument check, naming the option, the value and the range
        assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
        assert "--speed" in p.stderr and "'Infinity'" in p.stderr and "µm/s" in p.stderr, p.stderr
        for speed in (True, 0, -1.0, 1e300, 1e-300, "fast"):
            rep = c.request("move", target=[1.0, 0.0, 0.0], speed=speed)
            assert rep["ok"] is False and "speed" in rep["error"], (speed, rep)
        cur = c.status()["reference_um"]
        assert c.move(cur["x"], cur["y"], cur["z"], speed=1e6)["ok"]  # to the current reference, fastest
        assert c.move(-3.0, 2.0, 0.0, speed=1e6)["ok"]
        wait_for(lambda: abs(c.status()["position_um"]["x"] + 3.0) < 1e-3)
        s = c.status()
        assert s["state"] == "running" and s["fault"] is None and s["pids"] == pids
        assert len(pids_alive(list(pids.values()))) == 3
        out = c.record_stop()
    data = read_recording(out["path"])
    du = np.abs(np.diff(np.column_stack([data[f"u_{a}"] for a in "xyz"]), axis=0))
    assert du.max() <= 2000.0 / 1000 * (1 + 1e-9)  # never a step beyond the slew limit
    assert (np.diff(data["k"]) == 1).all() or (np.diff(data["k"]) >= 1).all()


def test_clients_name_files_only_inside_the_configured_directories(tmp_path):
    recdir = tmp_path / "state" / "recordings"
    wdir = tmp_path / "state" / "weights"
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d, d.client() as c:
        victim = tmp_path / "victim.txt"
        victim.write_text("precious\n")
        (recdir / "evil.csv").symlink_to(victim)
        (recdir / "exists.csv").write_text("keep me\n")
        os.mkfifo(recdir / "fifo.csv")
        (recdir / "sub").symlink_to(tmp_path)
        for name, why in ((str(victim), "absolute"), ("../victim.txt", ".."), ("evil.csv", "symbolic link"),
                          ("exists.csv", "exists"), ("fifo.csv", "regular"), ("sub/victim.txt", "link"),
                          ("", "required")):
            t0 = time.monotonic()
            rep = c.request("record_start", name=name)
            assert rep["ok"] is False and why in rep["error"], (name, rep)
            assert time.monotonic() - t0 < 5.0  # a FIFO is refused, not waited on
        assert victim.read_text() == "precious\n" and (recdir / "exists.csv").read_text() == "keep me\n"
        assert c.status()["recording"] is None
        # weights: saved inside weights.directory with a safe mode, loaded from there only
        rep = c.weights_save("w1.yaml")
        assert rep["path"] == str(wdir / "w1.yaml") and (os.stat(wdir / "w1.yaml").st_mode & 0o777) == 0o640
        assert c.weights_load("w1.yaml")["ok"]
        assert not c.request("weights_save", name="w1.yaml")["ok"]  # never overwritten
        (wdir / "secret.yaml").write_text("TOPSECRET: [the, first, line]\nmore: 1\n")
        rep = c.request("weights_load", name="secret.yaml")
        assert rep["ok"] is False and "TOPSECRET" not in rep["error"] and "first" not in rep["error"]
        (wdir / "link.yaml").symlink_to(wdir / "w1.yaml")
        assert "symbolic link" in c.request("weights_load", name="link.yaml")["error"]
        assert not c.request("weights_load", path=str(wdir / "w1.yaml"))["ok"]
        # trajectories come as data: the daemon opens no client path, by any field
        csv = tmp_path / "traj.csv"
        csv.write_text("t,r_x,r_y\n0,0,0\n0.5,4,1\n1.0,0,2\n")
        for req in ({"csv": str(csv)}, {"name": "csv", "options": {"path": str(csv)}},
                    {"path": str(victim)}):
            rep = c.request("track", **req)
            assert rep["ok"] is False, req
        assert c.track_csv(str(csv))["ok"]
        wait_for(lambda: c.status()["reference"] == "track")
        # a long trajectory goes in chunks under the request-size limit (64 KiB)
        t = np.linspace(0.0, 40.0, 40_001)
        r = np.column_stack([5 * np.sin(t), 5 * np.cos(t), 0 * t])
        rep = c.track_knots(t, r, name="long")
        assert rep["ok"] and rep["rows"] == t.size
        rep = c.request("track_data", rows=[[0.0, 1e6, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
        assert not rep["ok"] and "range" in rep["error"]
        assert c.status()["state"] == "running"


def test_the_server_serves_many_clients_refuses_beyond_its_cap_in_json_and_times_out_slow_requests(tmp_path):
    import concurrent.futures

    text = _cfg(tmp_path) + "server: {max_clients: 100, request_timeout_s: 1.0}\n"
    with DaemonProc(tmp_path, text) as d:
        def poll(_):
            with d.client() as c:
                return sum(bool(c.status()["ok"]) for _ in range(3))

        with concurrent.futures.ThreadPoolExecutor(max_workers=90) as ex:
            assert sum(ex.map(poll, range(90))) == 270  # 90 concurrent clients (>= 64), every request served
        idle = []
        for _ in range(100):
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            s.settimeout(30)
            s.connect(d.sock)
            s.sendall(b'{"kind": "ping"}\n')
            assert json.loads(s.makefile("rb").readline())["ok"]  # accepted and served
            idle.append(s)
        extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        extra.settimeout(30)
        extra.connect(d.sock)  # the backlog takes it (no EAGAIN) ...
        rep = json.loads(extra.makefile("rb").readline())  # ... and the server refuses it in JSON
        assert rep["ok"] is False and rep["busy"] and "max_clients" in rep["error"]
        extra.close()
        for s in idle[:10]:
            s.close()
        with d.client() as c:
            wait_for(lambda: c.request("status").get("ok"), timeout=10)
            # a request line that never ends is answered with a timeout and closed
            slow = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            slow.settimeout(30)
            slow.connect(d.sock)
            slow.sendall(b'{"kind": "sta')
            rep = json.loads(slow.makefile("rb").readline())
            assert rep["ok"] is False and "timed out" in rep["error"]
            assert slow.recv(10) == b""
            s = c.status()
            assert s["state"] == "running" and s["fault"] is None
            srv = s["server"]
            assert srv["refused"] >= 1 and srv["timeouts"] >= 1 and srv["loop_errors"] == 0
        for s in idle[10:]:
            s.close()


def test_record_start_refuses_a_name_whose_extension_picks_no_format(tmp_path):
    """The extension picks the format (.csv, .f64, .h5/.hdf5): any other is refused before a file exists,
    and the reply names the extensions; the loop keeps running and a good name still records."""
    area = tmp_path / "state" / "recordings"
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d, d.client() as c:
        for bad in ("x.txt", "x", "x.dat", "x.csv.bak"):
            rep = c.request("record_start", name=bad)
            assert not rep["ok"] and ".csv, .f64, .h5, .hdf5" in rep["error"], (bad, rep)
        assert sorted(p.name for p in area.iterdir()) == []
        assert c.status()["state"] == "running" and not c.status()["recording"]
        assert c.request("record_start", name="X.CSV")["ok"]  # the extension's case does not matter
        t = c.status()["ticks"]
        wait_for(lambda: c.status()["ticks"] > t + 50, timeout=10)
        rows = c.record_stop()["rows"]
        c.stop()
        assert d.wait(60) == 0
    assert rows > 0 and read_recording(area / "X.CSV")["t"].size == rows


def test_a_sigkilled_daemons_shared_memory_is_removed_at_the_next_start(tmp_path):
    """Blocks are named pzctl_<creator pid>_…: a daemon killed with SIGKILL (its process group, resource
    tracker included) leaves them in /dev/shm; the next daemon's start removes those whose creator is dead,
    and a clean stop leaves none of its own."""
    def blocks(pid):
        return sorted(n for n in os.listdir("/dev/shm") if n.startswith(f"pzctl_{pid}_"))

    with DaemonProc(tmp_path, _cfg(tmp_path)) as d, d.client() as c:
        pid = c.status()["pids"]["supervisor"]
        left = blocks(pid)
        assert len(left) >= 4, left  # sample ring, status, heartbeats, weights
        d.kill()
    wait_for(lambda: not pids_alive([pid]), timeout=30)
    assert blocks(pid) == left  # the leak this guards against: nothing else removes them
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d, d.client() as c:
        assert blocks(pid) == []
        pid2 = c.status()["pids"]["supervisor"]
        assert len(blocks(pid2)) >= 4
        assert "removed stale shared memory" in d.log_text()
        c.stop()
        assert d.wait(60) == 0
    assert blocks(pid2) == []


def test_a_fifo_never_blocks_the_drain_or_stop(tmp_path):
    with DaemonProc(tmp_path, _cfg(tmp_path)) as d, d.client() as c:
        os.mkfifo(tmp_path / "state" / "recordings" / "f.f64")
        assert not c.request("record_start", name="f.f64")["ok"]
        t = c.status()["ticks"]
        wait_for(lambda: c.status()["ticks"] > t + 100, timeout=10)
        c.stop()
        assert d.wait(60) == 0


def _start_fails(tmp_path, text, name="bad"):
    cfg = tmp_path / f"{name}.yaml"
    cfg.write_text(text)
    p = _pzctl("daemon", "-c", str(cfg))
    return p.returncode, p.stdout + p.stderr


def test_runtime_dir_owner_mode_and_symlinked_lock_files_are_refused(tmp_path):
    rt = tmp_path / "rt"
    rt.mkdir(mode=0o700)
    rt.chmod(0o777)
    code, out = _start_fails(tmp_path, _cfg(tmp_path))  # (the preflight that config check runs: exit 2)
    assert code == 2 and "writable by every user" in out and "runtime_dir" in out and "Traceback" not in out
    rt.chmod(0o700)
    if os.geteuid() == 0:
        os.chown(rt, 65534, 65534)
        code, out = _start_fails(tmp_path, _cfg(tmp_path))
        assert code == 2 and "owned by uid 65534" in out
        os.chown(rt, 0, 0)
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    (rt / "test.lock").symlink_to(victim)
    code, out = _start_fails(tmp_path, _cfg(tmp_path))
    assert code == 1 and "symbolic link" in out
    assert victim.read_text() == "precious\n"
    (rt / "test.lock").unlink()
    # pzctl start's log file: a planted symlink is refused, not appended through
    (rt / "test.log").symlink_to(victim)
    cfg = tmp_path / "good.yaml"
    cfg.write_text(_cfg(tmp_path))
    p = _pzctl("start", "-c", str(cfg), "--log", str(rt / "test.log"))
    assert p.returncode == 1 and "symbolic link" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert victim.read_text() == "precious\n"
    (rt / "test.log").unlink()
    real = tmp_path / "realrt"
    real.mkdir(mode=0o700)
    (tmp_path / "rt2").symlink_to(real)
    code, out = _start_fails(tmp_path, _cfg(tmp_path).replace(str(rt), str(tmp_path / "rt2")))
    assert code == 2 and "symbolic link" in out


def test_two_daemons_with_different_runtime_dirs_cannot_drive_one_stage(tmp_path):
    from pzctl.daemon.config import load_yaml_lines, parse_config
    from pzctl.daemon.locks import stage_identity, stage_lock

    master, slave = os.openpty()
    try:
        port = os.ttyname(slave)
        alias = tmp_path / "ttyPZ0"
        alias.symlink_to(port)
        text = config_text(runtime_dir=tmp_path / "rt_a", driver="serial", options={"port": port}, rate=1000)
        d, lines = load_yaml_lines(text, "a.yaml")
        held = stage_lock(parse_config(d, lines, "a.yaml", str(tmp_path)))
        held.acquire()  # "the first daemon" holds the stage
        try:
            other = config_text(runtime_dir=tmp_path / "rt_b", driver="serial", options={"port": str(alias)},
                                rate=1000).replace("name: test", "name: other")
            d2, l2 = load_yaml_lines(other, "b.yaml")
            assert stage_identity(parse_config(d2, l2, "b.yaml", ".")) == stage_identity(
                parse_config(d, lines, "a.yaml", "."))  # a symlink to the device is the same stage
            code, out = _start_fails(tmp_path, other, "b")
            assert code == 1 and "same stage" in out and port in out
        finally:
            held.release()
    finally:
        os.close(master)
        os.close(slave)
    # two simulated stages share no hardware: both run
    (tmp_path / "a").mkdir()
    with DaemonProc(tmp_path / "a", _cfg(tmp_path / "a")) as a, \
            DaemonProc(tmp_path, _cfg(tmp_path).replace("name: test", "name: second"), name="second") as b:
        with a.client() as ca, b.client() as cb:
            assert ca.status()["state"] == "running" and cb.status()["state"] == "running"


def test_a_killed_solver_is_detected_logged_shown_and_restarted_while_the_loop_runs_on(tmp_path):
    text = _cfg(tmp_path) + "supervisor: {watchdog_timeout_s: 5.0, solver_restart_s: 4.0}\n"
    text = text.replace("supervisor: {watchdog_timeout_s: 5.0}\n", "")
    with DaemonProc(tmp_path, text) as d, d.client() as c:
        s = c.status()
        old = s["pids"]["solver"]
        assert old and s["solver"]["state"] == "running"
        c.weights_save("w.yaml")
        os.kill(old, signal.SIGKILL)
        s = wait_for(lambda: (lambda s: s if s["solver"]["state"] != "running" else None)(c.status()), timeout=10)
        assert s["pids"]["solver"] is None and s["solver"]["deaths"] == 1 and "-9" in s["solver"]["down_reason"]
        t0 = time.monotonic()
        rep = c.request("adapt", on=True)
        assert rep["ok"] is False and "solver process is down" in rep["error"]
        rep = c.request("weights_load", name="w.yaml")
        assert rep["ok"] is False and "down" in rep["error"] and time.monotonic() - t0 < 3.0
        assert c.request("adapt", on=False)["ok"]  # freezing needs no solver
        ticks = c.status()["ticks"]
        s = wait_for(lambda: (lambda s: s if s["solver"]["restarts"] == 1 else None)(c.status()), timeout=120)
        new = s["pids"]["solver"]
        assert new and new != old and pids_alive([new]) == [new]
        assert s["state"] == "running" and s["fault"] is None and s["ticks"] > ticks
        assert c.adapt(True)["ok"] and c.weights_load("w.yaml")["ok"]
    log = d.log_text()
    assert "solver process died" in log and "solver restarted" in log


def test_random_command_sequences_against_a_real_daemon(tmp_path):
    """The stateful property test's short run through the socket: random requests (edge values included)
    against one real daemon; after every step it answers, its loop runs, state and fault agree; the
    recordings made meanwhile keep the voltage and slew limits."""
    from hypothesis import HealthCheck, settings
    from hypothesis import strategies as st
    from hypothesis.stateful import RuleBasedStateMachine, invariant, rule, run_state_machine_as_test

    coord = st.sampled_from([0.0, 14.0, -14.0, 14.5, 3.0, -7.5, 1e300, True, "x", None])
    speed = st.sampled_from([None, 0, -1, 1e-300, 1e300, 1e6, 50.0, True, "fast", [1]])
    recs: list[str] = []

    with DaemonProc(tmp_path, _cfg(tmp_path, rate=1000)) as d, d.client() as c:
        pids = c.status()["pids"]
        box = {"n": 0}
        # one recording spans the random run from its first step (the machine's own record rule may draw
        # no real name in a short run: the limits below were then checked on nothing)
        assert c.request("record_start", name="0-all.f64")["ok"]

        class DaemonMachine(RuleBasedStateMachine):
            @rule(x=coord, y=coord, z=coord, s=speed)
            def move(self, x, y, z, s):
                rep = c.request("move", target=[x, y, z], speed=s)
                nums = all(isinstance(v, float) and abs(v) <= 14.0 for v in (x, y, z))
                good_s = s is None or (type(s) in (int, float) and MIN_SPEED_UM_S <= s <= MAX_SPEED_UM_S)
                if rep["ok"]:
                    assert nums and good_s, rep

            @rule()
            def move_to_current(self):
                r = c.status()["reference_um"]
                c.request("move", target=[r["x"], r["y"], r["z"]])

            @rule(kind=st.sampled_from(["hold", "reset", "status", "stats", "ping", "nope"]))
            def simple(self, kind):
                rep = c.request(kind)
                assert rep["ok"] or rep["error"]
                if kind == "nope":
                    assert not rep["ok"]

            @rule(m=st.sampled_from(["open", "comp", "comp+dec", 7, None]), on=st.sampled_from([True, False, 1]))
            def mode_adapt(self, m, on):
                assert c.request("mode", mode=m)["ok"] == (m in ("open", "comp"))
                assert c.request("adapt", on=on)["ok"] == isinstance(on, bool)

            @rule(name=st.sampled_from(["circle", "rectangle", "lissajous1", "csv", "../../etc"]),
                  amp=st.sampled_from([None, 0.5, 1e9, -1.0]))
            def track(self, name, amp):
                rep = c.request("track", name=name, options={} if amp is None else {"amp_v": amp})
                if name in ("csv", "../../etc"):
                    assert not rep["ok"]

            @rule(n=st.sampled_from([0, 1, 2, 50]), bad=st.booleans())
            def track_data(self, n, bad):
                t = np.arange(n) * 0.01
                rows = np.column_stack([t, np.sin(t), np.cos(t), 0 * t]).tolist()
                if bad and rows:
                    rows[-1][1] = 1e9
                rep = c.request("track_data", rows=rows)
                assert rep["ok"] == (n >= 2 and not bad), rep

            @rule(name=st.sampled_from(["a.csv", "b.f64", "/tmp/x.csv", "../x.csv", ""]))
            def record(self, name):
                if c.status()["recording"]:
                    rep = c.request("record_stop")
                    assert rep["ok"]
                    recs.append(rep["path"])
                box["n"] += 1
                real = name in ("a.csv", "b.f64")
                nm = f"{box['n']}-{name}" if real else name
                assert c.request("record_start", name=nm)["ok"] == real

            @rule(name=st.sampled_from(["w.yaml", "../w.yaml"]))
            def weights(self, name):
                box["n"] += 1
                nm = f"{box['n']}{name}" if name == "w.yaml" else name
                ok = c.request("weights_save", name=nm)["ok"]
                assert ok == (name == "w.yaml")
                if ok:
                    assert c.request("weights_load", name=nm)["ok"]

            @invariant()
            def daemon_runs(self):
                s = c.status()
                assert s["state"] in ("running", "fault") and (s["fault"] is not None) == (s["state"] == "fault")
                assert s["pids"]["loop"] == pids["loop"] and s["pids"]["supervisor"] == pids["supervisor"]

        run_state_machine_as_test(DaemonMachine, settings=settings(
            max_examples=4, stateful_step_count=40, deadline=None, database=None,
            suppress_health_check=list(HealthCheck)))
        if c.status()["recording"]:
            recs.append(c.record_stop()["path"])
        assert pids_alive(list(pids.values())) == [p for p in pids.values() if p]
    assert recs
    for path in recs:
        data = read_recording(path)
        if data["t"].size < 2:
            continue
        U = np.column_stack([data[f"u_{a}"] for a in "xyz"])
        assert np.isfinite(U).all() and (U >= -2.0 - 1e-9).all() and (U <= 12.0 + 1e-9).all()
        assert np.abs(np.diff(U, axis=0)).max() <= 2000.0 / 1000 * (1 + 1e-9)


# ---- the control server in process (real sockets): its event loop cannot die ----------------------------
def _serve(tmp_path, handler=None, **kw):
    from pzctl.daemon.server import ControlServer

    def echo(req, session):
        if req["kind"] == "boom":
            raise RuntimeError("handler bug")
        return {"ok": True, "kind_seen": req["kind"]}

    srv = ControlServer(str(tmp_path / "s.sock"), handler or echo, is_fast=lambda k: k != "slow", **kw)
    srv.start()
    return srv


def _ask(path, line=b'{"kind": "ping"}\n', timeout=10.0):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(timeout)
    try:
        s.connect(path)
        s.sendall(line)
        return json.loads(s.makefile("rb").readline())
    finally:
        s.close()


def test_server_survives_handler_bugs_and_errors_in_its_own_loop_and_reports_health(tmp_path):
    srv = _serve(tmp_path)
    try:
        assert srv.healthy()
        rep = _ask(srv.path, b'{"kind": "boom"}\n')
        assert rep["ok"] is False and "internal error" in rep["error"] and "handler bug" not in rep["error"]
        orig = srv._sweep
        calls = {"n": 0}

        def broken(now):
            calls["n"] += 1
            if calls["n"] <= 3:
                raise OSError("injected")
            orig(now)

        srv._sweep = broken
        wait_for(lambda: srv.count.loop_errors >= 3, timeout=10)
        assert _ask(srv.path)["ok"] and srv.healthy()
    finally:
        srv.close()
    assert not srv.healthy()  # closed: the supervisor stops feeding the systemd watchdog


def test_server_out_of_file_descriptors_refuses_and_recovers_instead_of_dying(tmp_path):
    import resource

    srv = _serve(tmp_path)
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    clients = ("import json, socket, sys\n"
               "out = []\n"
               "socks = []\n"
               "for i in range(40):\n"
               "    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM); s.settimeout(30)\n"
               "    s.connect(sys.argv[1]); s.sendall(b'{\"kind\": \"ping\"}\\n'); socks.append(s)\n"
               "for s in socks:\n"
               "    line = s.makefile('rb').readline()\n"
               "    out.append(json.loads(line) if line else None)\n"
               "print(json.dumps(out))\n")
    try:
        n_open = len(os.listdir("/proc/self/fd"))
        resource.setrlimit(resource.RLIMIT_NOFILE, (n_open + 8, hard))  # room for ~6 connections
        p = subprocess.run([sys.executable, "-c", clients, srv.path], capture_output=True, text=True,
                           timeout=120,  # (the clients get the normal limit back)
                           preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard)))
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    try:
        assert p.returncode == 0, p.stderr
        reps = json.loads(p.stdout)
        assert all(r is not None for r in reps)  # every client got a line: a reply or a refusal
        served = [r for r in reps if r["ok"]]
        refused = [r for r in reps if not r["ok"]]
        assert served and refused and all("file descriptors" in r["error"] or "busy" in r["error"]
                                          for r in refused)
        assert srv.thread.is_alive() and srv.healthy()
        assert _ask(srv.path)["ok"]  # with descriptors back, it serves again
    finally:
        srv.close()


def test_concurrent_record_starts_leave_one_recording_and_no_empty_files(tmp_path):
    """Clients racing ``record_start`` (each its own connection, released together): one wins; a refused
    one must not leave its empty file behind, which would block that name for good."""
    import threading

    with DaemonProc(tmp_path, _cfg(tmp_path)) as d:
        clients = [d.client() for _ in range(6)]
        for c in clients:
            c.__enter__()
        go = threading.Barrier(len(clients))
        replies: dict[int, dict] = {}

        def start(i: int) -> None:
            go.wait()
            replies[i] = clients[i].request("record_start", name=f"race{i}.h5")

        try:
            threads = [threading.Thread(target=start, args=(i,)) for i in range(len(clients))]
            for t in threads:
                t.start()
            for t in threads:
                t.join(30)
            won = [i for i, r in replies.items() if r.get("ok")]
            assert len(replies) == len(clients) and len(won) == 1, replies
            assert all("already recording" in r["error"] for i, r in replies.items() if i != won[0]), replies
            rec_dir = tmp_path / "state" / "recordings"
            assert sorted(p.name for p in rec_dir.iterdir()) == [f"race{won[0]}.h5"]
            assert clients[0].record_stop()["name"] == f"race{won[0]}.h5"
            # a refused name is free again
            loser = next(i for i in range(len(clients)) if i != won[0])
            assert clients[1].request("record_start", name=f"race{loser}.h5")["ok"]
            clients[1].record_stop()
        finally:
            for c in clients:
                c.__exit__(None, None, None)
