"""Can the robot reach the pick window at all?  Checked from the configuration and a calibration.

A tool offset typed ten times too long, or a calibration that puts the belt somewhere else,
leaves every target outside the robot's reach: the cell would run and never pick, silently.
This samples the window between the upstream and downstream lines, a belt width either side of
the board's origin (wider than the belt wherever the board lay on it), at each enabled recipe's
pick height and a few flange yaws, for each tool in use: if no sample is reachable, that tool's
recipes can never be picked.  Pure: configuration in, fractions out.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from cell.config.dsl import ConfigError, Problem
from cell.kin.fromconfig import workspace_from
from cell.track.frame import BeltMap
from cell.track.params import BeltFrame, RecipeView, ToolGeometry, window_from_frame
from cell.track.tools import SUCTION, tool_offset

_YAWS = (-90.0, -45.0, 0.0, 45.0, 90.0)


def window_reach(cfg: Any, calibration: Any, n_along: int = 12, n_across: int = 13, *,
                 place: Any = None) -> dict[str, float]:
    """The share of sampled window points the robot reaches with each tool in use (0..1);
    ``place``: a robot along the line (its tools and workspace; default the first)."""
    frame = calibration if isinstance(calibration, BeltFrame) else BeltFrame.from_calib(calibration)
    up, down = window_from_frame(frame)
    belt = BeltMap(frame)
    tools = ToolGeometry.from_config(cfg.tools if place is None else place.tools)
    ws = workspace_from(cfg.robot if place is None else place.robot)
    width = float(cfg.belt.width_mm)
    heights: dict[str, set[float]] = {}
    for r in cfg.recipes:
        if r.enabled:
            view = RecipeView.from_config(r)
            heights.setdefault(SUCTION if view.tool == SUCTION else "gripper", set()).add(view.pick_height_mm)
    out: dict[str, float] = {}
    for tool, hs in sorted(heights.items()):
        hits = total = 0
        for bx in np.linspace(up, down, n_along):
            for by in np.linspace(-width, width, n_across):
                for h in hs:
                    total += 1
                    x, y, z = belt.robot(float(bx), float(by))
                    hits += any(ws.check(x - ox, y - oy, z + h - oz, r) is None
                                for r in _YAWS for ox, oy, oz in (tool_offset(tool, r, tools),))
        out[tool] = hits / total if total else 0.0
    return out


def require_window_in_reach(cfg: Any, calibration: Any, *, place: Any = None) -> dict[str, float]:
    """:func:`window_reach`, raising :class:`ConfigError` for a tool that reaches none of it."""
    reach = window_reach(cfg, calibration, place=place)
    problems = []
    who = f"robot {place.name}: " if place is not None and len(cfg.robots) > 1 else ""
    for tool, share in reach.items():
        if share == 0.0:
            cats = sorted(r.category for r in cfg.recipes if r.enabled and
                          (SUCTION if RecipeView.from_config(r).tool == SUCTION else "gripper") == tool)
            option = f"tools.{tool}.offset_mm"
            problems.append(Problem(str(cfg.file), 1, 1, option,
                                    f"{who}no point of the pick window is within the robot's reach for the {tool} "
                                    f"(offset {list(getattr(cfg.tools, tool).offset_mm)} mm): the cell would never "
                                    f"pick {', '.join(cats)}; check {option}, robot.workspace and the calibration"))
    if problems:
        raise ConfigError(problems)
    return reach
