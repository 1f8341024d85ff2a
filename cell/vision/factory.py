"""Wiring for the cell: ``cell.yaml`` values → a picklable :class:`WorkerConfig`.

The factories are ``functools.partial`` objects of module-level functions, so the spawned
worker process can rebuild the camera and the detector itself.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np

from cell.vision.detectors import make_detector
from cell.vision.filter import FilterConfig, PixelToPlane
from cell.vision.source import open_source
from cell.vision.worker import WorkerConfig


def worker_config(
    *,
    detector: str = "classical",
    model: str = "",
    labels: str = "",
    threads: int = 1,
    min_confidence: float = 0.5,
    source: str = "0",
    latency_ms: float = 0.0,
    fps: float | None = None,
    size: tuple[int, int] | None = None,
    sim: Callable[[], tuple[np.ndarray, int | None] | None] | None = None,
    record: str = "",
    pixel_to_plane: PixelToPlane,
    belt_speed_mm_s: float | None = None,
    belt_direction_deg: float = 0.0,
    belt_width_mm: float | None = None,
    belt_centre_across_mm: float = 0.0,
    camera_centre_mm: tuple[float, float, float] | None = None,
    emit: str = "settled",
    queue_size: int = 32,
) -> WorkerConfig:
    """Everything from ``vision:`` and the camera device in ``cell.yaml`` plus calibration.

    ``pixel_to_plane`` and ``sim`` must be picklable (module-level callables or objects
    such as :class:`cell.vision.planemap.CameraPlane`).  The ROI is the belt between its
    edges (``belt_width_mm`` about ``belt_centre_across_mm``, across the belt direction).
    """
    half = (belt_width_mm / 2.0) if belt_width_mm else math.inf
    fcfg = FilterConfig(
        belt_direction_deg=belt_direction_deg,
        belt_speed_mm_s=belt_speed_mm_s,
        roi_across_mm=(belt_centre_across_mm - half, belt_centre_across_mm + half),
        min_confidence=min_confidence,
        camera_centre_mm=camera_centre_mm,
        emit=emit,
    )
    return WorkerConfig(
        source_factory=functools.partial(open_source, source, latency_ms, fps, size, sim, record),
        detector_factory=functools.partial(make_detector, detector, model, labels, threads),
        pixel_to_plane=pixel_to_plane,
        filter=fcfg,
        queue_size=queue_size,
        threads=threads,
    )
