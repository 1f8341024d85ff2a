"""Tool choice per recipe and the tool transforms applied to the commanded flange pose.

Gripper: fingers close across the object's short edge; opening = width × (1 + margin), margin at
most 10 %, opening at most 130 mm; force from the recipe.  Suction: target and limits from the
recipe.  Paper eq. 28: both tools are rotated 30° about z from the flange; the suction cup sits
at (157, 0, −20) mm in the flange frame, so the flange goes to ``target − R(r)·offset`` for the
cup to land on the target.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

from cell.track.frame import BeltMap
from cell.track.params import RecipeView, ToolGeometry, TrackParams
from cell.track.targets import Target

GRIPPER = "gripper"
SUCTION = "suction"


@dataclass(frozen=True, slots=True)
class ToolChoice:
    tool: str  # gripper | suction
    recipe: str
    bin: str
    reject: bool  # going to the reject bin (unknown / low confidence, per configuration)
    priority: int
    speed_scale: float
    opening_mm: float  # gripper opening before the grasp (130 for suction: out of the way)
    force_n: float
    suction_target_kpa: float
    suction_weakest_kpa: float
    suction_strongest_kpa: float
    suction_timeout_s: float
    dwell_s: float  # close / suction dwell while tracking
    release_s: float
    grasp_axis_deg: float | None  # gripper: robot-frame direction the fingers close along
    pick_height_mm: float
    grip_width_mm: float = 0.0  # gripper: the object's width between the fingers (0: suction)


_REJECT_RECIPE = RecipeView(name="reject", labels=frozenset(), tool=GRIPPER, priority=-1000)


def choose_tool(
    target: Target,
    book: Mapping[str, RecipeView],
    params: TrackParams,
    tools: ToolGeometry,
    belt_map: BeltMap,
) -> tuple[ToolChoice | None, str]:
    """The tool plan for ``target``, or ``(None, reason)`` when it must not be picked."""
    recipe = book.get(target.label)
    reject = False
    implausible = recipe is not None and not (
        recipe.width_range_mm[0] <= target.width_mm <= recipe.width_range_mm[1]
        and recipe.length_range_mm[0] <= target.length_mm <= recipe.length_range_mm[1])
    if recipe is None or target.confidence < params.min_confidence or implausible:
        why = "unknown_label" if recipe is None else "implausible_size" if implausible else "low_confidence"
        if params.unknown_action != "reject":
            return None, why
        recipe = _REJECT_RECIPE
        reject = True
    elif not recipe.enabled:
        return None, "recipe_disabled"
    tool = SUCTION if recipe.tool == SUCTION else GRIPPER
    axis: float | None = None
    width = 0.0
    opening = tools.max_opening_mm
    height = recipe.pick_height_mm
    if tool == GRIPPER:
        # The recipe's height is above what the object lies on: on another object, the
        # fingers close above that one, not into it.  (The cup searches down to the first
        # surface anyway.)
        if target.raised_mm > 0.0:
            height += target.raised_mm + tools.support_clearance_mm
        width = target.width_mm
        if target.length_mm <= tools.round_ratio * width:
            width = target.length_mm  # round: the diameter (see ToolGeometry.round_ratio)
        if not width > 0.0 or width >= tools.max_opening_mm:
            return None, "too_wide"
        margin = min(max(recipe.opening_margin, 0.0), tools.max_margin)
        opening = min(max(width * (1.0 + margin), width + tools.min_clearance_mm),
                      width * (1.0 + tools.max_margin), tools.max_opening_mm)
        axis = math.degrees(belt_map.robot_yaw(target.angle_b))
    return ToolChoice(
        tool=tool, recipe=recipe.name, bin=params.reject_bin if reject else recipe.bin,
        reject=reject, priority=recipe.priority, speed_scale=recipe.speed_scale,
        opening_mm=opening, force_n=recipe.force_n,
        suction_target_kpa=recipe.suction_target_kpa,
        suction_weakest_kpa=recipe.suction_weakest_kpa,
        suction_strongest_kpa=recipe.suction_strongest_kpa,
        suction_timeout_s=recipe.suction_timeout_s, dwell_s=recipe.dwell_s,
        release_s=recipe.release_dwell_s, grasp_axis_deg=axis,
        pick_height_mm=height, grip_width_mm=width,
    ), ""


def wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def gripper_yaw(axis_deg: float, r_now: float, tools: ToolGeometry) -> float:
    """Flange yaw that puts the closing axis on ``axis_deg`` (mod 180°), nearest ``r_now``.

    The fingers close along ``close_axis_deg`` of the tool frame, which is the flange frame
    rotated by ``gripper_rotation_deg``; a two-finger grip is symmetric under 180°.
    """
    base = axis_deg - tools.gripper_rotation_deg - tools.close_axis_deg
    # candidates base + k·180 within the yaw range; take the one closest to where r is now
    k = round((r_now - base) / 180.0)
    best = None
    for kk in (k, k - 1, k + 1):
        r = base + 180.0 * kk
        if abs(r) <= tools.r_limit_deg and (best is None or abs(r - r_now) < abs(best - r_now)):
            best = r
    if best is None:  # range narrower than 180°: the closest in range
        best = wrap180(base)
    return best


def tool_offset(tool: str, r_deg: float, tools: ToolGeometry) -> tuple[float, float, float]:
    """Tool point minus flange point in the robot frame for flange yaw ``r_deg``."""
    if tool == SUCTION:
        (ox, oy, oz), rot = tools.suction_offset_mm, tools.suction_rotation_deg
    else:
        (ox, oy, oz), rot = tools.gripper_offset_mm, tools.gripper_rotation_deg
    if ox == 0.0 and oy == 0.0:
        return 0.0, 0.0, oz
    a = r_deg + rot if tools.offset_in_tool_frame else r_deg
    c, s = math.cos(math.radians(a)), math.sin(math.radians(a))
    return c * ox - s * oy, s * ox + c * oy, oz


def flange_for(tool: str, x: float, y: float, z: float, r_deg: float,
               tools: ToolGeometry) -> tuple[float, float, float, float]:
    """Flange pose that puts the tool point on (x, y, z): flange = target − R(r)·offset."""
    dx, dy, dz = tool_offset(tool, r_deg, tools)
    return x - dx, y - dy, z - dz, r_deg


def suction_yaw(x: float, y: float, z: float, r_now: float, tools: ToolGeometry,
                in_workspace: Callable[..., bool] | None = None) -> float:
    """Flange yaw for the cup: keep the current yaw if that flange pose is allowed, else point
    the cup radially outward so the flange sits closer to the robot axis."""
    if abs(r_now) <= tools.r_limit_deg:
        if in_workspace is None:
            return r_now
        fx, fy, fz, _ = flange_for(SUCTION, x, y, z, r_now, tools)
        if in_workspace(fx, fy, fz):
            return r_now
    ox, oy, _ = tools.suction_offset_mm
    rot = tools.suction_rotation_deg if tools.offset_in_tool_frame else 0.0
    r = math.degrees(math.atan2(y, x) - math.atan2(oy, ox)) - rot if (x or y) else 0.0
    return wrap180(r)
