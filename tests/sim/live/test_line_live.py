"""A line of two robots, live: each robot's server and tool peers, driven by the cell's driver plant."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from cell.config.loader import load_config
from cell.config.robots import replicate
from cell.core.image import GripperMode, GripperOut, Health, OutputImage, RobotCommand, RobotOp, StationOut
from cell.engine.live import DriverPlant
from cell.sim.live import LiveOptions, LiveSim

from .conftest import wait_until

CFG = load_config(Path(__file__).resolve().parents[3] / "cell.yaml")


def _host_port(text: str) -> tuple[str, int]:
    h, p = text.rsplit(":", 1)
    return h, int(p)


def test_each_robot_of_a_line_has_its_server_and_tool_devices_and_only_its_commands_move_it() -> None:
    cfg = replicate(CFG, 2)
    live = LiveSim("paper-clean", LiveOptions(robot_port=0, modbus_port=0, rtu=False, frames=("127.0.0.1", 0)),
                   render=False, robot_offsets=(0.0, 1200.0))
    addr = live.start()
    plant = None
    try:
        assert len(addr.more_robots) == 1
        plant = DriverPlant(cfg, modbus_tcp=live.modbus.tcp_address, robot_addr=_host_port(addr.robot),
                            more_robot_addrs=tuple(_host_port(a) for a in addr.more_robots))
        assert wait_until(plant.connected, timeout=10.0)
        assert wait_until(lambda: plant.read().stations[0].safety.health is Health.OK)
        inp = plant.read()
        (st,) = inp.stations
        assert st.robot.health is st.gripper.health is st.vacuum.health is Health.OK
        assert st.safety.health is Health.OK and not st.safety.estop  # its zone's safety inputs
        first = (inp.robot.x, inp.robot.y, inp.robot.z)
        x, y, z = st.robot.x, st.robot.y, st.robot.z - 40.0
        plant.write(replace(OutputImage(), stations=(StationOut(
            (RobotCommand(RobotOp.MOVE, 1, x, y, z, 0.0),), GripperOut(GripperMode.OPEN, 60.0, 0.0), True),)))
        assert wait_until(lambda: plant.read().stations[0].robot.acked_seq >= 1, timeout=5.0)
        assert wait_until(lambda: abs(plant.read().stations[0].robot.z - z) < 1.0, timeout=5.0)
        assert wait_until(lambda: abs(plant.read().stations[0].gripper.position_mm - 60.0) < 1.0, timeout=5.0)
        assert wait_until(lambda: plant.read().stations[0].vacuum.valve_on, timeout=5.0)
        now = plant.read()
        # the first robot and its tool never moved: each command reached its own robot only
        assert max(abs(a - b) for a, b in zip((now.robot.x, now.robot.y, now.robot.z), first)) < 0.5  # its noise
        assert not now.vacuum.valve_on
        assert abs(live.lp.robots[1].pose()[2] - z) < 1.0 and abs(live.lp.robots[0].pose()[2] - first[2]) < 1.0
    finally:
        if plant is not None:
            plant.safe()
            plant.close()
        live.stop()
