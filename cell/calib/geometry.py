"""Rigid-transform helpers shared by the calibration modules (homogeneous 4x4, Kabsch)."""
from __future__ import annotations

import numpy as np


def rot_z(angle: float) -> np.ndarray:
    """3x3 rotation about z by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def homogeneous(R: np.ndarray, t: np.ndarray | list[float]) -> np.ndarray:
    """4x4 from a 3x3 rotation and a translation."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = np.asarray(t, dtype=float)
    return M


def apply(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to an (n, 3) array (or one 3-vector)."""
    p = np.asarray(points, dtype=float)
    return p @ M[:3, :3].T + M[:3, 3]


def inverse(M: np.ndarray) -> np.ndarray:
    R = M[:3, :3]
    return homogeneous(R.T, -R.T @ M[:3, 3])


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Rigid 4x4 T minimising sum |T src_i - dst_i|^2 (paper eqs. 9-15).

    The determinant guard only matters for degenerate or mirrored data; with the
    paper's data it never fires, so it does not change eq. 14's R = V U^T.
    """
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    m_bar = src.mean(axis=0)  # eq. 12
    d_bar = dst.mean(axis=0)  # eq. 11
    M = (src - m_bar).T @ (dst - d_bar)  # eq. 13
    U, _S, Vt = np.linalg.svd(M)
    R = Vt.T @ U.T  # eq. 14
    if np.linalg.det(R) < 0:
        Vt = Vt.copy()
        Vt[-1] *= -1
        R = Vt.T @ U.T
    return homogeneous(R, d_bar - R @ m_bar)  # eq. 15


def T_CB(delta: float, theta: float) -> np.ndarray:
    """Paper eq. 22: camera (board-at-E0) frame to belt frame after the belt moved ``delta`` mm."""
    return homogeneous(rot_z(-theta), [delta, 0.0, 0.0])


def T_BU(theta: float, L1: float) -> np.ndarray:
    """Belt frame to upstream (board-at-E1) frame: the inverse of eq. 22 at delta = L1.

    Eq. 18 as printed has translation (-L1, 0, 0); that equals this only for theta = 0
    and would put T_B^R T_C^B(L1) hundreds of mm away from T_U^R for theta = pi/3.
    The authors' published code (Rz(theta) then a -L1 shift along the belt) is this form.
    """
    return homogeneous(rot_z(theta), rot_z(theta) @ np.array([-L1, 0.0, 0.0]))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def euler_norm_deg(R: np.ndarray) -> float:
    """Paper eq. 25: L2 norm of the (x-y-z) Euler angles of R, degrees."""
    from scipy.spatial.transform import Rotation

    return float(np.linalg.norm(Rotation.from_matrix(R).as_euler("xyz", degrees=True)))
