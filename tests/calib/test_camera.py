import numpy as np
import pytest

import synth
from cell.calib.camera import CameraCalibrationError, CameraModel, calibrate, detect_corners
from cell.calib.board import BoardSpec


@pytest.fixture(scope="module")
def cal(shots):
    return calibrate(shots)


def test_corners_found_in_board_order(shots):
    pts = BoardSpec().inner_corner_points()
    for (name, img), (R, t) in list(zip(shots, synth.poses()))[::4]:
        d = detect_corners(img)
        assert d.ok, (name, d.reason)
        truth = CameraModel(synth.K, synth.DIST, synth.SIZE, R, t).board_to_pixel(pts)
        err = np.linalg.norm(d.corners - truth, axis=1)
        assert err.mean() < 0.15 and err.max() < 0.5, name  # origin first, x fastest, sub-pixel


def test_intrinsics_and_per_image_errors(cal):
    K = cal.model.K
    assert K[0, 0] == pytest.approx(700, rel=0.015) and K[1, 1] == pytest.approx(700, rel=0.015)
    assert K[0, 2] == pytest.approx(405, abs=4) and K[1, 2] == pytest.approx(296, abs=4)
    assert cal.model.rms_px < 0.2
    assert all(i.accepted and 0 < i.reproj_rms_px < 0.3 for i in cal.images)
    assert not cal.warnings


def test_belt_plane_map_against_truth(cal):
    truth = CameraModel(synth.K, synth.DIST, synth.SIZE, *synth.poses()[-1])
    g = np.stack(np.meshgrid(np.linspace(0, 799, 17), np.linspace(0, 599, 13)), -1).reshape(-1, 2)
    pb = truth.pixel_to_board(g)
    e = np.linalg.norm(cal.model.pixel_to_board(g) - pb, axis=1)
    on_board = (pb[:, 0] > -20) & (pb[:, 0] < 200) & (pb[:, 1] > -20) & (pb[:, 1] < 140)
    assert e[on_board].max() < 0.1  # mm, where the last board lay
    central = (np.abs(g[:, 0] - 400) <= 320) & (np.abs(g[:, 1] - 300) <= 240)
    assert e[central].mean() < 0.3 and e[central].max() < 1.0


def test_rejections_with_reasons(shots, rays):
    R, t = synth.poses()[0]
    blank = np.full_like(shots[0][1], 120)
    assert "not found" in detect_corners(blank).reason or "blurred" in detect_corners(blank).reason
    blurred = synth.render(R, t, rays, blur=6.0, seed=99)
    d = detect_corners(blurred)
    assert not d.ok and "blurred" in d.reason
    Rp, tp = synth.rotation(0, 0, 0), np.array([200.0, 0.0, 620.0])  # board half out of the image
    partial = synth.render(Rp, tp, rays, seed=98)
    images = shots[5:8] + [("partial.png", partial)] + shots[8:]
    cal = calibrate(images)
    rep = {i.name: i for i in cal.images}
    assert not rep["partial.png"].accepted
    assert "not found" in rep["partial.png"].reason or "edge" in rep["partial.png"].reason
    assert sum(i.accepted for i in cal.images) == len(shots) - 5


def test_coverage_warning_and_minimum(shots, rays):
    central = [(f"c{k}.png", synth.render(synth.rotation(5 * k - 20, 4 * k - 16, 3 * k), np.array([-90.0, -60.0, 620.0]), rays, seed=k))
               for k in range(8)]
    cal = calibrate(central, min_images=8)
    assert any("cover" in w for w in cal.warnings)
    with pytest.raises(CameraCalibrationError, match="need 10"):
        calibrate(shots[-5:])
    with pytest.raises(CameraCalibrationError, match="last image"):
        calibrate(shots[:3] + [("blank.png", np.full_like(shots[0][1], 120))], min_images=4)
    with pytest.raises(CameraCalibrationError, match="only 3 usable"):  # blanks are rejected, not counted
        calibrate([("b.png", np.full_like(shots[0][1], 120))] * 2 + shots[-3:], min_images=5)
