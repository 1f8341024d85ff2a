"""RuntimeHandler over the real cell, with the real configuration and recipe files: commands,
recipe checks and reloads (by request, file change, SIGHUP), backpressure, and the jog tool
reading the status and the refusals of step."""
from __future__ import annotations

import sys

import pytest

from cell.core.image import Command, CommandKind, Health, JogAction, JogRequest
from cell.service.api import ApiError, ApiServer, RuntimeHandler
from cell.service.client import ApiClient, CellRefused

from ops_helpers import Pty, wait_until


def reloads(cell) -> list[int]:  # noqa: ANN001
    return [c.seq for c in cell.commands if c.kind is CommandKind.RELOAD]


def glass_priority(cell) -> int:  # noqa: ANN001
    return next(r.priority for r in cell.staged_recipes() if r.category == "glass_bottle")


@pytest.fixture
def rig(short_tmp, cell):
    with ApiServer(short_tmp / "c.sock", cell.handler) as srv:
        yield cell, srv


def test_commands_and_recipes(rig):
    cell, srv = rig
    with ApiClient(srv.socket_path, timeout=20) as cl:
        assert cl.call("status")["devices"]["robot"]["z"] == -790.0
        assert cl.call("start")["seq"] == 1
        with pytest.raises(CellRefused, match="not calibrating"):
            cl.call("calibrate", action="touch", n=2)
        assert [(c.kind, c.arg) for c in cell.commands] == [(CommandKind.START, ""),
                                                            (CommandKind.CALIBRATE, "touch:2")]
        wait_until(lambda: cell.state() == "run", what="run")
        with pytest.raises(CellRefused, match="cell is running"):
            cl.call("jog", axis="x", delta=5)
        assert len(cell.commands) == 2

        res = cl.call("recipes_check")
        assert res["valid"] and "glass_bottle" in res["recipes"]
        res = cl.call("recipes_reload")
        assert reloads(cell) == [res["generation"]]
        assert {r.category for r in cell.staged_recipes()} == set(res["recipes"])

        bad = cell.cfg.paths.recipes / "glass_bottle.yaml"
        bad.write_text(bad.read_text().replace("force_n: 20,", "force_n: 20, forse_n: 3,")
                       .replace("priority: 7", "priority: lots"))
        res = cl.call("recipes_check")
        assert res["valid"] is False and len(res["problems"]) >= 2
        assert any("glass_bottle.yaml" in p and "priority" in p for p in res["problems"])
        with pytest.raises(CellRefused, match="old recipes stay in use") as exc:
            cl.call("recipes_reload")
        assert "glass_bottle.yaml" in str(exc.value)
        assert len(reloads(cell)) == 1 and glass_priority(cell) == 7  # nothing half-applied


def test_without_statistics_or_reload_the_handler_says_so(cell):
    handler = RuntimeHandler(cell.runtime, cell.cfg)
    with pytest.raises(ApiError, match="statistics are not available"):
        handler.stats()
    with pytest.raises(ApiError, match="recipe reload is not available"):
        handler.recipes_reload(1)


def test_jogs_reach_the_scan_and_the_workspace_is_the_robots(rig):
    cell, srv = rig
    with ApiClient(srv.socket_path, timeout=20) as cl:
        for delta, x in ((50, 50.0), (100, 150.0), (100, 250.0), (100, 350.0), (100, 450.0)):
            cl.call("jog", axis="x", delta=delta)
            wait_until(lambda: cl.call("status")["devices"]["robot"]["x"] == x, what=f"x = {x}")
        with pytest.raises(CellRefused, match="robot refused the move: .*frame rule"):
            cl.call("jog", axis="x", delta=100)  # 550 mm: beyond the robot's frame rule
        wait_until(lambda: cl.call("status")["devices"]["robot"]["refused"] == 1, what="the refusal")
        robot = cl.call("status")["devices"]["robot"]
        assert robot["x"] == 450.0 and "frame rule" in robot["last_error"]
        cl.call("start")
        wait_until(lambda: cl.call("status")["state"] == "run", what="run")
        with pytest.raises(CellRefused, match="the cell is running"):
            cl.call("jog", axis="x", delta=1)
    kinds = [c.kind for c in cell.commands]
    assert kinds == [CommandKind.JOG] * 6 + [CommandKind.START]
    assert len({c.seq for c in cell.commands}) == 7


def test_a_stalled_scan_takes_only_so_many_commands(cell):
    cell.handler.max_pending = 2
    cell.plant.stall.set()  # read() hangs, as on a dead bus call
    assert cell.plant.stalled.wait(20)
    first = cell.handler.submit(Command(CommandKind.START))
    second = cell.handler.submit(Command(CommandKind.STOP))
    assert first == {"accepted": True, "seq": 1, "message": "start: queued"} and second["seq"] == 2
    with pytest.raises(ApiError, match="takes no more"):
        cell.handler.submit(Command(CommandKind.RESET))
    cell.plant.release.set()
    wait_until(lambda: not cell.runtime.inbox, what="the scan taking the queued commands")
    assert [c.seq for c in cell.commands] == [1, 2]


def test_jog_tool_shows_position_and_the_refusals_of_step(rig):
    cell, srv = rig
    p = Pty([sys.executable, "-m", "cell.cli.main", "jog", "--socket", str(srv.socket_path)])
    try:
        wait_until(lambda: "state: idle" in p.screen(), what="the jog screen")
        p.type("4")
        p.type("d")
        wait_until(lambda: "x    +50.00" in p.screen(), what="the position from the status")
        cell.plant.health["robot"] = Health.STALE  # step refuses a move from an unknown position
        p.type("d")
        wait_until(lambda: "refused: robot position unknown (not connected)" in p.screen(),
                   what="the refusal reported by step")
        p.type("q")
        assert p.proc.wait(30) == 0
    finally:
        p.close()
    x50 = JogRequest(JogAction.MOVE, axis="x", delta=50.0)
    assert [(c.kind, c.jog) for c in cell.commands] == [(CommandKind.JOG, x50), (CommandKind.JOG, x50)]


def test_reload_on_file_change(short_tmp, cell):
    srv = ApiServer(short_tmp / "c.sock", cell.handler, watch=cell.cfg.paths.recipes, watch_interval=0.05)
    srv.start()
    try:
        f = cell.cfg.paths.recipes / "glass_bottle.yaml"
        f.write_text(f.read_text().replace("priority: 7", "priority: 6"))
        wait_until(lambda: srv.last_reload is not None, what="the reload after a file change")
        assert len(reloads(cell)) == 1 and glass_priority(cell) == 6
        assert srv.last_reload["ok"] and srv.last_reload["source"] == "file change"

        # an invalid edit: refused, old recipes kept, the error in the log and the status
        f.write_text(f.read_text().replace("priority: 6", "priority: high"))
        wait_until(lambda: srv.last_reload["ok"] is False, what="the refused reload")
        assert len(reloads(cell)) == 1 and glass_priority(cell) == 6
        assert "priority" in srv.last_reload["error"]
        with ApiClient(srv.socket_path, timeout=20) as cl:
            rr = cl.call("status")["recipes_reload"]
        assert rr["ok"] is False and any("glass_bottle.yaml" in p for p in rr["problems"])

    finally:
        srv.stop()


def test_reload_on_sighup(short_tmp, cell):
    import os
    import signal

    old = signal.getsignal(signal.SIGHUP)
    with ApiServer(short_tmp / "c.sock", cell.handler) as srv:  # no file watching here
        try:
            srv.install_sighup()
            f = cell.cfg.paths.recipes / "glass_bottle.yaml"
            f.write_text(f.read_text().replace("priority: 7", "priority: 5"))
            os.kill(os.getpid(), signal.SIGHUP)  # `systemctl reload cell`
            wait_until(lambda: srv.last_reload is not None, what="the reload after SIGHUP")
            assert len(reloads(cell)) == 1 and glass_priority(cell) == 5
            assert srv.last_reload == {"source": "SIGHUP", "ok": True, "seq": 1, "generation": 1}
        finally:
            signal.signal(signal.SIGHUP, old)
