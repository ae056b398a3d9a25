"""SerialTransport over what pyserial opens: a real pty (the file-descriptor path the binary driver uses) and
a descriptor-less URL (``loop://``, the fallback the text driver allows); and its refusals."""

from __future__ import annotations

import os
import pty
import time
import tty

import pytest

pytest.importorskip("serial")

from pzctl.hw.base import DriverFault
from pzctl.hw.transport import SerialTransport


def test_pty_read_write_timeout_and_hangup():
    master, slave = pty.openpty()
    tty.setraw(master)
    tty.setraw(slave)
    t = SerialTransport(os.ttyname(slave), 115200)
    try:
        t.open()
        assert t.is_open
        buf = bytearray(16)
        t0 = time.monotonic()
        assert t.read_into(buf, 0.05) == 0  # nothing there: waits the timeout, returns 0
        assert time.monotonic() - t0 >= 0.04
        os.write(master, b"hello\nrest")
        assert t.read_until(b"\n", 2.0) == b"hello\n"
        n = t.read_into(buf, 2.0)
        assert bytes(buf[:n]) == b"rest"
        t.write(b"to-device")
        assert os.read(master, 64) == b"to-device"
        os.close(master)
        master = -1
        with pytest.raises(OSError):
            for _ in range(100):  # the other end is gone: a hang-up, not an endless timeout
                t.read_into(buf, 0.05)
    finally:
        t.close()
        t.close()  # idempotent
        assert not t.is_open
        if master >= 0:
            os.close(master)
        os.close(slave)


def test_descriptor_less_url_uses_pyserial_reads_unless_a_descriptor_is_required():
    t = SerialTransport("loop://", 115200, require_fd=False)
    t.open()
    try:
        t.write(b"ping\n")
        assert t.read_until(b"\n", 1.0) == b"ping\n"  # loop:// echoes
        assert t.read_until(b"\n", 0.05) == b""  # a timeout gives what arrived: nothing
    finally:
        t.close()
    strict = SerialTransport("loop://", 115200, label="serial", require_fd=True)
    with pytest.raises(DriverFault, match=r"serial: 'loop://' is not a file-descriptor serial port"):
        strict.open()
    assert not strict.is_open


def test_a_missing_port_and_a_closed_transport_are_refused(tmp_path):
    t = SerialTransport(str(tmp_path / "ttyNOPE"), 115200, label="serial-ascii")
    with pytest.raises(DriverFault, match="serial-ascii: cannot open"):
        t.open()
    with pytest.raises(OSError, match="closed"):
        t.write(b"x")
    with pytest.raises(OSError, match="closed"):
        t.read_into(bytearray(1), 0.0)
