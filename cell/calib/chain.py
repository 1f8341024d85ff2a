"""The calibrated chain: pixel + encoder counts -> robot-frame point (paper eqs. 1-3, 22, 28).

``P_R = T_B^R · T_C^B(Ke·(E_now − E_exposure)) · H(pixel)``: H puts the pixel on the belt plane in
F_C (the board frame of the last camera image, fixed in space); the belt then carried the
object Ke·ΔE mm along F_B's x axis.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from cell.calib.calfile import CalibFile
from cell.calib.camera import CameraModel
from cell.calib.geometry import T_CB, apply, homogeneous, inverse, rot_z

# Paper eq. 28 / hardware.md: tool frames in the flange frame
TOOLS: dict[str, tuple[float, tuple[float, float, float]]] = {
    "gripper": (30.0, (0.0, 0.0, 0.0)),
    "suction": (30.0, (157.0, 0.0, -20.0)),
}


def tool_transform(tool: str, rotation_deg: float | None = None,
                   offset_mm: tuple[float, float, float] | None = None) -> np.ndarray:
    """T_E^tool (eq. 28): the tool frame in the flange frame; defaults are the reference cell's."""
    if tool not in TOOLS and (rotation_deg is None or offset_mm is None):
        raise ValueError(f"unknown tool {tool!r}; known: {', '.join(TOOLS)}")
    rot, off = TOOLS.get(tool, (0.0, (0.0, 0.0, 0.0)))
    rot = rot if rotation_deg is None else rotation_deg
    off = off if offset_mm is None else offset_mm
    return homogeneous(rot_z(math.radians(rot)), off)


@dataclass
class Chain:
    T_BR: np.ndarray
    theta: float
    Ke: float
    to_board: Callable[[np.ndarray], np.ndarray]  # pixels (n, 2) -> board plane points (n, 3)
    wrap: float | None = None  # encoder count wrap (e.g. 51200), None = counts never wrap

    @classmethod
    def from_file(cls, cf: CalibFile, wrap: float | None = None) -> "Chain":
        if cf.camera is None:
            raise ValueError(f"{cf.path or 'calibration'}: has no camera part; run `cell calibrate camera` "
                             f"and solve with --camera")
        r = cf.result
        return cls(r.T_BR, r.theta, r.Ke, cf.camera.pixel_to_board, wrap if wrap is not None else cf.encoder_wrap)

    @classmethod
    def from_parts(cls, T_BR: np.ndarray, theta: float, Ke: float, camera: CameraModel,
                   wrap: float | None = None) -> "Chain":
        return cls(np.asarray(T_BR, float), theta, Ke, camera.pixel_to_board, wrap)

    def counts_between(self, e_from: float, e_to: float) -> float:
        d = e_to - e_from
        if self.wrap:
            d = (d + self.wrap / 2) % self.wrap - self.wrap / 2
        return d

    def belt_travel_mm(self, e_exposure: float, e_now: float) -> float:
        return self.Ke * self.counts_between(e_exposure, e_now)

    def board_to_robot(self, p_board: np.ndarray, e_exposure: float, e_now: float) -> np.ndarray:
        p = np.asarray(p_board, float).reshape(-1, np.shape(p_board)[-1])
        if p.shape[1] == 2:
            p = np.concatenate([p, np.zeros((len(p), 1))], axis=1)
        return apply(self.T_BR @ T_CB(self.belt_travel_mm(e_exposure, e_now), self.theta), p)

    def pixel_to_robot(self, uv: np.ndarray, e_exposure: float, e_now: float) -> np.ndarray:
        """Robot-frame points (n, 3) of pixels seen at count ``e_exposure``, now at count ``e_now``."""
        return self.board_to_robot(self.to_board(np.asarray(uv, float).reshape(-1, 2)), e_exposure, e_now)

    def object_pose(self, uv: tuple[float, float], alpha_rad: float, e_exposure: float, e_now: float) -> np.ndarray:
        """Paper eq. 3: the object's 4x4 pose in the robot frame (alpha = its angle in F_C)."""
        t = self.to_board(np.asarray(uv, float).reshape(1, 2))[0]
        return self.T_BR @ T_CB(self.belt_travel_mm(e_exposure, e_now), self.theta) @ homogeneous(rot_z(alpha_rad), t)

    @staticmethod
    def flange_pose(T_object: np.ndarray, tool: str | np.ndarray) -> np.ndarray:
        """Flange pose that puts ``tool``'s frame on ``T_object``: T_R^E = T_R^obj (T_E^tool)^-1."""
        T_tool = tool_transform(tool) if isinstance(tool, str) else np.asarray(tool, float)
        return T_object @ inverse(T_tool)
