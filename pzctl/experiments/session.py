"""An offline daemon session: the daemon's loop code on a simulated clock, faster than real time.

What runs is the daemon's own :class:`pzctl.daemon.loop.Loop` (its tick, the one control law
:mod:`pzctl.control.law`, its idle-time housekeeping: command pipe, prepared weight swaps, status), with
the driver the config names (the sim driver in-process), a real shared-memory sample ring, weight and
status buffers, and a real pipe for commands. What the supervisor and the solver process do around it
is done here, in the same order, on simulated time:

- every ``ident.feed_period_s`` the ring is drained; the rows go to the recording and, paired as the
  supervisor pairs them (:func:`pzctl.daemon.protocol.ident_pairs`), to the daemon's identifier
  (:func:`pzctl.daemon.solver.make_identifier`, same grids, window and options);
- an accepted model is packed as the solver packs it (:func:`pzctl.daemon.model.pack_weights`, with the
  prepared compensator buffers) and published to the weight buffer ``solve_latency_s`` after the feed
  that completed its database: the loop picks it up in its idle time through the prepared-swap path.

``solve_latency_s`` is the daemon's database-complete → new-weights-in-use time. The default,
:data:`SOLVE_LATENCY_S`, is the median the daemon showed on this project's shared 2-core machine
(``pzctl bench loop --rate 5000 --duration 240``, 124 swaps: p50 64 ms, max 177 ms; docs/daemon.md);
set it to what your machine's daemon shows (status ``weights.last_swap_latency_ms``).
The clock does not advance during a tick, so a session never misses a tick: timing faults are the
daemon's business, not the experiment's.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import threading
import time
from dataclasses import dataclass, field
from multiprocessing.reduction import ForkingPickler
from typing import Any

import numpy as np

from pzctl.daemon import protocol as P

#: commands up to this size are written inline (far below a socketpair's buffer, ~200 kB)
_PIPE_INLINE_BYTES = 65536

#: database complete → new weights in use in the daemon [s] (measured, see the module docstring)
SOLVE_LATENCY_S = 0.064


class SimClock:
    """CLOCK_MONOTONIC stand-in [ns] that only moves when the session moves it."""

    def __init__(self, t0_ns: int = 1_000_000_000) -> None:
        self.ns = int(t0_ns)

    def __call__(self) -> int:
        return self.ns


class _Beats:
    """The supervisor/loop heartbeat cells (the session is the supervisor: it beats every tick)."""

    def __init__(self) -> None:
        self.cells = np.zeros(4, dtype=np.int64)


@dataclass
class Recording:
    """Rows the loop pushed (P.row_slices layout) as arrays: t [s], r, u, y (N, n)."""

    t: np.ndarray
    r: np.ndarray
    u: np.ndarray
    y: np.ndarray
    state: np.ndarray

    def window(self, t0: float, t1: float) -> Recording:
        m = (self.t >= t0 - 1e-12) & (self.t < t1 - 1e-12)
        return Recording(self.t[m], self.r[m], self.u[m], self.y[m], self.state[m])


@dataclass
class SessionStats:
    ticks: int = 0
    databases: int = 0
    published: int = 0
    rejected: int = 0
    solve_s: list[float] = field(default_factory=list)
    swap_latency_s: list[float] = field(default_factory=list)


class Session:
    """One daemon loop on a simulated clock. ``overrides``: stage-description overrides for the sim driver
    (``driver.options.overrides``); ``seed``: the sim driver's noise seed."""

    def __init__(self, cfg, *, seed: int | None = None, overrides: dict | None = None,
                 solve_latency_s: float = SOLVE_LATENCY_S, adapt: bool | None = None, realtime: bool = False,
                 driver=None) -> None:
        """``realtime``: pace the ticks on the real clock (a hardware driver: ``pzctl identify -d``);
        ``driver``: an already constructed driver (default: the config's, built here)."""
        from pzctl.daemon.config import find_driver_class
        from pzctl.daemon.loop import Loop, driver_spec, load_decoupler
        from pzctl.daemon.model import W_HDR, build_initial
        from pzctl.daemon.shm import SampleRing, SeqBuffer
        from pzctl.daemon.solver import make_identifier
        from pzctl.daemon.swap import PreparedSwap
        from pzctl.mpi.compensator import Compensator

        if not (solve_latency_s >= 0 and math.isfinite(solve_latency_s)):
            raise ValueError(f"solve_latency_s must be a finite number >= 0, got {solve_latency_s!r}")
        self.cfg = cfg
        n = self.n = cfg.n_axes
        self.ts = 1.0 / cfg.rate_hz
        self.latency_ns = round(solve_latency_s * 1e9)
        self.realtime = bool(realtime)
        self.sim_clock = None if self.realtime else SimClock()
        self.clock: Any = time.monotonic_ns if self.sim_clock is None else self.sim_clock
        self.plumb = plumb = build_initial(cfg)
        comp = Compensator(plumb.model)
        dec = load_decoupler(cfg)
        drv = driver if driver is not None else find_driver_class(cfg.driver_name)()
        spec = driver_spec(cfg)
        if seed is not None or overrides is not None:
            opts = dict(spec.options)
            if seed is not None:
                opts["seed"] = int(seed)
            if overrides is not None:
                opts["overrides"] = overrides
            spec = dataclasses.replace(spec, options=opts)
        try:  # a driver that fails to come up is still shut down (its port closed), then the error shows
            drv.configure(spec)
            drv.activate()
        except BaseException:
            drv.shutdown()
            raise
        self.driver = drv
        self.feed_ticks = max(1, round(cfg.feed_period_s * cfg.rate_hz))
        cap = max(4 * self.feed_ticks, 1024)
        self._shm: list[Any] = []
        try:  # a loop that cannot be built (a servo unusable at this rate, …): nothing is left behind
            self.ring = SampleRing(cap, P.row_width(n), create=True)
            self.status_buf = SeqBuffer(P.status_size(n), create=True)
            self.wpub = SeqBuffer(plumb.buffer_size, create=True)
            wread = SeqBuffer(plumb.buffer_size, name=self.wpub.shm.name)
            self._shm = [self.ring, self.status_buf, self.wpub, wread]
            self.beats = _Beats()
            self.conn, loop_conn = mp.Pipe()
            self.loop = loop = Loop(cfg, drv, comp, dec, self.ring, self.status_buf, wread, self.beats, loop_conn,
                                    model_plumbing=plumb, clock=self.clock)
            if plumb.n_prepared:
                loop.prepared = PreparedSwap(comp, loop.wbuf[W_HDR + plumb.n_model :])
            loop._spec = spec
            self.adapting = cfg.ident_enabled if adapt is None else bool(adapt)
            self.ident = make_identifier(cfg, plumb) if self.adapting else None
            self.version = int(plumb.model.version)
            self._pending: list[tuple[int, np.ndarray]] = []
            self._u_prev: np.ndarray | None = None
            self._rows: list[np.ndarray] = []
            self.events: list[dict] = []
            self.stats = SessionStats()
            loop.begin()
        except BaseException:
            self._release()
            raise
        self._next_feed = self.feed_ticks
        self._closed = False

    # ---- time ----------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Loop time of the next tick [s] (the rows' t)."""
        return self.loop.k * self.ts

    def run(self, seconds: float) -> None:
        """Advance the loop by ``seconds`` of simulated time."""
        self.run_ticks(round(seconds / self.ts))

    def run_ticks(self, n_ticks: int) -> None:
        loop, clock, sim, beats = self.loop, self.clock, self.sim_clock, self.beats.cells
        tick, idle = loop.tick, loop.idle
        if self.realtime:
            from pzctl.daemon.pacer import wait_until

            paced = loop._paced
        for _ in range(int(n_ticks)):
            if self.realtime:
                now = None if paced else wait_until(loop.deadline, loop.spin_ns, clock)
                beats[0] = clock()
            else:
                assert sim is not None
                sim.ns = now = loop.deadline
                beats[0] = now
            if self._pending and self._pending[0][0] <= beats[0]:
                self.wpub.publish(self._pending.pop(0)[1])
            t_done = tick(now)
            if idle(t_done, loop.deadline):
                raise RuntimeError("the loop exited during an offline session")
            self.stats.ticks += 1
            self._next_feed -= 1
            if self._next_feed <= 0:
                self._next_feed = self.feed_ticks
                self._feed()

    def _feed(self) -> None:
        """The supervisor's drain (recording, identification feed) and the solver's work, at one instant."""
        from pzctl.daemon.model import pack_weights

        rows = self.ring.drain()
        if not rows.shape[0]:
            return
        self._rows.append(rows)
        if self.ident is None or not self.adapting:
            return
        pairs = P.ident_pairs(rows, self.n, self._u_prev)
        if pairs is None:
            self._u_prev = None
            return
        U, Y = pairs
        self._u_prev = U[-1] if rows.shape[0] == 1 else rows[-1, P.row_slices(self.n)[1]].copy()
        t_db = int(self.clock())
        for up in self.ident.push(U, Y, k=rows[:, P.ROW_K]):  # windows spanning missed ticks are not used
            self.stats.databases += 1
            if up.solve_s is not None:
                self.stats.solve_s.append(float(up.solve_s))
            if up.model is None or not up.ok:
                self.stats.rejected += 1
                continue
            self.version += 1
            buf = pack_weights(self.plumb, up.model, self.version, t_db * 1e-9, float(up.solve_s or 0.0))
            self._pending.append((t_db + self.latency_ns, buf))
            self.stats.published += 1

    def startup(self) -> float:
        """Run the daemon's start-up identification (``ident.startup_s``, if any) to its end; returns the
        loop time after it."""
        if self.cfg.ident_enabled and self.cfg.ident_startup_s > 0:
            self.run(max(0.0, self.cfg.ident_startup_s - self.t) + self.ts)
        return self.t

    def set_adapt(self, on: bool) -> None:
        """Identification on/off (the supervisor's ``adapt``: the loop's flag and the solver feed)."""
        self.command({"kind": "adapt", "on": bool(on)})
        self.adapting = bool(on) and self.ident is not None
        self._u_prev = None

    # ---- commands (through the loop's own command pipe) ------------------------------------------------
    def command(self, msg: dict, max_ticks: int = 100) -> dict:
        """Send a loop command and tick until its reply (the loop polls its pipe in its idle time)."""
        msg = dict(msg)
        msg["id"] = mid = f"s{len(self.events)}-{self.stats.ticks}"
        # a message larger than the socket buffer (a multisine of Samples, ~0.6 MB) would block this
        # thread's send forever, since the loop that reads it runs in this same thread: such a message is
        # sent from a thread, as the supervisor sends from its own process. Either way the loop's end is
        # readable before the first tick, so the command lands on the same tick every run (a session is
        # deterministic; a thread that starts writing only after some ticks made it depend on scheduling)
        buf = ForkingPickler.dumps(msg)
        sender = None
        if len(buf) <= _PIPE_INLINE_BYTES:
            self.conn.send_bytes(buf)
        else:
            sender = threading.Thread(target=self.conn.send_bytes, args=(buf,), daemon=True)
            sender.start()
            if not self.loop.conn.poll(30.0):
                raise TimeoutError(f"the {msg.get('kind')!r} command did not reach the loop's pipe in 30 s")
        for _ in range(max_ticks):
            self.run_ticks(1)
            while self.conn.poll():
                rep = self.conn.recv()
                if rep.get("kind") == "reply" and rep.get("id") == mid:
                    if sender is not None:
                        sender.join()
                    return rep
                self.events.append(rep)
        raise TimeoutError(f"no reply to {msg.get('kind')!r} within {max_ticks} ticks")

    def mode(self, mode: str) -> None:
        rep = self.command({"kind": "mode", "mode": mode})
        if not rep.get("ok"):
            raise ValueError(rep.get("error"))

    def play(self, src) -> float:
        """Run a reference source object (pzctl.reference) through the loop's ``track``; returns the
        loop time at which it starts after the approach ramp."""
        rep = self.command({"kind": "track", "source": src})
        if not rep.get("ok"):
            raise ValueError(rep.get("error"))
        law_src = self.loop.law.src
        return self.loop.law.src_t0 + (law_src.starts[-1] if hasattr(law_src, "starts") else 0.0)

    def track(self, name: str, repeat: bool = True, **options) -> tuple[float, float]:
        """Track a trajectory (the daemon's ``track``: approach ramp, then the trajectory). Returns the loop
        time at which the trajectory proper starts and its period [s]."""
        from pzctl.reference import track

        src = track(name, [a.gain_um_per_v for a in self.cfg.axes], options, repeat=repeat)
        rep = self.command({"kind": "track", "source": src})
        if not rep.get("ok"):
            raise ValueError(rep.get("error"))
        law_src = self.loop.law.src
        ramp = law_src.starts[-1] if hasattr(law_src, "starts") else 0.0
        return self.loop.law.src_t0 + ramp, float(src.period)

    # ---- results ---------------------------------------------------------------------------------------
    def recording(self) -> Recording:
        self._feed()
        rows = np.concatenate(self._rows) if self._rows else np.zeros((0, P.row_width(self.n)))
        self._rows = [rows]
        rc, uc, yc = P.row_slices(self.n)
        return Recording(rows[:, P.ROW_T], rows[:, rc], rows[:, uc], rows[:, yc], rows[:, P.ROW_STATE])

    def status(self) -> dict:
        self.loop._hk_status(int(self.clock()))
        buf = self.status_buf.read_latest()
        assert buf is not None  # _hk_status just wrote it
        return P.decode_status(buf, self.cfg.axis_names)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.conn.close()
        self.loop.conn.close()
        self._release()

    def _release(self) -> None:
        """Driver to its safe end, shared memory closed and unlinked (also when the constructor fails)."""
        for fn in (self.driver.deactivate, self.driver.shutdown):
            try:
                fn()
            except Exception:
                pass
        for b in self._shm:
            b.close()  # the creating objects unlink

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
