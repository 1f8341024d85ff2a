"""Is a (well-formed) calibration physically plausible for the cell that is about to use it?

:func:`cell.calib.calfile.load_calibration` checks a file on its own (shapes, finiteness,
orthonormal rotations).  A file can pass that and still be wrong for this cell: a hand edit
(``Ke: 1000``), a file copied from another cell, counts read at the wrong step.  These checks
hold it against ``cell.yaml``; each message names the file, the key and what to do.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cell.calib.calfile import CalibFile, CalibFileError, load_calibration
from cell.calib.geometry import T_BU
from cell.config.devices import CameraSpec
from cell.config.loader import Config


@dataclass(frozen=True)
class Tolerances:
    # Ke against 1 / belt.counts_per_mm.  Real measuring wheels stay within about 2 % of their
    # nominal perimeter (diameter tolerance ~0.8 % on a 200 mm wheel, tyre wear and belt slip
    # another 1 %; the simulator's worn wheel is -0.6 %), and the calibration itself measures Ke
    # to < 0.1 %.  The mistakes worth stopping come in factors (x2 or x4 quadrature, a gear,
    # perimeter for diameter = pi, a typed 1000): +-5 % lets every real wheel through and
    # stops all of those.  (A 1000-for-1024 counts mix-up, 2.4 %, is as large as real wear.)
    ke_band: float = 0.05
    # The belt plane against the robot's xy plane.  A Delta cell is levelled to well under a
    # degree; 5 deg is ~50 mm of height across the 1130 mm pick window, far beyond any cell the
    # robot could pick in, so a larger tilt is a bad file, not a real belt.
    tilt_deg: float = 5.0
    # The board's origin may lie just outside the touched markers (marker 1 sits at (-10, -10))
    reach_margin_mm: float = 25.0
    # The solvers write T_BR = T_UR T_BU(theta, L1), L1 = Ke (e1 - e0), L2 = Ke (e2 - e1) exactly
    # (full float precision); more than this disagreement means the numbers were edited.
    consistency_mm: float = 0.01


def problems(cf: CalibFile, cfg: Config, tol: Tolerances = Tolerances()) -> list[str]:
    """Every implausibility of ``cf`` for the cell ``cfg`` (empty when it is fit to use): each
    robot's result, and one result for each robot along the line."""
    where = cf.path or "(calibration)"
    places = cfg.robots
    results = cf.results()
    out: list[str] = []
    if len(results) != len(places):
        out.append(f"{where}: robots: the file calibrates {len(results)} robot(s), {cfg.file} lists {len(places)} "
                   f"({', '.join(p.name for p in places)}): every robot touches the board at its own lines — "
                   "calibrate again with all of them")
    names = [p.name for p in places]
    for k, (r, place) in enumerate(zip(results, places)):
        if k and cf.others[k - 1][0] != names[k]:
            out.append(f"{where}: robots[{k - 1}].name: {cf.others[k - 1][0]!r} is not {cfg.file}'s robot {k + 1} "
                       f"({names[k]!r}): the results must be in the order of robots.line — calibrate again")
        out += _result_problems(r, f"{where}: result" if k == 0 else f"{where}: robots[{k - 1}].result",
                                cfg, place.robot, tol)
    if cf.camera is None and cfg.device(CameraSpec) is not None:
        out.append(f"{cf.path or '(calibration)'}: camera: missing, and the cell sees its targets through a camera "
                   "— run `cell calibrate camera --images DIR --out CAMERA.yaml`, then solve again with "
                   "`--camera CAMERA.yaml --write`")
    return out


def _result_problems(r: Any, src: str, cfg: Config, robot: Any, tol: Tolerances) -> list[str]:
    out: list[str] = []
    nominal = 1.0 / cfg.belt.counts_per_mm
    nom_txt = f"the nominal {nominal:.5g} mm/count (1 / belt.counts_per_mm {cfg.belt.counts_per_mm:g} in {cfg.file})"
    if r.Ke < 0:
        out.append(f"{src}: Ke: {r.Ke:.5g} mm/count is negative: the counts fell as the belt ran forward, but "
                   f"{nom_txt} has them rise — check that e1 and e2 of the touch log are from steps 2 and 3 "
                   "and the encoder's direction, then recalibrate")
    elif abs(r.Ke / nominal - 1.0) > tol.ke_band:
        ratio = r.Ke / nominal
        off = f"{ratio:.3g} times" if not 0.5 < ratio < 2.0 else f"{100 * (ratio - 1):+.1f} % off"
        out.append(f"{src}: Ke: {r.Ke:.5g} mm/count is {off} {nom_txt}; "
                   f"a real measuring wheel is within ±{100 * tol.ke_band:g} % — check belt.counts_per_mm and the "
                   "encoder counts of the touch log, then recalibrate")
    for key, length, counts in (("L1", r.L1, r.e1 - r.e0), ("L2", r.L2, r.e2 - r.e1)):
        if abs(length - r.Ke * counts) > tol.consistency_mm:
            out.append(f"{src}: {key}: {length:.3f} mm disagrees with Ke × its encoder counts "
                       f"({r.Ke * counts:.3f} mm): the file was edited by hand — recalibrate")
    expected = r.T_UR @ T_BU(r.theta, r.L1)
    off_mm = float(np.linalg.norm(r.T_BR[:3, 3] - expected[:3, 3]))
    if off_mm > tol.consistency_mm or float(np.max(np.abs(r.T_BR[:3, :3] - expected[:3, :3]))) > 1e-6:
        out.append(f"{src}: T_BR: does not follow from T_UR, theta_deg and L1 (its origin is {off_mm:.3g} mm "
                   "away): the file was edited by hand — recalibrate")
    tilt = math.degrees(math.acos(min(1.0, abs(float(r.T_UR[2, 2])))))
    if tilt > tol.tilt_deg:
        out.append(f"{src}: T_UR: the board plane is tilted {tilt:.1f}° against the robot's xy plane (limit "
                   f"{tol.tilt_deg:g}°): the belt of a working cell is level with its robot — recalibrate")
    out += _reach(src, r.T_UR[:3, 3], cfg, robot, tol)
    return out


def _reach(src: str, p: np.ndarray, cfg: Config, robot: Any, tol: Tolerances) -> list[str]:
    """The robot touched the board at the upstream line: its origin lies in the robot's envelope."""
    ws, m = robot.workspace, tol.reach_margin_mm
    x, y, z = (float(v) for v in p)
    radius = math.hypot(x, y)
    low = min(robot.belt_z_mm, ws.z_min_mm)
    if radius <= ws.radius_mm + m and low - m <= z <= ws.z_max_mm + m:
        return []
    return [f"{src}: T_UR: the board at the upstream line is at ({x:.0f}, {y:.0f}, {z:.0f}) mm, outside this "
            f"robot's reach (radius {ws.radius_mm:g} mm, z {low:g} .. {ws.z_max_mm:g} mm in {cfg.file}) where it "
            "was touched: the file is from another cell or the touches are not this robot's — recalibrate"]


def load_for_cell(path: str | Path, cfg: Config, tol: Tolerances = Tolerances()) -> CalibFile:
    """:func:`load_calibration` plus :func:`problems`; raises CalibFileError listing them all."""
    cf = load_calibration(path)
    found = problems(cf, cfg, tol)
    if found:
        raise CalibFileError("\n".join(found))
    return cf
