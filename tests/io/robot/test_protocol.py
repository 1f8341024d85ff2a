from hypothesis import given, strategies as st
import pytest

from cell.core.image import RobotCommand, RobotOp
from cell.io import robot_protocol as rp


def test_format_move_matches_reference_example():
    # straight unless asked otherwise: the reference server's default (ace.cs Straight=true), which
    # its client never changes
    c = RobotCommand(RobotOp.MOVE, 1, x=10.5, y=-3, z=-900, r=0, speed_pct=100, wait=True)
    assert rp.format_request(c) == "<MA:x10.5,y-3,z-900,r0,f100,a100,d100,s0,l1,w1>"
    c = RobotCommand(RobotOp.MOVE, 1, x=10.5, y=-3, z=-900, r=0, speed_pct=100, straight=False)
    assert rp.format_request(c) == "<MA:x10.5,y-3,z-900,r0,f100,a100,d100,s0,l0,w0>"


def test_format_other_commands():
    assert rp.format_request(RobotCommand(RobotOp.HALT, 1)) == "<HALT:0>"
    assert rp.format_request(RobotCommand(RobotOp.POWER, 1, on=False)) == "<POWER:0>"
    assert rp.format_request(RobotCommand(RobotOp.CONTROLLER, 1, on=True)) == "<CONTROLLER:1>"
    mi = RobotCommand(RobotOp.MOVE_REL, 2, x=-0.00001, z=5, speed_pct=0.2, scurve=12, straight=True)
    assert rp.format_request(mi) == "<MI:x0,y0,z5,r0,f1,a100,d100,s8,l1,w0>"


def test_format_rejects_non_finite():
    with pytest.raises(ValueError):
        rp.format_request(RobotCommand(RobotOp.MOVE, 1, x=float("nan")))


@pytest.mark.parametrize("frame,ok,msg", [
    ("<ok|>", True, ""), ("<error|>", False, ""), ("<ok|Position: 1 2 3 4 5 6>", True, "Position: 1 2 3 4 5 6"),
    ("<command error>", False, "command error"),
])
def test_parse_reply(frame, ok, msg):
    r = rp.parse_reply(frame)
    assert isinstance(r, rp.Reply) and r.ok is ok and r.message == msg


@pytest.mark.parametrize("frame", ["<>", "<okay|>", "<ok>", "ok|", "<OK|>", "<fine|x>"])
def test_parse_reply_malformed(frame):
    assert isinstance(rp.parse_reply(frame), rp.Malformed)


def test_position_and_info():
    # the reference reads "x y z yaw pitch roll" with the tool down: r is the last field
    p = rp.parse_position(rp.Reply(True, "Position: 1.5 -2 -790.25 0 180 30"))
    assert p == rp.Position(1.5, -2.0, -790.25, 0.0, 180.0, 30.0) and p.r == 30.0
    real = rp.parse_position(rp.Reply(True, "Position: -121.079 364.487 -931.753 0.0 180.0 0.001"))
    assert isinstance(real, rp.Position) and (real.x, real.z, real.r) == (-121.079, -931.753, 0.001)
    assert rp.parse_position(rp.Reply(True, "Position: 0 0 -800 10 180 30")).r == 20.0  # roll - yaw
    for bad in ["Position: 1 2 3", "Pos: 1 2 3 4 5 6", "Position: 1 2 x 4 5 6", "Position: nan 2 3 4 5 6",
                "Position: 1.5 -2 -790.25 30 0 0"]:  # the last: our old simulator's form, not tool-down
        assert isinstance(rp.parse_position(rp.Reply(True, bad)), rp.Malformed)
    assert isinstance(rp.parse_position(rp.Reply(False, "")), rp.Malformed)
    info = rp.parse_info(rp.Reply(True, ",Controller: True,Robot Number: 1,Enable Status: True,Power: False"))
    assert isinstance(info, rp.RobotInfo)
    assert info.power is False and info.controller is True and ("Robot Number", "1") in info.fields
    assert isinstance(rp.parse_info(rp.Reply(True, ",Power True")), rp.Malformed)


def test_frame_reader_splits_and_flags_garbage():
    fr = rp.FrameReader()
    assert fr.feed(b"<ok|>\r\n<er") == ["<ok|>"]
    assert fr.feed(b"ror|>") == ["<error|>"]
    out = fr.feed(b"junk<ok|>")
    assert len(out) == 1 and isinstance(out[0], rp.Malformed)
    assert isinstance(fr.feed(b"<" + b"a" * 2000)[0], rp.Malformed)
    assert isinstance(fr.feed(b"<ok|\xff>")[0], rp.Malformed)


def test_nul_reply_and_bare_command_error():
    fr = rp.FrameReader()
    frame = b"<" + b"\0" * 16384 + b">"  # what the reference sends for an unknown command
    out = []
    for i in range(0, len(frame), 1000):  # in pieces, as TCP delivers it
        out += fr.feed(frame[i:i + 1000])
    assert out == [rp.NUL_FRAME]
    r = rp.parse_reply(out[0])
    assert isinstance(r, rp.Reply) and not r.ok and r.kind == rp.KIND_NUL and r.fault == rp.FAULT_NUL_REPLY
    assert fr.feed(b"<ok|>") == ["<ok|>"]  # still in step afterwards
    assert fr.feed(b"\0" * 16384) == [rp.NUL_FRAME]  # a bare buffer of NULs is one reply too
    assert fr.feed(b"\0" * 100 + b"<ok|>") == ["<ok|>"]  # a few stray NULs are noise
    # the reference answers an unframed piece with "command error", without <>
    assert fr.feed(b"comm") == [] and fr.feed(b"and error") == ["command error"]
    r = rp.parse_reply("command error")
    assert r.kind == rp.KIND_COMMAND_ERROR and r.fault == rp.FAULT_COMMAND_ERROR
    assert fr.feed(b"command error<ok|>") == ["command error", "<ok|>"]


@pytest.mark.parametrize("req", [
    "<R:p>", "<R:i>", "<HALT:0>", "<POWER:1>", "<POWER:0>", "<CONTROLLER:1>",
    "<MA:x10.5,y-3,z-900,r0,f100,a100,d100,s0,l0,w0>", "<MI:z10>", "<MA:f50>",
])
def test_check_request_admits_what_the_driver_formats(req):
    assert rp.check_request(req) is None


@pytest.mark.parametrize("req", [
    "<HALT>", "<MA:>", "<R:>", "<MA:x10,lTrue>", "<MA:,x10>", "<MA:x>", "<MA:x1e5>", "<R:e>", "<ma:x1>",
    "<MA:x1,f0>", "<MA:x1,f101>", "<MA:x1,s9>", "<MA:x1,w2>", "<MA:x1,l0.5>", "<MA:x1,q3>", "<R:p>\r\n",
    "<POWER:true>", "<POWER:2>", "R:p", "<MA:x1><R:p>", "<MA:xnan>", "<HALT:0",
])
def test_check_request_refuses_what_would_stop_or_confuse_the_server(req):
    assert rp.check_request(req) is not None


@given(st.builds(RobotCommand, st.sampled_from(list(RobotOp)), st.integers(0, 10),
                 x=st.floats(-2000, 2000), y=st.floats(-2000, 2000), z=st.floats(-2000, 2000),
                 r=st.floats(-720, 720), speed_pct=st.floats(-1e9, 1e9), accel_pct=st.floats(allow_nan=True),
                 decel_pct=st.integers(-10**9, 10**9), scurve=st.integers(-50, 50),
                 straight=st.booleans(), wait=st.booleans(), on=st.booleans()))
def test_every_formatted_request_is_admitted(cmd):
    assert rp.check_request(rp.format_request(cmd)) is None


@given(st.binary(max_size=300))
def test_frame_reader_and_parsers_never_raise(data):
    fr = rp.FrameReader()
    for f in fr.feed(data) + fr.feed(data):
        if isinstance(f, str):
            r = rp.parse_reply(f)
            if isinstance(r, rp.Reply):
                rp.parse_position(r)
                rp.parse_info(r)


@given(st.text(max_size=200))
def test_parse_reply_never_raises(text):
    r = rp.parse_reply(text)
    assert isinstance(r, (rp.Reply, rp.Malformed))
