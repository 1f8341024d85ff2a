import numpy as np
import pytest

from cell.calib.calfile import load_calibration
from cell.calib.steps import CaptureTracker, solve_and_write, touch_log_from_session
from helpers import CELL, marker_touches


def test_live_session_to_calibration_file(tmp_path):
    t = marker_touches(4, np.random.default_rng(3), 0.1)
    up = {i + 1: tuple(p) for i, p in enumerate(t.up_robot)}
    dn = {i + 1: tuple(p) for i, p in enumerate(t.down_robot)}
    log, warns = touch_log_from_session(CELL.e0, [CELL.e1] * 4, [CELL.e2, CELL.e2 + 0.5], up, dn)
    assert not warns and log.downstream.shape == (4, 3)
    checks, res, path = solve_and_write(log, tmp_path / "cal.yaml")
    assert checks.ok and path is not None
    assert np.allclose(load_calibration(path).result.T_BR, CELL.T_BR, atol=0.5)


def test_live_session_flags_moving_belt_and_missing_touches():
    t = marker_touches(1)
    up = {i + 1: tuple(p) for i, p in enumerate(t.up_robot)}
    _log, warns = touch_log_from_session(CELL.e0, [CELL.e1, CELL.e1 + 40], CELL.e2, up, {1: tuple(t.down_robot[0])})
    assert any("belt moved" in w for w in warns)
    with pytest.raises(ValueError, match=r"\[3\]"):
        touch_log_from_session(CELL.e0, CELL.e1, CELL.e2, {k: v for k, v in up.items() if k != 3}, {1: (0, 0, 0)})


def test_capture_tracker_feedback(shots):
    tr = CaptureTracker()
    fb = tr.add("blank", np.full_like(shots[0][1], 120))
    assert not fb.ok and fb.reason and fb.usable == 0
    for name, img in shots[:4]:
        fb = tr.add(name, img)
    assert fb.ok and fb.usable == 4 and 0 < fb.coverage < 1
