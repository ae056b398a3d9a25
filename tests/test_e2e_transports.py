"""End to end: the daemon's real-time loop tracks the circle through each real transport.

The loop (``pzctl.daemon.loop.Loop``, the code the loop process runs) drives the real drivers over their
real transports: the binary serial protocol on a pty pair, Modbus TCP to a pymodbus server on loopback.
The emulated devices hold the same plant as the in-process reference driver. The loop runs on a fake
clock (as in test_daemon_loop.py), so the comparison is exact and independent of machine load: the
transport must not change what the loop sees. Real-time figures over these transports are
``pzctl bench io`` / ``pzctl bench loop --driver ...``, not asserted here.

Plant: the simulated stage (``config/xyz200m-sim.yaml``) when its description exists, else a linear plant
whose gain differs from the loop's linear model by 10 % (so the tracking error is not trivially zero).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from multiprocessing import Pipe
from pathlib import Path

import numpy as np
import pytest
from daemon_helpers import DaemonProc, FakeClock, config_text, loop_parts, wait_for

pytest.importorskip("serial")
pytest.importorskip("pymodbus")

from pzctl.hw.base import DeviceInfo, Driver
from pzctl.hw.modbus_driver import ModbusDriver
from pzctl.hw.modbus_map import parse_map
from pzctl.hw.serial_driver import SerialDriver
from pzctl.hw.sim_driver import SimDriver
from pzctl.sim.modbus_device import ModbusDeviceEmulator
from pzctl.sim.serial_device import SerialDeviceEmulator

from pzctl.daemon import loop as L
from pzctl.mpi.compensator import Compensator
from pzctl.recording import read_recording
from pzctl.reference import track

STAGE_YAML = Path(__file__).resolve().parents[1] / "config" / "xyz200m-sim.yaml"
RATE = 1000.0
N_TICKS = 2500
MAP = {"setpoint": {"address": 0}, "position": {"table": "input", "address": 0}}


class LinearPlant:
    axes = ("x", "y", "z")

    def __init__(self):
        self.gain = 2.2  # the loop's model says 2.0
        self.v_min = np.full(3, -2.0)
        self.v_max = np.full(3, 12.0)

    def step(self, u):
        return self.gain * (np.asarray(u, float) - 5.0)


class InProcessPlant(Driver):
    """The in-process reference for the linear plant, with SimDriver's tick semantics."""

    def __init__(self, plant):
        super().__init__()
        self.plant = plant

    def on_activate(self):
        self.yv = self.plant.step(np.array(self.spec.safe_volts))
        return DeviceInfo(identity="in-process plant", axes=self.spec.axes, paced=False)

    def on_deactivate(self):
        pass

    def read(self, out):
        out[:] = self.yv

    def write(self, volts):
        self.yv = self.plant.step(volts)


def stop_after(drv, n, loop_box, hook=None):
    """Make ``drv`` end the run after n writes (the loop then ramps to safe and returns); ``hook(k)`` is
    called after write k (fault injection)."""
    orig = drv.write
    count = {"n": 0}

    def write(volts):
        orig(volts)
        count["n"] += 1
        if hook is not None:
            hook(count["n"])
        if count["n"] == n:
            loop_box["loop"].stop_requested = True

    drv.write = write
    return drv


def run_loop(drv, stage_cfg: bool, options: dict, hook=None, extra: str = ""):
    axes = "{name: %s, v_min: %s, v_max: %s, u_center: 5.0, gain_um_per_v: %s, slew_v_per_s: 2000.0, " \
           "safe_v: 0.0, stroke_um: [%s, %s]}"
    txt = config_text(rate=RATE, driver="sim", mode="comp", ident=False, extra=extra)
    txt = txt.replace("max_missed_ms: 3600000", "max_missed_ms: 3600000\n  spin_us: 10000")
    if stage_cfg:
        import yaml

        raw = yaml.safe_load(txt)
        raw["axes"] = [yaml.safe_load(axes % ("x", 0.0, 10.0, 20.0, -150, 150)),
                       yaml.safe_load(axes % ("y", 0.0, 10.0, 20.0, -150, 150)),
                       yaml.safe_load(axes % ("z", 0.0, 10.0, 20.0, -150, 150))]
        txt = yaml.safe_dump(raw)
    cfg, plumb, bufs = loop_parts(txt, "e2e.yaml", 1 << 13)
    ring, status, beats, weights = bufs.ring, bufs.status, bufs.beats, bufs.weights
    box = {}
    conn_a, conn_b = Pipe()
    try:
        drv.configure(dataclasses.replace(L.driver_spec(cfg), options=options))
        drv.activate()
        stop_after(drv, N_TICKS, box, hook)
        loop = L.Loop(cfg, drv, Compensator(plumb.model), None, ring, status, weights, beats, conn_b,
                      model_plumbing=plumb, clock=FakeClock(20_000))
        box["loop"] = loop
        beats.cells[0] = 1
        src = track("circle", [a.gain_um_per_v for a in cfg.axes], {"freq_hz": 2.0}, repeat=True)
        assert loop.command({"kind": "track", "source": src})["ok"]
        rows = []
        # Drain the ring from the loop's own clock, every 256 clock calls (each tick makes at least one
        # call, so at most 256 rows arrive between drains; the ring holds 8192). This test used to drain
        # from a second thread every 20 ms: under load that thread was starved while the fake-clock loop,
        # paced by nothing real after the device vanished, ran tens of thousands of ticks a second, so the
        # ring overwrote rows (ring.lost > 0) and the recorded k had a gap, 3 runs in 5. The daemon's drain
        # is not exposed to this (real-time pacing, a 4 s ring), so the fix is in the test.
        clock = loop.clock

        def watch():
            if clock.calls % 256 == 0:
                rows.append(ring.drain())
                if loop.state == L.ST_FAULT and loop.safe_reached:
                    loop.stop_requested = True  # what an operator would do after reading the fault

        clock.watch = watch
        rc = loop.run()
        clock.watch = None
        rows.append(ring.drain())
        assert ring.lost == 0, f"{ring.lost} rows overwritten in the ring before they were drained"
        stats = drv.stats()
        drv.shutdown()
    finally:
        bufs.close()
    rows = np.vstack([r for r in rows if r.size])
    return rc, rows, stats, loop


def nrmse(rows, n=3, skip=500):
    r = rows[:, L.ROW_FIXED : L.ROW_FIXED + n]
    y = rows[:, L.ROW_FIXED + 2 * n : L.ROW_FIXED + 3 * n]
    k = rows[:, L.ROW_K]
    sel = (k >= skip) & (k < N_TICKS - 5)
    e = y[sel, :2] - r[sel, :2]  # x and y draw the circle
    return float(np.sqrt(np.mean(e**2)) / (r[sel, :2].max() - r[sel, :2].min()))


def transports(stage: bool):
    if stage:
        from pzctl.sim.stage import load_stage

        def fresh():
            return load_stage(STAGE_YAML, seed=0, ts=1.0 / RATE)
    else:
        fresh = LinearPlant
    return fresh


@pytest.fixture(params=["linear", "stage"])
def plant_kind(request):
    if request.param == "stage" and not STAGE_YAML.exists():
        pytest.skip(f"{STAGE_YAML.name} not present: the simulated-stage description is not in the tree yet")
    return request.param


def test_circle_over_pty_serial_and_modbus_tcp_tracks_like_the_in_process_driver(plant_kind):
    stage = plant_kind == "stage"
    fresh = transports(stage)
    results = {}
    # the in-process reference
    if stage:
        ref, opts = SimDriver(), {"stage_config": str(STAGE_YAML), "seed": 0}
    else:
        ref, opts = InProcessPlant(fresh()), {}
    rc, rows, _, _ = run_loop(ref, stage, opts)
    assert rc == 0
    results["in-process"] = (nrmse(rows), rows)
    # pty serial
    with serial_emulator(fresh()) as emu:
        rc, rows, st, _ = run_loop(SerialDriver(), stage, {"port": emu.path, "timeout_s": 2.0, "watchdog_ms": 0})
        assert rc == 0 and st["timeouts"] == 0 and st["crc_errors"] == 0
        results["serial"] = (nrmse(rows), rows)
    # Modbus TCP on loopback
    with modbus_emulator(fresh()) as memu:
        rc, rows, st, _ = run_loop(ModbusDriver(), stage, modbus_opts(memu, timeout_s=2.0))
        assert rc == 0 and st["timeouts"] == 0 and st["exception_responses"] == 0
        results["modbus"] = (nrmse(rows), rows)
    base = results["in-process"][0]
    assert math.isfinite(base) and base > 0
    for name in ("serial", "modbus"):
        e, rows = results[name]
        assert e <= 1.10 * base, f"{name}: NRMSE {e:.5f} vs in-process {base:.5f}"
        assert np.array_equal(rows[:, L.ROW_K], np.arange(rows.shape[0]))  # every tick recorded
        assert rows.shape[0] == results["in-process"][1].shape[0]


# ---- faults mid-run, through the loop: the safe state is reached and every tick is recorded -------------
def assert_all_recorded(rows):
    assert rows.shape[0] > 0
    assert np.array_equal(rows[:, L.ROW_K], np.arange(rows.shape[0]))  # no recorded tick lost


@contextlib.contextmanager
def serial_emulator(p):
    """The pty serial device emulator on plant ``p``, stopped when the block ends."""
    emu = SerialDeviceEmulator(p.step, 3, v_min=p.v_min, v_max=p.v_max, v_safe=np.zeros(3)).start()
    try:
        yield emu
    finally:
        emu.stop()


@contextlib.contextmanager
def modbus_emulator(p, **kw):
    """The Modbus TCP device emulator (loopback) on plant ``p``, stopped when the block ends."""
    memu = ModbusDeviceEmulator(p.step, parse_map(MAP, "r", 3), v_safe=np.zeros(3), **kw).start()
    try:
        yield memu
    finally:
        memu.stop()


def at_ticks(actions):
    """A run_loop hook: at tick k, call ``actions[k]()`` (a fault injected mid-run)."""
    return lambda k: actions[k]() if k in actions else None


def modbus_opts(memu, **kw):
    return {"host": "127.0.0.1", "port": memu.port, "registers": MAP, **kw}


def test_serial_crc_errors_mid_run_are_counted_and_survived():
    with serial_emulator(LinearPlant()) as emu:
        hook = at_ticks({600: lambda: emu.inject("corrupt_crc", 4), 900: lambda: emu.inject("garbage", 3)})
        rc, rows, st, loop = run_loop(SerialDriver(), False, {"port": emu.path, "timeout_s": 2.0}, hook)
        assert rc == 0 and loop.fault == L.F_NONE
        assert loop.derr_total == 4 and st["crc_errors"] == 4 and st["discarded_bytes"] > 0
        assert_all_recorded(rows)
        assert rows.shape[0] >= N_TICKS


def test_serial_device_going_silent_mid_run_faults_and_outputs_go_safe():
    with serial_emulator(LinearPlant()) as emu:
        rc, rows, st, loop = run_loop(SerialDriver(), False,
                                      {"port": emu.path, "timeout_s": 0.02, "max_consecutive_errors": 5},
                                      at_ticks({500: lambda: emu.inject("silent")}))
        assert loop.fault in (L.F_DRIVER, L.F_DRIVER_ERRORS)
        assert st["timeouts"] >= 1
        wait_for(lambda: emu.stops >= 1, timeout=10)  # STOP reached the (still listening) device
        np.testing.assert_array_equal(emu.u, np.zeros(3))
        assert_all_recorded(rows)


def test_serial_device_disappearing_mid_run_faults_and_every_tick_is_recorded():
    with serial_emulator(LinearPlant()) as emu:
        rc, rows, st, loop = run_loop(SerialDriver(), False, {"port": emu.path, "timeout_s": 0.5, "watchdog_ms": 50},
                                      at_ticks({500: lambda: emu.inject("close")}))
        assert loop.fault == L.F_DRIVER
        assert st["disconnects"] == 1
        assert_all_recorded(rows)


def test_modbus_exception_responses_mid_run_are_counted_and_survived():
    with modbus_emulator(LinearPlant()) as memu:
        rc, rows, st, loop = run_loop(ModbusDriver(), False, modbus_opts(memu, timeout_s=2.0),
                                      at_ticks({700: lambda: memu.fail_next(3)}))
        assert rc == 0 and loop.fault == L.F_NONE
        assert st["exception_responses"] == 3 and loop.derr_total >= 2  # write errors are counted by the driver
        assert_all_recorded(rows)


def test_modbus_server_going_away_mid_run_faults_and_the_device_watchdog_goes_safe():
    with modbus_emulator(LinearPlant(), watchdog_s=0.1) as memu:
        rc, rows, st, loop = run_loop(ModbusDriver(), False,
                                      modbus_opts(memu, timeout_s=0.2, reconnect={"attempts": 0}),
                                      at_ticks({500: memu.go_away}))
        assert loop.fault == L.F_DRIVER
        assert st["disconnects"] == 1
        wait_for(lambda: memu.watchdog_trips >= 1, timeout=10)  # nobody can write any more: the device goes safe
        np.testing.assert_array_equal(memu.u, np.zeros(3))
        assert_all_recorded(rows)


# ---- the real daemon (separate processes, real pacing) --------------------------------------------------
def _daemon_track(tmp_path, tag, driver, rate, seconds):
    import time

    import yaml

    base = Path(__file__).resolve().parents[1] / "config" / "pzctl-sim.yaml"
    raw = yaml.safe_load(base.read_text())
    name = f"e2e{tag}{os.getpid()}"
    raw.update({"name": name, "runtime_dir": str(tmp_path / "rt"), "state_dir": str(tmp_path / "state")})
    raw["loop"].update({"rate_hz": rate, "max_missed_ms": 3.6e6, "cpu": None})
    # (the shipped decoupler and servo are designed for the shipped 5 kHz; this test runs the compensator at
    # its own rate)
    raw.setdefault("control", {}).update({"mode": "comp", "decoupler": None, "servo": None})
    raw["ident"] = {"enabled": False}
    raw["log"] = {"level": "warning", "format": "json"}
    raw["driver"] = driver
    rec = tmp_path / "state" / "recordings" / f"{name}.csv"
    with DaemonProc(tmp_path, yaml.safe_dump(raw, sort_keys=False), name) as dp, dp.client() as c:
        assert c.track("circle", repeat=True)["ok"]
        c.record_start(rec.name)
        time.sleep(seconds)
        stats = c.stats()
        c.record_stop()
        c.stop()
        assert dp.wait(120) == 0
    d = read_recording(rec)
    r = np.column_stack([d["r_x"], d["r_y"]])
    y = np.column_stack([d["y_x"], d["y_y"]])
    sel = slice(len(r) // 5, None)  # after the approach to the circle
    e = float(np.sqrt(np.mean((y[sel] - r[sel]) ** 2)) / (r[sel].max() - r[sel].min()))
    return e, stats


@pytest.mark.slow
def test_real_daemon_tracks_the_circle_over_each_transport_like_the_sim_driver(tmp_path):
    """The daemon as deployed (supervisor, loop and solver processes; software pacing) at 200 Hz, the
    emulated devices in their own processes (``pzctl sim serve``) holding the same stage and seed."""
    import json
    import subprocess
    import sys

    if not STAGE_YAML.exists():
        pytest.skip("no stage description")
    rate = 200.0
    stage = ["--config", str(STAGE_YAML), "--rate", str(rate), "--seed", "0"]
    res = {}
    res["sim"] = _daemon_track(tmp_path, "sim", {"name": "sim", "options": {"stage_config": str(STAGE_YAML)}},
                               rate, 4.0)
    for kind, args in (("serial", ["--serial"]), ("modbus", ["--modbus", "127.0.0.1:0"])):
        proc = subprocess.Popen([sys.executable, "-m", "pzctl", "sim", "serve", "--json", *args, *stage],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            info = json.loads(proc.stdout.readline() or "{}")
            assert info, proc.stderr.read()
            if kind == "serial":
                drv = {"name": "serial", "options": {"port": info["port"], "timeout_s": 0.5}}
            else:
                from pzctl.commands.sim_serve import DEFAULT_MAP

                drv = {"name": "modbus", "options": {"host": "127.0.0.1", "port": info["port"],
                                                     "registers": DEFAULT_MAP, "timeout_s": 0.5}}
            res[kind] = _daemon_track(tmp_path, kind, drv, rate, 4.0)
        finally:
            proc.terminate()
            proc.wait(30)
    base = res["sim"][0]
    for kind in ("serial", "modbus"):
        assert res[kind][0] <= 1.10 * base, {k: v[0] for k, v in res.items()}
