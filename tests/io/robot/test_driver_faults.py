"""The driver against scripted peers: malformed replies, error replies, and the workspace guard."""
import math
from pathlib import Path

from hypothesis import HealthCheck, given, settings, strategies as st
import pytest

from cell.core.image import Health, RobotCommand, RobotOp
from cell.io import robot_protocol as rp
from cell.io.robot import RobotDriver
from cell.config.loader import load_config
from cell.kin.fromconfig import workspace_from

from .conftest import FakeRobotServer, wait_until

WS = workspace_from(load_config(Path(__file__).resolve().parents[3] / "cell.yaml").robot)  # the configured one


def driver_for(srv, **kw):
    kw.setdefault("poll_hz", 200.0)
    kw.setdefault("timeout_s", 0.3)
    kw.setdefault("backoff_max_s", 0.1)
    d = RobotDriver("127.0.0.1", srv.port, WS, **kw)
    d.start()
    return d


@pytest.mark.parametrize("garbage", [
    b"<ok|Position: 1 2>", b"hello", b"<okay|>", b"<ok|Position: a b c d e f>", b"\xff\xfe<ok|>",
])
def test_malformed_position_reply_is_named_fault(fake_server, garbage):
    def responder(req):
        return garbage if req == "R:p" else FakeRobotServer.default(req)

    srv = fake_server(responder)
    d = driver_for(srv, error_hold_s=10.0)
    try:
        assert wait_until(lambda: d.snapshot().errors >= 1)
        s = d.snapshot()
        assert s.last_error.startswith("malformed_reply:")
        assert s.health in (Health.ERROR, Health.OFFLINE)
        assert d.stats()["connects"] >= 1
    finally:
        d.stop()


def test_error_and_command_error_replies(fake_server):
    def responder(req):
        if req.startswith("MA:"):
            return b"<command error>" if "x1," in req else b"<error|>"
        return FakeRobotServer.default(req)

    srv = fake_server(responder)
    d = driver_for(srv)
    try:
        assert wait_until(lambda: d.snapshot().health is Health.OK)
        d.submit((RobotCommand(RobotOp.MOVE, 1, x=1, z=-800),))
        assert wait_until(lambda: d.snapshot().errors == 1)
        assert "command error" in d.snapshot().last_error
        d.submit((RobotCommand(RobotOp.MOVE, 2, x=2, z=-800),))
        assert wait_until(lambda: d.snapshot().errors == 2)
        s = d.snapshot()
        assert s.last_error.startswith("error_reply:") and s.acked_seq == 2
        assert s.health is Health.ERROR
    finally:
        d.stop()


def test_no_server_is_offline():
    import socket
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    d = RobotDriver("127.0.0.1", port, WS, backoff_max_s=0.05)
    d.start()
    try:
        assert wait_until(lambda: d.snapshot().last_error.startswith("connect_failed"))
        assert d.snapshot().health is Health.OFFLINE
        d.submit((RobotCommand(RobotOp.MOVE, 1, z=-800),))  # queued, never raises
    finally:
        d.stop()


def _wire_targets(reqs):
    out = []
    for r in reqs:
        assert not r.startswith("MI:"), r  # MI is converted to a checked MA
        if r.startswith("MA:"):
            kv = {p[0]: float(p[1:]) for p in r[3:].split(",")}
            out.append((kv["x"], kv["y"], kv["z"], kv["r"]))
    return out


nums = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1200, 1200),
    st.sampled_from([0.0, -960.0, -960.0001, WS.z_floor, WS.z_floor - 1e-4, WS.z_ceiling, WS.z_ceiling + 1e-4,
                     396.0, 565.0, -700.0, 1e308, -1e308, 360.0, 360.0001]),
)
# callers that ignore the type hints too: None, strings, bools, ints too big for a float
weird = st.one_of(st.none(), st.text(max_size=5), st.booleans(), st.integers(-10**400, 10**400))
anyv = st.one_of(nums, nums, nums, weird)
pct = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), weird)
cmd = st.builds(
    lambda op, seq, x, y, z, r, w, f, sc: RobotCommand(op, seq, x=x, y=y, z=z, r=r, wait=w,
                                                       speed_pct=f, scurve=sc),
    st.sampled_from([RobotOp.MOVE, RobotOp.MOVE, RobotOp.MOVE_REL, RobotOp.HALT, RobotOp.POWER]),
    st.integers(0, 10**6), anyv, anyv, st.one_of(anyv, st.floats(-1000, -650)), anyv, st.booleans(),
    st.one_of(st.just(100.0), pct), st.one_of(st.just(0), st.integers(-5, 20)),
)


@pytest.fixture(scope="module")
def guarded():
    srv = FakeRobotServer()
    d = RobotDriver("127.0.0.1", srv.port, WS, poll_hz=200.0, timeout_s=0.5)
    d.start()
    assert wait_until(lambda: d.snapshot().health is Health.OK)
    yield srv, d
    d.stop()
    srv.close()


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(cmd, min_size=1, max_size=6))
def test_no_out_of_workspace_move_reaches_the_socket(guarded, cmds):
    srv, d = guarded
    d.submit(tuple(cmds))
    assert wait_until(lambda: d.pending() == 0, timeout=10)
    for t in _wire_targets(srv.recorded()):
        assert all(math.isfinite(v) for v in t)
        assert WS.check(*t) is None, t
    for req in srv.recorded():  # none of the forms that stop the reference script
        assert rp.check_request(f"<{req}>") is None, req
    assert d._thread is not None and d._thread.is_alive()  # nothing the caller sent killed it


def test_guard_lets_valid_moves_through(guarded):
    srv, d = guarded
    before = len(_wire_targets(srv.recorded()))
    d.submit((RobotCommand(RobotOp.MOVE, 1, x=100, y=-50, z=-900, r=10),))
    assert wait_until(lambda: d.pending() == 0)
    wire = _wire_targets(srv.recorded())
    assert len(wire) == before + 1 and wire[-1] == (100.0, -50.0, -900.0, 10.0)


def test_queue_rules_without_a_robot():
    d = RobotDriver("127.0.0.1", 9, WS)  # never started: submit only queues
    M = lambda seq, **kw: RobotCommand(RobotOp.MOVE, seq, z=-800, **kw)  # noqa: E731
    d.submit((M(1), M(2), M(3, wait=True), M(4), M(5)))
    assert [c.seq for c in d._queue] == [1, 2, 3, 4, 5]  # the robot runs moves in order: none merged
    d.submit((RobotCommand(RobotOp.POWER, 6), M(7), RobotCommand(RobotOp.HALT, 8), M(9)))
    assert [c.seq for c in d._queue] == [8, 6, 9]  # HALT first, queued moves dropped, POWER kept
    d.submit((RobotCommand(RobotOp.HALT, 10),))
    assert [c.seq for c in d._queue] == [8, 10, 6]
    assert d.pending() == 3 and d.stats()["dropped"] == 7
    for i in range(200):
        d.submit((RobotCommand(RobotOp.CONTROLLER, 100 + i), M(1000 + i, wait=True)))
    ops = [c.op for c in d._queue]
    assert ops.count(RobotOp.CONTROLLER) == 200 and RobotOp.HALT in ops  # never shed
    assert ops.count(RobotOp.MOVE) == 64  # a full queue refuses the newest moves, by name
    s = d.snapshot()
    assert s.refused == 200 - 64 and "queue full" in s.last_error
    assert [seq for seq, _ in s.refusals] == list(range(1200 - 16, 1200))  # the latest, by seq
    assert [c.seq for c in d._queue if c.op is RobotOp.MOVE] == list(range(1000, 1064))
