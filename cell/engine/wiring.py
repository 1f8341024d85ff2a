"""Wiring from configuration: the planner and the controller a configuration and a calibration give."""
from __future__ import annotations

from typing import Any

from cell.config.loader import Config
from cell.control.controller import Controller, Planner
from cell.kin.reach import require_reachable


def build_planner(cfg: Config, calibration: Any, *, synthetic_targets: int | None = None) -> Planner:
    """The real belt-tracking planner when a calibration is given, else a synthetic one."""
    from cell.track.synthetic import SyntheticPlanner

    if calibration is None:
        return SyntheticPlanner(cfg, synthetic_targets or 50)
    from cell.track.planner import TrackingPlanner
    from cell.track.window import require_window_in_reach

    results = calibration.results() if hasattr(calibration, "results") else (calibration,)
    for place, result in zip(cfg.robots, results):  # a window a robot cannot reach would never be picked
        require_window_in_reach(cfg, result, place=place)
    # the search for the next pick runs outside the step (cell.engine.slackplan)
    return TrackingPlanner(cfg, results if len(cfg.robots) > 1 else results[0], deferred=True)


def build_controller(cfg: Config, calibration: Any, synthetic: bool) -> Controller:
    require_reachable(cfg)  # a bin or a home out of reach is a configuration error, before any motion
    planner = build_planner(cfg, None if synthetic else calibration)
    return Controller(cfg, planner, calibrated=synthetic or calibration is not None)
