"""The three steps in the world simulator: rendered board photos -> camera; jogged touches with
the paper's "middle" noise -> solve; then the chain against the simulator's true robot-frame
positions over a grid spanning the pick window (between the lines, across the belt)."""
import numpy as np
import pytest

sim_scenario = pytest.importorskip("cell.sim.scenario")
sim_world = pytest.importorskip("cell.sim.world")

import cv2  # noqa: E402

from cell.calib.board import BoardSpec  # noqa: E402
from cell.calib.camera import calibrate  # noqa: E402
from cell.calib.chain import Chain  # noqa: E402
from cell.calib.solve import Touches, solve  # noqa: E402


def run_in_sim(seed: int = 3, n_down: int = 1, method: str = "joint"):
    w = sim_world.World(sim_scenario.by_name("paper-clean"), seed=seed, render=True, spawn=False)
    cam = w.camera
    X, Y = cam.model.plane_maps()
    rng = np.random.default_rng(seed)
    # step 1: the board moved around the field of view, photographed; the last photo is F_C
    xs = np.linspace(X.min() + 140, X.max() - 260, 5)
    ys = np.linspace(Y.min() + 160, Y.max() - 40, 3)
    spots = [(x, y, rng.uniform(-10, 10)) for x in xs for y in ys]
    spots.append((0.5 * (X.min() + X.max()) - 100, 0.5 * (Y.min() + Y.max()) + 60, 1.0))
    frames = []
    for k, (x, y, yaw) in enumerate(spots):
        w.place_board(x, y, yaw)
        frames.append((f"f{k:02d}", cv2.cvtColor(cam.renderer.render(w, w.t_ns, None), cv2.COLOR_BGR2GRAY)))
    cal = calibrate(frames)
    e0 = w.encoder_count()
    # step 2: marker 1 to the upstream line, touch markers 1..4; step 3: to the downstream line
    w.travel += w.travel_to_line(1, "upstream")
    e1 = w.encoder_count()
    up = np.array([w.jog_target(i, "middle") for i in range(1, 5)])
    w.travel += w.travel_to_line(1, "downstream")
    e2 = w.encoder_count()
    dn = np.array([w.jog_target(i, "middle") for i in range(1, n_down + 1)])
    m = BoardSpec().marker_points()
    res = solve(Touches(m, up, m[:n_down], dn, e0, e1, e2), method)
    chain = Chain.from_parts(res.T_BR, res.theta, res.Ke, cal.model)
    errs = []
    half = w.geometry.belt_width_mm / 2 - 30
    for xw in np.linspace(sim_scenario.UPSTREAM_LINE_X_S, sim_scenario.DOWNSTREAM_LINE_X_S, 7):
        for yw in np.linspace(-half, half, 7):
            for xe in np.linspace(X.min() + 60, X.max() - 60, 5):  # where the camera saw it
                uv = cam.model.project(np.array([[xe, yw, 0.0]]))
                if not (0 <= uv[0, 0] < cam.spec.width and 0 <= uv[0, 1] < cam.spec.height):
                    continue
                got = chain.pixel_to_robot(uv, 0.0, (xw - xe) * w.geometry.counts_per_mm)[0]
                errs.append(np.linalg.norm(got - w.geometry.to_robot(np.array([xw, yw, 0.0]))))
    return np.array(errs), cal, res


@pytest.mark.slow
@pytest.mark.parametrize("n_down", [1, 4])
def test_three_steps_in_the_simulator(n_down):
    errs, cal, res = run_in_sim(n_down=n_down)
    print(f"sim end-to-end joint n_down={n_down}: {len(errs)} points, mean {errs.mean():.3f} mm, "
          f"max {errs.max():.3f} mm, camera rms {cal.model.rms_px:.3f} px")
    assert len(errs) > 100
    assert errs.mean() <= 0.5 and errs.max() <= 1.0
