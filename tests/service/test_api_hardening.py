"""The control API against an adversarial client, over real sockets in front of the real cell:
request limits, idle connections, the operator's reserved slot, commands answered by what the
controller (and the robot driver) did, and the CLI's exit codes and broken pipes."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading

import pytest

from cell.core.image import CommandKind
from cell.service.api import MAX_DEPTH, MAX_NUMBER_CHARS, ApiServer
from cell.service.client import ApiClient, CellRefused

from ops_helpers import REPO, Raw, wait_until


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("CELL_SOCKET", None)
    return subprocess.run([sys.executable, "-m", "cell.cli.main", *args], capture_output=True,
                          text=True, env=env, cwd=REPO, timeout=60)


# ---------------------------------------------------------------- request limits

@pytest.mark.parametrize("line,name,words", [
    (b"[" * 60000, "too_deep", f"nested too deeply (more than {MAX_DEPTH} levels"),
    (b'{"id": 1, "cmd": "status", "args": ' + b'{"a": ' * 20 + b"1" + b"}" * 21, "too_deep",
     "nested too deeply"),
    (b'{"id": ' + b"7" * 5000 + b', "cmd": "status"}', "number_too_long",
     f"number too long: a literal of 5000 characters (at most {MAX_NUMBER_CHARS})"),
    (b'{"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": 1.' + b"0" * 400 + b"}}",
     "number_too_long", "number too long"),
])
def test_limits_are_named_replies_and_one_log_line(log_lines, raw, cell, caplog, line, name, words):
    caplog.set_level(logging.WARNING, logger="asyncio")
    c = raw()
    c.send(line + b"\n")
    r = c.line()
    assert r["ok"] is False and r["id"] is None and words in r["error"], r
    assert c.ask({"id": 2, "cmd": "status"})["ok"] is True  # the connection survives
    rejected = [e for e in log_lines() if e["event"] == "api.request_rejected"]
    assert len(rejected) == 1 and rejected[0]["reason"] == name and rejected[0]["level"] == "warning"
    assert not [e for e in log_lines() if "exception" in e or e["level"] == "error"]
    assert not caplog.records  # no "Task exception was never retrieved" from asyncio
    assert cell.commands == []


def test_brackets_inside_strings_do_not_nest(raw):
    r = raw().ask({"id": "[" * 100, "cmd": "status", "args": {}})
    assert r["ok"] is True and r["id"] == "[" * 100


def test_id_string_length_is_bounded(raw):
    r = raw().ask({"id": "x" * 129, "cmd": "status"})
    assert r == {"id": None, "ok": False, "error": '"id" is a string of 129 characters; at most 128'}
