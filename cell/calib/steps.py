"""Glue for the live calibrate_1..3 steps (pure logic: the controller feeds frames and touches).

* step 1: :class:`CaptureTracker` checks each captured frame (board found? why not?) and keeps a
  coverage readout for the operator; at the end :meth:`CaptureTracker.calibrate` runs Zhang.
* steps 2-3: :func:`touch_log_from_session` turns the recorded touches/counts into a
  :class:`TouchLog` (the same the offline `cell calibrate solve` reads), and
  :func:`solve_and_write` checks, solves and writes the calibration file.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from cell.calib.board import BoardSpec
from cell.calib.calfile import CalibFile, write_calibration
from cell.calib.camera import CameraCalibration, CameraModel, coverage_of, calibrate, detect_corners
from cell.calib.checks import CheckReport, CheckTolerances, check_touches
from cell.calib.solve import CalibResult, solve
from cell.calib.touches import TouchLog


@dataclass
class CaptureFeedback:
    ok: bool
    reason: str  # why the frame is not usable ("" if ok)
    usable: int  # usable frames so far
    coverage: float  # fraction of the field of view reached so far (0..1)
    corners_reached: bool  # every image corner region reached


@dataclass
class CaptureTracker:
    spec: BoardSpec = field(default_factory=BoardSpec)
    frames: list[tuple[str, np.ndarray]] = field(default_factory=list)
    corners: list[np.ndarray] = field(default_factory=list)

    def add(self, name: str, gray: np.ndarray) -> CaptureFeedback:
        det = detect_corners(gray, self.spec)
        self.frames.append((name, gray))
        if det.ok:
            self.corners.append(det.corners)
        size = (gray.shape[1], gray.shape[0])
        cov, hit = coverage_of(self.corners, size) if self.corners else (0.0, False)
        return CaptureFeedback(det.ok, det.reason, len(self.corners), cov, hit)

    def calibrate(self, min_images: int = 10) -> CameraCalibration:
        """Zhang on every frame; the last frame must show the board where it stays for steps 2-3."""
        return calibrate(self.frames, self.spec, min_images=min_images)


def _count(name: str, v: float | Sequence[float], warnings: list[str], spread_counts: float) -> float:
    vals = [float(v)] if np.isscalar(v) else [float(x) for x in v]
    if not vals:
        raise ValueError(f"no encoder count recorded for {name}")
    if max(vals) - min(vals) > spread_counts:
        warnings.append(f"the encoder changed by {max(vals) - min(vals):.0f} counts during {name}: the belt moved "
                        f"between touches — redo that step with the belt stopped")
    return float(np.mean(vals))


def touch_log_from_session(e0: float, e1: float | Sequence[float], e2: float | Sequence[float],
                           upstream: Mapping[int, Sequence[float]], downstream: Mapping[int, Sequence[float]],
                           spec: BoardSpec | None = None, wrap: float | None = None,
                           spread_counts: float = 2.0) -> tuple[TouchLog, list[str]]:
    """Touches keyed by marker number (1..4) -> TouchLog (+ warnings about a moving belt)."""
    warnings: list[str] = []
    missing = sorted(set(range(1, 5)) - set(upstream))
    if missing:
        raise ValueError(f"upstream markers {missing} were not touched")
    if 1 not in downstream:
        raise ValueError("marker 1 was not touched at the downstream line")
    down_ids = [1, 2, 3, 4] if set(downstream) >= {1, 2, 3, 4} else [1]
    log = TouchLog(
        path="(live session)", board=spec or BoardSpec(), e0=float(e0),
        e1=_count("step 2", e1, warnings, spread_counts), e2=_count("step 3", e2, warnings, spread_counts),
        upstream=np.array([upstream[i] for i in range(1, 5)], float),
        downstream=np.array([downstream[i] for i in down_ids], float), wrap=wrap)
    return log, warnings


def solve_and_write(log: TouchLog, calfile: str | Path | None, *, method: str = "joint",
                    camera: CameraModel | None = None, tol: CheckTolerances | None = None,
                    force: bool = False) -> tuple[CheckReport, CalibResult, Path | None]:
    """Check, solve and (if the checks pass, or ``force``) write the calibration file."""
    checks = check_touches(log.touches(), tol)
    res = solve(log.touches(), method)
    path = None
    if calfile is not None and (checks.ok or force):
        cf = CalibFile(res, camera, inputs=log.to_dict(), encoder_wrap=log.wrap)
        path = write_calibration(calfile, cf)
    return checks, res, path


def frames_from(images: Iterable[tuple[str, np.ndarray]]) -> CaptureTracker:
    """A tracker filled from stored frames (offline replay of a step 1)."""
    tr = CaptureTracker()
    for name, img in images:
        tr.add(name, img)
    return tr
