"""The control channel: a Unix stream socket, newline-delimited JSON, size-limited requests.

One request per line: ``{"cmd": "status"}``, ``{"cmd": "move", "target": [1, 2, 0]}``, ... One reply per
line: ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. A request longer than the limit, not
JSON, not an object, or with an unknown ``cmd`` gets an error reply and changes nothing. The socket is
created with permissions 0660 (group from the config), in the runtime directory.
"""

from __future__ import annotations

import contextlib
import grp
import json
import os
import socket
import threading
from collections.abc import Callable


class ControlServer:
    def __init__(self, path: str, handler: Callable[[dict], dict], max_request: int = 65536,
                 mode: int = 0o660, group: str | None = None, log=None):
        self.path = str(path)
        self.handler = handler
        self.max_request = max_request
        self.mode = mode
        self.group = group
        self.log = log
        self.sock: socket.socket | None = None
        self.threads: list[threading.Thread] = []
        self.closing = threading.Event()
        self.requests = 0
        self.bad_requests = 0

    def start(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)  # stale (we hold the instance lock, so nobody else owns it)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        old = os.umask(0o777 & ~self.mode)
        try:
            s.bind(self.path)
        finally:
            os.umask(old)
        os.chmod(self.path, self.mode)
        if self.group:
            with contextlib.suppress(KeyError, PermissionError):
                os.chown(self.path, -1, grp.getgrnam(self.group).gr_gid)
        s.listen(16)
        s.settimeout(0.2)
        self.sock = s
        t = threading.Thread(target=self._accept, name="pzctl-server", daemon=True)
        t.start()
        self.threads.append(t)

    def _accept(self) -> None:
        while not self.closing.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            t = threading.Thread(target=self._serve, args=(conn,), name="pzctl-client", daemon=True)
            t.start()

    def _reply(self, conn: socket.socket, obj: dict) -> None:
        conn.sendall((json.dumps(obj, default=_jsonable) + "\n").encode())

    def _serve(self, conn: socket.socket) -> None:
        conn.settimeout(60.0)
        buf = b""
        try:
            while not self.closing.is_set():
                try:
                    chunk = conn.recv(65536)
                except TimeoutError:
                    break
                if not chunk:
                    break
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    if len(line) > self.max_request:
                        self.bad_requests += 1
                        self._reply(conn, {"ok": False, "error": f"request too large (> {self.max_request} bytes)"})
                        continue
                    if line.strip():
                        self._reply(conn, self.handle_line(line))
                if len(buf) > self.max_request:
                    self.bad_requests += 1
                    self._reply(conn, {"ok": False, "error": f"request too large (> {self.max_request} bytes)"})
                    return  # cannot resynchronise inside an over-long line: drop the connection
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                conn.close()

    def handle_line(self, line: bytes) -> dict:
        self.requests += 1
        try:
            req = json.loads(line)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            self.bad_requests += 1
            return {"ok": False, "error": f"malformed request (not JSON: {exc})"}
        if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
            self.bad_requests += 1
            return {"ok": False, "error": 'malformed request: expected an object with a string "cmd"'}
        try:
            return self.handler(req)
        except Exception as exc:
            if self.log:
                self.log.error("request failed", cmd=req.get("cmd"), error=f"{type(exc).__name__}: {exc}")
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}

    def close(self) -> None:
        self.closing.set()
        if self.sock is not None:
            with contextlib.suppress(OSError):
                self.sock.close()
            self.sock = None
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)


def _jsonable(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:
        pass
    return str(o)
