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


# ---------------------------------------------------------------- idle connections and slots

def test_idle_connection_is_closed_and_the_client_reconnects(short_tmp, cell):
    with ApiServer(short_tmp / "c.sock", cell.handler, idle_timeout=0.3) as srv:
        c = Raw(srv.socket_path)
        assert c.ask({"id": 1, "cmd": "status"})["ok"]
        r = c.line()  # nothing more sent: the server says why it closes
        assert r["ok"] is False and "idle timeout" in r["error"]
        with pytest.raises(EOFError):
            c.line()
        c.close()
        with ApiClient(srv.socket_path, timeout=20) as cl:
            assert cl.call("status")["state"] == "idle"
            wait_until(lambda: not srv._clients, what="the idle close")
            assert cl.call("status")["state"] == "idle"  # a fresh connection, the request not lost


def test_a_partial_line_does_not_keep_a_connection(short_tmp, cell):
    with ApiServer(short_tmp / "c.sock", cell.handler, idle_timeout=0.3) as srv:
        c = Raw(srv.socket_path)
        c.send(b'{"id": 1, "cmd": "sta')
        assert "idle timeout" in c.line()["error"]
        c.close()


def test_operator_gets_past_32_idle_connections(short_tmp, cell):
    # evict_idle out of reach: the reserved slot, not an idle client making room, lets them in
    with ApiServer(short_tmp / "c.sock", cell.handler, evict_idle=600) as server:
        operator_past_idle_clients(server, cell)


def operator_past_idle_clients(server: ApiServer, cell) -> None:  # noqa: ANN001
    idle = [Raw(server.socket_path) for _ in range(32)]
    try:
        for c in idle:
            assert c.ask({"id": 1, "cmd": "status"})["ok"]
        r = cli("stop", "--socket", str(server.socket_path))
        assert r.returncode == 0 and r.stdout == "stop: the cell is not running (idle); nothing to stop\n", r
        r = cli("status", "--socket", str(server.socket_path))
        assert r.returncode == 0 and r.stdout.startswith("state: idle"), r.stderr
        # the reserve is not for a process that already holds connections
        extra = Raw(server.socket_path)
        assert "too many API clients" in extra.line()["error"]
        extra.close()
    finally:
        for c in idle:
            c.close()
    assert [c.kind for c in cell.commands] == [CommandKind.STOP]


def test_a_reserved_slot_is_not_kept_by_an_idle_client(short_tmp, cell):
    with ApiServer(short_tmp / "c.sock", cell.handler, max_clients=1, reserved=1,
                   reserved_idle=0.3, evict_idle=600) as srv:
        a = Raw(srv.socket_path)
        assert a.ask({"id": 1, "cmd": "status"})["ok"]
        # another process takes the reserved slot and sits on it, asking nothing
        script = ("import socket, sys\n"
                  "s = socket.socket(socket.AF_UNIX); s.connect(sys.argv[1])\n"
                  "print(s.makefile().readline().strip(), flush=True)\n")
        p = subprocess.run([sys.executable, "-c", script, str(srv.socket_path)], capture_output=True,
                           text=True, timeout=60)
        assert "idle timeout" in json.loads(p.stdout)["error"]  # closed: it asked nothing
        r = cli("status", "--socket", str(srv.socket_path))
        assert r.returncode == 0, r.stderr
        a.close()


def test_idle_connections_make_room(short_tmp, cell):
    with ApiServer(short_tmp / "c.sock", cell.handler, max_clients=2, reserved=0, evict_idle=0) as srv:
        a, b = Raw(srv.socket_path), Raw(srv.socket_path)
        assert a.ask({"id": 1, "cmd": "status"})["ok"] and b.ask({"id": 1, "cmd": "status"})["ok"]
        c = Raw(srv.socket_path)
        assert c.ask({"id": 1, "cmd": "status"})["ok"]  # a, idle longest, made room
        assert "closed to make room" in a.line()["error"]
        with pytest.raises(EOFError):
            a.line()
        assert b.ask({"id": 2, "cmd": "status"})["ok"]
        for x in (a, b, c):
            x.close()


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


@pytest.mark.parametrize("args", [("status",), ("status", "--json"), ("--help",)])
def test_cli_output_into_a_closed_pipe_is_quiet(server, args):
    read, write = os.pipe()
    os.close(read)  # the reader is gone before the first line: every write fails
    env = dict(os.environ, PYTHONPATH=str(REPO))
    try:
        p = subprocess.run([sys.executable, "-m", "cell.cli.main", *args, "--socket", str(server.socket_path)]
                           if args != ("--help",) else [sys.executable, "-m", "cell.cli.main", *args],
                           stdout=write, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO, timeout=60)
    finally:
        os.close(write)
    assert p.stderr == "", p.stderr
    # argparse's help swallows the write error itself (and exits 0)
    assert p.returncode == (0 if args == ("--help",) else 141)


def test_cli_status_into_head(server):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.run(["bash", "-c", f'"$0" -m cell.cli.main status --socket "$1" | head -1; '
                                      'echo "status=${PIPESTATUS[0]}" >&2',
                        sys.executable, str(server.socket_path)],
                       capture_output=True, text=True, env=env, cwd=REPO, timeout=60)
    assert p.stdout.startswith("state: idle") and p.stdout.count("\n") == 1
    assert p.stderr in ("status=0\n", "status=141\n"), p.stderr  # 0 if it wrote all before head left
