"""Byte transports between a driver and its port (after PyMeasure's adapters).

A driver speaks its protocol through a :class:`Transport`, not through a port API, so its protocol logic
runs unchanged over a real serial port (:class:`SerialTransport`: a tty, a pty, a USB CDC device, any
pyserial URL) and over an in-memory transport in unit tests (``tests/memory_transport.py``: scripted
exchanges, simulated time, no threads). The pty and TCP tests remain as the end-to-end layer.

Semantics every transport keeps (the drivers rely on them):

- ``read_into(buf, timeout_s)`` waits at most ``timeout_s`` for bytes, copies what is there (at most
  ``len(buf)``) and returns the count; 0 means nothing arrived in time;
- a device that went away raises ``OSError`` from ``write`` or ``read_into`` (the driver's reconnect
  logic takes it from there); a full output queue raises ``BlockingIOError``;
- nothing allocates on the real-time path of :class:`SerialTransport` (poll + readinto on the fd).
"""

from __future__ import annotations

import io
import select
import time
from abc import ABC, abstractmethod
from typing import Any

from pzctl.hw.base import Clock, DriverFault


class Transport(ABC):
    """A byte stream to one device."""

    #: the clock read_until's deadline is measured with (a simulated one in the in-memory transport)
    clock: Clock = staticmethod(time.monotonic)

    @abstractmethod
    def open(self) -> None:
        """Open (or re-open) the port; raise DriverFault naming it when that is impossible."""

    @abstractmethod
    def close(self) -> None:
        """Close the port; safe to call when already closed."""

    @property
    @abstractmethod
    def is_open(self) -> bool: ...

    @abstractmethod
    def write(self, data: bytes | bytearray | memoryview) -> None:
        """Send all of ``data`` (OSError: device gone; BlockingIOError: output queue full)."""

    @abstractmethod
    def read_into(self, buf: memoryview | bytearray, timeout_s: float) -> int:
        """Wait up to ``timeout_s`` and copy what arrived into ``buf``; 0 on timeout, OSError when gone."""

    @abstractmethod
    def reset_input(self) -> None:
        """Drop everything received and not yet read."""

    def read_until(self, term: bytes, timeout_s: float, limit: int = 4096) -> bytes:
        """Bytes up to and including ``term``, or what arrived before ``timeout_s`` (then without ``term``).

        Not for the binary protocol's tick (it allocates); text protocols are slow enough for it.
        """
        deadline = self.clock() + timeout_s
        out = bytearray()
        one = bytearray(1)
        while not out.endswith(term) and len(out) < limit:
            left = deadline - self.clock()
            if left <= 0 or self.read_into(one, left) == 0:
                break
            out += one
        return bytes(out)


class SerialTransport(Transport):
    """A pyserial port (device path or URL). With ``require_fd`` the port must be a file descriptor
    (tty/pty), read with poll + readinto (no allocation); otherwise pyserial's own read is used as a
    fallback for URLs without one (``loop://``, ``socket://``)."""

    def __init__(self, url: str, baudrate: int, *, label: str = "serial", require_fd: bool = True,
                 write_timeout_s: float = 1.0):
        self.url = url
        self.baudrate = baudrate
        self.label = label
        self.require_fd = require_fd
        self.write_timeout_s = write_timeout_s
        self._ser: Any = None
        self._fd = -1
        self._fio: io.FileIO | None = None
        self._poll = select.poll()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    def open(self) -> None:
        import os

        import serial  # pyserial: the 'serial' extra

        self.close()
        try:
            self._ser = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0,
                                              write_timeout=self.write_timeout_s)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverFault(f"{self.label}: cannot open {self.url!r}: {exc}") from exc
        try:
            self._fd = self._ser.fileno()
            os.fstat(self._fd)
            self._fio = io.FileIO(self._fd, "rb", closefd=False)
            self._poll = select.poll()
            self._poll.register(self._fd, select.POLLIN | select.POLLERR | select.POLLHUP)
        except (AttributeError, OSError, io.UnsupportedOperation) as exc:
            self._fd = -1
            self._fio = None
            if self.require_fd:
                self.close()
                raise DriverFault(f"{self.label}: {self.url!r} is not a file-descriptor serial port ({exc})") from exc
        self._ser.reset_input_buffer()

    def close(self) -> None:
        if self._ser is not None:
            try:
                if self._fd >= 0:
                    self._poll.unregister(self._fd)
            except (KeyError, ValueError, OSError):
                pass
            try:
                self._ser.close()
            except Exception:  # closing a vanished device may fail; it is gone either way
                pass
        self._ser = None
        self._fio = None
        self._fd = -1

    def write(self, data: bytes | bytearray | memoryview) -> None:
        import os

        if self._ser is None:
            raise OSError(f"{self.url} is closed")
        if self._fd < 0:
            self._ser.write(data)
            return
        n = len(data)
        sent = os.write(self._fd, data)
        while sent < n:  # a full output queue: rare, bounded by the kernel buffer
            sent += os.write(self._fd, data[sent:])

    def read_into(self, buf: memoryview | bytearray, timeout_s: float) -> int:
        if self._ser is None:
            raise OSError(f"{self.url} is closed")
        if self._fd < 0:  # pyserial URL without a descriptor
            self._ser.timeout = max(0.0, timeout_s)
            got = self._ser.read(len(buf))
            buf[: len(got)] = got
            return len(got)
        events = self._poll.poll(max(0, int(timeout_s * 1000 + 0.999)))
        if not events:
            return 0
        if events[0][1] & (select.POLLHUP | select.POLLERR) and not events[0][1] & select.POLLIN:
            raise OSError("device hung up")
        assert self._fio is not None
        k = self._fio.readinto(buf)
        if k is None:
            return 0
        if k == 0:
            raise OSError("device reports readiness to read but returned no data (disconnected)")
        return k

    def reset_input(self) -> None:
        if self._ser is not None:
            self._ser.reset_input_buffer()
