"""A damaged calibration file is a CalibFileError naming the file, the key and what to do —
never a traceback from numpy, PyYAML or the codec."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from cell.calib.calfile import CalibFile, CalibFileError, load_calibration, to_dict, write_calibration
from cell.calib.camera import CameraModel
from cell.calib.solve import solve
from helpers import marker_touches


def _good() -> dict:
    cam = CameraModel(np.array([[700.0, 0, 400], [0, 700, 300], [0, 0, 1]]), np.array([-0.2, 0.05, 0, 0, 0]),
                      (800, 600), np.eye(3), np.array([-90.0, -60.0, 620.0]), 0.1)
    return json.loads(json.dumps(to_dict(CalibFile(solve(marker_touches(1), "joint"), cam))))


@pytest.mark.parametrize("content, words", [
    (bytes(range(128, 256)) * 4, "not a calibration file: byte 0 is not UTF-8 text (a binary or damaged file?)"),
    (b"format: cell-hece-ic-calibration\n\x00\x01", "not valid YAML: character #x0000 at offset 33 is not allowed"),
    (b"", "the calibration file is empty"),
    (b"  \n\n", "the calibration file is empty"),
    (b"version: !!int abc\n", "not valid YAML: invalid literal for int()"),
    (b"result: [unclosed\n", "not valid YAML: line 2, column 1:"),
], ids=["binary", "nul", "empty", "blank", "bad-tag", "syntax"])
def test_unreadable_files_are_named(tmp_path, content, words):
    p = tmp_path / "calibration.yaml"
    p.write_bytes(content)
    with pytest.raises(CalibFileError) as exc:
        load_calibration(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and words in msg and "\n" not in msg
    assert "recalibrate (`cell calibrate solve" in msg  # what to do


@pytest.mark.parametrize("mutate, words", [
    (lambda d: d["camera"].__setitem__("dist", "abc"),
     "camera: dist: must be a list of 4, 5, 8, 12 or 14 finite numbers, got 'abc'"),
    (lambda d: d["camera"].__setitem__("dist", [[1, 2], [3]]), "camera: dist: must be a list of"),
    (lambda d: d["camera"].__setitem__("dist", [0.1, 0.2, 0.0, 0.0, float("nan")]), "camera: dist: must be a list of"),
    (lambda d: d.__setitem__("warnings", 5), "warnings: must be a list, got 5"),
    (lambda d: d.__setitem__("residuals", 5), "residuals: must be a list, got 5"),
    (lambda d: d["residuals"].__setitem__(0, "x"), "residuals[0]: malformed entry (needs name, stage"),
    (lambda d: d.__setitem__("inputs", 5), "inputs: must be a mapping, got 5"),
    (lambda d: d.__setitem__("validation", [1]), "validation: must be a mapping, got [1]"),
    (lambda d: d["camera"].__setitem__("rms_px", "x"), "camera: rms_px: must be a finite number, got 'x'"),
    (lambda d: d["camera"].__setitem__("image_size", [True, 600]), "camera: image_size: must be [width, height]"),
    (lambda d: d["result"]["T_UR"][1].__setitem__(1, 0.5), "result: T_UR: rotation part is not orthonormal"),
    (lambda d: d["camera"]["R_board"][0].__setitem__(1, 0.01), "camera: R_board: rotation part is not orthonormal"),
], ids=["dist-text", "dist-ragged", "dist-nan", "warnings", "residuals", "residual-entry", "inputs",
        "validation", "rms", "image-size", "T_UR-rotation", "R_board-rotation"])
def test_wrong_values_name_their_key(tmp_path, mutate, words):
    d = _good()
    mutate(d)
    p = tmp_path / "calibration.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(CalibFileError) as exc:
        load_calibration(p)
    assert str(exc.value).startswith(f"{p}: ") and words in str(exc.value)


def test_the_previous_file_is_offered_when_there_is_one(tmp_path):
    p = tmp_path / "calibration.yaml"
    cf = CalibFile(solve(marker_touches(1), "joint"))
    write_calibration(p, cf)
    write_calibration(p, cf)  # the first one is kept as calibration.yaml.prev
    p.write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(CalibFileError, match=r"or put back the previous calibration .*calibration\.yaml\.prev"):
        load_calibration(p)
