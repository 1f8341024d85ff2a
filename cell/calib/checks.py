"""Touch checks before solving: each failure names the touch, the size, and what to redo.

* board geometry: each upstream touch against where the other touches put that marker
  (leave-one-out rigid fit on the known board coordinates);
* coplanarity: the four markers lie in one plane.  A single out-of-plane touch of a
  rectangle tilts every 3-point plane alike, so the culprit is found with the downstream
  touches: the belt moves the board in its own plane, and only the plane of the *good*
  touches contains that motion;
* downstream: the motion is in the board plane, long enough, and — with four downstream
  touches — one rigid translation (no slip, no turn).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cell.calib.geometry import apply, kabsch, rotation_angle_deg
from cell.calib.solve import Touches


@dataclass(frozen=True)
class CheckTolerances:
    # defaults: < 1 % false alarms with sigma = 0.2 mm touch noise, a 4.9 mm slip still caught
    board_mm: float = 2.0  # a touch vs the position the others give it (board geometry)
    coplanar_mm: float = 2.0  # a touch off the plane of the others
    belt_plane_mm: float = 4.0  # downstream motion off the board plane (over the L2 lever)
    rigid_mm: float = 2.0  # a downstream touch vs the common translation
    turn_deg: float = 0.8  # board rotation between steps 2 and 3
    min_travel_mm: float = 50.0  # belt travel between steps 2 and 3


@dataclass
class CheckIssue:
    kind: str  # board | coplanar | belt_plane | rigid | turn | travel
    touch: str  # the touch to redo ("" when it cannot be told)
    size: float  # mm (deg for "turn")
    message: str


@dataclass
class CheckReport:
    issues: list[CheckIssue] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.issues

    def messages(self) -> list[str]:
        return [i.message for i in self.issues]


def _range_names(names: list[str]) -> str:
    nums = [n.split()[-1] for n in names]
    if len(nums) >= 3 and all(b.isdigit() for b in nums) and \
            [int(b) for b in nums] == list(range(int(nums[0]), int(nums[0]) + len(nums))):
        return f"{nums[0]}–{nums[-1]}"
    return ", ".join(nums)


def _leave_one_out(board: np.ndarray, robot: np.ndarray, i: int) -> tuple[np.ndarray, float]:
    keep = [k for k in range(len(board)) if k != i]
    T = kabsch(board[keep], robot[keep])
    fit_rms = float(np.sqrt(np.mean(np.sum((apply(T, board[keep]) - robot[keep]) ** 2, axis=1))))
    return T, fit_rms


def _plane_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    n = np.cross(b - a, c - a)
    nn = np.linalg.norm(n)
    return float(abs(np.dot(p - a, n)) / nn) if nn > 1e-9 else 0.0


def check_touches(t: Touches, tol: CheckTolerances | None = None) -> CheckReport:
    """Run every check on ``t``; an empty report means the touches are fit to solve."""
    tol = tol or CheckTolerances()
    rep = CheckReport()
    n = len(t.up_board)
    bad_up: set[int] = set()
    if n >= 4:
        _board_check(t, tol, rep, bad_up)
        _coplanar_check(t, tol, rep, bad_up)
    _downstream_checks(t, tol, rep, bad_up)
    return rep


def _board_check(t: Touches, tol: CheckTolerances, rep: CheckReport, bad: set[int]) -> None:
    n = len(t.up_board)
    fits = [_leave_one_out(t.up_board, t.up_robot, i) for i in range(n)]
    err_in = []
    for i, (T, _rms) in enumerate(fits):
        e = t.up_robot[i] - apply(T, t.up_board[i])
        nrm = T[:3, 2]
        err_in.append(float(np.linalg.norm(e - np.dot(e, nrm) * nrm)))
    if max(err_in) <= tol.board_mm:
        return
    c = int(np.argmin([rms for _T, rms in fits]))  # the others agree best without the culprit
    if fits[c][1] > tol.board_mm / 2:
        rep.issues.append(CheckIssue("board", "", max(err_in),
                                     f"touches {_range_names(t.up_names)} disagree with the board geometry by up to "
                                     f"{max(err_in):.1f} mm and no single touch explains it — redo all upstream touches"))
        return
    others = [t.up_names[k] for k in range(n) if k != c]
    dist_txt = []
    for k in range(n):
        if k == c:
            continue
        d_meas = np.linalg.norm(t.up_robot[c] - t.up_robot[k])
        d_true = np.linalg.norm(t.up_board[c] - t.up_board[k])
        dist_txt.append(f"{t.up_names[c].split()[-1]}–{t.up_names[k].split()[-1]} {d_meas - d_true:+.1f} mm")
    bad.add(c)
    rep.issues.append(CheckIssue(
        "board", t.up_names[c], err_in[c],
        f"{t.up_names[c]} is {err_in[c]:.1f} mm from where touches {_range_names(others)} put it on the board "
        f"(distances {', '.join(dist_txt)}) — redo {t.up_names[c]}"))


def _coplanar_check(t: Touches, tol: CheckTolerances, rep: CheckReport, bad: set[int]) -> None:
    n = len(t.up_board)
    good = [k for k in range(n) if k not in bad]
    if len(good) < 4:
        return
    P = t.up_robot
    off = []
    for i in good:
        rest = [k for k in good if k != i][:3]
        off.append(_plane_dist(P[i], *P[rest]))
    if max(off) <= tol.coplanar_mm:
        return
    # which touch?  only the plane of the good three contains the belt motion
    scores = []
    for i in good:
        rest = [k for k in good if k != i]
        T = kabsch(t.up_board[rest], P[rest])
        nrm = T[:3, 2]
        s = [abs(float(np.dot(t.down_robot[j] - apply(T, t.down_board[j]), nrm))) for j in range(len(t.down_board))]
        scores.append(max(s) if s else np.inf)
    order = np.argsort(scores)
    best = int(order[0])
    i = good[best]
    rest_names = [t.up_names[k] for k in good if k != i]
    cands = [good[k] for k in order if np.isfinite(scores[k]) and scores[k] <= max(3 * scores[best], scores[best] + 1.5)]
    if len(cands) == 1:
        bad.add(i)
        size = off[best]
        rep.issues.append(CheckIssue(
            "coplanar", t.up_names[i], size,
            f"{t.up_names[i]} is {size:.1f} mm off the plane of touches {_range_names(rest_names)} — redo {t.up_names[i]}"))
    else:
        size = max(off)
        all_names = _range_names([t.up_names[k] for k in good])
        if 1 < len(cands) < len(good):
            names = " or ".join(t.up_names[k] for k in sorted(cands))
            redo = " and ".join(t.up_names[k] for k in sorted(cands))
            why = "the downstream touches cannot tell which"
        else:
            names, redo = "one of them", f"touches {all_names}"
            why = "the downstream touches cannot tell which" if len(t.down_board) else \
                "touch the downstream line to tell which"
        rep.issues.append(CheckIssue(
            "coplanar", "", size,
            f"touches {all_names} are not coplanar: {names} is {size:.1f} mm off the plane of the others "
            f"({why}) — redo {redo}"))
        bad.update(good)


def _downstream_checks(t: Touches, tol: CheckTolerances, rep: CheckReport, bad: set[int]) -> None:
    keep = [k for k in range(len(t.up_board)) if k not in bad]
    if len(keep) < 3:
        return
    T = kabsch(t.up_board[keep], t.up_robot[keep])
    nrm = T[:3, 2]
    D = t.down_robot - apply(T, t.down_board)  # motion of each downstream point
    for j, d in enumerate(D):
        travel = float(np.linalg.norm(d))
        if travel < tol.min_travel_mm:
            rep.issues.append(CheckIssue(
                "travel", t.down_names[j], travel,
                f"{t.down_names[j]} is only {travel:.1f} mm from the upstream position of its marker (need ≥ "
                f"{tol.min_travel_mm:g} mm) — move the board to the downstream line and redo step 3"))
            return
    flagged: set[int] = set()
    if len(D) >= 2:
        med = np.median(D, axis=0)
        dev = np.linalg.norm(D - med, axis=1)
        j = int(np.argmax(dev))
        if dev[j] > tol.rigid_mm:
            others = np.delete(D, j, axis=0)
            spread = float(np.max(np.linalg.norm(others - others.mean(axis=0), axis=1)))
            if spread <= tol.rigid_mm:
                flagged.add(j)
                rep.issues.append(CheckIssue(
                    "rigid", t.down_names[j], float(dev[j]),
                    f"{t.down_names[j]} is {dev[j]:.1f} mm off the rigid move of the other downstream touches "
                    f"— redo {t.down_names[j]}"))
            else:
                rep.issues.append(CheckIssue(
                    "rigid", "", float(dev[j]),
                    f"the downstream touches disagree with one rigid move along the belt by up to {dev[j]:.1f} mm "
                    f"(did the board slip?) — redo step 3"))
                return
        if len(D) >= 3:
            ok = [k for k in range(len(D)) if k not in flagged]
            if len(ok) >= 3:
                Tm = kabsch(apply(T, t.down_board[ok]), t.down_robot[ok])
                turn = rotation_angle_deg(Tm[:3, :3])
                if turn > tol.turn_deg:
                    rep.issues.append(CheckIssue(
                        "turn", "", turn,
                        f"the board turned {turn:.2f}° between steps 2 and 3 (limit {tol.turn_deg:g}°): it slipped on "
                        f"the belt — redo steps 2 and 3"))
    for j, d in enumerate(D):
        if j in flagged:
            continue
        off = abs(float(np.dot(d, nrm)))
        if off > tol.belt_plane_mm:
            rep.issues.append(CheckIssue(
                "belt_plane", t.down_names[j], off,
                f"{t.down_names[j]} is {off:.1f} mm off the board plane of the upstream touches (the belt carries the "
                f"board in its own plane) — redo {t.down_names[j]}"))
