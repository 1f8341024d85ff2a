import numpy as np
import pytest

from cell.calib.checks import CheckTolerances, check_touches
from helpers import CELL, marker_touches
from cell.calib.geometry import T_CB

R_UP = (CELL.T_BR @ T_CB(CELL.L1, CELL.theta))[:3, :3]
NORMAL, X_DIR, Y_DIR = R_UP[:, 2], R_UP[:, 0], R_UP[:, 1]


@pytest.mark.parametrize("n_down", [1, 4])
def test_good_touches_pass(n_down):
    rng = np.random.default_rng(1)
    for _ in range(50):
        rep = check_touches(marker_touches(n_down, rng, 0.2))
        assert rep.ok, rep.messages()


def test_off_plane_touch_named_with_size_and_redo():
    for k in range(4):
        t = marker_touches(4)
        t.up_robot[k] += 4.9 * NORMAL
        rep = check_touches(t)
        assert len(rep.issues) == 1, rep.messages()
        issue = rep.issues[0]
        assert issue.kind == "coplanar" and issue.touch == f"touch {k + 1}"
        assert issue.size == pytest.approx(4.9, abs=0.05)
        others = "–".join([str(i + 1) for i in range(4) if i != k][::2]) if k in (0, 3) else None
        assert f"touch {k + 1} is 4.9 mm off the plane of touches" in issue.message
        assert issue.message.endswith(f"redo touch {k + 1}")
        if others:
            assert others in issue.message


def test_paper_example_message():
    t = marker_touches(1)
    t.up_robot[1] += 4.9 * NORMAL  # touch 2, one downstream touch of marker 1 tells it
    assert check_touches(t).messages() == ["touch 2 is 4.9 mm off the plane of touches 1, 3, 4 — redo touch 2"]


def test_off_plane_ambiguous_with_one_downstream_touch_says_so():
    t = marker_touches(1)
    t.up_robot[0] += 4.9 * NORMAL
    (issue,) = check_touches(t).issues
    assert issue.kind == "coplanar" and "touch 1" in issue.message and "cannot tell" in issue.message


@pytest.mark.parametrize("k", range(4))
def test_in_plane_slip_named(k):
    t = marker_touches(1)
    t.up_robot[k] += 3.0 * X_DIR
    (issue,) = check_touches(t).issues
    assert issue.kind == "board" and issue.touch == f"touch {k + 1}"
    assert issue.size == pytest.approx(3.0, abs=0.05)
    assert issue.message.startswith(f"touch {k + 1} is 3.0 mm from where touches")
    assert issue.message.endswith(f"redo touch {k + 1}")


def test_two_bad_touches_not_blamed_on_one():
    t = marker_touches(1)
    t.up_robot[0] += 3.0 * X_DIR
    t.up_robot[3] -= 3.0 * Y_DIR
    (issue,) = check_touches(t).issues
    assert issue.kind == "board" and issue.touch == "" and "redo all upstream touches" in issue.message


def test_downstream_touch_off_rigid_motion_named():
    t = marker_touches(4)
    t.down_robot[2] += 2.5 * Y_DIR
    (issue,) = check_touches(t).issues
    assert issue.kind == "rigid" and issue.touch == "downstream touch 3"
    assert "2.5 mm" in issue.message and issue.message.endswith("redo downstream touch 3")


def test_downstream_touch_off_belt_plane_named():
    t = marker_touches(1)
    t.down_robot[0] += 6.0 * NORMAL
    (issue,) = check_touches(t).issues
    assert issue.kind == "belt_plane" and issue.touch == "downstream touch 1" and "6.0 mm" in issue.message


def test_board_turned_between_steps():
    t = marker_touches(4)
    c = t.down_robot.mean(axis=0)
    a = np.radians(1.5)
    # rotate the downstream touches about the board normal through their centre
    K = np.array([[0, -NORMAL[2], NORMAL[1]], [NORMAL[2], 0, -NORMAL[0]], [-NORMAL[1], NORMAL[0], 0]])
    Rn = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    t.down_robot = (t.down_robot - c) @ Rn.T + c
    kinds = {i.kind for i in check_touches(t).issues}
    assert "turn" in kinds or "rigid" in kinds


def test_too_little_travel():
    t = marker_touches(1)
    t.down_robot[0] = t.up_robot[0] + 10 * X_DIR
    (issue,) = check_touches(t).issues
    assert issue.kind == "travel"


def test_tolerances_are_parameters():
    t = marker_touches(1)
    t.up_robot[1] += 1.0 * X_DIR
    assert check_touches(t).ok
    assert not check_touches(t, CheckTolerances(board_mm=0.5)).ok
