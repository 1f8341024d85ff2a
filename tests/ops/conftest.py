from __future__ import annotations

import json
import socket
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from cell.api import ApiServer  # noqa: E402
from ops_fakecell import FakeCell  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def short_tmp() -> Iterator[Path]:
    # pytest's tmp_path can exceed the 107-byte limit of a Unix socket path
    import tempfile

    with tempfile.TemporaryDirectory(prefix="ops") as d:
        yield Path(d)


@pytest.fixture
def cell() -> FakeCell:
    return FakeCell()


@pytest.fixture
def server(short_tmp: Path, cell: FakeCell) -> Iterator[ApiServer]:
    srv = ApiServer(short_tmp / "run" / "cell.sock", cell)
    srv.start()
    yield srv
    if cell.gate is not None:
        cell.gate.set()
    srv.stop()


class Raw:
    """A raw line client, to send what ApiClient never would."""

    def __init__(self, path: Path | str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(20)
        self.sock.connect(str(path))
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def line(self) -> dict[str, Any]:
        while b"\n" not in self.buf:
            chunk = self.sock.recv(65536)
            if not chunk:
                raise EOFError("server closed the connection")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return json.loads(line)

    def ask(self, obj: Any) -> dict[str, Any]:
        self.send(json.dumps(obj).encode() + b"\n")
        return self.line()

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw(server: ApiServer) -> Iterator[Callable[[], Raw]]:
    made: list[Raw] = []

    def make() -> Raw:
        r = Raw(server.socket_path)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def wait_until(cond: Callable[[], bool], timeout: float = 20.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)
