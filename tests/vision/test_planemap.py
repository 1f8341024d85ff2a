"""Pixel → plane maps: camera model round trip, homography, picklable for the worker."""
from __future__ import annotations

import pickle

import cv2
import numpy as np
import pytest

from cell.vision.planemap import CameraPlane, Homography


def camera() -> CameraPlane:
    K = np.array([[910.0, 0, 405], [0, 912.0, 296], [0, 0, 1]])
    a = np.radians(1.2)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    R_cw = Rz @ np.diag([1.0, -1.0, -1.0])
    return CameraPlane.of(K, (-0.09, 0.05, 0.0006, -0.0004, 0.0), R_cw, (4.0, -3.0, 806.0))


def test_camera_plane_round_trip():
    cam = camera()
    pts = np.array([[0.0, 0.0, 0.0], [250.0, -180.0, 0.0], [-300.0, 200.0, 0.0]])
    px = cam.project(pts)
    back = cam.many(px)
    assert np.allclose(back, pts[:, :2], atol=1e-3)
    # A point on top of a 60 mm object maps correctly only on the 60 mm plane.
    top = np.array([[250.0, -180.0, 60.0]])
    ptop = cam.project(top)
    assert np.allclose(cam.many(ptop, plane_z=60.0), top[:, :2], atol=1e-3)
    assert np.linalg.norm(cam.many(ptop)[0] - top[0, :2]) > 10.0
    cam2 = pickle.loads(pickle.dumps(cam))
    assert cam2(*px[1]) == pytest.approx(tuple(pts[1, :2]), abs=1e-3)


def test_homography():
    src = np.array([[0, 0], [800, 0], [800, 600], [0, 600]], np.float64)
    dst = np.array([[-350, 260], [360, 265], [355, -270], [-345, -262]], np.float64)
    H = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
    h = pickle.loads(pickle.dumps(Homography.of(H)))
    for (u, v), (x, y) in zip(src, dst):
        assert h(u, v) == pytest.approx((x, y), abs=1e-3)
