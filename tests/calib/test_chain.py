import numpy as np
import pytest

from cell.calib.camera import CameraModel
from cell.calib.chain import Chain, tool_transform
from cell.calib.geometry import rot_z
from cell.calib.solve import solve
from helpers import CELL, true_down, true_up
import synth


def _camera() -> CameraModel:
    R, t = synth.poses()[-1]
    return CameraModel(synth.K, synth.DIST, synth.SIZE, R, t)


def test_pixel_to_robot_follows_the_board():
    cam = _camera()
    from helpers import marker_touches

    r = solve(marker_touches(4), "joint")
    chain = Chain.from_parts(r.T_BR, r.theta, r.Ke, cam)
    pts = np.array([[0.0, 0, 0], [180, 120, 0], [60, 60, 0], [-10, 130, 0]])
    uv = cam.board_to_pixel(pts)
    # seen at E0 (the camera position), now at E1 / E2: the board's true upstream / downstream spots
    assert np.allclose(chain.pixel_to_robot(uv, CELL.e0, CELL.e1), true_up(pts), atol=1e-6)
    assert np.allclose(chain.pixel_to_robot(uv, CELL.e0, CELL.e2), true_down(pts), atol=1e-6)
    # exposure time does not matter, only the counts since
    assert np.allclose(chain.pixel_to_robot(uv, CELL.e0 + 77, CELL.e1 + 77), true_up(pts), atol=1e-6)


def test_undistortion_accurate_at_image_corners():
    cam = _camera()
    uv = np.array([[0.0, 0.0], [799.0, 0.0], [0.0, 599.0], [799.0, 599.0], [400.0, 300.0]])
    back = cam.board_to_pixel(cam.pixel_to_board(uv))
    assert np.abs(back - uv).max() < 1e-6


def test_encoder_wrap():
    cam = _camera()
    from helpers import marker_touches

    r = solve(marker_touches(1), "paper")
    chain = Chain.from_parts(r.T_BR, r.theta, r.Ke, cam, wrap=51200)
    assert chain.counts_between(51100, 100) == 200
    assert chain.counts_between(100, 51100) == -200


def test_object_pose_and_tools():
    cam = _camera()
    from helpers import marker_touches

    r = solve(marker_touches(1), "paper")
    chain = Chain.from_parts(r.T_BR, r.theta, r.Ke, cam)
    uv = cam.board_to_pixel(np.array([[60.0, 60.0, 0.0]]))[0]
    T = chain.object_pose(uv, np.radians(10), CELL.e0, CELL.e1)
    assert np.allclose(T[:3, 3], true_up(np.array([[60.0, 60.0, 0.0]]))[0], atol=1e-6)
    G, S = tool_transform("gripper"), tool_transform("suction")
    assert np.allclose(G[:3, :3], rot_z(np.pi / 6)) and np.allclose(S[:3, 3], [157, 0, -20])
    F = Chain.flange_pose(T, "suction")
    assert np.allclose((F @ S)[:3, 3], T[:3, 3])  # the suction cup lands on the object
    with pytest.raises(ValueError):
        tool_transform("laser")
