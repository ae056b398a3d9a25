"""Pacing and real-time process setup for the loop process.

Two pacing policies (as ros2_control keeps them apart):

- **hardware**: the driver's ``read`` blocks on the device's sample clock (``Driver.paced``); the loop
  only measures when each sample arrived.
- **software**: ``time.sleep`` until ``spin_us`` before the deadline, then spin on ``time.monotonic_ns``
  (measured on this class of machine: sleep alone is 100 µs late at the median; sleep+spin with 1 ns
  timer slack is 0.1 µs at the median).

In both, a tick that starts more than one period late skips the ticks it missed: the deadline moves on
by whole periods and the skipped ticks are counted, never accumulated into a burst of catch-up ticks.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
import time

PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2

_libc = None


def libc():
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


def set_timer_slack(ns: int = 1) -> bool:
    try:
        return libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except OSError:
        return False


def mlockall() -> bool:
    try:
        return libc().mlockall(MCL_CURRENT | MCL_FUTURE) == 0
    except OSError:
        return False


def setup_realtime(cpu: int | None, sched_fifo: bool, priority: int, nice: int | None = None) -> dict[str, object]:
    """Best-effort real-time setup of the calling process/thread; returns what took effect."""
    done: dict[str, object] = {"timer_slack_1ns": set_timer_slack(1)}
    if nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
            done["nice"] = nice
        except OSError as exc:
            done["nice"] = f"failed: {exc.strerror}"

    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            done["cpu"] = cpu
        except OSError as exc:
            done["cpu"] = f"failed: {exc.strerror}"
    if sched_fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            done["sched_fifo"] = priority
        except (OSError, PermissionError) as exc:
            done["sched_fifo"] = f"failed: {getattr(exc, 'strerror', exc)}"
    done["mlockall"] = mlockall()
    return done


def freeze_gc() -> None:
    """Collect once, move every object to the permanent generation, disable the collector."""
    gc.collect()
    gc.freeze()
    gc.disable()


def wait_until(deadline_ns: int, spin_ns: int, clock=time.monotonic_ns, sleep=time.sleep) -> int:
    """Sleep to ``deadline - spin``, spin to the deadline; return the time it returned (ns)."""
    now = clock()
    early = deadline_ns - spin_ns - now
    if early > 0:
        sleep(early * 1e-9)
    now = clock()
    while now < deadline_ns:
        now = clock()
    return now
