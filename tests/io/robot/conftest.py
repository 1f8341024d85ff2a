import socket
import threading

import pytest

from tests.waiting import wait_until  # noqa: F401 - the tests here import it from this conftest


class FakeRobotServer:
    """A scripted peer: records every request; `responder(req) -> bytes | None` makes replies."""

    def __init__(self, responder=None):
        self.requests: list[str] = []
        self.responder = responder or self.default
        self._ls = socket.socket()
        self._ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._ls.bind(("127.0.0.1", 0))
        self._ls.listen(4)
        self._ls.settimeout(0.1)
        self.port = self._ls.getsockname()[1]
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    @staticmethod
    def default(req: str) -> bytes:
        if req == "R:p":
            return b"<ok|Position: 0.000 0.000 -790.000 0.000 180.000 0.000>"
        if req == "R:i":
            return b"<ok|,Controller: True,Robot Number: 1,Power: True>"
        return b"<ok|>"

    def _run(self):
        while not self._stop.is_set():
            try:
                c, _ = self._ls.accept()
            except (socket.timeout, OSError):
                continue
            c.settimeout(0.1)
            buf = b""
            while not self._stop.is_set():
                try:
                    d = c.recv(4096)
                except socket.timeout:
                    continue
                except OSError:
                    break
                if not d:
                    break
                buf += d
                while b">" in buf:
                    i = buf.index(b">")
                    frame, buf = buf[: i + 1], buf[i + 1:]
                    req = frame.decode("ascii", "replace").lstrip("<")[:-1]
                    with self._lock:
                        self.requests.append(req)
                    out = self.responder(req)
                    if out:
                        try:
                            c.sendall(out)
                        except OSError:
                            break
            c.close()

    def recorded(self) -> list[str]:
        with self._lock:
            return list(self.requests)

    def close(self):
        self._stop.set()
        self._ls.close()
        self._t.join(2)


@pytest.fixture
def fake_server():
    servers = []

    def make(responder=None):
        s = FakeRobotServer(responder)
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.close()
