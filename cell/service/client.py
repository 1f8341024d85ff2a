"""Client of the cell's control API (see cell/service/api.py): one connection, one request at a time."""
from __future__ import annotations

import errno
import json
import os
import select
import socket
from pathlib import Path
from typing import Any

from cell.service.api import DEFAULT_SOCKET


class ApiClientError(Exception):
    """Base of everything the client raises; ``str()`` is meant for the operator."""


class CellNotRunning(ApiClientError):
    """Nothing answers on the socket (service stopped, wrong path, no permission)."""


class CellRefused(ApiClientError):
    """The cell answered with ``ok: false``; the message says why and what to do."""


class CellTimeout(ApiClientError):
    """The cell accepted the connection but did not answer in time."""


class ApiClient:
    """``ApiClient(path).call("status")`` → the reply's result dict.

    The connection is opened on first use and kept for later calls (the jog tool polls);
    after a broken connection the next call reconnects.  A request whose reply was lost is
    never re-sent, since start/jog are not idempotent.
    """

    def __init__(self, socket_path: Path | str = DEFAULT_SOCKET, timeout: float = 5.0, *,
                 tcp_port: int | None = None, token: str | None = None):
        self.socket_path = Path(socket_path)
        self.timeout = timeout
        self.tcp_port = tcp_port
        self.token = token
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._next_id = 1

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.tcp_port}" if self.tcp_port is not None else str(self.socket_path)

    def connect(self) -> None:
        if self._sock is not None:
            return
        where = self.address
        if self.tcp_port is not None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            target: Any = ("127.0.0.1", self.tcp_port)
        else:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            target = str(self.socket_path)
        sock.settimeout(self.timeout)
        try:
            sock.connect(target)
        except (FileNotFoundError, ConnectionRefusedError) as e:
            sock.close()
            raise CellNotRunning(f"no cell is listening on {where} — is the service running? "
                                 "`systemctl status cell`") from e
        except PermissionError as e:
            sock.close()
            raise CellNotRunning(f"permission denied on {where}: add your user to the group "
                                 "'cell' (`sudo usermod -aG cell $USER`, then log in again)") from e
        except socket.timeout as e:
            sock.close()
            raise CellTimeout(f"the cell on {where} did not accept the connection within "
                              f"{self.timeout:g} s; it may be overloaded — `journalctl -u cell`") from e
        except OSError as e:
            sock.close()
            if e.errno == errno.ENOTDIR:
                raise CellNotRunning(f"no cell is listening on {where} (not a socket path)") from e
            raise CellNotRunning(f"cannot connect to the cell on {where}: {e.strerror}") from e
        self._sock = sock
        self._buf.clear()

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None
                self._buf.clear()

    def __enter__(self) -> "ApiClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _closed_by_server(self) -> bool:
        """The server has closed this connection (idle timeout, its slot given away) and said
        so, or just closed it.  Asked before sending, so a request is never lost to it."""
        assert self._sock is not None
        try:
            readable, _, _ = select.select([self._sock], [], [], 0)
            if not readable:
                return False
            data = self._sock.recv(65536, socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True
        if not data:
            return True
        self._buf += data  # a farewell (an id-less error) before the close, or a stray reply
        for line in bytes(self._buf).split(b"\n")[:-1]:
            try:
                if json.loads(line).get("id") is None:
                    return True
            except (ValueError, AttributeError):
                continue
        return False

    def request(self, cmd: str, args: dict[str, Any] | None = None) -> dict[str, Any]:
        """Send one request and return the whole reply (``ok``, ``result`` or ``error``)."""
        self.connect()
        assert self._sock is not None
        if self._closed_by_server():
            self.close()
            self.connect()
            assert self._sock is not None
        req_id = self._next_id
        self._next_id += 1
        msg: dict[str, Any] = {"id": req_id, "cmd": cmd, "args": args or {}}
        if self.token is not None:
            msg["token"] = self.token
        try:
            try:
                self._sock.sendall(json.dumps(msg).encode() + b"\n")
            except OSError:
                # the server may have refused the connection with a reason (too many clients)
                # and closed it before the request went out: that reason is the answer
                reply = self._pending_reply()
                if reply is None:
                    raise
                self.close()
                return reply
            while True:
                reply = json.loads(self._readline())
                # an id-less reply is the server refusing the line itself (oversize, ...)
                if reply.get("id") in (req_id, None):
                    return reply
        except socket.timeout as e:
            self.close()
            raise CellTimeout(f"the cell on {self.address} did not answer '{cmd}' within "
                              f"{self.timeout:g} s — `journalctl -u cell`") from e
        except (OSError, ValueError) as e:
            self.close()
            raise CellNotRunning(f"the connection to the cell on {self.address} broke during "
                                 f"'{cmd}' ({e}); is the service restarting? "
                                 "`systemctl status cell`") from e

    def call(self, cmd: str, **args: Any) -> dict[str, Any]:
        """Send a request; returns its result, raises CellRefused with the cell's message."""
        reply = self.request(cmd, args)
        if not reply.get("ok"):
            raise CellRefused(str(reply.get("error") or "the cell refused the request"))
        result = reply.get("result")
        return result if isinstance(result, dict) else {"value": result}

    def _pending_reply(self) -> dict[str, Any] | None:
        assert self._sock is not None
        try:
            self._sock.settimeout(0.5)
            line = self._readline()
            reply = json.loads(line)
        except (OSError, ValueError):
            return None
        return reply if isinstance(reply, dict) and reply.get("ok") is False else None

    def _readline(self) -> bytes:
        assert self._sock is not None
        while True:
            nl = self._buf.find(b"\n")
            if nl >= 0:
                line = bytes(self._buf[:nl])
                del self._buf[:nl + 1]
                return line
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ConnectionResetError("the cell closed the connection")
            self._buf += chunk


def resolve_socket(explicit: str | None = None, config_socket: str | None = None) -> str:
    """Socket path: --socket, else $CELL_SOCKET, else the configuration's, else the default."""
    if explicit:
        return explicit
    env = os.environ.get("CELL_SOCKET")
    if env:
        return env
    return config_socket or DEFAULT_SOCKET
