"""One robot standing by the belt: its tool, its true frame, what it holds.

The world (:mod:`cell.sim.world`) keeps one :class:`RobotSite` per robot.  A site is what the
tool's physics (:meth:`cell.sim.grasp.ToolPhysics.step`) acts on: it offers the same calls the
world offers (``to_world_tool``, ``object_at``, ``attach``, ``land``, ...), answering the
robot-specific ones from its own frame and bins and handing the shared ones (objects, belt
travel, truth) to the world.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from cell.sim.grasp import ToolCommand, ToolPhysics, ToolPose
from cell.sim.objects import WasteObject
from cell.sim.scenario import Geometry

if TYPE_CHECKING:
    from collections.abc import Callable

    from cell.sim.world import World


class RobotSite:
    """Robot ``index`` standing ``offset_mm`` downstream of robot 0, with its own tool."""

    def __init__(self, world: "World", index: int, offset_mm: float, geometry: Geometry,
                 tool: ToolPhysics, rng_touch: np.random.Generator):
        self.world = world
        self.index = index
        self.offset_mm = offset_mm
        self.geometry = geometry  # true T_wr of this robot and its bins (bins_r, its own frame)
        self.tool = tool
        self.rng_touch = rng_touch  # the operator's jog noise at this robot
        self.tool_cmd: ToolCommand = ToolCommand()
        self.tool_pose: ToolPose | None = None
        self.sensor_sink: Callable[[ToolPhysics], None] | None = None  # after every tool step
        self.holding: WasteObject | None = None
        self._tcp: tuple[float, float, float, float] | None = None
        self._held_pose = (0.0, 0.0, 0.0, "")  # held object's centre/yaw relative to the tool, tool
        R = geometry.T_wr[:3, :3]
        self._yaw_r = math.degrees(math.atan2(R[1, 0], R[0, 0]))  # world x direction in robot
        self._T_rw = geometry.T_rw
        # its rows as plain floats: indexing an ndarray per call is the tool step's main cost
        self._rw = tuple(tuple(float(v) for v in row) for row in self._T_rw[:3])
        # shared world state: bound once (the tool calls these every fine step)
        self.object_at = world.object_at
        self.object_xy = world.object_xy
        self.covered = world.covered
        truth = world.truth
        self.log_attempt = lambda att: truth.attempt(att, robot=index)  # which robot tried, in the truth log
        self.nudge = world.nudge
        self.destroy = world.destroy

    # -- stepping (World.advance) ----------------------------------------------------------------
    def command(self) -> ToolCommand:
        """The tool peers' command, read once per world advance."""
        cmd = self.tool_cmd
        return cmd.snapshot() if hasattr(cmd, "snapshot") else cmd

    def busy(self) -> bool:
        """Fine sub-steps needed: the tool acts, holds, or is low over the belt."""
        if self.tool_pose is None:
            return False
        if self.tool.active():
            return True
        tcp = self._tcp
        if tcp is None:
            return True
        r2 = self._rw[2]  # the tool's height above the belt: below 150 mm it can touch the tallest objects
        return r2[0] * tcp[0] + r2[1] * tcp[1] + r2[2] * tcp[2] + r2[3] < 150.0

    def step(self, t_ns: int, dt: float, cmd: ToolCommand) -> None:
        """Move the tool to its true pose at ``t_ns`` and let it act for ``dt`` seconds."""
        self._tcp = tcp = tuple(self.tool_pose.tcp(t_ns))  # type: ignore[union-attr]
        self.tool.step(self, t_ns, dt, tcp, cmd)  # type: ignore[arg-type]
        if self.sensor_sink is not None:
            self.sensor_sink(self.tool)

    # -- geometry ----------------------------------------------------------------------------
    def to_world_tool(self, p: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        """A robot-frame tool point (x, y, z, angle°) in the world frame (z = height above belt)."""
        r0, r1, r2 = self._rw
        x, y, z, a = p
        return (r0[0] * x + r0[1] * y + r0[2] * z + r0[3],
                r1[0] * x + r1[1] * y + r1[2] * z + r1[3],
                r2[0] * x + r2[1] * y + r2[2] * z + r2[3], a - self._yaw_r)

    def held_world(self, obj: WasteObject) -> tuple[float, float, float]:
        """World x, y and yaw of the object this tool holds."""
        tp = self.tool.gripper_point(self._tcp) if self._held_pose[3] == "gripper" else self.tool.cup_point(self._tcp)
        x, y, z, a = self.to_world_tool(tp)
        lx, ly, dyaw, _ = self._held_pose
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        return x + c * lx - s * ly, y + s * lx + c * ly, a + dyaw

    # -- what the tool does to objects -----------------------------------------------------------
    def attach(self, obj: WasteObject, tool_w: tuple[float, float, float, float], t_ns: int) -> None:
        """``obj`` now moves with this tool; remember where it sits relative to the tool point."""
        w = self.world
        x, y, z, a = tool_w
        dx, dy = obj.bx + w.travel - x, obj.y - y
        c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
        self._held_pose = (c * dx + s * dy, -s * dx + c * dy, obj.yaw - a, self.tool.held_by)
        self.holding = obj
        obj.state = "held"
        for o in w.objects:  # whatever lay on it falls onto the belt
            if o.under == obj.oid:
                o.under, o.base_z = -1, 0.0
        if obj.under >= 0:
            obj.under, obj.base_z = -1, 0.0
        w.truth.event(t_ns, "picked", obj.oid, tool=self.tool.held_by, robot=self.index)

    def land(self, obj: WasteObject, t_ns: int, why: str) -> None:
        """A held object leaves the tool: into this robot's bin below, back onto the belt, or
        the floor."""
        w = self.world
        x, y, yaw = self.held_world(obj)
        self.holding = None
        obj.yaw = yaw
        g = self.geometry
        pr = g.to_robot(np.array([x, y, 0.0]))
        for i, (bx, by, _bz) in enumerate(g.bins_r):
            if math.hypot(pr[0] - bx, pr[1] - by) <= g.bin_radius_mm:
                w._remove(obj)
                w.truth.fate(obj, t_ns, "binned", bin=i, why=why, robot=self.index)
                return
        b = w.geometry  # the belt is the world's
        if abs(y) <= b.belt_width_mm / 2 and b.belt_start_x <= x <= b.belt_end_x:
            obj.state, obj.bx, obj.y, obj.base_z, obj.under = "belt", x - w.travel, y, 0.0, -1
            w.truth.event(t_ns, "fell_on_belt", obj.oid, why=why, robot=self.index)
            return
        w._remove(obj)
        w.truth.fate(obj, t_ns, "dropped", why=why, robot=self.index)
