"""The real driver against the simulated robot over loopback sockets."""
import math
from pathlib import Path
import time

import pytest

from cell.core.image import Health, RobotCommand, RobotOp
from cell.io.robot import RobotDriver
from cell.config.loader import load_config
from cell.kin.fromconfig import workspace_from
from cell.sim.robot_model import RobotModel
from cell.sim.robot_server import RobotServer

from .conftest import wait_until

WS = workspace_from(load_config(Path(__file__).resolve().parents[3] / "cell.yaml").robot)  # the configured one


@pytest.fixture
def sim():
    model = RobotModel()
    server = RobotServer(model)
    port = server.start()
    drivers = []

    def driver(**kw):
        kw.setdefault("poll_hz", 100.0)
        d = RobotDriver("127.0.0.1", port, WS, **kw)
        d.start()
        drivers.append(d)
        assert wait_until(lambda: d.snapshot().health is Health.OK)
        return d

    yield model, server, driver
    for d in drivers:
        d.stop()
    server.stop()


def mv(seq, x, y, z, r=0.0, **kw):
    return RobotCommand(RobotOp.MOVE, seq, x=x, y=y, z=z, r=r, **kw)


def near(s, p, tol=0.5):
    return math.dist((s.x, s.y, s.z), p) < tol


def test_position_readout_and_info(sim):
    model, _, driver = sim
    d = driver()
    s = d.snapshot()
    assert near(s, (0, 0, -790), 0.2) and s.powered and s.t_ns > 0
    assert s.t_ns <= time.monotonic_ns()


def test_move_w0_reaches_target_and_reports_moving(sim):
    model, _, driver = sim
    d = driver()
    d.submit((mv(1, 250, -50, -900, 15, speed_pct=20),))
    assert wait_until(lambda: d.snapshot().moving)
    assert wait_until(lambda: not d.snapshot().moving and near(d.snapshot(), (250, -50, -900)))
    s = d.snapshot()
    assert s.acked_seq == 1 and abs(s.r - 15) < 0.1 and s.errors == 0


def test_move_w1_acks_after_the_move(sim):
    model, _, driver = sim
    d = driver()
    d.submit((mv(5, -200, 100, -850, wait=True, speed_pct=30),))
    assert wait_until(lambda: d.snapshot().acked_seq == 5)
    # the reply came only when done: the truth is at the target already
    assert model.pose()[:3] == (-200.0, 100.0, -850.0)


def test_a_later_move_waits_for_the_running_one(sim):
    # the robot queues its moves: the second one starts when the first reaches its end point
    # (the corner cut by the blend, 2.5 mm at f10), it does not replace it
    model, _, driver = sim
    starts = []
    model.add_listener(lambda ev, t, pose: starts.append(pose) if ev == "move_start" else None)
    d = driver()
    d.submit((mv(1, 350, 0, -800, speed_pct=10),))
    assert wait_until(lambda: d.snapshot().x > 20)
    d.submit((mv(2, -100, -100, -900, speed_pct=10),))
    assert wait_until(lambda: near(d.snapshot(), (-100, -100, -900)) and not d.snapshot().moving, timeout=10.0)
    assert model.moves == 2 and len(starts) == 2
    # the second began within the first's braking distance of the first target (500 mm/s, 50 m/s²)
    assert math.dist(starts[1][:3], (350, 0, -800)) <= 500.0 ** 2 / (2 * 50000.0) + 1e-6


def test_halt_stops_motion(sim):
    model, _, driver = sim
    d = driver()
    d.submit((mv(1, 350, 0, -800, speed_pct=5, accel_pct=5),))
    assert wait_until(lambda: d.snapshot().x > 10)
    d.submit((RobotCommand(RobotOp.HALT, 2),))
    assert wait_until(lambda: d.snapshot().acked_seq == 2)
    assert wait_until(lambda: not model.moving)
    x = model.pose()[0]
    assert 10 < x < 349
    time.sleep(0.1)
    assert model.pose()[0] == x


def test_halt_jumps_queue_and_drops_queued_moves(sim):
    model, server, driver = sim
    d = driver()
    server.delay_s = 0.05  # keep the queue from draining instantly
    d.submit((mv(1, 100, 0, -800), mv(2, 0, 100, -800), RobotCommand(RobotOp.POWER, 3, on=True),
              RobotCommand(RobotOp.HALT, 4)))
    assert wait_until(lambda: d.pending() == 0)
    assert d.snapshot().acked_seq == 4
    assert model.moves <= 1  # at most the move already on the wire went out
    assert d.stats()["dropped"] >= 1


def test_error_reply_is_a_named_fault(sim):
    model, _, driver = sim
    d = driver(error_hold_s=30.0)
    model.set_power(False)  # robot refuses moves with power off -> <error|>
    d.submit((mv(1, 0, 0, -800),))
    assert wait_until(lambda: d.snapshot().errors == 1)
    s = d.snapshot()
    assert s.last_error.startswith("error_reply:") and "seq 1" in s.last_error
    assert s.health is Health.ERROR and s.acked_seq == 1
    assert wait_until(lambda: not d.snapshot().powered)


def test_power_commands(sim):
    model, _, driver = sim
    d = driver()
    d.submit((RobotCommand(RobotOp.POWER, 1, on=False),))
    assert wait_until(lambda: not model.powered and not d.snapshot().powered)
    d.submit((RobotCommand(RobotOp.POWER, 2, on=True), RobotCommand(RobotOp.CONTROLLER, 3, on=True)))
    assert wait_until(lambda: model.powered and d.snapshot().acked_seq == 3)


def test_workspace_refusal_never_reaches_robot(sim):
    model, _, driver = sim
    d = driver()
    d.submit((mv(1, 0, 0, -969), mv(2, 0, 0, -800)))  # moves are never merged: both are checked
    assert wait_until(lambda: d.snapshot().refused == 1 and d.pending() == 0)
    assert "z_floor" in d.snapshot().last_error
    d.submit((mv(3, 300, 300, -900),))
    assert wait_until(lambda: d.snapshot().refused == 2)
    s = d.snapshot()
    assert "frame rule" in s.last_error and s.last_error.startswith("refused:")
    assert model.refusals == 0 and model.moves == 1
    # which moves will not run, by seq: the controller answers a jog from this
    assert [seq for seq, _ in s.refusals] == [1, 3]
    assert "z_floor" in s.refusals[0][1] and s.refusals[1][1] == s.last_error


def test_incremental_move_becomes_checked_absolute(sim):
    model, _, driver = sim
    d = driver()
    d.submit((mv(1, 100, 0, -850, wait=True),))
    assert wait_until(lambda: d.snapshot().acked_seq == 1 and near(d.snapshot(), (100, 0, -850)))
    time.sleep(0.05)
    # tool frame (tool down): +x is world -x at r = 0, +z is down
    d.submit((RobotCommand(RobotOp.MOVE_REL, 2, x=20, z=-5, wait=True),))
    assert wait_until(lambda: d.snapshot().acked_seq == 2)
    x, y, z, _ = model.pose()
    assert abs(x - 80) < 0.5 and abs(z + 845) < 0.5
    d.submit((RobotCommand(RobotOp.MOVE_REL, 3, z=200),))  # 200 mm down: below the floor
    assert wait_until(lambda: d.snapshot().refused == 1)
    assert "z_floor" in d.snapshot().last_error


def test_peer_killed_and_restarted(sim):
    model, server, driver = sim
    d = driver(stale_s=0.1, backoff_max_s=0.2)
    server.stop()
    assert wait_until(lambda: d.snapshot().health in (Health.OFFLINE, Health.STALE))
    assert wait_until(lambda: d.snapshot().health is Health.OFFLINE)
    server.start()
    assert wait_until(lambda: d.snapshot().health is Health.OK)
    d.submit((mv(9, 50, 50, -850, wait=True),))
    assert wait_until(lambda: d.snapshot().acked_seq == 9)


def test_peer_stops_answering_goes_stale_then_recovers(sim):
    model, server, driver = sim
    d = driver(stale_s=0.1, timeout_s=0.3)
    server.mute = True
    assert wait_until(lambda: d.snapshot().health is not Health.OK)
    seen = set()
    end = time.monotonic() + 0.8
    while time.monotonic() < end:
        seen.add(d.snapshot().health)
        time.sleep(0.01)
    assert Health.OK not in seen and Health.STALE in seen
    assert "timeout" in d.snapshot().last_error
    server.mute = False
    assert wait_until(lambda: d.snapshot().health is Health.OK)


def test_stream_of_moves_does_not_starve_position_polls(sim):
    model, _, driver = sim
    d = driver(poll_hz=100.0)
    stamps = set()
    for i in range(1, 301):  # a scan writing a tracking move every ~1 ms
        d.submit((mv(i, 100 + (i % 50), 0, -850),))
        stamps.add(d.snapshot().t_ns)
        time.sleep(0.001)
    assert wait_until(lambda: d.pending() == 0)
    assert len(stamps) >= 5  # the position kept being refreshed while moves streamed
    assert d.snapshot().health is Health.OK
    st = d.stats()
    # every move was sent in order or refused by name (the queue holds 64), none merged away
    assert st["sent"] + st["refused"] >= 300 and model.moves == st["sent"]
    assert st["refused"] == 0 or "queue full" in d.snapshot().last_error


def test_sim_garbage_knob_is_a_malformed_fault(sim):
    model, server, driver = sim
    d = driver(error_hold_s=10.0)
    server.garbage = b"<zz>"
    assert wait_until(lambda: d.snapshot().last_error.startswith("malformed_reply"))
    server.garbage = None
    assert wait_until(lambda: d.snapshot().health is Health.ERROR)  # held for error_hold_s


def test_emulated_wait_keeps_polling_and_sequencing(sim):
    model, server, driver = sim
    d = driver(wait_on_wire=False)
    d.submit((mv(1, 300, 0, -850, speed_pct=10, wait=True), mv(2, -300, 0, -850, speed_pct=10, wait=True)))
    assert wait_until(lambda: d.snapshot().x > 30)
    s = d.snapshot()
    assert s.acked_seq == 0 and s.moving and s.health is Health.OK  # answered, not done yet
    assert model.moves == 1  # the second move waits for the first to finish
    assert wait_until(lambda: d.snapshot().acked_seq >= 1)
    assert abs(model.pose()[0] - 300) < 1 or model.moves == 2
    # HALT is not stuck behind a waiting move
    assert wait_until(lambda: model.moves == 2 and d.snapshot().x < 250)
    d.submit((RobotCommand(RobotOp.HALT, 3),))
    assert wait_until(lambda: d.snapshot().acked_seq == 3)
    assert wait_until(lambda: not model.moving)
    assert model.pose()[0] > -290  # stopped short of the second target


@pytest.mark.parametrize("garbage,fault", [
    (b"<" + b"\0" * 16384 + b">", "nul_reply"),  # the reference's reply to a request it does not know
    (b"\0" * 16384, "nul_reply"),  # a bare buffer of NULs
    (b"command error", "command_error"),  # the reference's reply to a piece without '>'
])
def test_nul_and_command_error_replies_are_named_and_survived(sim, garbage, fault):
    model, server, driver = sim
    d = driver(error_hold_s=0.2)
    server.garbage = garbage
    assert wait_until(lambda: d.snapshot().last_error.startswith(fault + ":"))
    assert d._thread is not None and d._thread.is_alive()
    server.garbage = None
    assert wait_until(lambda: d.snapshot().health is Health.OK)
    assert d.stats()["connects"] == 1  # the stream stayed in step: no reconnect
    if fault == "command_error":
        assert d.stats()["retries"] >= 1  # the request went once more before it was a fault
    d.submit((mv(1, 50, 0, -850, wait=True),))  # and it still works
    assert wait_until(lambda: d.snapshot().acked_seq == 1) and model.pose()[:3] == (50.0, 0.0, -850.0)


def test_position_sample_time_and_age(sim):
    model, server, driver = sim
    d = driver()
    before = time.monotonic_ns()
    assert wait_until(lambda: d.snapshot().t_ns > before)
    s = d.snapshot()
    assert 0 <= s.age_ns and s.t_ns + s.age_ns <= time.monotonic_ns()
    assert server.stopped_by == ""  # nothing the driver sent stopped the script
