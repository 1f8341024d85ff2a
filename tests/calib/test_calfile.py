import json

import numpy as np
import pytest
import yaml

from cell.calib.calfile import CalibFile, CalibFileError, load_calibration, to_dict, write_calibration
from cell.calib.camera import CameraModel
from cell.calib.solve import solve
from helpers import marker_touches


def _cf() -> CalibFile:
    cam = CameraModel(np.array([[700.0, 0, 400], [0, 700, 300], [0, 0, 1]]), np.array([-0.2, 0.05, 0, 0, 0]),
                      (800, 600), np.eye(3), np.array([-90.0, -60.0, 620.0]), 0.1)
    return CalibFile(solve(marker_touches(1), "joint"), cam, inputs={"note": "test"})


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_round_trip_and_prev(tmp_path, suffix):
    p = tmp_path / "var" / f"calibration{suffix}"
    cf = _cf()
    write_calibration(p, cf)
    got = load_calibration(p)
    assert np.allclose(got.result.T_BR, cf.result.T_BR) and got.result.Ke == cf.result.Ke
    assert got.result.method == "joint" and got.camera is not None and got.camera.image_size == (800, 600)
    assert len(got.result.residuals) == 5 and got.created_utc
    first = p.read_text()
    cf.result.Ke *= 1.001
    write_calibration(p, cf)
    assert (tmp_path / "var" / f"calibration{suffix}.prev").read_text() == first
    assert load_calibration(p).result.Ke == pytest.approx(cf.result.Ke)
    assert sorted(x.name for x in p.parent.iterdir()) == [p.name, p.name + ".prev"]  # no temp files left


def _write_dict(tmp_path, d):
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["result"].__setitem__("T_BR", [[1, 0, 0], [0, 1, 0], [0, 0, 1]]), "T_BR: must have shape"),
    (lambda d: d["result"]["T_BR"][0].__setitem__(0, 1.01), "T_BR: rotation part is not orthonormal"),
    (lambda d: d["result"]["T_BR"][0].__setitem__(3, float("nan")), "T_BR: contains a non-finite"),
    (lambda d: d["result"]["T_BR"].__setitem__(3, [0, 0, 1, 1]), r"last row must be \[0, 0, 0, 1\]"),
    (lambda d: d.__setitem__("version", 99), "newer cell"),
    (lambda d: d.__setitem__("format", "other"), "format"),
    (lambda d: d["result"].__setitem__("Ke", "fast"), "Ke: must be a finite number"),
    (lambda d: d["result"].__setitem__("L2", -5.0), "L2: must be > 0"),
    (lambda d: d["camera"].__setitem__("dist", [1, 2, 3]), "dist"),
    (lambda d: d["camera"].__setitem__("R_board", np.diag([1, 1, -1.0]).tolist()), "reflection"),
    (lambda d: d.__setitem__("method", "guess"), "method"),
])
def test_invalid_files_rejected_with_key(tmp_path, mutate, match):
    d = json.loads(json.dumps(to_dict(_cf())))
    mutate(d)
    with pytest.raises(CalibFileError, match=match):
        load_calibration(_write_dict(tmp_path, d))


def test_missing_and_garbage(tmp_path):
    with pytest.raises(CalibFileError, match="no calibration file"):
        load_calibration(tmp_path / "nope.yaml")
    p = tmp_path / "g.json"
    p.write_text("{not json")
    with pytest.raises(CalibFileError, match="not valid JSON"):
        load_calibration(p)
