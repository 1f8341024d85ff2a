"""Bad files reaching the running cell: a recipe reload with an empty or non-UTF-8 recipe is
refused by name and the old recipes stay; a garbage or truncated statistics database is named
by `cell stats`, and `cell run` goes on without statistics, saying so in its status and once in
its log."""
from __future__ import annotations

import dataclasses
import os
import re
import sqlite3
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import pytest

from cell.cli.main import main as cell_main
from cell.cli.ops import format_status
from cell.cli.run import _stats_writer
from cell.core.image import CommandKind
from cell.service import stats as st
from cell.service.api import ApiError, ApiServer, RuntimeHandler, stats_from_db
from cell.service.client import ApiClient, CellRefused

from ops_helpers import REPO, wait_until

# ---------------------------------------------------------------- recipes


def _recipes_in_use(cell) -> tuple:  # noqa: ANN001
    return cell.staged_recipes()


@pytest.mark.parametrize("content, words", [
    (b"", "glass_bottle.yaml:1:1: (file): the file is empty (no options at all); write the recipe into it"),
    (b"category: glass\xff\n", "glass_bottle.yaml:1:16: (file): not UTF-8 text (byte 0xff)"),
    (b"\x00\x00\x00\x01", "glass_bottle.yaml:1:1: (file): not a text file: character #x0000"),
], ids=["empty", "latin-1", "binary"])
def test_a_reload_with_a_bad_recipe_file_is_refused_by_name(short_tmp, cell, content, words):
    before = _recipes_in_use(cell)
    (cell.cfg.paths.recipes / "glass_bottle.yaml").write_bytes(content)
    with ApiServer(short_tmp / "c.sock", cell.handler) as srv, ApiClient(srv.socket_path, timeout=20) as cl:
        with pytest.raises(CellRefused) as exc:
            cl.call("recipes_reload")
        check = cl.call("recipes_check")
    msg = str(exc.value)
    assert "recipes not reloaded, the old recipes stay in use" in msg and words in msg
    assert "internal error" not in msg
    assert check["valid"] is False and any(words in p for p in check["problems"])
    assert not [c for c in cell.commands if c.kind is CommandKind.RELOAD]
    assert _recipes_in_use(cell) == before  # nothing half-applied
    assert cell.handler.last_reload["ok"] is False


def test_cell_recipes_reload_prints_the_refusal(short_tmp, cell):
    (cell.cfg.paths.recipes / "bag.yaml").write_bytes(b"")
    with ApiServer(short_tmp / "c.sock", cell.handler) as srv:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        r = subprocess.run([sys.executable, "-m", "cell.cli.main", "recipes", "reload", "--socket",
                            str(srv.socket_path)], capture_output=True, text=True, env=env, cwd=REPO, timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert "cell recipes: refused: recipes not reloaded, the old recipes stay in use:" in r.stderr
    assert "bag.yaml:1:1: (file): the file is empty" in r.stderr


# ---------------------------------------------------------------- statistics database files

def _real_db(path: Path, picks: int = 300) -> bytes:
    """A statistics database with ``picks`` picks, checkpointed into the one file; its bytes."""
    db = st.StatsDB(path)
    for i in range(picks):
        db.record_pick(t=1.8e9 + i, category="bag", result="ok")
        db.record_target(t=1.8e9 + i, label="bag", state="picked")
    db.conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    return path.read_bytes()


def _garbage(path: Path) -> str:
    path.write_bytes(bytes((i * 37 + 11) % 256 for i in range(16384)))
    return "statistics database unusable (file is not a database)"


def _text(path: Path) -> str:
    path.write_text("picks,ok\n" * 500)
    return "statistics database unusable (file is not a database)"


def _truncated_mid_page(path: Path) -> str:
    data = _real_db(path)
    path.write_bytes(data[:len(data) - 3000])  # the last page cut short: sqlite would read it as zeros
    return f"statistics database truncated ({len(data) - 3000} of {len(data)} bytes)"


def _truncated_half(path: Path) -> str:
    data = _real_db(path)
    path.write_bytes(data[:len(data) // 2])
    return "statistics database unusable (database disk image is malformed)"


def _foreign(path: Path) -> str:
    conn = sqlite3.connect(path)
    conn.execute("CREATE TABLE picks (id INTEGER PRIMARY KEY, what TEXT)")
    conn.commit()
    conn.close()
    return "not this cell's statistics database (its picks table has no column t)"


def _newer(path: Path) -> str:
    _real_db(path, picks=1)
    conn = sqlite3.connect(path)
    conn.execute("UPDATE meta SET value = '2' WHERE key = 'schema'")
    conn.commit()
    conn.close()
    return "not this cell's statistics database (schema 2, this cell writes 1)"


BAD_DBS = {"garbage": _garbage, "text": _text, "truncated-mid-page": _truncated_mid_page,
           "truncated-half": _truncated_half, "foreign": _foreign, "newer": _newer}


@pytest.mark.parametrize("make", list(BAD_DBS.values()), ids=list(BAD_DBS))
def test_cell_stats_names_a_bad_database(tmp_path, capsys, make):
    db = tmp_path / "stats.db"
    words = make(db)
    for cmd in (["stats", "--db", str(db)], ["report", "--db", str(db), "--out", str(tmp_path / "r.html")]):
        assert cell_main(cmd) == 1
        out = capsys.readouterr()
        assert "Traceback" not in out.err and out.out == ""
        assert out.err.startswith(f"cell {cmd[0]}: {db}: {words}")
        assert f"mv {db} {db}.bad" in out.err  # what to do
    assert not (tmp_path / "r.html").exists()


def test_a_good_database_still_reads(tmp_path, capsys):
    db = tmp_path / "stats.db"
    _real_db(db, picks=3)
    assert cell_main(["stats", "--db", str(db)]) == 0
    assert "detected   3    attempted 3    succeeded 3" in capsys.readouterr().out


class Log:
    """A logger that keeps what it is told (the writer logs from its own thread)."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict[str, Any]]] = []

    def error(self, event: str, **kw: Any) -> None:
        self.events.append(("error", event, kw))

    def info(self, event: str, **kw: Any) -> None:
        self.events.append(("info", event, kw))


@pytest.mark.parametrize("make", [_garbage, _truncated_half, _truncated_mid_page], ids=["garbage", "half", "mid-page"])
def test_the_writer_goes_off_with_one_event(tmp_path, make):
    db = tmp_path / "stats.db"
    words = make(db)
    log = Log()
    w = st.StatsWriter(db, log=log).start()
    assert w.wait_open(20)
    assert not w.submit({"name": "pick.done", "category": "bag", "result": "ok"})
    w.on_event({"name": "target.gone", "label": "bag", "state": "picked"})
    assert not w.flush(5)
    w.close()
    assert w.status() == {"on": False, "path": str(db), "error": w.unusable}
    assert words in w.unusable and w.written == 0 and w.dropped == 0
    (ev,) = log.events
    assert ev[:2] == ("error", "stats.unavailable") and words in ev[2]["error"]
    assert ev[2]["effect"] == "the cell runs without statistics"


def test_start_does_not_wait_for_the_database(tmp_path):
    """A locked file holds the open in the writer's thread, never the cell's start."""
    db = tmp_path / "stats.db"
    holder = sqlite3.connect(db, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        w = st.StatsWriter(db, log=Log()).start()
        assert w.submit({"name": "pick.done", "category": "bag", "result": "ok", "t_wall": 1.8e9})
        assert not w.wait_open(0)  # start() has returned; the open is still waiting for the lock
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert w.wait_open(20) and w.flush(20)
    w.close()
    assert w.status()["on"] is True and w.written == 1


def test_a_failing_write_is_counted_and_logged_once(tmp_path):
    log = Log()
    w = st.StatsWriter(tmp_path / "stats.db", log=log).start()
    for _ in range(3):
        w.submit({"name": "pick.done", "category": "bag", "result": "ok", "phases_ms": 5})  # not a mapping
    assert w.flush(20)
    w.close()
    assert w.errors == 3 and w.status()["errors"] == 3
    assert [e[1] for e in log.events] == ["stats.write_failed"]


def test_the_running_cell_says_statistics_are_off(cell, tmp_path):
    db = tmp_path / "stats.db"
    words = _garbage(db)
    cfg = dataclasses.replace(cell.cfg, paths=dataclasses.replace(cell.cfg.paths, stats_db=db))
    log = Log()
    cell.runtime.log, saved = log, cell.runtime.log
    try:
        writer = _stats_writer(cfg, cell.runtime)
    finally:
        cell.runtime.log = saved
    assert writer.wait_open(20)
    handler = RuntimeHandler(cell.runtime, cfg, stats=stats_from_db(db), statistics=writer.status)
    status = handler.status()
    assert status["statistics"]["on"] is False and words in status["statistics"]["error"]
    assert f"statistics: OFF — {db}: {words}" in format_status(status)
    with pytest.raises(ApiError, match=f"statistics are off: {db}: statistics database unusable"):
        handler.stats()
    cycles = status["scan"]["cycles"]
    wait_until(lambda: handler.status()["scan"]["cycles"] > cycles, what="the scan going on")
    assert [e[1] for e in log.events] == ["stats.unavailable"]
    writer.close()


def test_the_api_stats_of_a_bad_database_is_a_named_refusal(tmp_path):
    db = tmp_path / "stats.db"
    words = _truncated_half(db)
    with pytest.raises(ApiError, match=f"statistics are off: {re.escape(f'{db}: {words}')}"):
        stats_from_db(db)()


def test_no_thread_is_left_behind(tmp_path):
    db = tmp_path / "stats.db"
    _garbage(db)
    w = st.StatsWriter(db, log=Log()).start()
    assert w.wait_open(20)
    w.close(5)
    assert not [t for t in threading.enumerate() if t.name == "stats-writer" and t.is_alive()]
