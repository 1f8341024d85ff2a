"""Calibrating a line of robots: the board photographed once, each robot's touches solved and stored."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from cell.bench.simcalib import chain_error, run_sim_calibration
from cell.calib.board import BoardSpec
from cell.calib.calfile import load_calibration, write_calibration
from cell.calib.plausible import problems
from cell.calib.touches import TouchLog, write_touch_log
from cell.cli.main import main
from cell.config.loader import load_config
from cell.config.robots import replicate
from cell.service.api import jog_command
from cell.sim.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def line_cal():  # noqa: ANN201
    sc = load_scenario("paper-clean")
    return sc, run_sim_calibration(sc, 101, robot_offsets=(0.0, 1200.0))


def test_each_robot_is_calibrated_at_its_own_lines_with_the_one_e0(line_cal, tmp_path: Path) -> None:
    sc, cal = line_cal
    r1, r2 = cal.calib.results()
    assert r1.e0 == r2.e0 and r2.e1 > r1.e2  # the board was carried on to the second robot's lines
    assert r2.L1 == pytest.approx(r1.L1 + 1200.0, abs=2.0) and r2.L2 == pytest.approx(r1.L2, abs=2.0)
    for k, off in enumerate((0.0, 1200.0)):
        err = chain_error(cal.calib, sc, robot=k, offset_mm=off)
        assert err["mean_mm"] < 1.0 and err["max_mm"] < 2.0, err
    # stored and read back with every robot's result; the cell's checks hold it against its robots
    path = write_calibration(tmp_path / "cal.yaml", cal.calib)
    back = load_calibration(path)
    assert [n for n, _ in back.others] == ["r2"] and np.allclose(back.others[0][1].T_BR, r2.T_BR)
    cfg = load_config(ROOT / "cell.yaml")
    assert problems(back, replicate(cfg, 2)) == []
    one = problems(back, cfg)
    assert any("calibrates 2 robot(s)" in p and "lists 1" in p for p in one)


def test_calibrate_solve_takes_one_touch_log_per_robot(line_cal, tmp_path: Path, capsys) -> None:  # noqa: ANN001
    _, cal = line_cal
    paths = []
    for k, t in enumerate(cal.every_touches):
        p = tmp_path / f"t{k + 1}.yaml"
        write_touch_log(p, TouchLog(str(p), BoardSpec(), t.e0, t.e1, t.e2, t.up_robot, t.down_robot))
        paths.append(str(p))
    out = tmp_path / "cal.yaml"
    assert main(["calibrate", "solve", *paths, "--names", "r1,r2", "--write", "--calfile", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out.splitlines()[0])
    assert set(d["robots"]) == {"r1", "r2"}
    back = load_calibration(out)
    assert [n for n, _ in back.others] == ["r2"]
    assert back.others[0][1].L1 == pytest.approx(cal.calib.others[0][1].L1, abs=1e-6)
    assert main(["calibrate", "solve", *paths, "--names", "r1"]) == 2
    assert "one distinct name per touch log" in capsys.readouterr().err


def test_the_api_takes_a_robot_number_for_a_jog() -> None:
    c = jog_command({"axis": "z", "delta": -5, "robot": 2})
    assert c.jog is not None and c.jog.robot == 1 and c.jog.delta == -5.0
    assert jog_command({"gripper": "open", "robot": 2}).jog.robot == 1  # type: ignore[union-attr]
    from cell.service.api import RequestError

    for bad in ({"axis": "z", "delta": -5, "robot": 0}, {"belt": "forward", "robot": 2}, {"robot": 2}):
        with pytest.raises(RequestError):
            jog_command(bad)


def test_a_malformed_robot_entry_in_the_file_is_named(line_cal) -> None:  # noqa: ANN001
    from cell.calib.calfile import CalibFileError, from_dict, to_dict

    d = to_dict(line_cal[1].calib)
    for bad, words in (([{"name": "r2"}], "robots[0]: result: missing"),
                       ([{"result": {}}], "robots[0]: must be a mapping with the robot's name"),
                       ("r2", "robots: must be a list")):
        with pytest.raises(CalibFileError, match=re.escape(words)):
            from_dict({**d, "robots": bad}, "cal.yaml")
