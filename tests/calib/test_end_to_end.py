"""End to end with our own renderer: photos of the board on the belt -> camera; touches with the
paper's "middle" noise -> solve; then the chain against the true robot position of pixels that
the belt carries anywhere into the pick window (reference-like geometry: 1600x1200 camera 0.8 m
above the belt, L1 = 790 mm, L2 = 750 mm, Ke = 200/1024 mm/count)."""
import numpy as np
import pytest

import synth
from cell.calib.board import BoardSpec
from cell.calib.camera import CameraModel, calibrate
from cell.calib.chain import Chain
from cell.calib.geometry import T_CB, apply, homogeneous, rot_z
from cell.calib.solve import Touches, solve

SIZE = (1600, 1200)
K = np.array([[1350.0, 0, 806], [0, 1350.0, 597], [0, 0, 1]])
DIST = np.array([-0.12, 0.05, 0.0004, -0.0003, -0.01])


def _rx(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def run_end_to_end(n_down: int, seed: int = 0, n_images: int = 14):
    rng = np.random.default_rng(seed)
    rays = synth.pixel_rays(K, DIST, SIZE)
    poses = []
    spots = [(-1, -1), (1, -1), (-1, 1), (1, 1), (0, -1), (0, 1), (-1, 0), (1, 0)]
    for k in range(n_images):
        gx, gy = spots[k] if k < len(spots) else rng.uniform(-0.8, 0.8, 2)
        tilt = (rng.uniform(-15, 15), rng.uniform(-15, 15)) if k % 3 == 2 else rng.normal(0, 0.3, 2)
        R = synth.rotation(tilt[0], tilt[1], rng.uniform(-20, 20))
        if k == n_images - 1:  # the board left lying on the belt for steps 2 and 3
            gx, gy, R = 0.0, 0.0, synth.rotation(0.3, -0.4, 2.0)
        t = np.array([gx * 330, gy * 235, 800.0]) - R @ np.array([90.0, 60.0, 0.0])
        poses.append((R, t))
    shots = [(f"im{k:02d}.png", synth.render(R, t, rays, size=SIZE, seed=k)) for k, (R, t) in enumerate(poses)]
    cal = calibrate(shots)
    truth_cam = CameraModel(K, DIST, SIZE, *poses[-1])
    # true cell: board z into the belt, robot z up
    T_BR = homogeneous(rot_z(np.radians(-60)) @ _rx(180), [-530.5, 1038.9, -967.0])
    theta, L1, L2, Ke = np.radians(3.0), 790.0, 750.0, 200.0 / 1024.0
    e0 = 12345.0
    e1, e2 = e0 + L1 / Ke, e0 + (L1 + L2) / Ke
    m = BoardSpec().marker_points()
    noise = lambda shape: np.clip(rng.normal(0, 0.2, shape), -0.4, 0.4)  # Table II "middle"
    up = apply(T_BR @ T_CB(L1, theta), m) + noise((4, 3))
    dn = apply(T_BR @ T_CB(L1 + L2, theta), m[:n_down]) + noise((n_down, 3))
    res = solve(Touches(m, up, m[:n_down], dn, e0, e1, e2), "joint")
    chain = Chain.from_parts(res.T_BR, res.theta, res.Ke, cal.model)
    uv = np.stack(np.meshgrid(np.linspace(0, SIZE[0] - 1, 9), np.linspace(0, SIZE[1] - 1, 7)), -1).reshape(-1, 2)
    errs = []
    for travel in np.linspace(L1, L1 + L2, 6):  # the whole pick window along the belt
        counts = travel / Ke
        got = chain.pixel_to_robot(uv, 0.0, counts)
        want = apply(T_BR @ T_CB(travel, theta), truth_cam.pixel_to_board(uv))
        errs.append(np.linalg.norm(got - want, axis=1))
    e = np.concatenate(errs)
    cam_err = np.linalg.norm(cal.model.pixel_to_board(uv) - truth_cam.pixel_to_board(uv), axis=1)
    print(f"camera part: mean {cam_err.mean():.3f} max {cam_err.max():.3f} mm; coverage {cal.coverage:.2f}; "
          f"rejected {[i.name for i in cal.images if not i.accepted]}")
    return float(e.mean()), float(e.max()), cal


@pytest.mark.slow
@pytest.mark.parametrize("n_down, max_mm", [(1, 1.2), (4, 1.0)])
def test_chain_end_to_end(n_down, max_mm):
    # the grid is the whole image carried through the whole pick window, image corners included;
    # with one downstream touch the far image corners at the downstream line reach ~1.0 mm
    mean, mx, cal = run_end_to_end(n_down)
    print(f"end-to-end n_down={n_down}: mean {mean:.3f} mm, max {mx:.3f} mm, camera rms {cal.model.rms_px:.3f} px")
    assert mean <= 0.5 and mx <= max_mm
