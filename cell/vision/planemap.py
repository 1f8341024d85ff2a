"""Picklable pixel → belt-plane maps for the target filter (the worker is spawned).

The calibration area provides the cell's real map; these are the two usual forms of it:
a plane homography, and a full camera model (intrinsics, distortion, pose) intersected
with the belt plane.  Any callable ``(u, v) -> (x_mm, y_mm)`` works in the filter.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Homography:
    """``[x, y, 1] ~ H [u, v, 1]`` (undistorted pixels unless ``K``/``dist`` are given)."""

    H: tuple[tuple[float, float, float], ...]
    K: tuple[tuple[float, float, float], ...] | None = None
    dist: tuple[float, ...] | None = None

    @staticmethod
    def of(H: np.ndarray, K: np.ndarray | None = None,
           dist: np.ndarray | None = None) -> Homography:
        return Homography(tuple(map(tuple, np.asarray(H, float))),
                          None if K is None else tuple(map(tuple, np.asarray(K, float))),
                          None if dist is None else tuple(np.asarray(dist, float).ravel()))

    def __call__(self, u: float, v: float) -> tuple[float, float]:
        if self.K is not None:
            p = cv2.undistortPoints(np.array([[[u, v]]], np.float64), np.array(self.K),
                                    np.array(self.dist or (0.0,) * 5), P=np.array(self.K))
            u, v = float(p[0, 0, 0]), float(p[0, 0, 1])
        H = self.H
        w = H[2][0] * u + H[2][1] * v + H[2][2]
        return ((H[0][0] * u + H[0][1] * v + H[0][2]) / w,
                (H[1][0] * u + H[1][1] * v + H[1][2]) / w)


@dataclass(frozen=True)
class CameraPlane:
    """Pinhole + OpenCV distortion; a pixel's ray meets the plane ``z = plane_z``.

    ``R_cw`` rotates plane-frame vectors into the camera frame; ``centre`` is the camera
    centre in the plane frame.  ``plane_z`` > 0 maps onto a plane above the belt (the
    top of an object of that height) — the same pixel, measured where it really is.
    """

    K: tuple[tuple[float, float, float], ...]
    dist: tuple[float, ...]
    R_cw: tuple[tuple[float, float, float], ...]
    centre: tuple[float, float, float]
    plane_z: float = 0.0

    @staticmethod
    def of(K: np.ndarray, dist: np.ndarray | tuple[float, ...], R_cw: np.ndarray,
           centre: np.ndarray, plane_z: float = 0.0) -> CameraPlane:
        return CameraPlane(tuple(map(tuple, np.asarray(K, float))),
                           tuple(float(d) for d in np.asarray(dist, float).ravel()),
                           tuple(map(tuple, np.asarray(R_cw, float))),
                           tuple(float(c) for c in np.asarray(centre, float).ravel()),
                           float(plane_z))

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit-depth ray directions (N, 3) in the plane frame for pixels (N, 2)."""
        n = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(-1, 1, 2),
                                np.array(self.K), np.array(self.dist)).reshape(-1, 2)
        rc = np.column_stack([n, np.ones(len(n))])
        return rc @ np.array(self.R_cw)  # R_cw.T @ r for each row

    def many(self, uv: np.ndarray, plane_z: float | None = None) -> np.ndarray:
        z = self.plane_z if plane_z is None else plane_z
        r = self.rays(uv)
        c = np.array(self.centre)
        s = (z - c[2]) / r[:, 2]
        return c[:2] + r[:, :2] * s[:, None]

    def __call__(self, u: float, v: float) -> tuple[float, float]:
        p = self.many(np.array([[u, v]]))[0]
        return float(p[0]), float(p[1])

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """Plane-frame points (N, 3) → pixels (N, 2)."""
        R = np.array(self.R_cw)
        t = -R @ np.array(self.centre)
        rvec, _ = cv2.Rodrigues(R)
        px, _ = cv2.projectPoints(np.asarray(xyz, np.float64).reshape(-1, 1, 3), rvec, t,
                                  np.array(self.K), np.array(self.dist))
        return px.reshape(-1, 2)
