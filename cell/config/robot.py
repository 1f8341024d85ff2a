"""``robot:`` home, workspace, Delta kinematics, speed limits and the travel heights."""
from __future__ import annotations

from dataclasses import dataclass, field

from cell.config.dsl import Mark, Section


@dataclass(frozen=True)
class Kinematics:
    base_radius_mm: float = 225.0
    platform_radius_mm: float = 75.0
    upper_arm_mm: float = 315.0
    lower_arm_mm: float = 825.0
    arm_angles_deg: tuple[float, float, float] = (90.0, 210.0, 330.0)


@dataclass(frozen=True)
class Workspace:
    z_min_mm: float  # floor above the belt
    z_max_mm: float
    frame_half_mm: float  # reference server: |x|,|y| after rotating by frame_rotation_deg
    frame_rotation_deg: float
    radius_mm: float  # XY envelope


@dataclass(frozen=True)
class Robot:
    home: tuple[float, float, float]
    workspace: Workspace
    kinematics: Kinematics
    max_speed_mm_s: float
    max_accel_mm_s2: float
    travel_speed_pct: float
    approach_speed_pct: float
    safe_z_mm: float  # travel height above the belt
    belt_z_mm: float  # belt surface in the robot frame (nominal)
    home_mark: Mark | None = field(default=None, compare=False)  # where ``home`` is written (reach checks)


def _workspace(s: Section) -> Workspace:
    ws = Workspace(
        z_min_mm=s.getfloat("z_min_mm", unit="mm"),
        z_max_mm=s.getfloat("z_max_mm", unit="mm"),
        frame_half_mm=s.getfloat("frame_half_mm", 396.0, above=0.0, unit="mm"),
        frame_rotation_deg=s.getfloat("frame_rotation_deg", -30.0, minval=-180.0, maxval=180.0),
        radius_mm=s.getfloat("radius_mm", above=0.0, maxval=5000.0, unit="mm"),
    )
    if ws.z_max_mm <= ws.z_min_mm:
        s.error("z_max_mm", "must be above z_min_mm")
    s.finish()
    return ws


def _kinematics(s: Section) -> Kinematics:
    default = Kinematics()
    kin = Kinematics(
        base_radius_mm=s.getfloat("base_radius_mm", default.base_radius_mm, above=0.0, unit="mm"),
        platform_radius_mm=s.getfloat("platform_radius_mm", default.platform_radius_mm, above=0.0, unit="mm"),
        upper_arm_mm=s.getfloat("upper_arm_mm", default.upper_arm_mm, above=0.0, unit="mm"),
        lower_arm_mm=s.getfloat("lower_arm_mm", default.lower_arm_mm, above=0.0, unit="mm"),
        arm_angles_deg=s.getxyz("arm_angles_deg", default.arm_angles_deg),
    )
    s.finish()
    return kin


def load(top: Section) -> Robot:
    s = top.getsection("robot")
    home = s.getxyz("home")
    ws = _workspace(s.getsection("workspace"))
    kin = _kinematics(s.getsection("kinematics", required=False))
    r = Robot(
        home=home, workspace=ws, kinematics=kin,
        max_speed_mm_s=s.getfloat("max_speed_mm_s", 5000.0, above=0.0, maxval=5000.0, unit="mm/s"),
        max_accel_mm_s2=s.getfloat("max_accel_mm_s2", 50000.0, above=0.0, maxval=50000.0, unit="mm/s²"),
        travel_speed_pct=s.getfloat("travel_speed_pct", 100.0, above=0.0, maxval=100.0, unit="%"),
        approach_speed_pct=s.getfloat("approach_speed_pct", 50.0, above=0.0, maxval=100.0, unit="%"),
        safe_z_mm=s.getfloat("safe_z_mm", unit="mm"),
        belt_z_mm=s.getfloat("belt_z_mm", unit="mm"),
        home_mark=s.mark("home"),
    )
    if not (ws.z_min_mm <= r.safe_z_mm <= ws.z_max_mm):
        s.error("safe_z_mm", f"must lie inside the workspace z range {ws.z_min_mm:g}..{ws.z_max_mm:g} mm")
    if not (ws.z_min_mm <= home[2] <= ws.z_max_mm):
        s.error("home", "must lie inside the workspace z range")
    if r.belt_z_mm >= ws.z_min_mm:
        s.error("belt_z_mm", "the belt must lie below the workspace floor z_min_mm")
    s.finish()
    return r
