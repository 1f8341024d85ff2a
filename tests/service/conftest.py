from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Callable, Iterator

import pytest

sys.path.insert(0, str(Path(__file__).parent))

from cell.service.api import ApiServer  # noqa: E402
from ops_cell import OpsCell  # noqa: E402

from ops_helpers import REPO, Raw, wait_until  # noqa: E402,F401


@pytest.fixture
def log_lines():
    """The cell's log configured as `cell run` does (JSON lines), into a buffer."""
    import io

    import structlog

    from cell.core.log import setup_logging

    before = structlog.get_config()
    buf = io.StringIO()
    setup_logging("info", stream=buf, json=True)
    yield lambda: [json.loads(line) for line in buf.getvalue().splitlines()]
    structlog.configure(**before)


@pytest.fixture
def short_tmp() -> Iterator[Path]:
    # pytest's tmp_path can exceed the 107-byte limit of a Unix socket path
    import tempfile

    with tempfile.TemporaryDirectory(prefix="ops") as d:
        yield Path(d)


@pytest.fixture
def cell(short_tmp: Path) -> Iterator[OpsCell]:
    c = OpsCell(short_tmp).start()
    yield c
    c.close()


@pytest.fixture
def server(short_tmp: Path, cell: OpsCell) -> Iterator[ApiServer]:
    srv = ApiServer(short_tmp / "run" / "cell.sock", cell.handler)
    srv.start()
    yield srv
    if cell.handler.gate is not None:
        cell.handler.gate.set()
    srv.stop()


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


