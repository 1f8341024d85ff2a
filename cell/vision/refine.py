"""Box refinement: the object's turned rectangle inside an axis-aligned detector box.

A YOLO box says *what* and roughly *where*, but not how the object lies: a bottle lying at
45° fills a square box, so its width read from the box is half its length — too wide for
the plausible-size check and useless for a gripper that must close across the short edge.
Inside each box (a little enlarged) the belt-background model of the classical detector
finds the object's pixels; the blob that fills the box best gives centre, short edge, long
edge and angle (``cv2.minAreaRect``), and the detector's class and score are kept.  A box
without one clear blob of its own (a pile, an object touching a neighbour, so that the blob
runs out of the box) stays as it was: a rectangle across two objects is worse than none.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector
from cell.vision.detector import RawDetection, from_min_area_rect


@dataclass(frozen=True, slots=True)
class RefineConfig:
    pad_px: int = 8  # the box is enlarged by this much: YOLO boxes are often a little tight
    look_frac: float = 0.5  # outlines are traced this far (of the box size) around it, so an
    # object touching a neighbour shows as one blob running out of the box, and is refused
    min_fill: float = 0.35  # the outline must cover this much of the box …
    min_inside: float = 0.85  # … and lie this much inside the enlarged box


class BoxRefiner:
    """Keeps the belt background model; turns each frame's boxes into turned rectangles."""

    def __init__(self, cfg: RefineConfig = RefineConfig(),
                 segment: ClassicalConfig = ClassicalConfig(model="none", split_touching=False,
                                                            pile_split=False)) -> None:
        self.cfg = cfg
        self._fg = ClassicalDetector(segment)  # only its background model and mask are used

    def refine(self, frame_bgr: np.ndarray, dets: list[RawDetection]) -> list[RawDetection]:
        """``dets`` with turned rectangles where the object's outline is clear.

        Called on every frame, boxes or not: the background model must see them all."""
        mask = self._fg.foreground(frame_bgr)
        return [self._one(mask, d) for d in dets]

    def _one(self, mask: np.ndarray, d: RawDetection) -> RawDetection:
        cfg = self.cfg
        h, w = mask.shape
        x1, y1, x2, y2 = d.box
        lx, ly = cfg.look_frac * (x2 - x1) + cfg.pad_px, cfg.look_frac * (y2 - y1) + cfg.pad_px
        ox, oy = max(int(x1 - lx), 0), max(int(y1 - ly), 0)
        ex, ey = min(int(np.ceil(x2 + lx)), w), min(int(np.ceil(y2 + ly)), h)
        if ex - ox < 4 or ey - oy < 4:
            return d
        roi = np.ascontiguousarray(mask[oy:ey, ox:ex])
        # the enlarged box in ROI pixels
        bx1, by1 = int(x1) - cfg.pad_px - ox, int(y1) - cfg.pad_px - oy
        bx2, by2 = int(np.ceil(x2)) + cfg.pad_px - ox, int(np.ceil(y2)) + cfg.pad_px - oy
        n, lab, stats, cents = cv2.connectedComponentsWithStats(roi, connectivity=8)
        if n <= 1:
            return d
        inner = lab[max(by1, 0):by2, max(bx1, 0):bx2]
        counts = np.bincount(inner.ravel(), minlength=n)
        counts[0] = 0
        k = int(np.argmax(counts))
        box_area = max((x2 - x1) * (y2 - y1), 1.0)
        if (counts[k] < cfg.min_fill * box_area
                or counts[k] < cfg.min_inside * stats[k, cv2.CC_STAT_AREA]):
            return d  # no clear single outline (a pile, touching objects): the box is all we know
        pts = cv2.findNonZero((lab == k).astype(np.uint8))
        (cx, cy), size, ang = cv2.minAreaRect(pts)
        if d.label in self._fg.cfg.centroid_labels:  # irregular (bag): area centroid, as classical
            cx, cy = float(cents[k, 0]), float(cents[k, 1])
        return from_min_area_rect(((cx + ox, cy + oy), size, ang), d.label, d.confidence,
                                  d.class_id, box=d.box)
