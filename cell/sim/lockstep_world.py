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

Several robots (``robot_offsets``): robot k gets its own model and its own plant for its
gripper/valve/vacuum peers (plant 0 also drives the belt and the encoder; the others' conveyors
are never commanded), wired to the world's site k the way robot 0 is wired to site 0.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

from cell.kin.motion import move_time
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


def _tool_feedback(plant: Plant) -> Callable[[ToolPhysics], None]:
    """The world tool's truth written back into its plant's gripper and vacuum peers."""

    def feedback(tool: ToolPhysics) -> None:
        held = tool.held is not None and tool.held_by == "gripper"
        plant.set_object_between_fingers(tool.grip_width if held else None)
        plant.set_vacuum_override(tool.vacuum)

    return feedback


@dataclass
class LockstepPlant:
    world: World
    plant: Plant  # robot 0's tool peers, the belt drive and the encoder
    robot: RobotModel  # robot 0
    robots: list[RobotModel] = field(default_factory=list)  # index k = robot k; [0] is robot
    plants: list[Plant] = field(default_factory=list)  # index k = robot k's peers; [0] is plant

    def __post_init__(self) -> None:
        self.robots = self.robots or [self.robot]
        self.plants = self.plants or [self.plant]

    @classmethod
    def build(cls, scenario: Scenario, seed: int | None = None, render: bool = False,
              start_belt: bool = True, t0_ns: int = 0, spawn: bool = True,
              robot: RobotModelParams | None = None,
              robot_offsets: tuple[float, ...] = (0.0,)) -> "LockstepPlant":
        """Wire robot, plant and world for ``scenario``; ``spawn=False`` gives an empty belt
        (calibration runs lay the board with ``world.place_board``); ``robot``: the robot
        model's parameters (default: the reference robot, seeded like the world);
        ``robot_offsets``: one robot per entry, mm downstream of robot 0 (see :class:`World`);
        robot k >= 1 gets the same model parameters seeded ``seed * 1000 + k``."""
        seed = scenario.seed if seed is None else seed
        truth = scenario.truth
        nominal_max = PlantParams().max_belt_speed_mm_s
        # the drive's true speed per % differs from its data sheet: only the encoder tells the truth
        pp = PlantParams(counts_per_mm=truth.counts_per_mm,
                         max_belt_speed_mm_s=nominal_max * (1.0 + scenario.perturbation.drive_speed_pct / 100.0))
        plant = Plant(pp, t0_ns=t0_ns)
        if start_belt:  # the setpoint a controller would send for the scenario's nominal speed
            plant.write("conveyor", "setpoint", 100.0 * scenario.belt_speed_mm_s / nominal_max)
            plant.write("conveyor", "command", "run_forward")
        params = RobotModelParams(seed=seed) if robot is None else robot
        spec = ToolSpec(finger_speed_mm_s=pp.gripper_speed_mm_s, max_opening_mm=pp.gripper_max_mm)
        world = World(scenario, seed=seed, render=render, tool_spec=spec, t0_ns=t0_ns, belt=plant, spawn=spawn,
                      robot_offsets=robot_offsets)
        models: list[RobotModel] = []
        plants: list[Plant] = []
        for k, site in enumerate(world.sites):
            p_k = plant if k == 0 else Plant(pp, t0_ns=t0_ns)  # k >= 1: tool peers only
            m_k = RobotModel(params if k == 0 else replace(params, seed=params.seed * 1000 + k), t0_ns=t0_ns)
            world.attach_tool(RobotPose(m_k), PlantToolCommand(p_k), robot=k)  # type: ignore[arg-type]
            site.sensor_sink = _tool_feedback(p_k)
            models.append(m_k)
            plants.append(p_k)
        return cls(world, plant, models[0], models, plants)

    def advance(self, t_ns: int) -> None:
        """Move plants, world and robots to ``t_ns`` (the world advances the robots per sub-step)."""
        for p in self.plants:
            p.advance(t_ns)
        self.world.advance(t_ns)
        for r in self.robots:
            r.advance(t_ns)

    @property
    def t_ns(self) -> int:
        return self.world.t_ns


# -- a perfect-knowledge picker: a yardstick for the world, never for the controller -------------
BIN_FOR_LABEL = {"plastic_bottle": 0, "bag": 0, "glass_bottle": 1, "metal_can": 1, "carton": 2,
                 "fruit": 3, "other": 3}
FORCE_FOR_LABEL = {"glass_bottle": 20.0, "plastic_bottle": 10.0, "metal_can": 13.0, "fruit": 8.0,
                   "other": 13.0, "bag": 10.0, "carton": 13.0}
SUCTION_LABELS = ("bag", "carton")


class OraclePicker:
    """Picks by reading the world's truth (exact poses, exact belt speed) with the simulated
    robot and tool peers, the way a controller with perfect perception and calibration would.

    It measures the *world*: what the grasp rules, the robot's speed and the feed allow at best,
    so a controller's figures can be read against a ceiling.  It is not the controller and its
    numbers are never the project's sorting figures.
    """

    def __init__(self, lp: LockstepPlant, x_from: float = 800.0, x_to: float = 1480.0,
                 close_ms: float = 300.0, suction_ms: float = 250.0, release_ms: float = 200.0):
        self.lp = lp
        self.x_from, self.x_to = x_from, x_to
        self.close_ns, self.suction_ns, self.release_ns = (int(close_ms * 1e6), int(suction_ms * 1e6),
                                                           int(release_ms * 1e6))
        self.state = "idle"
        self.until = 0
        self.target = None
        self.tool = "gripper"
        self.r = 0.0
        self.picks = 0
        lp.robot.configure(speed=100, accel=100, decel=100)

    def _grasp_pose(self, obj, t_ns: int) -> tuple[float, float, float, float]:
        import math

        import numpy as np
        w = self.lp.world
        x, y = w.object_xy(obj)
        x += w.belt_speed_mm_s * (t_ns - w.t_ns) / 1e9
        spec = w.tool.spec
        if self.tool == "suction":
            cup = w.geometry.to_robot(np.array([x, y, obj.top_z - 3.0]))
            ang = math.degrees(math.atan2(cup[1], cup[0]))  # cup outward, flange inward
            r = ang - spec.suction_rotation_deg
            a = math.radians(ang)
            return (cup[0] - math.cos(a) * spec.suction_offset[0], cup[1] - math.sin(a) * spec.suction_offset[0],
                    cup[2] - spec.suction_offset[2], (r + 180.0) % 360.0 - 180.0)
        z_w = max(obj.top_z - max(0.5 * obj.height, 12.0), 3.0)
        p = w.geometry.to_robot(np.array([x, y, z_w]))
        r = obj.yaw + 90.0 + w._yaw_r - spec.gripper_rotation_deg
        r = (r + 90.0) % 180.0 - 90.0  # the fingers are symmetric: keep r in [-90, 90)
        return (float(p[0]), float(p[1]), float(p[2]), r)

    def _move_s(self, p: tuple[float, float, float, float]) -> float:
        """Seconds a move from where the robot is to p takes at the current settings."""
        robot = self.lp.robot
        st = robot.settings
        lim = robot.params.limits.scaled(st.speed, st.accel, st.decel, st.scurve > 0)
        return move_time(robot.pose(), p, lim)

    def _choose(self):
        w = self.lp.world
        c = [o for o in w.visible_objects() if not o.distractor and self.x_from <= o.bx + w.travel <= self.x_to
             and not w.covered(o)]
        return max(c, key=lambda o: o.bx, default=None)

    def step(self, t_ns: int) -> None:
        lp, robot, plant = self.lp, self.lp.robot, self.lp.plant
        if t_ns < self.until or (self.state in ("approach", "descend", "to_bin") and robot.moving):
            return
        obj = self.target
        if self.state == "idle":
            obj = self._choose()
            if obj is None:
                return
            self.target = obj
            self.tool = "suction" if obj.label in SUCTION_LABELS else "gripper"
            if self.tool == "gripper":
                plant.write("gripper", "target", min(obj.width_at(obj.yaw + 90.0) + 8.0, 130.0))
                plant.write("gripper", "command", "move")
            robot.configure(speed=100)
            p = self._grasp_pose(obj, t_ns + 300_000_000)
            if not robot.move(p[0], p[1], p[2] + 60.0, p[3]).ok:
                self.target, self.state = None, "idle"
                self.until = t_ns + 50_000_000
                lp.world.truth.event(t_ns, "oracle_skip", obj.oid)
                return
            self.state = "approach"
        elif self.state == "approach":
            if obj.state != "belt":
                self.state = "idle"
                return
            if self.tool == "gripper" and lp.world.tool.moving:
                # the fingers are still opening: hover over the object until they are
                p = self._grasp_pose(obj, t_ns + 20_000_000)
                robot.move(p[0], p[1], p[2] + 60.0, p[3])
                return
            # the robot queues its moves (a second one would not correct the first): aim once,
            # where the object will be when a move there ends
            p = self._grasp_pose(obj, t_ns + 120_000_000)
            for _ in range(3):
                p = self._grasp_pose(obj, t_ns + int(self._move_s(p) * 1e9))
            robot.move(*p)
            self.state = "descend"
        elif self.state == "descend":
            v = lp.world.belt_speed_mm_s
            import math
            dx, dy = lp.world.geometry.T_wr[0, 0], lp.world.geometry.T_wr[1, 0]  # belt x in robot
            x, y, z, r = robot.pose()
            robot.configure(speed=max(100.0 * abs(v) / 5000.0, 0.1))
            robot.move(x + dx * v * 1.5, y + dy * v * 1.5, z, r)  # trace the belt
            if self.tool == "gripper":
                plant.write("gripper", "force", FORCE_FOR_LABEL.get(obj.label, 13.0))
                plant.write("gripper", "push_limit", 0.0)
                plant.write("gripper", "command", "push")
                self.until = t_ns + self.close_ns
            else:
                plant.write("gripper", "valve", "on")
                self.until = t_ns + self.suction_ns
            self.state = "lift"
        elif self.state == "lift":
            robot.halt()  # end the trace: a queued lift would wait for it to finish
            robot.configure(speed=100)
            bx, by, bz = lp.world.geometry.bins_r[BIN_FOR_LABEL.get(obj.label, 3)]
            x, y, z, r = robot.pose()
            robot.move(x, y, z + 60.0, r)
            self.until = t_ns + 60_000_000
            if self.tool == "suction":  # the cup, not the flange, goes over the bin; flange inward
                import math
                sp = lp.world.tool.spec
                ang = math.atan2(by, bx)
                r = (math.degrees(ang) - sp.suction_rotation_deg + 180.0) % 360.0 - 180.0
                bx -= math.cos(ang) * sp.suction_offset[0]
                by -= math.sin(ang) * sp.suction_offset[0]
                bz -= sp.suction_offset[2]
            self._bin = (bx, by, bz, r)
            self.state = "go_bin"
        elif self.state == "go_bin":
            if not robot.move(*self._bin).ok:
                lp.world.truth.event(t_ns, "oracle_bin_refused", obj.oid)
            self.state = "to_bin"
        elif self.state == "to_bin":
            if self.tool == "gripper":
                plant.write("gripper", "target", 130.0)
                plant.write("gripper", "command", "move")
            else:
                plant.write("gripper", "valve", "off")
            self.picks += 1
            self.until = t_ns + self.release_ns
            self.target = None
            self.state = "idle"
