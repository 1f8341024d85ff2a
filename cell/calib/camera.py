"""Camera calibration (Zhang, OpenCV) from board images, and the pixel -> belt-plane map H.

H is the paper's eq. 20 with the board frame of the *last* image (the board then stays on the
belt until step 3, so that frame is F_C).  Pixels are undistorted by iterating the forward
distortion model to 1e-9 px (OpenCV's default 5 fixed-point steps leave tenths of a pixel
at strongly distorted image corners).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import cv2
import numpy as np

from cell.calib.board import BoardSpec

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass
class CameraModel:
    """Intrinsics + distortion and the board pose of the last image (board -> camera)."""

    K: np.ndarray  # 3x3
    dist: np.ndarray  # OpenCV distortion coefficients
    image_size: tuple[int, int]  # (width, height)
    R: np.ndarray  # 3x3 board -> camera
    t: np.ndarray  # (3,) board -> camera, mm
    rms_px: float = 0.0

    def undistort(self, uv: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Pixels -> ideal normalised image coordinates (x/z, y/z), Newton-refined."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), self.K, self.dist, criteria=crit).reshape(-1, 2)
        h = 1e-6
        for _ in range(iterations):
            f0 = self._distort(xy)
            r = f0 - uv
            if np.max(np.abs(r)) < 1e-9:
                break
            jx = (self._distort(xy + [h, 0.0]) - f0) / h
            jy = (self._distort(xy + [0.0, h]) - f0) / h
            a, b, c, d = jx[:, 0], jy[:, 0], jx[:, 1], jy[:, 1]
            det = a * d - b * c
            xy = xy - np.stack([(d * r[:, 0] - b * r[:, 1]) / det, (-c * r[:, 0] + a * r[:, 1]) / det], axis=1)
        return xy

    def _distort(self, xy: np.ndarray) -> np.ndarray:
        pts = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        out, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, self.dist)
        return out.reshape(-1, 2)

    def pixel_to_board(self, uv: np.ndarray) -> np.ndarray:
        """Paper eq. 20: pixels -> points (x, y, 0) on the board plane of the last image, mm."""
        xy = self.undistort(uv)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)  # camera frame directions
        Rt = self.R.T
        d_b = rays @ Rt.T  # ray directions in the board frame
        o_b = -Rt @ self.t  # camera centre in the board frame
        s = -o_b[2] / d_b[:, 2]
        p = o_b + s[:, None] * d_b
        p[:, 2] = 0.0
        return p

    def board_to_pixel(self, pts: np.ndarray) -> np.ndarray:
        rvec, _ = cv2.Rodrigues(self.R)
        out, _ = cv2.projectPoints(np.asarray(pts, float).reshape(-1, 3), rvec, self.t.astype(float), self.K, self.dist)
        return out.reshape(-1, 2)

    @property
    def H(self) -> np.ndarray:
        """3x3 homography from *undistorted normalised* coordinates to board (x, y, 1)."""
        M = np.column_stack([self.R[:, 0], self.R[:, 1], self.t])
        H = np.linalg.inv(M)
        return H / H[2, 2]

    def to_dict(self) -> dict[str, Any]:
        return {"K": self.K.tolist(), "dist": np.ravel(self.dist).tolist(), "image_size": list(self.image_size),
                "R_board": self.R.tolist(), "t_board_mm": np.ravel(self.t).tolist(), "rms_px": self.rms_px}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraModel":
        return cls(np.array(d["K"], float), np.array(d["dist"], float), tuple(int(v) for v in d["image_size"]),
                   np.array(d["R_board"], float), np.array(d["t_board_mm"], float), float(d.get("rms_px", 0.0)))


@dataclass
class Detection:
    ok: bool
    corners: np.ndarray | None  # (n, 2) in board order (x fastest), first = board origin
    method: str = ""  # "sb" | "classic"
    reason: str = ""
    roughness_px: float = float("nan")


@dataclass
class ImageReport:
    name: str
    accepted: bool
    reason: str = ""
    method: str = ""
    reproj_rms_px: float = float("nan")


@dataclass
class CameraCalibration:
    model: CameraModel
    images: list[ImageReport] = field(default_factory=list)
    coverage: float = 0.0  # fraction of the image grid cells the corners reached
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"camera": self.model.to_dict(), "coverage": self.coverage, "warnings": self.warnings,
                "images": [vars(i) for i in self.images]}


class CameraCalibrationError(RuntimeError):
    pass


def _roughness(c: np.ndarray, pattern: tuple[int, int]) -> float:
    """RMS distance of the corners from a quadratic fit along each row and column.

    Lens distortion bends lines smoothly; detection noise does not — so a lower value is
    the better of two corner sets of the same image.
    """
    nx, ny = pattern
    g = c.reshape(ny, nx, 2)
    res = []
    for line in list(g) + list(g.transpose(1, 0, 2)):
        s = np.arange(len(line))
        for k in range(2):
            coef = np.polyfit(s, line[:, k], 2)
            res.append(line[:, k] - np.polyval(coef, s))
    return float(np.sqrt(np.mean(np.concatenate(res) ** 2)))


def _sample(gray: np.ndarray, p: np.ndarray) -> float:
    x, y = int(round(p[0])), int(round(p[1]))
    h, w = gray.shape
    if not (1 <= x < w - 1 and 1 <= y < h - 1):
        return float("nan")
    return float(gray[y - 1:y + 2, x - 1:x + 2].mean())


def _canonical(gray: np.ndarray, c: np.ndarray, pattern: tuple[int, int]) -> np.ndarray:
    """Order corners so the first is the board origin: square (-10, -10) outside it is black."""
    nx, ny = pattern
    g = c.reshape(ny, nx, 2)
    c00, ex, ey = g[0, 0], g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
    outside = _sample(gray, c00 - 0.25 * ex - 0.25 * ey)  # board (-5, -5): in the black corner square
    beside = _sample(gray, c00 - 0.25 * ex + 0.25 * ey)  # board (-5, +5): a white square
    if np.isfinite(outside) and np.isfinite(beside) and outside > beside:
        return c[::-1].copy()
    return c


def detect_corners(gray: np.ndarray, spec: BoardSpec | None = None, blur_px: float = 4.0) -> Detection:
    """Find the inner corners with findChessboardCornersSB and with classic + cornerSubPix; keep the better."""
    spec = spec or BoardSpec()
    pattern = spec.inner_corners
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    cands: list[tuple[str, np.ndarray]] = []
    ok, c = cv2.findChessboardCornersSB(gray, pattern, flags=cv2.CALIB_CB_ACCURACY)
    if ok:
        cands.append(("sb", c.reshape(-1, 2).astype(np.float64)))
    ok, c = cv2.findChessboardCorners(gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if ok:
        c = cv2.cornerSubPix(gray, c.astype(np.float32), (5, 5), (-1, -1),
                             (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3))
        cands.append(("classic", c.reshape(-1, 2).astype(np.float64)))
    if not cands:
        lap = float(cv2.Laplacian(gray, cv2.CV_64F).var())
        reason = "blurred (no sharp edges; refocus or hold still)" if lap < 20.0 else \
            "board not found (partly outside the image, covered, or too oblique)"
        return Detection(False, None, reason=reason)
    scored = sorted((_roughness(c, pattern), m, c) for m, c in cands)
    rough, method, corners = scored[0]
    corners = _canonical(gray, corners, pattern)
    h, w = gray.shape
    margin = 0.01 * max(w, h)
    if (corners.min(axis=0) < margin).any() or corners[:, 0].max() > w - margin or corners[:, 1].max() > h - margin:
        return Detection(False, None, method, "partial: the board touches the image edge", rough)
    try:
        res = cv2.estimateChessboardSharpness(gray, pattern, corners.reshape(-1, 1, 2).astype(np.float32))
        sharp = float(np.ravel(res[0] if isinstance(res, tuple) else res)[0])
        if sharp > blur_px:
            return Detection(False, None, method, f"blurred (edges {sharp:.1f} px wide, limit {blur_px:g})", rough)
    except cv2.error:
        pass
    return Detection(True, corners, method, "", rough)


def coverage_of(all_corners: list[np.ndarray], size: tuple[int, int], cells: tuple[int, int] = (8, 6)) -> tuple[float, bool]:
    w, h = size
    hit = np.zeros((cells[1], cells[0]), bool)
    for c in all_corners:
        # the printed squares reach one square beyond the inner corners (~1.2x the inner span)
        m = c.mean(axis=0)
        hull = cv2.convexHull((m + 1.2 * (c - m)).astype(np.float32))
        for j in range(cells[1]):
            for i in range(cells[0]):
                p = ((i + 0.5) * w / cells[0], (j + 0.5) * h / cells[1])
                if cv2.pointPolygonTest(hull, p, False) >= 0:
                    hit[j, i] = True
    # each image corner region (2 x 2 cells) must be reached
    corners_hit = all(hit[r, c].any() for r in (slice(0, 2), slice(-2, None)) for c in (slice(0, 2), slice(-2, None)))
    return float(hit.mean()), bool(corners_hit)


def calibrate(images: Iterable[tuple[str, np.ndarray]], spec: BoardSpec | None = None,
              min_images: int = 10, outlier_factor: float = 3.0,
              focal_px: float | None = None) -> CameraCalibration:
    """Zhang's calibration; the last image given is the board pose F_C (must be accepted).

    ``focal_px`` (the lens/sensor data-sheet value) fixes the focal length and the principal
    point at the image centre.  Photos of a board lying flat on the belt are all parallel, which
    leaves focal length and camera height undetermined (only their ratio is): the plane map is
    right either way, but the camera height — which the vision's parallax correction for tall
    objects needs — is only right with a known focal length.
    """
    spec = spec or BoardSpec()
    objp = spec.inner_corner_points().astype(np.float32)
    reports: list[ImageReport] = []
    found: list[tuple[int, np.ndarray]] = []
    size: tuple[int, int] | None = None
    items = list(images)
    if len(items) < min_images:
        raise CameraCalibrationError(f"only {len(items)} images given, need {min_images} (at least) of the board "
                                     f"spread over the field of view")
    for name, img in items:
        gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if img.ndim == 3 else img
        s = (gray.shape[1], gray.shape[0])
        if size is None:
            size = s
        if s != size:
            reports.append(ImageReport(name, False, f"size {s[0]}x{s[1]} differs from {size[0]}x{size[1]}"))
            continue
        det = detect_corners(gray, spec)
        reports.append(ImageReport(name, det.ok, det.reason, det.method))
        if det.ok:
            found.append((len(reports) - 1, det.corners))
    last = len(reports) - 1
    if not reports[last].accepted:
        raise CameraCalibrationError(f"the last image {reports[last].name!r} (the board pose kept for steps 2 and 3) "
                                     f"was rejected: {reports[last].reason} — retake it without moving the board")
    assert size is not None
    for _round in range(2):
        if len(found) < min_images:
            raise CameraCalibrationError(f"only {len(found)} usable images, need {min_images}: " + "; ".join(
                f"{r.name}: {r.reason}" for r in reports if not r.accepted))
        obj = [objp] * len(found)
        img = [c.reshape(-1, 1, 2).astype(np.float32) for _i, c in found]
        if focal_px:
            K0 = np.array([[focal_px, 0.0, size[0] / 2.0], [0.0, focal_px, size[1] / 2.0], [0.0, 0.0, 1.0]])
            flags = cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_FOCAL_LENGTH | cv2.CALIB_FIX_PRINCIPAL_POINT
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, K0, None, flags=flags)
        else:
            rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None)
        errs = []
        for (i, c), rv, tv in zip(found, rvecs, tvecs):
            proj, _ = cv2.projectPoints(objp, rv, tv, K, dist)
            e = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - c) ** 2, axis=1))))
            reports[i].reproj_rms_px = e
            errs.append(e)
        med = float(np.median(errs))
        bad = [k for k, e in enumerate(errs) if e > max(outlier_factor * med, 1.0) and found[k][0] != last]
        if not bad or _round == 1:
            break
        for k in bad:
            reports[found[k][0]].accepted = False
            reports[found[k][0]].reason = f"reprojection error {errs[k]:.2f} px > {outlier_factor:g} x median"
        found = [f for k, f in enumerate(found) if k not in bad]
    R, _ = cv2.Rodrigues(rvecs[-1])
    model = CameraModel(K, np.ravel(dist), size, R, np.ravel(tvecs[-1]).astype(float), float(rms))
    cov, corners_hit = coverage_of([c for _i, c in found], size)
    warnings = []
    if cov < 0.7 or not corners_hit:
        warnings.append(f"the board images cover {cov * 100:.0f} % of the field of view"
                        f"{'' if corners_hit else ' and miss an image corner'}: distortion near the edges is "
                        f"extrapolated — add images with the board near the edges and corners")
    normals = np.array([cv2.Rodrigues(rv)[0][:, 2] for rv in rvecs])
    spread = float(np.degrees(np.arccos(np.clip(np.min(normals @ normals.T), -1.0, 1.0))))
    if spread < 5.0 and not focal_px:
        warnings.append(f"all board images are within {spread:.1f}° of parallel: the focal length and distortion are "
                        f"weakly determined (the belt-plane map is still fine); for reliable intrinsics tilt the "
                        f"board (prop up one edge) in three or more images")
    if rms > 1.0:
        warnings.append(f"overall reprojection error {rms:.2f} px is high (> 1 px)")
    return CameraCalibration(model, reports, cov, warnings)


def load_images(directory: str | Path) -> list[tuple[str, np.ndarray]]:
    """Images of a directory in name order (the last one is the board pose F_C)."""
    d = Path(directory)
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    out = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CameraCalibrationError(f"{p}: cannot read image")
        out.append((p.name, img))
    return out
