"""The simulated camera: a pinhole with OpenCV distortion at its true pose, and frame timing.

Frames are exposed every ``1/fps`` on the world's virtual clock; a frame's timestamp is the
*middle of its exposure* (the instant the belt position must be taken at).  The frame is then
delivered ``latency_ms`` later plus a non-negative jitter (half-normal, σ = ``jitter_ms``),
never before the previous frame (a camera's transport keeps order).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from cell.sim.scenario import CameraSpec

if TYPE_CHECKING:
    from cell.sim.world import World

NS = 1_000_000_000


@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # H x W x 3, uint8, BGR
    t_exposure_ns: int  # middle of the exposure, world clock
    t_delivered_ns: int  # when it reaches the vision worker
    seq: int


class CameraModel:
    """Projection of the true camera (belt plane ↔ pixels), with precomputed pixel rays."""

    def __init__(self, spec: CameraSpec):
        self.spec = spec
        self.K = spec.K
        self.dist = np.array(spec.dist, dtype=float)
        self.rvec, self.tvec = spec.rvec_tvec
        self._plane: tuple[np.ndarray, np.ndarray] | None = None

    def project(self, pts_w: np.ndarray) -> np.ndarray:
        """World points (n, 3) → distorted pixel coordinates (n, 2)."""
        p = np.asarray(pts_w, dtype=np.float64).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(p, self.rvec, self.tvec, self.K, self.dist)
        return uv.reshape(-1, 2)

    def pixels_to_plane(self, uv: np.ndarray, z: float = 0.0) -> np.ndarray:
        """Distorted pixels (n, 2) → world points on the plane z_w = ``z`` (n, 2)."""
        pts = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
        n = cv2.undistortPoints(pts, self.K, self.dist, criteria=crit).reshape(-1, 2)
        # polish: a few fixed-point steps against the forward model (exact to ~1e-6 px)
        target = pts.reshape(-1, 2)
        for _ in range(3):
            p3 = np.concatenate([n, np.ones((len(n), 1))], 1).reshape(-1, 1, 3)
            uv, _ = cv2.projectPoints(p3, np.zeros(3), np.zeros(3), self.K, self.dist)
            err = target - uv.reshape(-1, 2)
            n = n + err / np.array([self.K[0, 0], self.K[1, 1]])
        d_c = np.concatenate([n, np.ones((len(n), 1))], 1)
        d_w = d_c @ self.spec.R_cw  # R_cw^T d_c, row-wise
        C = self.spec.centre_w
        t = (z - C[2]) / d_w[:, 2]
        return C[:2] + d_w[:, :2] * t[:, None]

    def plane_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Belt-plane world X and Y (mm) seen by every output pixel (H x W float64 each)."""
        if self._plane is None:
            # exact on an 8-px grid, bicubic spline in between (smooth maps: error ~1e-6 mm)
            from scipy.interpolate import RectBivariateSpline
            w, h, st = self.spec.width, self.spec.height, 8
            us = np.arange(0, w + st, st, dtype=np.float64)
            vs = np.arange(0, h + st, st, dtype=np.float64)
            U, V = np.meshgrid(us, vs)
            xy = self.pixels_to_plane(np.stack([U.ravel(), V.ravel()], 1))
            ui, vi = np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)
            X = RectBivariateSpline(vs, us, xy[:, 0].reshape(U.shape))(vi, ui)
            Y = RectBivariateSpline(vs, us, xy[:, 1].reshape(U.shape))(vi, ui)
            self._plane = (X, Y)
        return self._plane


class Camera:
    """Exposes frames of a world on its clock and delivers them with latency and jitter."""

    def __init__(self, world: "World", rng: np.random.Generator, t_first_ns: int | None = None):
        from cell.sim.render import Renderer
        self.world = world
        self.spec = world.geometry.camera
        self.model = CameraModel(self.spec)
        self.rng = rng
        self.renderer = Renderer(self.model, world.scenario, rng)
        self.period_ns = int(round(NS / self.spec.fps))
        self.next_exposure_ns = world.t_ns + (self.period_ns if t_first_ns is None else t_first_ns)
        self.seq = 0
        self.in_flight: deque[Frame] = deque()
        self._last_delivery = 0
        self.enabled = True
        self._exposure_travel: dict[int, float] = {}  # seq -> belt travel (truth, benchmarks only)

    def expose(self, t_ns: int, travel: float | None = None) -> None:
        self.next_exposure_ns = t_ns + self.period_ns
        if not self.enabled:
            return
        img = self.renderer.render(self.world, t_ns, travel)
        jitter = abs(self.rng.normal(0.0, self.spec.jitter_ms)) if self.spec.jitter_ms > 0 else 0.0
        t_del = max(t_ns + int((self.spec.latency_ms + jitter) * 1e6), self._last_delivery)
        self._last_delivery = t_del
        self.seq += 1
        self._exposure_travel[self.seq] = self.world.travel if travel is None else travel
        if len(self._exposure_travel) > 512:
            self._exposure_travel.pop(next(iter(self._exposure_travel)))
        self.in_flight.append(Frame(img, t_ns, t_del, self.seq))

    def truth_of(self, frame: Frame) -> list[dict]:
        """What really was in a frame (benchmarks only — never hand this to the controller):
        each visible object's id, label and pixel box of its top and footprint outline."""
        from cell.sim.objects import footprint
        travel = self._exposure_travel.get(frame.seq)
        if travel is None:
            return []
        out = []
        w, h = self.spec.width, self.spec.height
        for o in self.world.objects:
            if o.state != "belt":
                continue
            poly = footprint(o, o.bx + travel, o.y, 16)
            pts = np.concatenate([np.c_[poly, np.full(len(poly), o.base_z)],
                                  np.c_[poly, np.full(len(poly), o.top_z)]])
            uv = self.model.project(pts)
            u0, v0 = uv.min(0)
            u1, v1 = uv.max(0)
            if u1 < 0 or v1 < 0 or u0 >= w or v0 >= h:
                continue
            top = uv[len(poly):].mean(0)
            out.append({"oid": o.oid, "label": o.label, "distractor": o.distractor,
                        "box": (float(max(u0, 0)), float(max(v0, 0)), float(min(u1, w - 1)), float(min(v1, h - 1))),
                        "top_uv": (float(top[0]), float(top[1])),
                        "x_mm": o.bx + travel, "y_mm": o.y, "yaw_deg": o.yaw,
                        "width_mm": o.width, "length_mm": o.length, "height_mm": o.height,
                        "clipped": bool(u0 < 0 or v0 < 0 or u1 >= w or v1 >= h)})
        return out

    def deliver(self, t_ns: int, out: deque) -> None:
        while self.in_flight and self.in_flight[0].t_delivered_ns <= t_ns:
            out.append(self.in_flight.popleft())
