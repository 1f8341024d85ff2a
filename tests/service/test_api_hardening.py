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


# ---------------------------------------------------------------- commands answered by step

def test_jogs_answer_what_the_controller_and_driver_did(server, cell):
    cell.plant.place_robot(420.0, 0.0, -790.0)
    wait_until(lambda: cell.robot()[0] == 420.0, what="the robot at x 420")
    results: dict[int, str] = {}
    lock = threading.Lock()

    def worker(i: int) -> None:
        with ApiClient(server.socket_path, timeout=20) as cl:
            for j in range(10):
                n = i * 10 + j
                try:
                    if n % 8 == 0:  # x 520: beyond the frame rule, the driver refuses it
                        cl.call("jog", axis="x", delta=100)
                    else:  # a small turn, always within reach
                        cl.call("jog", axis="r", delta=1 if n % 2 else -1)
                    said = "ok"
                except CellRefused as e:
                    said = str(e)
                with lock:
                    results[n] = said

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert len(results) == 40
    refused = {n: said for n, said in results.items() if said != "ok"}
    assert set(refused) == {0, 8, 16, 24, 32}
    assert all(said.startswith("jog refused: robot refused the move: refused: seq ")
               and "frame rule" in said for said in refused.values()), refused
    assert cell.plant.refused == 5 and cell.robot()[0] == 420.0
    assert len(cell.commands) == 40


def test_jog_reply_says_the_robot_took_the_move(raw, cell):
    r = raw().ask({"id": 1, "cmd": "jog", "args": {"axis": "z", "delta": -5}})
    assert r["ok"] is True and r["result"]["message"] == "jog: the robot took the move"
    r = raw().ask({"id": 2, "cmd": "jog", "args": {"belt": "forward"}})
    assert r["ok"] is True and r["result"]["message"] == "jog: belt forward"


def test_a_move_the_driver_never_answers_is_refused_after_its_deadline(raw, cell):
    cell.plant.swallow = True
    r = raw().ask({"id": 1, "cmd": "jog", "args": {"axis": "z", "delta": -5}})
    assert r == {"id": 1, "ok": False,
                 "error": "jog refused: the robot driver did not answer the move within 2 s (robot ok)"}


def test_a_stop_halts_the_jogs_still_waiting(raw, cell):
    cell.plant.swallow = True
    c = raw()
    c.send(json.dumps({"id": 1, "cmd": "jog", "args": {"axis": "z", "delta": -5}}).encode() + b"\n")
    wait_until(lambda: cell.runtime.ctl.pending_jogs, what="the move waiting for the driver")
    cell.plant.estop = True  # the fault halts the robot: the waiting move will not run
    r = c.line()
    assert r["ok"] is False and r["error"].startswith("jog refused: halted (fault: estop)"), r


def test_a_command_the_scan_never_takes_times_out_by_name(short_tmp, cell):
    with ApiServer(short_tmp / "c.sock", cell.handler, outcome_timeout=0.3) as srv:
        cell.plant.stall.set()
        assert cell.plant.stalled.wait(20)
        with ApiClient(srv.socket_path, timeout=20) as cl:
            with pytest.raises(CellRefused, match=r"'start' is queued \(seq 1\) but the cell did not "
                                                  r"accept or refuse it within 0.3 s"):
                cl.call("start")
            assert cl.call("status")["state"] == "idle"  # the API answers while the scan hangs
        cell.plant.release.set()
        wait_until(lambda: cell.state() == "run", what="the queued start, taken late")


# ---------------------------------------------------------------- the CLI

def test_cli_start_while_faulted_and_refused_reset_exit_1(server, cell):
    cell.plant.estop = True
    wait_until(lambda: cell.state() == "fault", what="the e-stop fault")
    r = cli("start", "--socket", str(server.socket_path))
    assert r.returncode == 1 and r.stdout == ""
    assert r.stderr == ("cell start: start refused: the cell is in fault (estop: emergency stop "
                        "pressed); clear the cause, then `cell reset`\n")
    r = cli("reset", "--socket", str(server.socket_path))
    assert r.returncode == 1 and "reset refused: the fault's cause is still present (estop" in r.stderr
