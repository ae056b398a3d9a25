"""systemd integration: the shipped unit files verify, and the daemon speaks the notify protocol
(READY/STATUS/WATCHDOG/STOPPING) on a real datagram socket, feeding the watchdog only while the loop's
heartbeat advances."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import threading
import time
from pathlib import Path

import pytest
from daemon_helpers import DaemonProc, config_text, wait_for

from pzctl.daemon.notify import Notifier

ROOT = Path(__file__).resolve().parents[1]
UNITS = ("pzctl.service", "pzctl@.service")


def _analyze():
    for p in (shutil.which("systemd-analyze"), "/usr/bin/systemd-analyze"):
        if p and os.path.exists(p):
            return p
    return None


@pytest.mark.parametrize("unit", UNITS)
def test_unit_files_pass_systemd_analyze_verify(unit, tmp_path):
    exe = _analyze()
    if exe is None:
        pytest.skip("systemd-analyze not installed (.ci/run installs it)")
    text = (ROOT / "systemd" / unit).read_text()
    # verify checks that ExecStart exists: point it at this environment's pzctl
    pz = shutil.which("pzctl") or "/bin/true"
    (tmp_path / unit).write_text(text.replace("/usr/local/bin/pzctl", pz))
    target = tmp_path / (unit.replace("@.", "@stage-a.") if "@" in unit else unit)
    if "@" in unit:
        shutil.copy(tmp_path / unit, target)
    p = subprocess.run([exe, "verify", str(target)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    complaints = [ln for ln in (p.stdout + p.stderr).splitlines() if target.name in ln or unit in ln]
    assert p.returncode == 0 and not complaints, p.stdout + p.stderr
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "RuntimeDirectory=pzctl", "TimeoutStopSec=",
                "LimitRTPRIO=", "LimitMEMLOCK=infinity", "KillMode=mixed"):
        assert key in text, key


def test_notifier_sends_datagrams_to_notify_socket(tmp_path):
    path = str(tmp_path / "n.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    rx.settimeout(10)
    n = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"})
    assert n.enabled and n.watchdog_s == 2.0
    n.ready("hello")
    n.watchdog()
    n.stopping()
    msgs = [rx.recv(4096).decode() for _ in range(3)]
    assert "READY=1" in msgs[0].split("\n") and "STATUS=hello" in msgs[0]
    assert msgs[1] == "WATCHDOG=1"
    assert msgs[2].startswith("STOPPING=1")
    assert not Notifier({}).notify("READY=1")  # not under systemd: a no-op
    assert Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "5", "WATCHDOG_PID": "1"}).watchdog_s is None
    rx.close()


def test_daemon_notifies_ready_status_watchdog_and_stopping_and_starves_the_watchdog_when_the_loop_stalls(
        tmp_path):
    path = str(tmp_path / "notify.sock")
    rx = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    rx.bind(path)
    rx.settimeout(0.5)
    got: list[tuple[float, str]] = []
    done = threading.Event()

    def reader():
        while not done.is_set():
            try:
                msg = rx.recv(4096).decode()
                got.append((time.monotonic(), msg))  # (stamped on arrival, not when recv started)
            except TimeoutError:
                continue
            except OSError:
                break

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    marker = tmp_path / "stall"
    text = config_text(rate=1000, driver="daemon_helpers:LinearDriver", runtime_dir=tmp_path / "rt",
                       options={"stall_after": 6000, "stall_s": 4.0, "marker": str(marker)}
                       ).replace("supervisor:", "log: {level: debug}\nsupervisor:")
    try:
        with DaemonProc(tmp_path, text, wait_ready=False,
                        env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000"}) as d:
            wait_for(lambda: any("READY=1" in m.split("\n") for _, m in got), timeout=120)
            wait_for(marker.exists, timeout=120)  # the stall happened (about 6 s after start)
            t0, t1 = (float(x) for x in marker.read_text().split())
            wait_for(lambda: sum(m == "WATCHDOG=1" for t, m in got if t > t1) >= 1, timeout=60)
            os.kill(d.proc.pid, 15)
            assert d.wait() == 0
            wait_for(lambda: any(m.startswith("STOPPING=1") for _, m in got), timeout=30)
    finally:
        done.set()
        th.join(5)
        rx.close()
    kinds = [m.split("\n")[0].split("=")[0] for _, m in got]
    assert "STATUS" in kinds
    wd = [t for t, m in got if m == "WATCHDOG=1"]
    assert sum(1 for t in wd if t < t0) >= 2  # fed while the loop ran
    # during the 4 s stall the heartbeat did not advance: at most the one pending feed went out
    # during the 4 s stall the heartbeat did not advance: after the one feed that may have been pending
    # (at most WATCHDOG_USEC/2 later), none
    late = [round(t - t0, 3) for t in wd if t0 + 1.0 <= t <= t1]
    assert not late, (late, [round(t - t0, 3) for t in wd],
                      [ln for ln in d.log_text().splitlines() if "watchdog" in ln][-4:])
    ready_t = next(t for t, m in got if "READY=1" in m.split("\n"))
    assert all(t >= ready_t for t in wd)
