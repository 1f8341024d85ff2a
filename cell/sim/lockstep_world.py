"""Lockstep plant: world + simulated robot + Modbus plant on one virtual clock, one process.

The pieces of the simulated cell, wired the way the live simulator wires them but with no
sockets and no wall clock:

* :class:`~cell.sim.robot_model.RobotModel` — the robot's truth (true flange pose);
* :class:`~cell.sim.plant_devices.Plant` — the belt drive, encoder, gripper and valve peers the
  controller's drivers talk to (its counts per mm are the scenario's *true* encoder coefficient);
* :class:`~cell.sim.world.World` — objects, grasp physics, camera frames, truth log.

Each :meth:`LockstepPlant.advance` moves all of them to the same instant: the world sub-steps
and asks the robot for its pose at each sub-step, reads the gripper/valve commands the plant
holds, and writes back what the tool really senses (object between the fingers, the vacuum).
Without a controller the belt is started at the scenario speed and the robot stays home.
"""
from __future__ import annotations

from dataclasses import dataclass

from cell.sim.grasp import ToolCommand, ToolPhysics, ToolSpec
from cell.sim.plant_devices import Plant, PlantParams
from cell.sim.robot_model import RobotModel, RobotModelParams
from cell.sim.scenario import Scenario
from cell.sim.world import World


class RobotPose:
    """ToolPose adapter: the robot model advanced to the world's sub-step time."""

    def __init__(self, robot: RobotModel):
        self.robot = robot

    def tcp(self, t_ns: int) -> tuple[float, float, float, float]:
        self.robot.advance(t_ns)
        return self.robot.pose()


class PlantToolCommand:
    """ToolCommand adapter: what the controller last wrote to the gripper/valve peers."""

    def __init__(self, plant: Plant):
        self.plant = plant

    def snapshot(self) -> ToolCommand:
        # the plant's live state under its lock (state() deep-copies everything: too slow per step)
        lock, s = getattr(self.plant, "_lock", None), getattr(self.plant, "_s", None)
        if lock is None or s is None:
            s = self.plant.state()
            lock = None
        if lock is not None:
            with lock:
                return ToolCommand(gripper_mode=s.gripper_mode, gripper_target_mm=s.gripper_target_mm,
                                   gripper_force_n=s.gripper_force_n,
                                   gripper_push_limit_mm=s.gripper_push_limit_mm, valve_on=s.valve_on)
        return ToolCommand(gripper_mode=s.gripper_mode, gripper_target_mm=s.gripper_target_mm,
                           gripper_force_n=s.gripper_force_n,
                           gripper_push_limit_mm=s.gripper_push_limit_mm, valve_on=s.valve_on)


@dataclass
class LockstepPlant:
    world: World
    plant: Plant
    robot: RobotModel

    @classmethod
    def build(cls, scenario: Scenario, seed: int | None = None, render: bool = False,
              start_belt: bool = True, t0_ns: int = 0, spawn: bool = True) -> "LockstepPlant":
        """Wire robot, plant and world for ``scenario``; ``spawn=False`` gives an empty belt
        (calibration runs lay the board with ``world.place_board``)."""
        seed = scenario.seed if seed is None else seed
        truth = scenario.truth
        pp = PlantParams(counts_per_mm=truth.counts_per_mm)
        plant = Plant(pp, t0_ns=t0_ns)
        if start_belt:
            plant.write("conveyor", "setpoint", 100.0 * scenario.belt_speed_mm_s / pp.max_belt_speed_mm_s)
            plant.write("conveyor", "command", "run_forward")
        robot = RobotModel(RobotModelParams(seed=seed), t0_ns=t0_ns)
        spec = ToolSpec(finger_speed_mm_s=pp.gripper_speed_mm_s, max_opening_mm=pp.gripper_max_mm)
        world = World(scenario, seed=seed, render=render, tool_spec=spec, t0_ns=t0_ns, belt=plant, spawn=spawn)
        world.attach_tool(RobotPose(robot), PlantToolCommand(plant))  # type: ignore[arg-type]

        def feedback(tool: ToolPhysics) -> None:
            held = tool.held is not None and tool.held_by == "gripper"
            plant.set_object_between_fingers(tool.grip_width if held else None)
            plant.set_vacuum_override(tool.vacuum)

        world.sensor_sink = feedback
        return cls(world, plant, robot)

    def advance(self, t_ns: int) -> None:
        self.robot.advance(t_ns) if self.world.tool_pose is None else None
        self.plant.advance(t_ns)
        self.world.advance(t_ns)
        self.robot.advance(t_ns)

    @property
    def t_ns(self) -> int:
        return self.world.t_ns
