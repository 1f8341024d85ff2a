"""Synthetic belt frames with known truth, for tests and for runs without the simulator.

A top-down camera over a plain belt: objects are coloured rotated rectangles/ellipses
moving along +u.  This is the vision area's own test bed, not the plant simulator: it
has no lens model and no world, only enough to exercise sources, detectors and the
worker.  The truth it returns is used only by tests and the benchmark.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

# Per label: BGR colour, shape ("rect" or "ellipse"), (short, long) size in mm.
STYLE: dict[str, tuple[tuple[int, int, int], str, tuple[float, float]]] = {
    "plastic_bottle": ((230, 200, 120), "rect", (65.0, 200.0)),
    "glass_bottle": ((60, 140, 40), "rect", (70.0, 220.0)),
    "metal_can": ((190, 190, 200), "rect", (66.0, 120.0)),
    "carton": ((40, 170, 240), "rect", (90.0, 150.0)),
    "bag": ((200, 60, 200), "ellipse", (120.0, 180.0)),
    "fruit": ((30, 60, 220), "ellipse", (70.0, 80.0)),
    "other": ((250, 250, 250), "ellipse", (50.0, 60.0)),
}


@dataclass(slots=True)
class SynthObject:
    label: str
    x_mm: float  # along the belt, from the image's left edge at t = 0
    y_mm: float  # across, from the image's top edge
    angle_deg: float  # long axis direction
    short_mm: float
    long_mm: float
    oid: int = 0


@dataclass(slots=True)
class SynthBelt:
    """A belt seen from above at ``mm_per_px``, moving ``speed_mm_s`` along +u."""

    size: tuple[int, int] = (800, 600)  # (width, height) px
    mm_per_px: float = 0.75
    speed_mm_s: float = 104.0
    fps: float = 30.0
    spacing_mm: float = 260.0
    seed: int = 1
    belt_bgr: tuple[int, int, int] = (70, 72, 68)
    noise: float = 4.0
    realtime: bool = False
    objects: list[SynthObject] = field(default_factory=list)
    _i: int = 0
    _rng: np.random.Generator | None = None
    _t0_ns: int = 0
    _next_x: float = 0.0
    _spawned: int = 0

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        self._t0_ns = time.monotonic_ns()
        self._next_x = -100.0

    def px_to_mm(self, u: float, v: float) -> tuple[float, float]:
        """The camera's true pixel → belt-plane map at t = 0 of the image frame."""
        return (u * self.mm_per_px, v * self.mm_per_px)

    def _spawn(self, belt_offset: float) -> None:
        rng = self._rng
        assert rng is not None
        labels = list(STYLE)
        while self._next_x + belt_offset > -400.0:  # keep objects queued upstream
            lab = labels[int(rng.integers(len(labels)))]
            _, _, (s, ln) = STYLE[lab]
            k = float(rng.uniform(0.9, 1.1))
            h_mm = self.size[1] * self.mm_per_px
            self.objects.append(SynthObject(
                lab, self._next_x, float(rng.uniform(ln / 2 + 10, h_mm - ln / 2 - 10)),
                float(rng.uniform(-60, 60)), s * k, ln * k, self._spawned + 1))
            self._spawned += 1
            self._next_x -= self.spacing_mm * float(rng.uniform(0.8, 1.2))

    def render(self, t_s: float) -> tuple[np.ndarray, list[tuple[str, float, float, float]]]:
        """Frame at time ``t_s``, and truth ``(label, x_mm, y_mm, angle)`` in image mm."""
        img, objs = self.render_objects(t_s)
        return img, [(o.label, o.x_mm, o.y_mm, o.angle_deg) for o in objs]

    def render_objects(self, t_s: float) -> tuple[np.ndarray, list[SynthObject]]:
        """Frame at time ``t_s`` and the objects drawn, positioned at that time."""
        w, h = self.size
        off = self.speed_mm_s * t_s
        self._spawn(off)
        rng = self._rng
        assert rng is not None
        img = np.empty((h, w, 3), np.uint8)
        img[:] = self.belt_bgr
        truth = []
        s = 1.0 / self.mm_per_px
        for ob in self.objects:
            x = ob.x_mm + off
            if x - ob.long_mm > w * self.mm_per_px + 50:
                continue
            colour, shape, _ = STYLE[ob.label]
            centre = (x * s, ob.y_mm * s)
            axes = (ob.long_mm * s, ob.short_mm * s)
            if shape == "rect":
                pts = cv2.boxPoints((centre, axes, ob.angle_deg))
                cv2.fillConvexPoly(img, np.round(pts * 16).astype(np.int32), colour,
                                   cv2.LINE_AA, 4)
            else:
                cv2.ellipse(img, (round(centre[0] * 16), round(centre[1] * 16)),
                            (round(axes[0] * 8), round(axes[1] * 8)), ob.angle_deg, 0, 360,
                            colour, -1, cv2.LINE_AA, 4)
            truth.append(SynthObject(ob.label, x, ob.y_mm, ob.angle_deg, ob.short_mm,
                                     ob.long_mm, ob.oid))
        self.objects = [o for o in self.objects
                        if o.x_mm + off - o.long_mm <= w * self.mm_per_px + 50]
        if self.noise > 0:
            n = rng.normal(0, self.noise, (h, w, 1)).astype(np.int16)
            img = np.clip(img.astype(np.int16) + n, 0, 255).astype(np.uint8)
        return img, truth

    def grab(self) -> tuple[np.ndarray, int]:
        """Next frame and its exposure time (a ``CallableSource`` callable)."""
        t_ns = self._t0_ns + int(self._i * 1e9 / self.fps)
        if self.realtime:
            wait = t_ns - time.monotonic_ns()
            if wait > 0:
                time.sleep(wait / 1e9)
        img, _ = self.render((t_ns - self._t0_ns) * 1e-9)
        self._i += 1
        return img, t_ns


def synth_source(fps: float = 30.0, speed_mm_s: float = 104.0, seed: int = 1,
                 realtime: bool = True, fail: str = "", cut_after: int = 0):  # -> CallableSource
    """A picklable factory target for the worker: a real-time synthetic camera.

    ``fail`` makes opening the camera raise ``OSError(fail)``, and ``cut_after`` (> 0) cuts
    the feed after that many frames: no frame from then on, the source still open (for
    supervisor and camera-health tests).
    """
    from cell.vision.source import CallableSource

    if fail:
        raise OSError(fail)
    belt = SynthBelt(fps=fps, speed_mm_s=speed_mm_s, seed=seed, realtime=realtime)
    if cut_after <= 0:
        return CallableSource(belt.grab)
    left = [cut_after]

    def grab():  # noqa: ANN202
        if left[0] <= 0:
            return None
        got = belt.grab()
        if got is not None:
            left[0] -= 1
        return got
    return CallableSource(grab)


def synth_px_to_mm(u: float, v: float, mm_per_px: float = 0.75) -> tuple[float, float]:
    return (u * mm_per_px, v * mm_per_px)


def angle_axis_diff(a: float, b: float) -> float:
    """Smallest difference between two axis directions (180° periodic), degrees."""
    d = math.fmod(a - b, 180.0)
    return abs(d + 180.0 if d < -90 else d - 180.0 if d > 90 else d)


class SynthFeed:
    """The synthetic belt as a benchmark feed (``cell bench vision --source synth``)."""

    def __init__(self, fps: float = 15.0, speed_mm_s: float = 104.0, seed: int = 1) -> None:
        self.belt = SynthBelt(fps=fps, speed_mm_s=speed_mm_s, seed=seed)
        self.name = "synth"
        self.fps = fps
        self.belt_speed_mm_s = speed_mm_s
        self.belt_direction_deg = 0.0
        self.pixel_to_plane = self.belt.px_to_mm
        self._t0 = time.monotonic_ns()

    def frame(self, t_s: float):  # -> FeedFrame
        from cell.bench.feed import FeedFrame, TruthObject

        img, objs = self.belt.render_objects(t_s)
        w_mm = self.belt.size[0] * self.belt.mm_per_px
        h_mm = self.belt.size[1] * self.belt.mm_per_px
        truth = []
        for o in objs:
            r = o.long_mm / 2 + 2
            truth.append(TruthObject(o.oid, o.label, o.x_mm, o.y_mm,
                                     r < o.x_mm < w_mm - r and r < o.y_mm < h_mm - r,
                                     o.short_mm, o.long_mm))
        return FeedFrame(img, self._t0 + int(t_s * 1e9), tuple(truth))
