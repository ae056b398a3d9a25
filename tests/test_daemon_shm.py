"""Shared-memory primitives: seqlock double buffer (never torn, never blocks), SPSC ring, counters."""

from __future__ import annotations

import multiprocessing as mp
import os

import numpy as np

from pzctl.daemon.shm import SampleRing, SeqBuffer


def _writer(name, n, count):
    buf = SeqBuffer(n, name=name)
    v = np.empty(n)
    for i in range(1, count + 1):
        v.fill(float(i))
        buf.publish(v)
    buf.close()


def test_seqlock_reader_never_sees_a_torn_vector_from_another_process():
    n = 4096  # large, so a copy takes long enough for the writer to race it
    owner = SeqBuffer(n, create=True)
    try:
        ctx = mp.get_context("spawn")
        p = ctx.Process(target=_writer, args=(owner.name, n, 20000))
        p.start()
        reader = SeqBuffer(n, name=owner.name)
        out = np.empty(n)
        seen = 0
        last = 0.0
        while p.is_alive() or reader.changed():
            if reader.try_read(out):
                assert out.min() == out.max()  # one consistent publication, never a mix of two
                assert out[0] >= last  # and never an older one
                last = out[0]
                seen += 1
        p.join(60)
        assert p.exitcode == 0
        assert seen > 0
        assert reader.read_latest()[0] == 20000.0
        reader.close()
    finally:
        owner.close()


def test_try_read_reports_nothing_new_without_copying():
    b = SeqBuffer(3, create=True)
    try:
        out = np.full(3, -1.0)
        assert not b.try_read(out) and (out == -1).all()
        b.publish(np.array([1.0, 2.0, 3.0]))
        assert b.try_read(out) and out.tolist() == [1.0, 2.0, 3.0]
        out[:] = 0
        assert not b.try_read(out) and (out == 0).all()
    finally:
        b.close()


def test_ring_drains_in_order_across_the_wrap_and_counts_lost_rows():
    r = SampleRing(8, 2, create=True)
    try:
        row = np.zeros(2)
        for k in range(5):
            row[:] = k
            r.push(row)
        assert r.drain()[:, 0].tolist() == [0, 1, 2, 3, 4]
        for k in range(5, 12):
            row[:] = k
            r.push(row)
        assert r.drain()[:, 0].tolist() == list(range(5, 12))  # wrapped
        for k in range(12, 32):
            row[:] = k
            r.push(row)
        got = r.drain()[:, 0].tolist()
        assert got == list(range(24, 32)) and r.lost == 12  # fell a ring behind: the oldest are gone, counted
        assert r.drain().shape == (0, 2)
    finally:
        r.close()


def test_unlink_stale_removes_only_pzctl_blocks_whose_creator_is_dead(tmp_path):
    import subprocess

    from pzctl.daemon.shm import creator_pid, unlink_stale

    p = subprocess.Popen(["true"])
    p.wait()  # a pid that was ours and is now dead
    names = [f"pzctl_{p.pid}_0a1b2c", f"pzctl_{os.getpid()}_0a1b2c", "psm_0a1b2c", f"pzctl_{p.pid}", "pzctl_x_1"]
    for n in names:
        (tmp_path / n).write_bytes(b"")
    assert unlink_stale(str(tmp_path)) == [f"pzctl_{p.pid}_0a1b2c"]
    assert sorted(x.name for x in tmp_path.iterdir()) == sorted(names[1:])
    b = SeqBuffer(3, create=True)  # a real block of this (live) process: named by its pid, kept
    try:
        assert creator_pid(b.name) == os.getpid()
        assert b.name not in unlink_stale()
        assert os.path.exists(f"/dev/shm/{b.name}")
    finally:
        b.close()
    assert not os.path.exists(f"/dev/shm/{b.name}")
