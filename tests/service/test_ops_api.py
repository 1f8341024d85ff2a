"""The control API over a real Unix socket, in front of the real cell (in-process plant)."""
from __future__ import annotations

import json
import math
import os
import socket
import stat
import threading
import time
from pathlib import Path

import pytest

from cell.core.image import CommandKind, Health, JogAction, JogRequest
from cell.service.api import ApiServer, ApiStartError, RequestError, jog_command
from cell.service.client import ApiClient, CellNotRunning, CellRefused
from cell.service.stats import StatsDB

from ops_helpers import Raw, wait_until


# ---------------------------------------------------------------- every request type

def test_status_shape(raw, cell):
    cell.plant.health["encoder"] = Health.OFFLINE
    c = raw()
    wait_until(lambda: c.ask({"id": 1, "cmd": "status"})["result"]["devices"]["encoder"]["health"]
               == "offline", what="the encoder reported offline")
    r = c.ask({"id": 1, "cmd": "status"})
    assert r["id"] == 1 and r["ok"] is True
    res = r["result"]
    assert res["state"] == "idle"
    assert res["fault"] is None
    assert res["scan"]["cycles"] > 0 and res["scan"]["period_ms"] == 5.0
    assert res["devices"]["robot"]["z"] == -790.0
    assert res["devices"]["robot"]["health"] == "ok"
    assert res["devices"]["encoder"]["health"] == "offline"
    assert res["targets"] == cell.runtime.ctl.planner.target_count() > 0


@pytest.mark.parametrize("cmd,kind,message", [
    ("start", CommandKind.START, "start: the cell is running"),
    ("stop", CommandKind.STOP, "stop: the cell is not running (idle); nothing to stop"),
])
def test_state_commands_enter_as_commands(raw, cell, cmd, kind, message):
    """The reply comes once step has taken the command, and says what it did."""
    r = raw().ask({"id": "a", "cmd": cmd, "args": {}})
    assert r == {"id": "a", "ok": True,
                 "result": {"accepted": True, "seq": r["result"]["seq"], "message": message}}
    assert [c.kind for c in cell.commands] == [kind]
    assert cell.commands[0].seq == r["result"]["seq"] > 0


def test_a_refused_command_is_an_error_reply(raw, cell):
    r = raw().ask({"id": "a", "cmd": "reset", "args": {}})  # the cell is idle, not in fault
    assert r == {"id": "a", "ok": False,
                 "error": "reset refused: the cell is not in fault (idle); nothing to reset"}
    assert [c.kind for c in cell.commands] == [CommandKind.RESET]


def _move(axis: str, delta: float) -> JogRequest:
    return JogRequest(JogAction.MOVE, axis=axis, delta=delta)


@pytest.mark.parametrize("args,kind,jog", [
    ({"axis": "x", "delta": 10}, CommandKind.JOG, _move("x", 10.0)),
    ({"axis": "y", "delta": -5.5}, CommandKind.JOG, _move("y", -5.5)),
    ({"axis": "z", "delta": -1}, CommandKind.JOG, _move("z", -1.0)),
    ({"axis": "r", "delta": 45}, CommandKind.JOG, _move("r", 45.0)),
    ({"belt": "forward"}, CommandKind.JOG, JogRequest(JogAction.BELT, value="forward")),
    ({"belt": "reverse"}, CommandKind.JOG, JogRequest(JogAction.BELT, value="reverse")),
    ({"belt": "stop"}, CommandKind.JOG, JogRequest(JogAction.BELT, value="stop")),
    ({"gripper": "open"}, CommandKind.JOG, JogRequest(JogAction.GRIPPER, value="open")),
    ({"gripper": "close"}, CommandKind.JOG, JogRequest(JogAction.GRIPPER, value="close")),
    ({"valve": "on"}, CommandKind.JOG, JogRequest(JogAction.VALVE, value="on")),
    ({"valve": False}, CommandKind.JOG, JogRequest(JogAction.VALVE, value="off")),
    ({"home": True}, CommandKind.HOME, None),
])
def test_jog_forms(raw, cell, args, kind, jog):
    r = raw().ask({"id": 2, "cmd": "jog", "args": args})
    assert r["ok"] is True, r
    assert [(c.kind, c.jog) for c in cell.commands] == [(kind, jog)]


def test_calibrate_actions(raw, cell):
    """Each action in the step that takes it is answered with what it did."""
    c = raw()
    steps = [({"action": "begin"}, "begin", "calibration step 1"),
             ({"action": "capture"}, "capture", "photo 1 captured"),
             ({"action": "next"}, "next", "calibration step 2"),
             ({"action": "touch", "n": 3}, "touch:3", "marker 3 touched"),
             ({"action": "abort"}, "abort", "calibration aborted; the cell is idle")]
    for args, _arg, message in steps:
        r = c.ask({"id": 3, "cmd": "calibrate", "args": args})
        assert r["ok"] is True and r["result"]["message"] == f"calibrate: {message}", r
    assert [(c.kind, c.arg) for c in cell.commands] == [(CommandKind.CALIBRATE, a) for _, a, _ in steps]


@pytest.mark.parametrize("args,arg", [
    ({"action": "next"}, "next"), ({"action": "abort"}, "abort"), ({"action": "capture"}, "capture"),
    ({"action": "touch", "n": 3}, "touch:3"),
])
def test_calibrate_actions_out_of_order_are_refused(raw, cell, args, arg):
    r = raw().ask({"id": 3, "cmd": "calibrate", "args": args})
    assert r == {"id": 3, "ok": False, "error": "calibrate refused: not calibrating: send 'begin' first"}
    assert [(c.kind, c.arg) for c in cell.commands] == [(CommandKind.CALIBRATE, arg)]


def reloads(cell):
    return [c for c in cell.commands if c.kind is CommandKind.RELOAD]


def test_recipes_stats(raw, cell):
    db = StatsDB(cell.cfg.paths.stats_db)
    for result in ("ok", "ok", "ok", "missed"):
        db.record_pick(t=time.time(), category="glass_bottle", result=result)
    db.close()
    c = raw()
    assert c.ask({"id": 4, "cmd": "recipes_check"})["result"]["valid"] is True
    r = c.ask({"id": 5, "cmd": "recipes_reload"})
    assert r["ok"] and [c.seq for c in reloads(cell)] == [r["result"]["generation"]]
    glass = c.ask({"id": 6, "cmd": "stats"})["result"]["by_category"]["glass_bottle"]
    assert (glass["attempted"], glass["succeeded"]) == (4, 3)
    bad = cell.cfg.paths.recipes / "glass_bottle.yaml"
    bad.write_text(bad.read_text().replace("priority: 7", "priority: lots"))
    r = c.ask({"id": 7, "cmd": "recipes_reload"})
    assert r["ok"] is False and "old recipes stay in use" in r["error"]
    assert "glass_bottle.yaml:5:" in r["error"] and len(reloads(cell)) == 1
    r = c.ask({"id": 8, "cmd": "recipes_check"})
    assert r["ok"] and r["result"]["valid"] is False and r["result"]["problems"]


def test_sequence_numbers_unique_across_clients(raw, cell):
    a, b = raw(), raw()
    for _ in range(3):
        a.ask({"id": 1, "cmd": "start"})
        b.ask({"id": 1, "cmd": "stop"})
    seqs = [c.seq for c in cell.commands]
    assert len(set(seqs)) == 6 and seqs == sorted(seqs)


def test_pipelined_requests_answered_in_order(raw):
    c = raw()
    c.send(b"".join(json.dumps({"id": i, "cmd": "status"}).encode() + b"\n" for i in range(20)))
    assert [c.line()["id"] for _ in range(20)] == list(range(20))


# ---------------------------------------------------------------- bad requests

def test_malformed_json_gets_error_and_connection_survives(raw):
    c = raw()
    c.send(b'{"id": 1, "cmd": "status"\n')
    r = c.line()
    assert r["ok"] is False and r["id"] is None and "malformed JSON" in r["error"]
    c.send(b"\xff\xfe garbage\n")
    assert "UTF-8" in c.line()["error"]
    assert c.ask({"id": 2, "cmd": "status"})["ok"] is True


def test_unknown_command(raw):
    r = raw().ask({"id": 9, "cmd": "self_destruct"})
    assert r["ok"] is False and r["id"] == 9
    assert "unknown command 'self_destruct'" in r["error"] and "status" in r["error"]


@pytest.mark.parametrize("req,words", [
    ([1, 2, 3], "must be a JSON object"),
    ("status", "must be a JSON object"),
    ({"id": 1}, 'missing "cmd"'),
    ({"id": 1, "cmd": 5}, 'missing "cmd"'),
    ({"id": [1], "cmd": "status"}, '"id" must be'),
    ({"id": True, "cmd": "status"}, '"id" must be'),
    ({"id": 1, "cmd": "status", "extra": 1}, "unknown request field(s) extra"),
    ({"id": 1, "cmd": "status", "args": [1]}, '"args" must be a JSON object'),
    ({"id": 1, "cmd": "status", "args": {"verbose": 1}}, "does not take argument(s) verbose"),
    ({"id": 1, "cmd": "start", "args": {"now": 1}}, "does not take argument(s) now"),
    ({"id": 1, "cmd": "jog", "args": {}}, "jog takes one of"),
    ({"id": 1, "cmd": "jog", "args": {"axis": "q", "delta": 1}}, "axis must be one of"),
    ({"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": "1"}}, "finite number"),
    ({"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": True}}, "finite number"),
    ({"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": 0}}, "non-zero"),
    ({"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": 500}}, "at most 100 mm"),
    ({"id": 1, "cmd": "jog", "args": {"axis": "r", "delta": -400}}, "at most 180°"),
    ({"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": 1, "belt": "stop"}}, "jog takes one of"),
    ({"id": 1, "cmd": "jog", "args": {"belt": "sideways"}}, "belt must be one of"),
    ({"id": 1, "cmd": "jog", "args": {"gripper": 1}}, "gripper must be one of"),
    ({"id": 1, "cmd": "jog", "args": {"valve": "maybe"}}, "valve must be one of"),
    ({"id": 1, "cmd": "jog", "args": {"home": 1}}, "home: true"),
    ({"id": 1, "cmd": "calibrate", "args": {}}, "action must be one of"),
    ({"id": 1, "cmd": "calibrate", "args": {"action": "touch"}}, "marker number 1..4"),
    ({"id": 1, "cmd": "calibrate", "args": {"action": "touch", "n": 5}}, "marker number 1..4"),
    ({"id": 1, "cmd": "calibrate", "args": {"action": "next", "n": 1}}, "does not take argument(s) n"),
])
def test_bad_requests_get_error_replies(raw, cell, req, words):
    c = raw()
    r = c.ask(req)
    assert r["ok"] is False and words in r["error"], r
    assert cell.commands == []
    assert c.ask({"id": 2, "cmd": "status"})["ok"] is True  # still serving


def test_nan_delta_refused(raw, cell):
    c = raw()
    c.send(b'{"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": NaN}}\n')
    r = c.line()
    assert r["ok"] is False and "finite" in r["error"] and cell.commands == []


def test_oversize_line(raw, server):
    c = raw()
    c.send(b'{"id": 1, "cmd": "status", "args": {"pad": "' + b"x" * (server.max_line * 2))
    r = c.line()
    assert r["ok"] is False and "longer than" in r["error"]
    c.send(b'"}}\n')  # the rest of the oversize line is dropped, not parsed
    assert c.ask({"id": 2, "cmd": "status"})["id"] == 2


def test_oversize_complete_line(raw, server):
    c = raw()
    c.send(b" " * (server.max_line + 10) + b"\n" + json.dumps({"id": 3, "cmd": "status"}).encode() + b"\n")
    assert "longer than" in c.line()["error"]
    assert c.line()["id"] == 3


def test_handler_errors_are_replies(raw, cell, server):
    c = raw()
    assert c.ask({"id": 0, "cmd": "start"})["ok"]
    wait_until(lambda: cell.state() == "run", what="run")
    r = c.ask({"id": 1, "cmd": "jog", "args": {"axis": "x", "delta": 1}})
    assert r == {"id": 1, "ok": False,
                 "error": "jog refused: the cell is running; stop it first with `cell stop`"}
    cell.handler.explode = True
    r = c.ask({"id": 2, "cmd": "status"})
    assert r["ok"] is False and "internal error" in r["error"] and "RuntimeError: boom" in r["error"]
    cell.handler.explode = False
    assert c.ask({"id": 3, "cmd": "status"})["ok"] is True


def test_handler_timeout(short_tmp, cell):
    cell.handler.gate = threading.Event()
    with ApiServer(short_tmp / "c.sock", cell.handler, call_timeout=0.2) as srv:
        c = Raw(srv.socket_path)
        r = c.ask({"id": 1, "cmd": "status"})
        assert r["ok"] is False and "did not answer 'status'" in r["error"]
        cell.handler.gate.set()
        c.close()


# ---------------------------------------------------------------- connections

def test_disconnect_mid_request(raw, cell, server):
    # 1. half a line, then gone
    c = raw()
    c.send(b'{"id": 1, "cmd": "sta')
    c.close()
    # 2. a whole request whose reply is still being made when the client leaves
    handler = cell.handler
    handler.gate = threading.Event()
    c = raw()
    c.send(b'{"id": 2, "cmd": "status"}\n')
    assert handler.entered.wait(20)
    c.sock.shutdown(socket.SHUT_RDWR)
    c.close()
    handler.gate.set()
    handler.gate = None
    # 3. a start request sent and abandoned still reaches the cell exactly once
    c = raw()
    c.send(b'{"id": 3, "cmd": "start"}\n')
    c.close()
    wait_until(lambda: len(cell.commands) == 1, what="the abandoned start")
    assert server._thread is not None and server._thread.is_alive()
    wait_until(lambda: raw().ask({"id": 4, "cmd": "status"})["result"]["state"] == "run",
               what="the cell running")
    assert [c.kind for c in cell.commands] == [CommandKind.START]


def test_second_client_while_first_is_busy(raw, cell):
    a, b = raw(), raw()
    assert a.ask({"id": 1, "cmd": "status"})["ok"]
    cell.handler.gate = threading.Event()
    a.send(b'{"id": 2, "cmd": "status"}\n')  # a now waits inside the handler
    assert cell.handler.entered.wait(20)
    r = b.ask({"id": 10, "cmd": "start"})  # b is served meanwhile
    assert r["ok"] and [c.kind for c in cell.commands] == [CommandKind.START]
    cell.handler.gate.set()
    assert a.line()["id"] == 2


def test_many_clients_at_once(server, cell):
    errors: list[BaseException] = []

    def worker(i: int) -> None:
        try:
            with ApiClient(server.socket_path, timeout=20) as cl:
                for _ in range(5):
                    assert cl.call("status")["state"] in ("idle", "run")
                cl.call("jog", axis="x", delta=1)
        except BaseException as e:  # collected, raised below
            errors.append(e)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors
    # every client's jog reached the cell (where the robot ends depends on how they interleave
    # with the scans: each move is relative to the position measured at its scan)
    cmds = cell.commands
    assert [c.jog for c in cmds] == [JogRequest(JogAction.MOVE, axis="x", delta=1.0)] * 8
    assert len({c.seq for c in cmds}) == 8


def test_too_many_clients(short_tmp, cell):
    with ApiServer(short_tmp / "c.sock", cell.handler, max_clients=2, reserved=0) as srv:
        a, b = Raw(srv.socket_path), Raw(srv.socket_path)
        assert a.ask({"id": 1, "cmd": "status"})["ok"] and b.ask({"id": 1, "cmd": "status"})["ok"]
        c = Raw(srv.socket_path)
        assert "too many API clients" in c.line()["error"]
        a.close()
        wait_until(lambda: len(srv._clients) < 2, what="a client slot")
        d = Raw(srv.socket_path)
        assert d.ask({"id": 1, "cmd": "status"})["ok"]
        for x in (b, c, d):
            x.close()


# ---------------------------------------------------------------- the socket file

def ask_once(path, obj):
    c = Raw(path)
    try:
        return c.ask(obj)
    finally:
        c.close()


def test_socket_mode_and_parent_dir(server):
    st_ = os.stat(server.socket_path)
    assert stat.S_ISSOCK(st_.st_mode)
    assert stat.S_IMODE(st_.st_mode) == 0o660
    assert [p.name for p in server.socket_path.parent.iterdir()] == ["cell.sock"]  # no temp left


def test_stale_socket_replaced_and_removed_on_stop(short_tmp, cell):
    path = short_tmp / "cell.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # the file stays, nobody listens: what a crash leaves behind
    srv = ApiServer(path, cell.handler)
    srv.start()
    assert ask_once(path, {"id": 1, "cmd": "status"})["ok"]
    srv.stop()
    assert not path.exists()


def test_live_socket_not_stolen(server, cell):
    with pytest.raises(ApiStartError, match="already listening"):
        ApiServer(server.socket_path, cell.handler).start()
    assert ask_once(server.socket_path, {"id": 1, "cmd": "status"})["ok"]


def test_non_socket_file_not_removed(short_tmp, cell):
    path = short_tmp / "cell.sock"
    path.write_text("precious")
    with pytest.raises(ApiStartError, match="not a socket"):
        ApiServer(path, cell.handler).start()
    assert path.read_text() == "precious"


def test_path_too_long(short_tmp, cell):
    with pytest.raises(ApiStartError, match="too long"):
        ApiServer(short_tmp / ("x" * 120) / "c.sock", cell.handler).start()


# ---------------------------------------------------------------- TCP with token

def test_tcp_listener_needs_token(short_tmp, cell):
    token_file = short_tmp / "token"
    token_file.write_text("s3cret-token-123\n")
    with ApiServer(short_tmp / "c.sock", cell.handler, tcp_port=0, token_file=token_file) as srv:
        assert srv.tcp_port
        s = socket.create_connection(("127.0.0.1", srv.tcp_port), timeout=20)
        f = s.makefile("rwb")
        for req in ({"id": 1, "cmd": "start"}, {"id": 2, "cmd": "start", "token": "wrong"}):
            f.write(json.dumps(req).encode() + b"\n")
            f.flush()
            r = json.loads(f.readline())
            assert r["ok"] is False and "token" in r["error"] and r["id"] == req["id"]
        assert cell.commands == []
        with ApiClient(tcp_port=srv.tcp_port, token="s3cret-token-123", timeout=20) as cl:
            assert cl.call("status")["state"] == "idle"
            cl.call("start")
        assert [c.kind for c in cell.commands] == [CommandKind.START]
        # loopback only
        assert srv.tcp_port
        s.close()


def test_tcp_listener_bound_to_loopback_only(short_tmp, cell):
    token_file = short_tmp / "token"
    token_file.write_text("s3cret-token-123")
    with ApiServer(short_tmp / "c.sock", cell.handler, tcp_port=0, token_file=token_file) as srv:
        conns = Path("/proc/net/tcp").read_text().splitlines()[1:]
        port_hex = f"{srv.tcp_port:04X}"
        listening = [l.split()[1] for l in conns if l.split()[1].endswith(":" + port_hex)
                     and l.split()[3] == "0A"]
        assert listening == ["0100007F:" + port_hex]


@pytest.mark.parametrize("content", [None, "", "short"])
def test_tcp_token_file_problems(short_tmp, cell, content):
    token_file = short_tmp / "token"
    if content is not None:
        token_file.write_text(content)
    with pytest.raises(ApiStartError, match="token file"):
        ApiServer(short_tmp / "c.sock", cell.handler, tcp_port=0, token_file=token_file).start()
    assert not (short_tmp / "c.sock").exists()
    with pytest.raises(ApiStartError, match="token file"):
        ApiServer(short_tmp / "c.sock", cell.handler, tcp_port=0)


# ---------------------------------------------------------------- the client

def test_client_not_running(short_tmp):
    with pytest.raises(CellNotRunning, match=r"no cell is listening on .*systemctl status cell"):
        ApiClient(short_tmp / "cell.sock").call("status")
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(short_tmp / "cell.sock"))
    with pytest.raises(CellNotRunning, match="is the service running"):
        ApiClient(short_tmp / "cell.sock").call("status")
    stale.close()


def test_client_refusal_and_reconnect(short_tmp, cell):
    path = short_tmp / "cell.sock"
    cl = ApiClient(path, timeout=20)
    with ApiServer(path, cell.handler):
        with pytest.raises(CellRefused, match="unknown command"):
            cl.call("bogus")
        assert cl.call("status")["state"] == "idle"
    with pytest.raises(CellNotRunning):
        cl.call("status")  # server gone: the broken connection is reported …
    with ApiServer(path, cell.handler):
        assert cl.call("status")["state"] == "idle"  # … and the next call reconnects
    cl.close()


# ---------------------------------------------------------------- jog validation

def test_jog_command_raises_request_error():
    with pytest.raises(RequestError):
        jog_command({"axis": "x", "delta": math.inf})


# ---------------------------------------------------------------- the log

def test_api_errors_reach_the_log(log_lines, raw, cell):
    cell.handler.explode = True
    c = raw()
    assert c.ask({"id": 7, "cmd": "status"})["ok"] is False
    bad = cell.cfg.paths.recipes / "glass_bottle.yaml"
    bad.write_text(bad.read_text().replace("priority: 7", "priority: lots"))
    assert c.ask({"id": 8, "cmd": "recipes_reload"})["ok"] is False
    lines = log_lines()
    (failed,) = [e for e in lines if e["event"] == "api.handler_failed"]
    assert failed["level"] == "error" and failed["cmd"] == "status" and failed["id"] == 7
    assert "RuntimeError: boom" in failed["exception"]
    (refused,) = [e for e in lines if e["event"] == "recipes.reload_refused"]
    assert refused["level"] == "error" and any("glass_bottle.yaml" in p for p in refused["problems"])
