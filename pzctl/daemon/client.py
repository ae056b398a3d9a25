"""A small Python client for the daemon's control socket (the CLI uses it; so can a notebook)::

    from pzctl.daemon.client import Client
    with Client.for_config("config/pzctl-sim.yaml") as c:
        c.track("circle")
        print(c.status()["position_um"])
        c.move(10, 0, 0)
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from typing import Any

from pzctl.errors import DaemonError

__all__ = ["Client", "DaemonError", "default_socket"]


def default_socket(name: str = "pzctl") -> Path:
    env = os.environ.get("PZCTL_SOCKET")
    if env:
        return Path(env)
    from pzctl.daemon.config import default_runtime_dir

    return default_runtime_dir() / f"{name}.sock"


class Client:
    def __init__(self, path: str | os.PathLike | None = None, timeout: float = 30.0):
        self.path = str(path or default_socket())
        self.timeout = timeout
        self.sock: socket.socket | None = None
        self.buf = b""

    @classmethod
    def for_config(cls, config: str | os.PathLike, timeout: float = 30.0) -> Client:
        from pzctl.daemon.config import load_config

        return cls(load_config(config, check_driver=False).socket_path(), timeout)

    def connect(self) -> Client:
        if self.sock is None:
            s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
            s.settimeout(self.timeout)
            try:
                s.connect(self.path)
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                s.close()
                raise DaemonError(f"no daemon on {self.path} ({exc.strerror}); start one with "
                                  "'pzctl start -c CONFIG'") from None
            except PermissionError:
                s.close()
                raise DaemonError(f"{self.path}: permission denied (is your user in the daemon's group?)") from None
            self.sock = s
        return self

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    def __enter__(self) -> Client:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    def request(self, cmd: str, **kw: Any) -> dict:
        """Send one request, return the reply dict (``ok`` false replies are returned, not raised)."""
        req = (json.dumps({"cmd": cmd, **kw}) + "\n").encode()
        for attempt in (0, 1):
            self.connect()
            try:
                self.sock.sendall(req)
                while b"\n" not in self.buf:
                    chunk = self.sock.recv(65536)
                    if not chunk:
                        raise ConnectionResetError("the daemon closed the connection")
                    self.buf += chunk
                break
            except OSError as exc:
                # the server drops connections idle for a minute: reconnect once (the request was not read)
                self.close()
                self.buf = b""
                if attempt or not isinstance(exc, (BrokenPipeError, ConnectionResetError)):
                    raise DaemonError(f"lost the daemon on {self.path}: {exc}") from None
        line, self.buf = self.buf.split(b"\n", 1)
        return json.loads(line)

    def call(self, cmd: str, **kw: Any) -> dict:
        """Like :meth:`request` but raises :class:`DaemonError` on an error reply."""
        rep = self.request(cmd, **kw)
        if not rep.get("ok"):
            raise DaemonError(f"{cmd}: {rep.get('error', 'failed')}")
        return rep

    # convenience wrappers
    def ping(self) -> dict:
        return self.call("ping")

    def status(self) -> dict:
        return self.call("status")

    def stats(self) -> dict:
        return self.call("stats")

    def track(self, name: str, repeat: bool = False, **kw: Any) -> dict:
        return self.call("track", name=name, repeat=repeat, options=kw)

    def track_csv(self, path: str, repeat: bool = False) -> dict:
        return self.call("track", csv=str(Path(path).resolve()), repeat=repeat)

    def move(self, *target: float, speed: float | None = None) -> dict:
        return self.call("move", target=list(target), speed=speed)

    def hold(self) -> dict:
        return self.call("hold")

    def mode(self, mode: str) -> dict:
        return self.call("mode", mode=mode)

    def adapt(self, on: bool) -> dict:
        return self.call("adapt", on=bool(on))

    def weights_save(self, path: str) -> dict:
        return self.call("weights_save", path=str(Path(path).resolve()))

    def weights_load(self, path: str) -> dict:
        return self.call("weights_load", path=str(Path(path).resolve()))

    def record_start(self, path: str) -> dict:
        return self.call("record_start", path=str(Path(path).resolve()))

    def record_stop(self) -> dict:
        return self.call("record_stop")

    def reset(self) -> dict:
        return self.call("reset")

    def stop(self) -> dict:
        return self.call("stop")
