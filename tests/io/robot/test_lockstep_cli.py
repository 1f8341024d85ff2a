"""Server on a virtual clock (world-simulator mode) and the robot CLI tools."""
import argparse
import threading
from pathlib import Path

from cell.core.image import Health
from cell.cli import robot as robot_cli
from cell.io.robot import RobotConnection, RobotDriver
from cell.kin.motion import DEFAULT_LIMITS, move_time
from cell.config.loader import load_config
from cell.kin.fromconfig import workspace_from
from cell.sim.robot_model import RobotModel
from cell.sim.robot_server import RobotServer

from .conftest import wait_until

WS = workspace_from(load_config(Path(__file__).resolve().parents[3] / "cell.yaml").robot)  # the configured one

MS = 1_000_000


def test_w1_reply_waits_for_virtual_clock():
    model = RobotModel()
    done = []
    model.add_listener(lambda ev, t, pose: done.append((t, pose)) if ev == "move_done" else None)
    srv = RobotServer(model, realtime=False)
    port = srv.start()
    stop = threading.Event()

    def world():  # advances virtual time only while a move runs, 1 ms per step
        t = 0
        while not stop.is_set():
            if model.moving:
                t += MS
                model.advance(t)
            else:
                stop.wait(0.001)

    th = threading.Thread(target=world, daemon=True)
    th.start()
    c = RobotConnection("127.0.0.1", port)
    try:
        reply, _, _ = c.request("<MA:x100,y50,z-900,r0,f100,a100,d100,s0,l1,w1>", 20.0)
        assert reply.ok
        assert model.pose() == (100.0, 50.0, -900.0, 0.0)
        T = move_time((0, 0, -790), (100, 50, -900), DEFAULT_LIMITS)
        assert len(done) == 1 and abs(done[0][0] - T * 1e9) <= MS
        # settings persist: a later move without f runs at 100 % too
        reply, _, _ = c.request("<MA:x0,y0,z-800,w0>", 2.0)
        assert reply.ok and model.settings.speed == 100
    finally:
        stop.set()
        c.close()
        srv.stop()


def test_restart_on_same_port_keeps_model():
    model = RobotModel()
    srv = RobotServer(model)
    port = srv.start()
    srv.stop()
    assert srv.start() == port
    d = RobotDriver("127.0.0.1", port, WS, poll_hz=100)
    d.start()
    try:
        assert wait_until(lambda: d.snapshot().health is Health.OK)
    finally:
        d.stop()
        srv.stop()


def test_cli_registration_and_bench_function(capsys):
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd")
    robot_cli.register(sub)
    b = sub.add_parser("bench").add_subparsers(dest="bench")
    robot_cli.register_bench(b)
    a = ap.parse_args(["bench", "robot", "-n", "20", "--json"])
    assert a.func is robot_cli._cmd_bench and a.n == 20
    with RobotServer(RobotModel()) as srv:
        res = robot_cli.bench("127.0.0.1", srv.port, 20, WS)
        assert res["R:p"]["p50_ms"] > 0 and res["submit->ack"]["n"] == 20
        a = ap.parse_args(["robot-cmd", "--port", str(srv.port), "--unchecked", "<R:p>", "<MA:x0,y0,z-2000>"])
        assert a.func(a) == 1  # sent as it is: the second one is refused by the robot
        out = capsys.readouterr().out
        assert "Position:" in out and "ok=False" in out
        moves = srv.model.moves
        for req in ("<MA:x0,y0,z-2000>", "<MA:x500,y300,z-900>", "<MI:z500>", "<MA:x0,y0,z-900,lTrue>"):
            a = ap.parse_args(["robot-cmd", "--port", str(srv.port), req])
            assert a.func(a) == 2, req  # checked: not sent
            err = capsys.readouterr().err
            assert "not sent" in err and "--unchecked" in err, err
        assert srv.model.moves == moves  # nothing reached the robot
        a = ap.parse_args(["robot-cmd", "--port", str(srv.port), "<MI:z10>", "<MA:x10,y20,z-900,r15>"])
        assert a.func(a) == 0  # within reach: sent


def _link_run():
    from cell.core.image import RobotCommand, RobotOp
    from cell.sim.plant_io import RobotLink

    robot = RobotModel()
    link = RobotLink(robot, WS, poll_ns=25 * MS, reply_ns=10 * MS)
    arrived, samples = [], []
    for k in range(1, 400):
        now = 2 * MS * k
        robot.advance(now)
        s = link.read(now)
        if not samples or samples[-1][0] != s.t_ns:
            samples.append((s.t_ns, s.x))
        if k == 5:
            link.apply((RobotCommand(RobotOp.MOVE, 1, 100, 0, -800, speed_pct=50),
                        RobotCommand(RobotOp.MOVE, 2, 100, 100, -800, speed_pct=50)), now)
        while len(arrived) < robot.moves:
            arrived.append(now)
    return arrived, samples, robot.pose(), link.acked


def test_lockstep_link_is_one_connection_with_the_server_delay():
    arrived, samples, pose, acked = _link_run()
    # written at 10 ms, the moves reach the robot in order, each one server delay after the
    # connection was free: the first at 20 ms, the second at 30 ms
    assert arrived == [20 * MS, 30 * MS] and acked == 2
    assert pose[:3] == (100.0, 100.0, -800.0)  # both ran: the second queued behind the first
    gaps = [b[0] - a[0] for a, b in zip(samples, samples[1:])]
    assert min(gaps) >= 10 * MS  # no two polls closer than the server's delay
    assert _link_run() == (arrived, samples, pose, acked)  # deterministic
