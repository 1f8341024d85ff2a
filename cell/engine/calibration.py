"""Loading the calibration the cell runs with (the file at ``paths.calibration``)."""
from __future__ import annotations

from typing import Any

from cell.config.loader import Config
from cell.core.log import get_logger


def load_calibration_or_none(cfg: Config) -> Any:
    """The validated calibration file, plausible for this cell, or None (logged with what to do)
    — the cell then refuses to run (fault ``calibration_missing``) until one is installed."""
    from cell.calib.calfile import CalibFileError
    from cell.calib.plausible import load_for_cell

    path = cfg.paths.calibration
    try:
        return load_for_cell(path, cfg)
    except CalibFileError as exc:
        get_logger().error("calibration.invalid", path=str(path), error=str(exc),
                           advice="run `cell calibrate` or `cell calibrate solve TOUCHES.yaml --write`")
        return None
