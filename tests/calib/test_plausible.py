"""A well-formed calibration that does not fit this cell is refused by name: Ke far from
1 / belt.counts_per_mm or negative, a tilted belt, a board out of the robot's reach, numbers
edited by hand, no camera part for a cell with a camera."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import structlog
import yaml

from cell.calib.calfile import CalibFile, CalibFileError, to_dict, write_calibration
from cell.calib.camera import CameraModel
from cell.calib.geometry import apply, homogeneous, rot_z
from cell.calib.plausible import load_for_cell, problems
from cell.calib.solve import Touches, solve
from cell.config.loader import load_config
from cell.engine.calibration import load_calibration_or_none
from helpers import marker_touches

ROOT = Path(__file__).resolve().parents[2]
CAMERA = CameraModel(np.array([[700.0, 0, 400], [0, 700, 300], [0, 0, 1]]), np.array([-0.2, 0.05, 0, 0, 0]),
                     (800, 600), np.eye(3), np.array([-90.0, -60.0, 620.0]), 0.1)


@pytest.fixture(scope="module")
def cfg():
    """cell.yaml with the encoder scale of the test cell (Table I: 1 count per mm)."""
    c = load_config(ROOT / "cell.yaml", with_recipes=False)
    return dataclasses.replace(c, belt=dataclasses.replace(c.belt, counts_per_mm=1.0))


def _touches(move: np.ndarray = np.eye(4), counts: float = 1.0) -> Touches:
    """The test cell's touches, the robot points moved by ``move``, the counts scaled by ``counts``."""
    t = marker_touches(1)
    return dataclasses.replace(t, up_robot=apply(move, t.up_robot), down_robot=apply(move, t.down_robot),
                               e0=t.e0 * counts, e1=t.e1 * counts, e2=t.e2 * counts)


def _write(tmp_path: Path, t: Touches | None = None, camera: CameraModel | None = CAMERA, edit=None) -> Path:
    p = tmp_path / "calibration.yaml"
    write_calibration(p, CalibFile(solve(t or _touches(), "joint"), camera))
    if edit is not None:
        d = yaml.safe_load(p.read_text())
        edit(d)
        p.write_text(yaml.safe_dump(d))
    return p


def _refusal(path: Path, cfg) -> list[str]:  # noqa: ANN001
    with pytest.raises(CalibFileError) as exc:
        load_for_cell(path, cfg)
    lines = str(exc.value).splitlines()
    assert all(line.startswith(f"{path}: ") for line in lines)  # every line names the file
    return lines


def test_a_calibration_of_this_cell_passes(tmp_path, cfg):
    cf = load_for_cell(_write(tmp_path), cfg)
    assert cf.result.Ke == pytest.approx(1.0)


@pytest.mark.parametrize("counts_per_mm, ok", [(0.96, True), (1.04, True), (0.94, False), (1.06, False)])
def test_ke_band_is_five_percent_of_the_nominal(tmp_path, cfg, counts_per_mm, ok):
    c = dataclasses.replace(cfg, belt=dataclasses.replace(cfg.belt, counts_per_mm=counts_per_mm))
    p = _write(tmp_path)
    if ok:
        load_for_cell(p, c)
        return
    (line,) = _refusal(p, c)
    assert "result: Ke: 1 mm/count is " in line and "% off the nominal" in line
    assert "1 / belt.counts_per_mm" in line and "check belt.counts_per_mm" in line and "recalibrate" in line


def test_ke_of_1000_is_refused(tmp_path, cfg):
    p = _write(tmp_path, edit=lambda d: d["result"].__setitem__("Ke", 1000.0))
    lines = _refusal(p, cfg)
    assert "result: Ke: 1000 mm/count is 1e+03 times the nominal 1 mm/count" in lines[0]
    assert any("result: L1: " in line and "edited by hand" in line for line in lines)


def test_a_negative_ke_is_refused(tmp_path, cfg):
    # a real solve of counts that fall between the steps: consistent, only the sign is wrong
    p = _write(tmp_path, _touches(counts=-1.0))
    (line,) = _refusal(p, cfg)
    assert "result: Ke: -1 mm/count is negative" in line and "e1 and e2" in line


def test_a_tilted_belt_is_refused(tmp_path, cfg):
    c, s = np.cos(np.radians(8.0)), np.sin(np.radians(8.0))
    tilt = homogeneous(np.array([[1, 0, 0], [0, c, -s], [0, s, c]]), np.array([0.0, 0.0, -60.0]))
    (line,) = _refusal(_write(tmp_path, _touches(tilt)), cfg)
    assert "result: T_UR: the board plane is tilted 8.0° against the robot's xy plane (limit 5°)" in line


def test_a_board_out_of_the_robots_reach_is_refused(tmp_path, cfg):
    far = homogeneous(rot_z(0.0), np.array([900.0, 0.0, 0.0]))
    (line,) = _refusal(_write(tmp_path, _touches(far)), cfg)
    assert "result: T_UR: the board at the upstream line is at (920, 400, -900) mm, outside this robot's reach" in line
    assert "radius 565 mm" in line


def test_a_hand_edited_position_is_refused(tmp_path, cfg):
    p = _write(tmp_path, edit=lambda d: d["result"]["T_BR"][0].__setitem__(3, d["result"]["T_BR"][0][3] + 50.0))
    (line,) = _refusal(p, cfg)
    assert "result: T_BR: does not follow from T_UR, theta_deg and L1 (its origin is 50 mm away)" in line


def test_no_camera_part_is_refused_for_a_cell_with_a_camera(tmp_path, cfg):
    (line,) = _refusal(_write(tmp_path, camera=None), cfg)
    assert "camera: missing, and the cell sees its targets through a camera" in line
    assert "--camera CAMERA.yaml --write" in line


def test_problems_of_a_file_read_elsewhere_name_it(cfg):
    d = json.loads(json.dumps(to_dict(CalibFile(solve(_touches(), "joint"), CAMERA))))
    from cell.calib.calfile import from_dict

    cf = from_dict(d, "other.json")
    cf.result.Ke = -2.0
    assert problems(cf, cfg)[0].startswith("other.json: result: Ke: -2 mm/count is negative")


def test_the_cell_refuses_an_implausible_file_with_one_log_event(tmp_path, cfg):
    p = _write(tmp_path, edit=lambda d: d["result"].__setitem__("Ke", -1.0))
    c = dataclasses.replace(cfg, paths=dataclasses.replace(cfg.paths, calibration=p))
    with structlog.testing.capture_logs() as logs:
        assert load_calibration_or_none(c) is None
    (ev,) = [e for e in logs if e["event"] == "calibration.invalid"]
    assert ev["log_level"] == "error" and "result: Ke: -1 mm/count is negative" in ev["error"]


def test_cell_check_tells_whether_the_calibration_is_usable(tmp_path, capsys):
    from cell.cli.main import main

    cal = _write(tmp_path)  # the test cell's Ke of 1 mm/count, against the reference cell's 5.12 counts/mm
    text = (ROOT / "cell.yaml").read_text().replace("calibration: var/calibration.yaml", f"calibration: {cal}")
    (tmp_path / "cell.yaml").write_text(text.replace("recipes: recipes", f"recipes: {ROOT / 'recipes'}"))
    assert main(["check", "--config", str(tmp_path / "cell.yaml")]) == 0  # the configuration itself is fine
    out = capsys.readouterr().out
    assert "  calibration NOT usable, the cell will not sort until it is fixed:\n" in out
    assert f"    {cal}: result: Ke: 1 mm/count is 5.12 times the nominal 0.19531 mm/count" in out
