"""HECE-IC robot/belt/encoder solvers: ``paper`` (eqs. 4-22 as published) and ``joint`` (ML fit).

Frames (paper Section IV): C = the board's frame in the last camera image (encoder E0),
B = C rotated about z by theta so x runs along the belt, U = the board at the upstream line
(E1), R = the robot base.  A board point p seen at C is, after the belt moved d mm,
at ``T_B^R T_C^B(d) p`` in the robot frame.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from cell.calib.geometry import T_BU, T_CB, apply, homogeneous, inverse, kabsch

METHODS = ("paper", "joint")


class SolveError(ValueError):
    """The touches cannot be solved (degenerate geometry, missing point 1, ...)."""


@dataclass
class Touches:
    """Solver input: board coordinates (mm, z = 0) paired with robot TCP touches (mm)."""

    up_board: np.ndarray  # (n, 3)
    up_robot: np.ndarray  # (n, 3)
    down_board: np.ndarray  # (m, 3); row 0 is point 1, the one the paper's eqs. 5/16 use
    down_robot: np.ndarray  # (m, 3)
    e0: float
    e1: float
    e2: float
    up_names: list[str] = field(default_factory=list)
    down_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.up_board = np.asarray(self.up_board, dtype=float).reshape(-1, 3)
        self.up_robot = np.asarray(self.up_robot, dtype=float).reshape(-1, 3)
        self.down_board = np.asarray(self.down_board, dtype=float).reshape(-1, 3)
        self.down_robot = np.asarray(self.down_robot, dtype=float).reshape(-1, 3)
        if not self.up_names:
            self.up_names = [f"upstream touch {i + 1}" for i in range(len(self.up_board))]
        if not self.down_names:
            self.down_names = [f"downstream touch {i + 1}" for i in range(len(self.down_board))]


@dataclass
class TouchResidual:
    name: str
    stage: str  # "upstream" | "downstream"
    board_xy: tuple[float, float]
    vector_mm: tuple[float, float, float]  # measured - predicted, robot frame
    norm_mm: float


@dataclass
class CalibResult:
    method: str
    T_BR: np.ndarray  # belt -> robot, 4x4
    T_UR: np.ndarray  # board at the upstream line -> robot, 4x4
    theta: float  # rad, belt direction in the board frame
    Ke: float  # mm per encoder count
    L1: float  # mm, camera position -> upstream line
    L2: float  # mm, upstream line -> downstream line
    e0: float
    e1: float
    e2: float
    residuals: list[TouchResidual] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def predict(self, board_pts: np.ndarray, delta_mm: float) -> np.ndarray:
        """Robot-frame position of board points after the belt moved ``delta_mm`` from E0."""
        return apply(self.T_BR @ T_CB(delta_mm, self.theta), np.asarray(board_pts, float))

    def predict_at(self, board_pts: np.ndarray, count: float) -> np.ndarray:
        """Same, for the encoder count ``count`` (unwrapped, same scale as e0)."""
        return self.predict(board_pts, self.Ke * (count - self.e0))


def _belt_counts(t: Touches) -> tuple[float, float]:
    d01, d12 = t.e1 - t.e0, t.e2 - t.e1
    if d12 == 0:
        raise SolveError("encoder counts e1 and e2 are equal: the belt did not move between steps 2 and 3")
    return d01, d12


def _point1_upstream(t: Touches) -> int:
    p1 = t.down_board[0]
    hits = np.flatnonzero(np.linalg.norm(t.up_board - p1, axis=1) < 1e-6)
    if not len(hits):
        raise SolveError("the first downstream touch's board point was not touched upstream (eq. 5 needs it)")
    return int(hits[0])


def _check_geometry(t: Touches) -> None:
    if len(t.up_board) < 3:
        raise SolveError(f"need at least 3 upstream touches, got {len(t.up_board)}")
    if len(t.down_board) < 1:
        raise SolveError("need at least 1 downstream touch")
    c = t.up_board - t.up_board.mean(axis=0)
    if np.linalg.svd(c, compute_uv=False)[1] < 1.0:
        raise SolveError("upstream board points are collinear: the board pose is undetermined")


def solve_paper(t: Touches) -> CalibResult:
    """Paper eqs. 4-22 (with eq. 18's translation in the form eq. 22 implies, see geometry.T_BU)."""
    _check_geometry(t)
    d01, d12 = _belt_counts(t)
    i1 = _point1_upstream(t)
    P_U1, P_d = t.up_robot[i1], t.down_robot[0]
    Ke = float(np.linalg.norm(P_U1 - P_d) / d12)  # eq. 5
    L1, L2 = Ke * d01, Ke * d12  # eqs. 6, 7
    T_UR = kabsch(t.up_board, t.up_robot)  # eqs. 9-15
    p_hat = apply(inverse(T_UR), P_d)  # eq. 16
    # eq. 17: theta is the direction point 1 moved in F_U (the origin only if point 1 is it)
    x1, y1 = t.down_board[0, :2]
    theta = float(np.arctan2(p_hat[1] - y1, p_hat[0] - x1))
    T_BR = T_UR @ T_BU(theta, L1)  # eqs. 18, 19
    res = CalibResult("paper", T_BR, T_UR, theta, Ke, L1, L2, t.e0, t.e1, t.e2)
    if len(t.down_board) > 1:
        res.warnings.append(
            f"method paper uses only the first downstream touch; {len(t.down_board) - 1} more were only checked")
    _fill_residuals(res, t)
    return res


def _joint_model(x: np.ndarray, t: Touches) -> tuple[np.ndarray, np.ndarray]:
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    T_UR = homogeneous(R, x[3:6])
    theta, s = x[6], x[7]
    shift = np.array([np.cos(theta), np.sin(theta), 0.0]) * s  # belt moves in the board plane
    return T_UR, shift


def _joint_residuals(x: np.ndarray, t: Touches) -> np.ndarray:
    T_UR, shift = _joint_model(x, t)
    r_up = apply(T_UR, t.up_board) - t.up_robot
    r_dn = apply(T_UR, t.down_board + shift) - t.down_robot
    return np.concatenate([r_up.ravel(), r_dn.ravel()])


def solve_joint(t: Touches) -> CalibResult:
    """Maximum-likelihood fit of every touch (isotropic Gaussian touch noise).

    Unknowns: the board pose at the upstream line (6), the belt direction theta in the
    board plane and the travel L2 between steps 2 and 3.  Ke = L2 / (e2 - e1).  Because the
    board rides on the belt, the motion lies in the board plane, so downstream touches
    also pin the board's tilt over the 500 mm lever of L2 — the main gain over ``paper``.
    """
    _check_geometry(t)
    d01, d12 = _belt_counts(t)
    T0 = kabsch(t.up_board, t.up_robot)
    # start: board pose from Kabsch, motion from the mean downstream displacement
    disp = np.mean(apply(inverse(T0), t.down_robot) - t.down_board, axis=0)
    x0 = np.concatenate([Rotation.from_matrix(T0[:3, :3]).as_rotvec(), T0[:3, 3],
                         [np.arctan2(disp[1], disp[0]), np.hypot(disp[0], disp[1])]])
    sol = least_squares(_joint_residuals, x0, args=(t,), method="lm", xtol=1e-12, ftol=1e-12)
    T_UR, _shift = _joint_model(sol.x, t)
    theta, s = float(sol.x[6]), float(sol.x[7])
    if s < 0:  # same motion, opposite sign convention of the fit
        theta, s = theta + np.pi, -s
    theta = float(np.arctan2(np.sin(theta), np.cos(theta)))
    Ke = s / d12  # negative when the counter counts down as the belt runs forward: still valid
    L1, L2 = Ke * d01, s
    res = CalibResult("joint", T_UR @ T_BU(theta, L1), T_UR, theta, Ke, L1, L2, t.e0, t.e1, t.e2)
    _fill_residuals(res, t)
    return res


def _fill_residuals(res: CalibResult, t: Touches) -> None:
    up = res.predict_at(t.up_board, t.e1)
    dn = res.predict_at(t.down_board, t.e2)
    for stage, names, board, meas, pred in (("upstream", t.up_names, t.up_board, t.up_robot, up),
                                            ("downstream", t.down_names, t.down_board, t.down_robot, dn)):
        for name, b, m, p in zip(names, board, meas, pred):
            v = m - p
            res.residuals.append(TouchResidual(name, stage, (float(b[0]), float(b[1])),
                                               (float(v[0]), float(v[1]), float(v[2])),
                                               float(np.linalg.norm(v))))


def solve(t: Touches, method: str = "joint", residual_warn_mm: float = 1.0) -> CalibResult:
    """Solve with ``method`` ("paper" or "joint"); warns on touch residuals above the limit."""
    if method == "paper":
        res = solve_paper(t)
    elif method == "joint":
        res = solve_joint(t)
    else:
        raise SolveError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")
    if res.L1 <= 0:
        res.warnings.append(f"L1 = {res.L1:.1f} mm: the board did not move downstream from the camera to the "
                            f"upstream line (e0 and e1 swapped, or the belt ran backwards?)")
    for r in res.residuals:
        if r.norm_mm > residual_warn_mm:
            res.warnings.append(f"{r.name} residual {r.norm_mm:.2f} mm exceeds {residual_warn_mm:g} mm — redo it")
    return res
