"""What of the configuration the robot must reach, checked against its workspace and kinematics.

The configuration loader checks each option alone (a bin's height against the workspace's z
range); the full rule — the server's frame rule, the radius and the Delta's joint solutions —
lives here, in the kinematics, so ``cell check`` and every start-up refuse a bin or a home the
robot cannot reach, by file, line and option.  Duck-typed on ``cell.config.loader.Config``.
"""
from __future__ import annotations

from typing import Any

from cell.config.dsl import ConfigError, Mark, Problem
from cell.kin.fromconfig import workspace_from


def reach_problems(cfg: Any) -> list[Problem]:
    """Every configured point the robot must stand at (home, the bins) that it cannot reach."""
    ws = workspace_from(cfg.robot)
    out: list[Problem] = []

    def need(what: str, xyz: tuple[float, float, float], mark: Mark | None, option: str) -> None:
        why = ws.check(*xyz, 0.0)
        if why is None:
            return
        rule = (f"{what} [{', '.join(f'{v:g}' for v in xyz)}] is outside the robot's workspace ({why}): "
                f"move it within reach, or correct robot.workspace / robot.kinematics")
        out.append(mark.problem(rule) if mark is not None else Problem(str(cfg.file), 1, 1, option, rule))

    need("home", cfg.robot.home, cfg.robot.home_mark, "robot.home")
    for name, b in cfg.bins.items():
        need(f"bin {name!r}", b.at, b.at_mark, f"bins.{name}.at")
    return out


def require_reachable(cfg: Any) -> None:
    """Raise :class:`ConfigError` naming every point the robot cannot reach."""
    problems = reach_problems(cfg)
    if problems:
        raise ConfigError(problems)
