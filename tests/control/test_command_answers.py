"""Every operator command gets one answer from step naming its seq: ``command.accepted`` (what it
did) or ``<what>.refused`` (why not); a jog move is answered once the robot driver has sent it
(acked_seq) or named it among the moves that will not run (RobotIn.refusals)."""
from __future__ import annotations

from dataclasses import replace

from cell.control.controller import JOG_ANSWER_NS
from cell.core.image import Command, CommandKind, Event, JogAction, JogRequest, OutputImage

from .conftest import MS, healthy, make

K = CommandKind


def answers(out: OutputImage) -> list[tuple[int, bool, str]]:
    """(seq, accepted, text) of each answer in the scan's events."""
    def one(e: Event) -> tuple[int, bool, str] | None:
        f = e.as_dict()
        if e.name == "command.accepted":
            return int(f["seq"]), True, str(f["detail"])
        if e.name.endswith(".refused"):
            return int(f["seq"]), False, str(f["reason"])
        return None
    return [a for a in map(one, out.events) if a is not None]


def scan(ctl, t: int, *cmds: Command, **kw: object) -> OutputImage:  # noqa: ANN001
    return ctl.step(healthy(t, commands=cmds, **kw), t)


def test_state_commands_each_answered_once(cfg) -> None:
    ctl, _ = make(cfg)
    out = scan(ctl, MS, Command(K.RESET, "", 1), Command(K.STOP, "", 2), Command(K.START, "", 3),
               Command(K.START, "", 4), Command(K.STOP, "", 5))
    assert answers(out) == [
        (1, False, "the cell is not in fault (idle); nothing to reset"),
        (2, True, "the cell is not running (idle); nothing to stop"),
        (3, True, "the cell is running"),
        (4, False, "the cell is already running"),
        (5, True, "the cell is idle"),
    ]


def test_start_refused_in_fault_names_the_fault(cfg) -> None:
    ctl, _ = make(cfg)
    estop = replace(healthy().safety, estop=True)
    scan(ctl, MS, safety=estop)
    out = scan(ctl, 2 * MS, Command(K.START, "", 7), Command(K.RESET, "", 8), safety=estop)
    assert answers(out) == [
        (7, False, "the cell is in fault (estop: emergency stop pressed); clear the cause, then `cell reset`"),
        (8, False, "the fault's cause is still present (estop: emergency stop pressed)"),
    ]
    assert answers(scan(ctl, 3 * MS, Command(K.RESET, "", 9))) == [(9, True, "fault cleared: the cell is idle")]


def test_start_without_calibration_faults_and_says_so(cfg) -> None:
    ctl, _ = make(cfg, calibrated=False)
    out = scan(ctl, MS, Command(K.START, "", 3))
    assert answers(out) == [(3, False, "no valid calibration file; the cell is in fault now")]
    assert ctl.cell.state == "fault"


def test_a_jog_move_is_answered_when_the_driver_sends_it(cfg) -> None:
    ctl, _ = make(cfg)
    out = scan(ctl, MS, Command(K.JOG, "", 4, JogRequest(JogAction.MOVE, axis="x", delta=5.0)),
               Command(K.JOG, "", 5, JogRequest(JogAction.VALVE, value="on")))
    (mv,) = out.robot
    assert answers(out) == [(5, True, "valve on")]  # the move waits for the driver
    robot = healthy().robot
    assert answers(scan(ctl, 2 * MS, robot=replace(robot, acked_seq=mv.seq - 1))) == []
    out = scan(ctl, 3 * MS, robot=replace(robot, acked_seq=mv.seq))
    assert answers(out) == [(4, True, "the robot took the move")]
    assert answers(scan(ctl, 4 * MS, robot=replace(robot, acked_seq=mv.seq))) == []  # once


def test_a_jog_move_the_driver_refuses_is_refused(cfg) -> None:
    ctl, _ = make(cfg)
    out = scan(ctl, MS, Command(K.JOG, "", 4, JogRequest(JogAction.MOVE, axis="x", delta=5.0)),
               Command(K.HOME, "", 5))
    first, home = out.robot
    why = f"refused: seq {first.seq} MA: frame rule"
    # the later move's ack comes with it: the refusal list, not acked_seq, decides the first
    robot = replace(healthy().robot, acked_seq=home.seq, refusals=((first.seq - 9, "older"), (first.seq, why)))
    assert answers(scan(ctl, 2 * MS, robot=robot)) == [(4, False, f"robot refused the move: {why}"),
                                                       (5, True, "the robot took the move")]


def test_a_jog_move_never_answered_is_refused_at_its_deadline(cfg) -> None:
    ctl, _ = make(cfg)
    scan(ctl, MS, Command(K.JOG, "", 4, JogRequest(JogAction.MOVE, axis="z", delta=-5.0)))
    assert answers(scan(ctl, MS + JOG_ANSWER_NS)) == []
    assert answers(scan(ctl, MS + JOG_ANSWER_NS + 1)) == [
        (4, False, "the robot driver did not answer the move within 2 s (robot ok)")]
    assert ctl.pending_jogs == []


def test_a_halt_ends_the_jogs_waiting(cfg) -> None:
    ctl, _ = make(cfg)
    scan(ctl, MS, Command(K.JOG, "", 4, JogRequest(JogAction.MOVE, axis="z", delta=-5.0)))
    out = scan(ctl, 2 * MS, safety=replace(healthy().safety, estop=True))
    assert answers(out) == [(4, False, "halted (fault: estop) before the robot driver answered")]


def test_calibration_actions_answered(cfg) -> None:
    ctl, _ = make(cfg)
    out = scan(ctl, MS, *(Command(K.CALIBRATE, a, i) for i, a in enumerate(
        ("next", "begin", "capture", "touch:1", "next", "touch:9", "touch:2", "next", "abort", "abort"), 1)))
    assert answers(out) == [
        (1, False, "not calibrating: send 'begin' first"),
        (2, True, "calibration step 1"),
        (3, True, "photo 1 captured"),
        (4, False, "unknown calibration action 'touch:1' in calibrate_1"),
        (5, True, "calibration step 2"),
        (6, False, "touch number must be 1..4, got 'touch:9'"),
        (7, True, "marker 2 touched"),
        (8, False, "touch markers [1, 3, 4] first"),
        (9, True, "calibration aborted; the cell is idle"),
        (10, False, "not calibrating: send 'begin' first"),
    ]
