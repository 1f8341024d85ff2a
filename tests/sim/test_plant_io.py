"""The simulated plant in process (``cell run --simio``, ``cell bench scan``): the lockstep plant as
the runtime's plant, on a clock the test drives."""
from __future__ import annotations

from pathlib import Path

import pytest

from cell.config.loader import load_config
from cell.core.image import ConveyorOut, GripperMode, GripperOut, Health, OutputImage, RobotCommand, RobotOp
from cell.sim.plant_io import RealTimePlant

MS = 1_000_000
CFG = load_config(Path(__file__).resolve().parents[2] / "cell.yaml")


def run(plant: RealTimePlant, now: list[int], out: OutputImage, scans: int):  # noqa: ANN201
    inp = plant.read()
    for _ in range(scans):
        plant.write(out)
        now[0] += 2 * MS
        inp = plant.read()
    return inp


@pytest.fixture
def plant():  # noqa: ANN201
    now = [10**9]
    return RealTimePlant(CFG, clock=lambda: now[0]), now


def test_devices_answer_and_follow_the_outputs(plant):
    p, now = plant
    inp = p.read()
    assert all(getattr(inp, n).health is Health.OK for n in ("encoder", "conveyor", "gripper", "vacuum", "robot"))
    assert inp.vision.alive and (inp.robot.x, inp.robot.y, inp.robot.z) == pytest.approx(CFG.robot.home, abs=0.2)
    belt = ConveyorOut(True, True, CFG.belt.speed_pct)
    inp2 = run(p, now, OutputImage(conveyor=belt, valve_on=True), 500)  # 1 s
    assert inp2.conveyor.running and inp2.encoder.count > inp.encoder.count + 300
    assert inp2.vacuum.valve_on and inp2.vacuum.pressure_kpa < -1.0  # cup in free air: a little
    move = RobotCommand(RobotOp.MOVE, 1, 100.0, -50.0, -900.0, 0.0)
    run(p, now, OutputImage(robot=(move,)), 1)
    inp3 = run(p, now, OutputImage(), 500)
    assert (inp3.robot.x, inp3.robot.y, inp3.robot.z) == pytest.approx((100.0, -50.0, -900.0), abs=0.2)
    assert inp3.robot.acked_seq == 1 and not inp3.robot.moving


def test_a_move_outside_the_configured_workspace_never_reaches_the_robot(plant):
    p, now = plant
    below = CFG.robot.workspace.z_min_mm - 1.0  # above the robot server's own floor (-970)
    cmds = (RobotCommand(RobotOp.MOVE, 1, 0.0, 0.0, below, 0.0), RobotCommand(RobotOp.MOVE, 2, 300.0, 300.0, -900.0))
    run(p, now, OutputImage(robot=cmds), 1)
    inp = run(p, now, OutputImage(), 100)
    assert inp.robot.refused == 2 and "refused:" in inp.robot.last_error
    assert [seq for seq, _ in inp.robot.refusals] == [1, 2] and "frame rule" in inp.robot.refusals[1][1]
    assert p.sim.robot.moves == 0 and p.sim.robot.refusals == 0
    assert (inp.robot.x, inp.robot.y, inp.robot.z) == pytest.approx(CFG.robot.home, abs=0.2)


def test_safe_halts_the_robot_closes_the_valve_opens_the_gripper_stops_the_belt(plant):
    p, now = plant
    out = OutputImage(robot=(RobotCommand(RobotOp.MOVE, 1, 300.0, 0.0, -850.0, speed_pct=10.0),),
                      gripper=GripperOut(GripperMode.CLOSE, 0.0, 10.0), valve_on=True,
                      conveyor=ConveyorOut(True, True, CFG.belt.speed_pct))
    run(p, now, out, 1)
    run(p, now, OutputImage(gripper=out.gripper, valve_on=True, conveyor=out.conveyor), 100)
    assert p.sim.robot.moving
    p.safe()
    st = p.sim.plant.state()
    assert not st.valve_on and st.drive_cmd == "stop"
    assert st.gripper_mode == "move" and st.gripper_target_mm == CFG.tools.max_opening_mm
    for _ in range(250):  # the halt decelerates: short of the target, standing
        now[0] += 2 * MS
        inp = p.read()
    assert not inp.robot.moving and inp.robot.x < 290.0 and not inp.conveyor.running


def test_service_in_the_slack_applies_the_outputs_and_senses_the_next_image(plant):
    p, now = plant
    p.read()
    t0 = now[0]
    p.write(OutputImage(robot=(RobotCommand(RobotOp.MOVE, 1, 100.0, 0.0, -850.0),)))
    p.write(OutputImage(robot=(RobotCommand(RobotOp.MOVE, 2, 0.0, 100.0, -850.0),)))  # no service between
    assert p.sim.robot.moves == 0  # written, not applied: the plant's work is the service's
    now[0] += 1 * MS
    p.service()
    assert len(p.images.link._cq) + (p.images.link._inflight is not None) == 2  # both handed to the link
    for _ in range(30):  # each request holds the one connection for the server's reply delay
        now[0] += 1 * MS
        p.service()
    assert p.sim.robot.moves == 2  # both scans' requests, in order
    inp = p.read()  # what the service sensed, not sensed again
    assert inp.encoder.t_ns == t0 + 31 * MS and inp.robot.acked_seq == 2
    now[0] += 1 * MS
    assert p.read().encoder.t_ns == t0 + 32 * MS  # no service since: the read does it
