"""The calibration chain reduced to a few floats for the hot path.

Paper eq. 3 / 22: ``P_R = T_B^R · T_C^B(ΔE) · P_C``.  With ``P_C = (x, y, 0)`` on the board plane,
``T_C^B(ΔE)`` gives belt coordinates ``bx = c·x + s·y + ΔE``, ``by = −s·x + c·y`` (c, s of θ), so
an object is a fixed ``by`` and a ``bx`` that grows with the belt.  ``T_B^R`` then maps belt
coordinates affinely to the robot frame.  Everything is unrolled into Python floats because
numpy's per-call overhead would dominate for 50 targets every 2 ms.
"""
from __future__ import annotations

import math

import numpy as np

from cell.track.params import BeltFrame


class BeltMap:
    """Board plane ↔ belt coordinates ↔ robot frame, precomputed from a :class:`BeltFrame`."""

    __slots__ = (
        "frame", "c", "s", "r00", "r01", "r02", "r10", "r11", "r12", "r20", "r21", "r22",
        "tx", "ty", "tz", "yaw_offset",
    )

    def __init__(self, frame: BeltFrame) -> None:
        T = np.asarray(frame.T_BR, dtype=float)
        if T.shape != (4, 4):
            raise ValueError("T_BR must be 4x4")
        self.frame = frame
        self.c = math.cos(frame.theta)
        self.s = math.sin(frame.theta)
        (self.r00, self.r01, self.r02), (self.r10, self.r11, self.r12), (
            self.r20, self.r21, self.r22) = (tuple(float(v) for v in T[i, :3]) for i in range(3))
        self.tx, self.ty, self.tz = (float(v) for v in T[:3, 3])
        # yaw of the belt x axis in the robot frame (rotation of belt-frame angles)
        self.yaw_offset = math.atan2(self.r10, self.r00)

    # board plane → belt coordinates at ΔE = 0
    def board_to_belt(self, x: float, y: float) -> tuple[float, float]:
        c, s = self.c, self.s
        return c * x + s * y, -s * x + c * y

    def belt_angle(self, board_angle_rad: float) -> float:
        """Direction angle in F_B of a direction given in the board frame F_C."""
        return board_angle_rad - self.frame.theta

    def robot(self, bx: float, by: float, h: float = 0.0) -> tuple[float, float, float]:
        """Belt coordinates (and height ``h`` above the belt plane) → robot frame."""
        return (
            self.r00 * bx + self.r01 * by + self.r02 * h + self.tx,
            self.r10 * bx + self.r11 * by + self.r12 * h + self.ty,
            self.r20 * bx + self.r21 * by + self.r22 * h + self.tz,
        )

    def belt_dir(self) -> tuple[float, float, float]:
        """Unit belt motion direction (F_B x) in the robot frame."""
        return self.r00, self.r10, self.r20

    def robot_yaw(self, belt_angle_rad: float) -> float:
        """Direction angle in the robot XY plane of a direction given in F_B (radians)."""
        ca, sa = math.cos(belt_angle_rad), math.sin(belt_angle_rad)
        return math.atan2(self.r10 * ca + self.r11 * sa, self.r00 * ca + self.r01 * sa)

    def chain(self, x: float, y: float, delta_e_mm: float) -> np.ndarray:
        """Reference (slow) evaluation of eq. 3 with numpy, for tests and tools."""
        f = self.frame
        return (np.asarray(f.T_BR) @ f.T_CB(delta_e_mm) @ np.array([x, y, 0.0, 1.0]))[:3]
