"""The common detector interface: a BGR frame in, pixel-space detections out.

Detectors know nothing about the belt plane; the target filter maps pixels to millimetres
through the calibration's pixel→plane map.  Each detector also keeps the duration of its
last call's stages so the benchmark (and the worker's statistics) can report them.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

# The cell's default label set (recipes map detector labels to categories).
LABELS: tuple[str, ...] = (
    "plastic_bottle",
    "glass_bottle",
    "metal_can",
    "carton",
    "bag",
    "fruit",
    "other",
)


@dataclass(frozen=True, slots=True)
class RawDetection:
    """One object in pixel coordinates.

    ``rect`` is the rotated rectangle ``((cx, cy), (w, h), angle)`` in OpenCV's
    ``minAreaRect`` convention; ``box`` is the axis-aligned ``(x1, y1, x2, y2)``.
    ``width_px`` is the short edge, ``length_px`` the long one, and ``angle_deg`` is the
    direction of the short edge (the axis the gripper closes along), in (-90, 90],
    measured from the image +u axis towards +v.
    """

    label: str
    confidence: float
    class_id: int
    box: tuple[float, float, float, float]
    cx: float
    cy: float
    width_px: float
    length_px: float
    angle_deg: float

    def corners(self) -> np.ndarray:
        """The rotated rectangle's four corners (4, 2), in order around the rectangle."""
        a = math.radians(self.angle_deg)
        su = np.array([math.cos(a), math.sin(a)]) * (self.width_px / 2.0)  # short axis
        lu = np.array([-math.sin(a), math.cos(a)]) * (self.length_px / 2.0)  # long axis
        c = np.array([self.cx, self.cy])
        return np.array([c + su + lu, c - su + lu, c - su - lu, c + su - lu])


@dataclass(frozen=True, slots=True)
class StageTimes:
    """Durations of the last ``detect`` call, nanoseconds."""

    pre_ns: int = 0
    infer_ns: int = 0
    post_ns: int = 0


@runtime_checkable
class Detector(Protocol):
    names: tuple[str, ...]
    last_times: StageTimes

    def detect(self, frame_bgr: np.ndarray) -> list[RawDetection]: ...


def wrap_angle_deg(a: float) -> float:
    """Fold an axis direction (180° periodic) into (-90, 90]."""
    a = math.fmod(a, 180.0)
    if a <= -90.0:
        a += 180.0
    elif a > 90.0:
        a -= 180.0
    return a


def from_min_area_rect(
    rect: tuple[tuple[float, float], tuple[float, float], float],
    label: str,
    confidence: float,
    class_id: int,
    box: tuple[float, float, float, float] | None = None,
) -> RawDetection:
    """Build a detection from ``cv2.minAreaRect`` output, choosing the short edge."""
    (cx, cy), (w, h), ang = rect
    # OpenCV: edge "w" runs along direction ``ang``; "h" is perpendicular to it.
    if w <= h:
        short, long_, short_dir = w, h, ang
    else:
        short, long_, short_dir = h, w, ang + 90.0
    if box is None:
        a = math.radians(short_dir)
        hu = abs(math.cos(a)) * short / 2 + abs(math.sin(a)) * long_ / 2
        hv = abs(math.sin(a)) * short / 2 + abs(math.cos(a)) * long_ / 2
        box = (cx - hu, cy - hv, cx + hu, cy + hv)
    return RawDetection(
        label=label,
        confidence=float(confidence),
        class_id=int(class_id),
        box=tuple(float(b) for b in box),  # type: ignore[arg-type]
        cx=float(cx),
        cy=float(cy),
        width_px=float(short),
        length_px=float(long_),
        angle_deg=wrap_angle_deg(float(short_dir)),
    )


def from_box(
    x1: float, y1: float, x2: float, y2: float, label: str, confidence: float, class_id: int
) -> RawDetection:
    """An axis-aligned box: the short edge is horizontal (0°) or vertical (90°)."""
    w, h = x2 - x1, y2 - y1
    short, long_, ang = (w, h, 0.0) if w <= h else (h, w, 90.0)
    return RawDetection(
        label=label,
        confidence=float(confidence),
        class_id=int(class_id),
        box=(float(x1), float(y1), float(x2), float(y2)),
        cx=float((x1 + x2) / 2),
        cy=float((y1 + y2) / 2),
        width_px=float(short),
        length_px=float(long_),
        angle_deg=ang,
    )
