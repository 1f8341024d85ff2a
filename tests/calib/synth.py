"""Synthetic board photographs for the camera tests (our own renderer, not cell/sim's)."""
from __future__ import annotations

import cv2
import numpy as np

from cell.calib.board import BoardSpec, render_board, page_origin_mm

SIZE = (800, 600)
K = np.array([[700.0, 0.0, 405.0], [0.0, 700.0, 296.0], [0.0, 0.0, 1.0]])
DIST = np.array([-0.22, 0.08, 0.0008, -0.0005, -0.015])
PX_PER_MM = 6.0


def _page() -> tuple[np.ndarray, tuple[float, float]]:
    return render_board(BoardSpec(), dpi=PX_PER_MM * 25.4), page_origin_mm(BoardSpec())


def rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.radians([rx, ry, rz]))
    return R


SS = 2  # supersampling


def pixel_rays(K: np.ndarray = K, dist: np.ndarray = DIST, size: tuple[int, int] = SIZE) -> np.ndarray:
    """Ideal camera rays of every (supersampled) pixel — the same for every pose of one camera."""
    w, h = size
    u, v = np.meshgrid((np.arange(w * SS) + 0.5) / SS - 0.5, (np.arange(h * SS) + 0.5) / SS - 0.5)
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    xy = cv2.undistortPoints(pts, K, dist, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 60, 1e-12))
    xy = xy.reshape(-1, 2)
    return np.concatenate([xy, np.ones((len(xy), 1))], axis=1)


def render(R: np.ndarray, t: np.ndarray, rays: np.ndarray, size: tuple[int, int] = SIZE,
           blur: float = 0.0, noise: float = 2.0, seed: int = 0) -> np.ndarray:
    """Image of the A4 board (board -> camera pose R, t) on a mid-grey belt, with distortion."""
    page, (ox, oy) = _page()
    w, h = size
    ss = SS
    d_b = rays @ R  # R.T applied to each ray
    o_b = -R.T @ t
    s = -o_b[2] / d_b[:, 2]
    pb = o_b[:2] + s[:, None] * d_b[:, :2]
    mx = ((pb[:, 0] + ox) * PX_PER_MM - 0.5).reshape(h * ss, w * ss).astype(np.float32)
    my = ((pb[:, 1] + oy) * PX_PER_MM - 0.5).reshape(h * ss, w * ss).astype(np.float32)
    img = cv2.remap(page, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=90)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA).astype(np.float64)
    img = 40 + img * (200 / 255.0)  # print contrast
    if blur > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    img += np.random.default_rng(seed).normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def poses(n: int = 16) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses spread over the field of view, tilted, about 0.6 m away."""
    rng = np.random.default_rng(7)
    out = []
    grid = [(-1, -1), (1, -1), (-1, 1), (1, 1), (0, 0), (-1, 0), (1, 0), (0, -1), (0, 1), (0.5, 0.5), (-0.5, 0.5),
            (-1.12, -1.18), (1.12, -1.18), (-1.12, 1.18), (1.12, 1.18), (0, 0)]
    for k in range(n):
        gx, gy = grid[k % len(grid)]
        rx, ry, rz = rng.uniform(-18, 18), rng.uniform(-18, 18), rng.uniform(-15, 15)
        if k == n - 1:
            rx, ry, rz = 0.0, 0.0, 3.0  # last image: the board lying flat on the belt
        R = rotation(rx, ry, rz)  # board z into the belt = along the optical axis when flat
        z = 620.0
        c = np.array([gx * 225.0, gy * 150.0, z])  # where the board centre should be (camera frame)
        t = c - R @ np.array([90.0, 60.0, 0.0])
        out.append((R, t))
    return out
