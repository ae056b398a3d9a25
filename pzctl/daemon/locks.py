"""Instance and stage locks: ``flock`` on files opened without following symlinks.

- The **instance lock** (``<runtime dir>/<name>.lock``) keeps two daemons off one socket.
- The **stage lock** keeps two daemons off one stage, whatever their runtime dirs: it is keyed by the
  device's identity (serial device = its real path and device number, Modbus = host:port (or its serial
  line) and unit, NI = device name) and lives in a system-wide directory (``$PZCTL_LOCK_DIR``, else
  ``/run/lock`` when usable, else ``/tmp``), so every user's daemon sees the same file. A simulated stage
  shares no hardware: its identity includes its instance (the control socket), so the test suite can run
  several at once.

The lock files are opened with ``O_NOFOLLOW`` and must be regular files (a planted symlink is refused,
never followed and truncated).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import stat
from pathlib import Path

from pzctl.daemon.files import open_nofollow
from pzctl.errors import AlreadyRunning, StartError


class InstanceLock:
    """An exclusive ``flock`` on a file (released when the process dies)."""

    def __init__(self, path: Path, what: str, shared_dir: bool = False):
        self.path = Path(path)
        self.what = what
        self.shared_dir = shared_dir  # in a world-writable sticky dir: readable by all, held by flock only
        self.fd = -1

    def acquire(self) -> None:
        try:
            fd = open_nofollow(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except StartError as exc:
            if not self.shared_dir or "Permission" not in str(exc):
                raise StartError(f"lock file {self.path}: {str(exc).split(': ', 1)[-1]}") from None
            fd = open_nofollow(self.path, os.O_RDONLY)  # another user's lock file: flock works read-only
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            try:
                other = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            finally:
                os.close(fd)
            raise AlreadyRunning(f"another pzctl daemon (pid {other}) is already running on {self.what} "
                                 f"(lock {self.path}); stop it first with 'pzctl stop'") from None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd

    def release(self) -> None:
        if self.fd >= 0:  # the file stays: unlinking a lock file races with a starting daemon
            os.close(self.fd)
            self.fd = -1


def stage_identity(cfg) -> str:
    """What physically identifies the stage a config drives (see the module docstring)."""
    name = cfg.driver_name
    o = cfg.driver_options or {}
    if name == "sim" or _simulated(name):
        return f"sim:{name}:{cfg.socket_path()}"
    if name in ("serial", "serial-ascii") and isinstance(o.get("port"), str):
        return "serial:" + _device_id(o["port"])
    if name == "modbus":
        if o.get("transport", "tcp") == "tcp":
            return f"modbus:{o.get('host', '127.0.0.1')}:{o.get('port', 502)}/{o.get('device_id', 1)}"
        if isinstance(o.get("serial_port"), str):
            return f"modbus-rtu:{_device_id(o['serial_port'])}/{o.get('device_id', 1)}"
    if name == "ni" and isinstance(o.get("device"), str):
        return f"ni:{o['device']}"
    # unknown driver: the driver and its options (two configs with the same options drive one stage)
    return f"{name}:" + json.dumps(o, sort_keys=True, default=str)


def _simulated(name: str) -> bool:
    """A driver class that says it drives no hardware (``simulated = True``): e.g. the test suite's."""
    try:
        from pzctl.daemon.config import find_driver_class

        return bool(getattr(find_driver_class(name), "simulated", False))
    except Exception:
        return False


def _device_id(path: str) -> str:
    real = os.path.realpath(path)
    try:
        st = os.stat(real)
        if stat.S_ISCHR(st.st_mode):
            return f"{real}@{os.major(st.st_rdev)}:{os.minor(st.st_rdev)}"
    except OSError:
        pass
    return real


def lock_dir() -> tuple[Path, bool]:
    """(directory for stage locks, whether it is a shared sticky dir)."""
    env = os.environ.get("PZCTL_LOCK_DIR")
    if env:
        return Path(env), False
    for d in ("/run/lock", "/var/lock", "/tmp"):
        if os.path.isdir(d) and os.access(d, os.W_OK | os.X_OK):
            st = os.stat(d)
            return Path(d), bool(st.st_mode & stat.S_IWOTH)
    raise StartError("no writable directory for the stage lock (/run/lock, /var/lock, /tmp); set PZCTL_LOCK_DIR")


def stage_lock(cfg) -> InstanceLock:
    ident = stage_identity(cfg)
    d, shared = lock_dir()
    h = hashlib.sha1(ident.encode()).hexdigest()[:16]
    return InstanceLock(d / f"pzctl-stage-{h}.lock", f"the same stage ({ident})", shared_dir=shared)
