"""The three HECE-IC steps, run in the simulator the way an operator runs them on the cell.

1. the board is laid on the belt at many poses under the camera and photographed (rendered
   through the true camera); the last pose stays: encoder E0;
2. the belt carries it until marker 1 reaches the upstream line; the four markers are
   touched (simulated human alignment noise, paper Table II): E1;
3. the belt carries it on to the downstream line; marker 1 (or all four) is touched: E2.

The controller-side code then does what ``cell calibrate`` does: Zhang's camera calibration,
the touch solve, the calibration file.  Only :func:`chain_error` (the benchmark's judge) looks
at the simulator's truth.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from cell.calib.board import BoardSpec
from cell.calib.calfile import CalibFile
from cell.calib.camera import calibrate
from cell.calib.solve import Touches, solve
from cell.sim.lockstep_world import LockstepPlant
from cell.sim.scenario import Scenario

MS = 1_000_000
MARKERS = np.array([(-10.0, -10.0, 0.0), (190.0, -10.0, 0.0), (-10.0, 130.0, 0.0), (190.0, 130.0, 0.0)])
UPSTREAM_X_W = 790.0  # the lines marked on the belt frame (world x), see cell/sim/scenario.py
DOWNSTREAM_X_W = 1540.0

# board origin (first inner corner) positions and yaws for step 1, spread over the field of view
# (533 mm along the belt, 711 mm across with the camera turned on its mount; the board reaches
# +190 mm along x and -130 mm along y from its origin); two tilted in yaw; the last pose, square
# to the belt, stays for the encoder reading E0
_POSES = [(-215, -190, 3), (-90, -200, -4), (35, -185, 5), (-215, 65, -6), (30, 70, -3),
          (-215, 300, 4), (-90, 305, -2), (30, 295, 6), (-150, -40, 25), (-40, 180, -25), (-30, -60, 2),
          (-100, 70, 0)]


@dataclass
class SimCalibration:
    calib: CalibFile
    touches: Touches  # the first robot's
    camera_rms_px: float
    images_used: int
    every_touches: tuple[Touches, ...] = ()  # every robot's, upstream first


def _frame(sim: LockstepPlant, t: int) -> tuple[np.ndarray, int]:
    """Wait for the first frame exposed after ``t`` (the board was laid at ``t``; the belt is still)."""
    step = 20 * MS
    placed = t
    for _ in range(200):
        t += step
        sim.advance(t)
        frames = [f for f in sim.world.poll_frames() if f.t_exposure_ns > placed]
        if frames:
            return frames[-1].image, t
    raise RuntimeError("the simulated camera delivered no frame")


def _run_belt_until(sim: LockstepPlant, t: int, marker_x_w: float, speed_pct: float) -> int:
    plant, world = sim.plant, sim.world
    plant.write("conveyor", "setpoint", speed_pct)
    plant.write("conveyor", "command", "run_forward")
    while True:
        t += 2 * MS
        sim.advance(t)
        x = world.board.to_world(MARKERS[:1, :2], world.travel)[0, 0]
        if x >= marker_x_w:
            break
    plant.write("conveyor", "command", "stop")
    for _ in range(500):  # let the drive ramp down
        t += 2 * MS
        sim.advance(t)
        if abs(plant.belt_speed_mm_s) < 1e-6:
            break
    t += 200 * MS
    sim.advance(t)
    return t


def scenario_digest(scenario: Scenario) -> str:
    """Fingerprint of the scenario file a calibration was made on: a calibration of another
    camera mount or cell geometry must not be reused (the name alone does not change)."""
    import hashlib
    from pathlib import Path

    try:
        return hashlib.sha256(Path(scenario.file).read_bytes()).hexdigest()[:16]
    except OSError:
        return ""


def run_sim_calibration(scenario: Scenario, seed: int, *, downstream_touches: int = 1, noise: str | None = None,
                        method: str = "joint", speed_pct: float = 20.8,
                        robot_offsets: tuple[float, ...] = (0.0,), names: tuple[str, ...] = ()) -> SimCalibration:
    """``robot_offsets``: robots along the belt (mm downstream of the first): the board is
    photographed once, then carried on to each robot's upstream and downstream lines in turn,
    where that robot touches it; each robot's touches are solved with the one E0."""
    sim = LockstepPlant.build(scenario, seed=seed, render=True, start_belt=False, spawn=False,
                              robot_offsets=robot_offsets)
    world = sim.world
    t = 0
    images = []
    for i, (x, y, yaw) in enumerate(_POSES):
        world.place_board(float(x), float(y), float(yaw))
        img, t = _frame(sim, t)
        images.append((f"sim-{i:02d}", img))
    cam = calibrate(images, BoardSpec(), focal_px=scenario.camera.fx)  # nominal: the data sheet's
    e0 = sim.plant.sense(t)[0].count
    idx = [1] if downstream_touches == 1 else [1, 2, 3, 4]
    all_touches: list[Touches] = []
    for k, offset in enumerate(robot_offsets):
        t = _run_belt_until(sim, t, UPSTREAM_X_W + offset, speed_pct)
        up = np.array([world.jog_target(n, noise, robot=k) for n in (1, 2, 3, 4)])
        e1 = sim.plant.sense(t)[0].count
        t = _run_belt_until(sim, t, DOWNSTREAM_X_W + offset, speed_pct)
        down = np.array([world.jog_target(n, noise, robot=k) for n in idx])
        e2 = sim.plant.sense(t)[0].count
        all_touches.append(Touches(up_board=MARKERS, up_robot=up, down_board=MARKERS[[i - 1 for i in idx]],
                                   down_robot=down, e0=e0, e1=e1, e2=e2))
    results = [solve(tc, method) for tc in all_touches]
    rms = float(np.mean([r.reproj_rms_px for r in cam.images if r.accepted]))
    first = all_touches[0]
    names = names or tuple(f"r{k + 1}" for k in range(len(robot_offsets)))
    calib = CalibFile(results[0], cam.model, inputs={"source": f"simulator {scenario.name} seed {seed}",
                                                     "scenario_digest": scenario_digest(scenario),
                                                     "e0": e0, "e1": first.e1, "e2": first.e2},
                      others=tuple(zip(names[1:], results[1:])))
    return SimCalibration(calib, first, rms, sum(1 for r in cam.images if r.accepted), tuple(all_touches))


def chain_error(calib: CalibFile, scenario: Scenario, grid_step_mm: float = 50.0, *, robot: int = 0,
                offset_mm: float = 0.0) -> dict[str, Any]:
    """Judge (truth side): pixels over the whole pick window → robot frame, vs the true point.

    A belt point seen at pixel (u, v) when the encoder read E is carried by the chain to where
    the belt has moved it when the encoder reads E'; the simulator knows where that point truly
    is.  The grid spans the pick window along the belt and the belt's width.  ``robot``: the
    robot ``offset_mm`` down the line, its window and its frame, by the chain the tracker uses
    (the line's belt coordinates from the first robot's solve, this robot's T_B^R)."""
    from cell.sim.scenario import robot_geometry

    g = robot_geometry(scenario.truth, robot, offset_mm)
    cam = calib.camera
    from cell.track.params import BeltFrame, on_the_line

    res = calib.results()[robot]
    line = calib.result
    T_BR = on_the_line(BeltFrame.from_calib(res), BeltFrame.from_calib(line)).T_BR if robot else res.T_BR
    from cell.sim.camera import CameraModel as TrueCamera

    true_cam = TrueCamera(g.camera)
    ke_true = 1.0 / g.counts_per_mm
    errs = []
    half = scenario.belt_width_mm / 2 - 40
    for y_w in np.arange(-half, half + 1e-9, grid_step_mm):
        for x_w in np.arange(-250.0, 251.0, grid_step_mm):  # a belt point in the camera's view
            uv = true_cam.project(np.array([[x_w, y_w, 0.0]]))[0]
            if not (0 <= uv[0] < g.camera.width and 0 <= uv[1] < g.camera.height):
                continue
            up, down = UPSTREAM_X_W + offset_mm, DOWNSTREAM_X_W + offset_mm
            for travel in np.arange(up - x_w, down - x_w + 1e-9, 150.0):
                counts = travel / ke_true
                board = cam.pixel_to_board(np.array([uv]))[0]
                c, s_ = math.cos(line.theta), math.sin(line.theta)
                bx = c * board[0] + s_ * board[1] + line.Ke * counts
                by = -s_ * board[0] + c * board[1]
                p = (T_BR @ np.array([bx, by, 0.0, 1.0]))[:3]
                truth = g.to_robot(np.array([x_w + travel, y_w, 0.0]))
                if not (up <= x_w + travel <= down):
                    continue
                errs.append(float(np.linalg.norm(p[:3] - truth)))
    a = np.array(errs)
    return {"points": int(a.size), "mean_mm": float(a.mean()), "max_mm": float(a.max()),
            "p95_mm": float(np.percentile(a, 95))}


def _cmd(args: Any) -> int:
    import json

    from cell.sim.scenario import load_scenario
    from cell.calib.calfile import write_calibration
    from cell.config.loader import load_config

    sc = load_scenario(args.scenario)
    cfg = load_config(args.config)
    if args.robots is not None:
        from cell.config.robots import replicate

        cfg = replicate(cfg, args.robots, args.spacing_mm)
    offsets, names = tuple(p.offset_mm for p in cfg.robots), tuple(p.name for p in cfg.robots)
    r = run_sim_calibration(sc, args.seed, downstream_touches=args.downstream_touches, noise=args.noise,
                            method=args.method, robot_offsets=offsets, names=names)
    robots = []
    for k, (res, name, off) in enumerate(zip(r.calib.results(), names, offsets)):
        robots.append({"robot": name, "offset_mm": off, "method": res.method, "theta_deg": math.degrees(res.theta),
                       "Ke": res.Ke, "L1": res.L1, "L2": res.L2,
                       "touch_residuals_mm": {x.name: x.norm_mm for x in res.residuals},
                       "warnings": list(res.warnings), "chain_vs_truth": chain_error(r.calib, sc, robot=k, offset_mm=off)})
    out = {"scenario": sc.name, "seed": args.seed, "images": r.images_used, "camera_rms_px": r.camera_rms_px,
           **{k: v for k, v in robots[0].items() if k not in ("robot", "offset_mm")}}
    if len(robots) > 1:
        out["robots"] = robots
    if args.write:
        if len(robots) > 1:
            r.calib.inputs["robot_offsets_mm"] = list(offsets)
        out["written"] = str(write_calibration(cfg.paths.calibration, r.calib))
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"HECE-IC in the simulator: {sc.name}, seed {args.seed}, method {robots[0]['method']}")
    print(f"  camera: {r.images_used} images, reprojection {r.camera_rms_px:.3f} px")
    for d in robots:
        if len(robots) > 1:
            print(f"  robot {d['robot']} (+{d['offset_mm']:g} mm along the belt):")
        print(f"  theta {d['theta_deg']:.4f}°  Ke {d['Ke']:.6f} mm/count  L1 {d['L1']:.2f} mm  L2 {d['L2']:.2f} mm")
        for name, mm in d["touch_residuals_mm"].items():
            print(f"  {name:<22} residual {mm:.3f} mm")
        err = d["chain_vs_truth"]
        print(f"  chain vs truth over the pick window ({err['points']} points): mean {err['mean_mm']:.3f} mm, "
              f"p95 {err['p95_mm']:.3f} mm, max {err['max_mm']:.3f} mm")
    if args.write:
        print(f"  written: {out['written']}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("calibrate-sim", help="run the three HECE-IC steps in the simulator (writes the "
                                             "calibration for `cell run --sim`)")
    p.add_argument("--config", default="cell.yaml")
    p.add_argument("--scenario", default="paper-clean")
    p.add_argument("--seed", type=int, default=101)
    p.add_argument("--method", choices=("paper", "joint"), default="joint")
    p.add_argument("--downstream-touches", type=int, choices=(1, 4), default=1)
    p.add_argument("--noise", default=None, help="touch noise level (paper Table II), default the scenario's")
    p.add_argument("--write", action="store_true", help="write the calibration file of cell.yaml")
    p.add_argument("--robots", type=int, default=None, metavar="N",
                   help="N robots along the belt (copies of the configured one, --spacing-mm apart; default the "
                        "configuration's robots): each touches the board at its own lines")
    p.add_argument("--spacing-mm", type=float, default=1200.0, help="distance between neighbouring robots (mm)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd)
