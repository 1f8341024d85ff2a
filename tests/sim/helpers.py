"""Test helpers: a still world, a hand-placed object, a scripted tool pose (truth-side only)."""
from __future__ import annotations

import math

import numpy as np

from cell.sim.grasp import ToolCommand
from cell.sim.objects import sample_object
from cell.sim.scenario import by_name
from cell.sim.world import ConstantBelt, World

MS = 1_000_000


class ScriptedPose:
    """A tool that is exactly where the test puts it (the robot model's role)."""

    def __init__(self, x: float = 0.0, y: float = 0.0, z: float = -790.0, r: float = 0.0):
        self.pose = (x, y, z, r)

    def tcp(self, t_ns: int) -> tuple[float, float, float, float]:
        return self.pose


def still_world(speed: float = 0.0, seed: int = 3) -> World:
    w = World(by_name("paper-clean"), seed=seed, belt=ConstantBelt(speed), spawn=False)
    w.attach_tool(ScriptedPose(), ToolCommand())
    return w


def put(w: World, label: str, x: float = 1165.0, y: float = 0.0, yaw: float = 0.0, **over) -> object:
    obj = sample_object(np.random.default_rng(5), 0, label)
    obj.yaw = yaw
    for k, v in over.items():
        setattr(obj, k, v)
    return w.add_object(obj, x, y)


def gripper_pose_over(w: World, obj, along: float = 0.0, across: float = 0.0, depth: float | None = None):
    """Flange pose that puts the fingertip centre over ``obj`` with the closing axis across its
    long axis, offset ``along`` (the closing axis) / ``across`` (the object's long axis)."""
    g = w.geometry
    ox, oy = w.object_xy(obj)
    a = math.radians(obj.yaw)
    ux, uy = math.cos(a), math.sin(a)  # long axis
    cx, cy = -uy, ux  # closing axis (world)
    px, py = ox + along * cx + across * ux, oy + along * cy + across * uy
    z_w = obj.top_z - (depth if depth is not None else obj.height / 2)
    pr = g.to_robot(np.array([px, py, z_w]))
    axis_r = math.degrees(math.atan2(cy, cx)) + w._yaw_r
    r = axis_r - w.tool.spec.gripper_rotation_deg
    return (float(pr[0]), float(pr[1]), float(pr[2]), r)


def cup_pose_over(w: World, obj, dx: float = 0.0, dy: float = 0.0, press: float = 3.0):
    """Flange pose that puts the suction cup on ``obj``'s top at (dx, dy) in world mm."""
    g = w.geometry
    ox, oy = w.object_xy(obj)
    sp = w.tool.spec
    r = 0.0
    a = math.radians(r)  # eq. 28: the cup offset is in the flange frame
    ox_r = math.cos(a) * sp.suction_offset[0] - math.sin(a) * sp.suction_offset[1]
    oy_r = math.sin(a) * sp.suction_offset[0] + math.cos(a) * sp.suction_offset[1]
    pr = g.to_robot(np.array([ox + dx, oy + dy, obj.top_z - press]))
    return (float(pr[0] - ox_r), float(pr[1] - oy_r), float(pr[2] - sp.suction_offset[2]), r)


def run(w: World, ms: float) -> None:
    w.advance(w.t_ns + int(ms * MS))


def lift(w: World, dz: float = 120.0) -> None:
    x, y, z, r = w.tool_pose.pose
    w.tool_pose.pose = (x, y, z + dz, r)
