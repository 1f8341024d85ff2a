"""Several robots along one belt in one step: each its own pick machine, its own fault."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import pytest

from cell.config.robots import replicate
from cell.control.controller import Controller
from cell.core.image import CommandKind as K
from cell.core.image import Health, InputImage, RobotOp, SafetyIn, StationIn
from cell.fsm.cell_machine import CellState

from .conftest import FakePlanner, cmd, healthy, names
from .test_pick_machine import job


@dataclass
class FakeLinePlanner(FakePlanner):
    """The first robot's jobs here, the others' from ``more``; ``give_up`` calls recorded."""

    more: list[FakePlanner] = field(default_factory=list)
    gave_up: list[int] = field(default_factory=list)

    def robot(self, k: int) -> FakePlanner:
        return self.more[k - 1]


@dataclass
class GivingUp(FakePlanner):
    given_up: list[str] = field(default_factory=list)

    def give_up(self, now_ns: int, why: str) -> None:
        self.given_up.append(why)


def line(cfg, degraded: bool = True, n: int = 2):  # noqa: ANN001
    lcfg = replicate(cfg, n, degraded=degraded)
    planner = FakeLinePlanner(more=[GivingUp() for _ in range(n - 1)])
    return Controller(lcfg, planner, calibrated=True), planner


def line_inputs(t: int, n: int = 2, estop: tuple[bool, ...] = (), **kw: object) -> InputImage:
    base = healthy(t)
    stations = tuple(StationIn(base.robot, base.gripper, base.vacuum,
                               SafetyIn(bool(estop[k]) if k < len(estop) else False, True, t, Health.OK))
                     for k in range(1, n))
    first = SafetyIn(bool(estop[0]) if estop else False, True, t, Health.OK)
    return replace(base, safety=first, stations=stations, **kw)


def test_each_robot_gets_its_own_job_and_its_commands_go_to_it(cfg) -> None:
    ctl, planner = line(cfg)
    planner.jobs = [job(target_id=1)]
    planner.more[0].jobs = [job(target_id=2)]
    out = ctl.step(line_inputs(0, commands=(cmd(K.START),)), 0)  # started, and each robot took its job
    assert ctl.cell.current is CellState.RUN
    starts = [e.as_dict() for e in out.events if e.name == "pick.start"]
    assert [(s["target"], s["robot"]) for s in starts] == [(1, "r1"), (2, "r2")]
    assert ctl.stations[0].pick.busy and ctl.stations[1].pick.busy
    assert out.robot and out.stations and out.stations[0].robot  # each robot's moves in its own place
    assert all(c.seq >= 1 for c in out.stations[0].robot)


def test_a_robot_whose_zone_estop_is_pressed_stops_alone_when_the_line_may_run_degraded(cfg) -> None:
    ctl, planner = line(cfg)
    planner.more[0].jobs = [job(target_id=2)]
    ctl.step(line_inputs(0, commands=(cmd(K.START),)), 0)
    ctl.step(line_inputs(2_000_000), 2_000_000)
    assert ctl.stations[1].pick.busy
    out = ctl.step(line_inputs(4_000_000, estop=(False, True)), 4_000_000)
    assert ctl.cell.current is CellState.RUN  # the line sorts on
    stopped = [e.as_dict() for e in out.events if e.name == "robot.stopped"]
    assert stopped and stopped[0]["robot"] == "r2" and stopped[0]["reason"] == "estop"
    assert stopped[0]["running"] == ("r1",)
    assert [c.op for c in out.stations[0].robot] == [RobotOp.HALT] and not any(c.op is RobotOp.HALT for c in out.robot)
    assert not ctl.stations[1].pick.busy and planner.more[0].outcomes  # its pick ended, with an outcome
    assert planner.more[0].given_up  # and its target went back to the others
    # the first robot still takes work; the stopped one takes none
    planner.jobs = [job(target_id=3)]
    planner.more[0].jobs = [job(target_id=4)]
    out = ctl.step(line_inputs(6_000_000, estop=(False, True)), 6_000_000)
    assert [e.as_dict()["robot"] for e in out.events if e.name == "pick.start"] == ["r1"]
    # a reset while the e-stop is still pressed is refused and says why
    out = ctl.step(line_inputs(8_000_000, estop=(False, True), commands=(cmd(K.RESET),)), 8_000_000)
    assert "reset.refused" in names(out) and ctl.stations[1].fault is not None
    out = ctl.step(line_inputs(10_000_000, commands=(cmd(K.RESET),)), 10_000_000)
    assert "robot.back" in names(out) and ctl.stations[1].fault is None
    assert ctl.cell.current is CellState.RUN


def test_without_degraded_running_one_robots_estop_stops_the_line(cfg) -> None:
    ctl, _ = line(cfg, degraded=False)
    ctl.step(line_inputs(0, commands=(cmd(K.START),)), 0)
    out = ctl.step(line_inputs(2_000_000, estop=(False, True)), 2_000_000)
    assert ctl.cell.current is CellState.FAULT
    f = [e.as_dict() for e in out.events if e.name == "fault.enter"][0]
    assert f["reason"] == "estop" and f["detail"].startswith("r2:")
    # every robot is halted
    assert any(c.op is RobotOp.HALT for c in out.robot) and any(c.op is RobotOp.HALT for c in out.stations[0].robot)


def test_a_robot_that_goes_stale_stops_alone_and_the_line_faults_when_every_robot_has(cfg) -> None:
    ctl, _ = line(cfg)
    ctl.step(line_inputs(0, commands=(cmd(K.START),)), 0)
    inp = line_inputs(2_000_000)
    lost = replace(inp.robot, health=Health.STALE)
    out = ctl.step(replace(inp, robot=lost), 2_000_000)
    assert ctl.cell.current is CellState.RUN and ctl.stations[0].fault is not None
    assert [e.as_dict()["reason"] for e in out.events if e.name == "robot.stopped"] == ["device_lost"]
    st = replace(inp.stations[0], robot=replace(inp.stations[0].robot, health=Health.OFFLINE))
    out = ctl.step(replace(inp, robot=lost, stations=(st,)), 4_000_000)
    assert ctl.cell.current is CellState.FAULT
    assert "every robot has stopped" in [e.as_dict() for e in out.events if e.name == "fault.enter"][0]["detail"]


def test_a_line_needs_a_planner_for_every_robot(cfg) -> None:
    with pytest.raises(ValueError, match="2 robots along the line"):
        Controller(replicate(cfg, 2), FakePlanner(), calibrated=True)


def _at(inp: InputImage, k: int, x: float, y: float, z: float, count: float) -> InputImage:
    """Robot k (0 = the first) stands at (x, y, z); the encoder reads count."""
    enc = replace(inp.encoder, count=count)
    if k == 0:
        return replace(inp, robot=replace(inp.robot, x=x, y=y, z=z), encoder=enc)
    st = list(inp.stations)
    st[k - 1] = replace(st[k - 1], robot=replace(st[k - 1].robot, x=x, y=y, z=z))
    return replace(inp, stations=tuple(st), encoder=enc)


def test_calibration_steps_2_and_3_are_done_by_each_robot_in_turn(cfg) -> None:
    from cell.core.image import Command, CommandKind

    ctl, _ = line(cfg)
    t = [0]

    def send(arg: str, k: int = 0, xyz=(0.0, 0.0, -960.0), count: float = 0.0):  # noqa: ANN001, ANN202
        t[0] += 2_000_000
        inp = _at(line_inputs(t[0], commands=(Command(CommandKind.CALIBRATE, arg),)), k, *xyz, count)
        return ctl.step(inp, t[0])

    send("begin")
    send("capture", count=100.0)
    send("next", count=100.0)  # E0
    for n in (1, 2, 3, 4):
        send(f"touch:{n}", 0, (10.0 * n, 0.0, -960.0), 4000.0)
    send("next", 0, count=4000.0)
    send("touch:1", 0, (10.0, -700.0, -960.0), 8000.0)
    out = send("next", 0, count=8000.0)
    assert ctl.cell.current is CellState.CALIBRATE_2  # robot 2's turn: back to step 2
    step = [e.as_dict() for e in out.events if e.name == "calib.step"]
    assert step == [{"step": 2, "who": "r2"}]
    for n in (1, 2, 3, 4):
        out = send(f"touch:{n}", 1, (100.0 * n, 5.0, -955.0), 12000.0)
        touch = [e.as_dict() for e in out.events if e.name == "calib.touch"][0]
        assert touch["who"] == "r2" and touch["robot"] == (100.0 * n, 5.0, -955.0)  # robot 2's position
    send("next", 1, count=12000.0)
    send("touch:1", 1, (100.0, -690.0, -955.0), 16000.0)
    out = send("next", 1, count=16000.0)
    assert ctl.cell.current is CellState.IDLE
    (done,) = [e.as_dict() for e in out.events if e.name == "calib.touches"]
    assert done["e0"] == 100.0 and done["e1"] == 4000.0 and done["upstream"][0] == (10.0, 0.0, -960.0)
    r1, r2 = (dict(r) for r in done["robots"])
    assert (r1["name"], r1["e1"], r1["e2"]) == ("r1", 4000.0, 8000.0)
    assert (r2["name"], r2["e1"], r2["e2"]) == ("r2", 12000.0, 16000.0)
    assert r2["upstream"][3] == (400.0, 5.0, -955.0) and r2["downstream"] == ((100.0, -690.0, -955.0),)


def test_jogging_the_second_robot_moves_it_alone(cfg) -> None:
    from cell.core.image import Command, CommandKind, JogAction, JogRequest

    ctl, _ = line(cfg)
    jog = Command(CommandKind.JOG, seq=7, jog=JogRequest(JogAction.MOVE, axis="z", delta=-5.0, robot=1))
    out = ctl.step(line_inputs(0, commands=(jog,)), 0)
    assert not out.robot
    (move,) = out.stations[0].robot
    assert move.op is RobotOp.MOVE and move.z == pytest.approx(-795.0) and move.seq == 1
    inp = line_inputs(2_000_000)
    acked = replace(inp.stations[0], robot=replace(inp.stations[0].robot, acked_seq=1))
    out = ctl.step(replace(inp, stations=(acked,)), 2_000_000)
    assert [e.as_dict()["seq"] for e in out.events if e.name == "command.accepted"] == [7]
    grip = Command(CommandKind.JOG, seq=8, jog=JogRequest(JogAction.GRIPPER, value="close", robot=1))
    out = ctl.step(line_inputs(4_000_000, commands=(grip,)), 4_000_000)
    assert out.stations[0].gripper.mode.value == "close" and out.gripper.mode.value != "close"
    bad = Command(CommandKind.JOG, seq=9, jog=JogRequest(JogAction.MOVE, axis="x", delta=1.0, robot=5))
    out = ctl.step(line_inputs(6_000_000, commands=(bad,)), 6_000_000)
    assert "there is no robot 6" in [e.as_dict() for e in out.events if e.name == "jog.refused"][0]["reason"]


def test_a_line_of_robots_sorting_in_lockstep_replays_identically(cfg, tmp_path) -> None:  # noqa: ANN001
    """Two robots on the simulated dense belt for 28 s, every scan recorded; a fresh controller
    stepped through the recorded inputs gives the same outputs, scan for scan."""
    from cell.bench.lockstep import LockstepCell
    from cell.bench.simcalib import run_sim_calibration
    from cell.engine.record import Recorder, read_recording, replay
    from cell.sim.scenario import load_scenario
    from cell.track.planner import TrackingPlanner

    lcfg = replicate(cfg, 2)
    sc = load_scenario("dense")
    cal = run_sim_calibration(sc, 101, robot_offsets=(0.0, 1200.0))
    cell = LockstepCell(lcfg, sc, cal.calib)
    rec = Recorder(tmp_path / "line.rec", {"config": cell.cfg, "calibration": cal.calib, "synthetic": False})
    step = cell.ctl.step

    def recording(inp: InputImage, now: int):  # noqa: ANN202
        out = step(inp, now)
        rec.add(now, inp, out)
        return out

    cell.ctl.step = recording  # type: ignore[method-assign]
    cell.run(28.0)
    rec.close()
    assert cell.ctl.stations[1].picks_ok > 0  # the second robot sorted too
    fresh = Controller(cell.cfg, TrackingPlanner(cell.cfg, cal.calib, deferred=True), calibrated=True)
    got = replay(read_recording(tmp_path / "line.rec"), fresh.step)
    assert got.first_difference is None and got.scans == cell.scans
