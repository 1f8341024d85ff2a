"""A user's own Ultralytics export decodes to what Ultralytics' own predictor finds.

The fixtures in fixtures/ultralytics/ are real exports (``model.export(format="onnx")``) of
small models built from Ultralytics' model definitions — YOLOv5u and YOLOv8 detect, YOLO11
oriented boxes, YOLO11 segmentation — trained a few epochs on a synthetic belt, with the
predictions of Ultralytics' predictor on belt.png beside each (made by
tools/make_ultralytics_fixtures.py). Nothing here imports Ultralytics, except the last test,
which re-runs its predictor when it is installed.
"""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from cell.vision.detect_onnx import (
    OBB,
    SEG,
    V8,
    OnnxDetector,
    UnmappedClassError,
    map_classes,
)
from cell.vision.detector import RawDetection, wrap_angle_deg

pytest.importorskip("onnxruntime")

FIX = Path(__file__).with_name("fixtures") / "ultralytics"
ROOT = Path(__file__).resolve().parents[2]
REFS = sorted(FIX.glob("*.json"))
LAYOUT = {"detect": V8, "obb": OBB, "segment": SEG}
ANGLE_TOL_DEG = 2.0
# A mask (or box) this close to square has no meaningful axis: its angle is not compared.
MIN_ASPECT_FOR_ANGLE = 1.15


def _ref(path: Path) -> dict:
    return json.loads(path.read_text())


def _detector(ref: dict, **kw) -> OnnxDetector:
    # Ultralytics' predictor thresholds (conf, iou 0.7 — the cell's default iou is 0.45).
    return OnnxDetector(FIX / ref["model"], conf_thres=ref["conf"], iou_thres=ref["iou"], **kw)


def _frame() -> np.ndarray:
    img = cv2.imread(str(FIX / "belt.png"))
    assert img is not None
    return img


def _iou_xyxy(a, b) -> float:
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def _iou_rotated(ca: np.ndarray, cb: np.ndarray) -> float:
    ra, rb = cv2.minAreaRect(ca.astype(np.float32)), cv2.minAreaRect(cb.astype(np.float32))
    ret, pts = cv2.rotatedRectangleIntersection(ra, rb)
    if ret == cv2.INTERSECT_NONE or pts is None:
        return 0.0
    inter = cv2.contourArea(cv2.convexHull(pts))
    union = cv2.contourArea(ca.astype(np.float32)) + cv2.contourArea(cb.astype(np.float32)) - inter
    return inter / union if union > 0 else 0.0


def _angle_err(a: float, b: float) -> float:
    """Difference of two axis directions (180° periodic), degrees."""
    return abs(wrap_angle_deg(a - b))


def _short_dir(rect) -> tuple[float, float, float]:
    """(short edge, long edge, short-edge direction in degrees) of an OpenCV rotated rect."""
    (_, _), (w, h), a = rect
    return (w, h, a) if w <= h else (h, w, a + 90.0)


def _match(ref_dets: list[dict], ours: list[RawDetection], iou) -> list[tuple[dict, RawDetection, float]]:
    """Each reference detection with our best-overlapping detection of the same class."""
    pairs = []
    for r in ref_dets:
        same = [d for d in ours if d.class_id == r["cls"]]
        assert same, f"no detection of class {r['cls']} (reference {r})"
        best = max(same, key=lambda d: iou(r, d))
        pairs.append((r, best, iou(r, best)))
    return pairs


def _of(task: str) -> list[Path]:
    return [p for p in REFS if _ref(p)["task"] == task]


def test_fixtures_are_present_and_small() -> None:
    names = sorted(p.stem for p in REFS)
    assert names == sorted(["yolov5u-detect", "yolov8-detect", "yolo11-obb", "yolo11-seg",
                            "yolo26-detect-e2e", "yolo26-obb-e2e", "yolo26-seg-e2e"]), names
    total = sum(f.stat().st_size for f in FIX.iterdir())
    assert total < 8e6, f"fixtures are {total / 1e6:.1f} MB"
    for p in REFS:
        assert _ref(p)["detections"], f"{p.name}: the reference has no detections to compare"


@pytest.mark.parametrize("path", REFS, ids=[p.stem for p in REFS])
def test_layout_and_names_from_the_model(path: Path) -> None:
    ref = _ref(path)
    det = _detector(ref)
    assert det.task == ref["task"]
    assert det.layout == LAYOUT[ref["task"]]
    assert det.names == tuple(ref["names"][str(k)] for k in range(len(ref["names"])))
    assert det.input_size == (ref["imgsz"], ref["imgsz"])
    outs = det.session.get_outputs()
    n_cls = len(det.names)
    extra = {"detect": 0, "obb": 1, "segment": 32}[ref["task"]]
    assert det.end2end == path.stem.endswith("-e2e")
    if det.end2end:  # final rows: box, score, class, extra
        assert outs[0].shape == [1, 300, 6 + extra]
    else:
        assert outs[0].shape[:2] == [1, 4 + n_cls + extra]
    if ref["task"] == "segment":
        assert outs[1].shape == [1, 32, ref["imgsz"] // 4, ref["imgsz"] // 4]
    # oriented boxes and masks carry their own angle: no belt-background refiner
    assert (OnnxDetector(FIX / ref["model"], refine=True).refiner is None) == (ref["task"] != "detect")


@pytest.mark.parametrize("path", _of("detect"), ids=lambda p: p.stem)
def test_detect_matches_ultralytics(path: Path) -> None:
    ref = _ref(path)
    ours = _detector(ref).detect(_frame())
    assert len(ours) == len(ref["detections"])
    for r, d, iou in _match(ref["detections"], ours, lambda r, d: _iou_xyxy(r["xyxy"], d.box)):
        assert iou >= 0.9, (r, d)
        assert d.confidence == pytest.approx(r["conf"], abs=2e-3)


@pytest.mark.parametrize("path", _of("obb"), ids=lambda p: p.stem)
def test_obb_matches_ultralytics(path: Path) -> None:
    ref = _ref(path)
    ours = _detector(ref).detect(_frame())
    assert len(ours) == len(ref["detections"])
    pairs = _match(ref["detections"], ours,
                   lambda r, d: _iou_rotated(np.array(r["corners"]), d.corners()))
    compared = 0
    for r, d, iou in pairs:
        assert iou >= 0.9, (r, d)
        assert d.confidence == pytest.approx(r["conf"], abs=2e-3)
        x, y, w, h, t = r["xywhr"]
        short, long_, ang = _short_dir(((x, y), (w, h), math.degrees(t)))
        assert d.width_px == pytest.approx(short, abs=0.5)
        assert d.length_px == pytest.approx(long_, abs=0.5)
        assert (d.cx, d.cy) == pytest.approx((x, y), abs=0.5)
        if long_ / short >= MIN_ASPECT_FOR_ANGLE:
            assert _angle_err(d.angle_deg, ang) <= ANGLE_TOL_DEG, (r, d)
            compared += 1
    assert compared >= 2, "too few elongated oriented boxes to check the angle on"


@pytest.mark.parametrize("path", _of("segment"), ids=lambda p: p.stem)
def test_segment_matches_ultralytics(path: Path) -> None:
    ref = _ref(path)
    ours = _detector(ref).detect(_frame())
    assert len(ours) == len(ref["detections"])
    compared = 0
    for r, d, iou in _match(ref["detections"], ours, lambda r, d: _iou_xyxy(r["xyxy"], d.box)):
        assert iou >= 0.9, (r, d)
        assert d.confidence == pytest.approx(r["conf"], abs=2e-3)
        m = r["mask"]
        short, long_, ang = _short_dir(m["rect"])
        # the mask's own rectangle: the grasp's short edge and angle, not the box's
        assert d.width_px == pytest.approx(short, abs=max(1.5, 0.05 * short)), (r, d)
        assert d.length_px == pytest.approx(long_, abs=max(1.5, 0.05 * long_)), (r, d)
        if long_ / short >= MIN_ASPECT_FOR_ANGLE:
            assert _angle_err(d.angle_deg, ang) <= ANGLE_TOL_DEG, (r, d)
            compared += 1
    assert compared >= 2, "too few elongated masks to check the angle on"


def test_class_table_maps_model_names_to_recipe_labels() -> None:
    ref = _ref(FIX / "yolo11-obb.json")
    table = {"bottle": "plastic_bottle", "can": "metal_can"}
    known = ("plastic_bottle", "metal_can", "carton", "glass_bottle")
    det = _detector(ref, label_map=table, known_labels=known)
    assert det.model_names == ("bottle", "can", "carton")
    assert det.names == ("plastic_bottle", "metal_can", "carton")  # carton: a recipe label as it is
    labels = {d.label for d in det.detect(_frame())}
    assert labels and labels <= set(known)


def test_unmapped_class_is_a_clear_error() -> None:
    ref = _ref(FIX / "yolov8-detect.json")
    with pytest.raises(UnmappedClassError) as e:
        _detector(ref, label_map={"bottle": "plastic_bottle"}, known_labels=("plastic_bottle", "carton"))
    msg = str(e.value)
    assert "'can'" in msg and "'bottle'" not in msg and "'carton'" not in msg
    assert "yolov8-detect.onnx" in msg and "vision.classes" in msg and "cell.yaml" in msg


def test_no_table_and_no_recipes_keeps_names() -> None:
    # the default (empty table, no recipe check) behaves as before
    assert map_classes(("a", "b"), {}, None, "m.onnx") == ("a", "b")
    assert map_classes(("a", "b"), {"a": "x"}, ("x", "b"), "m.onnx") == ("x", "b")


def test_make_detector_passes_the_table() -> None:
    from cell.vision.detectors import make_detector

    det = make_detector("onnx", str(FIX / "yolo11-seg.onnx"), classes=(("bottle", "plastic_bottle"),),
                        known_labels=("plastic_bottle", "can", "carton"))
    assert det.names == ("plastic_bottle", "can", "carton")
    with pytest.raises(UnmappedClassError):
        make_detector("onnx", str(FIX / "yolo11-seg.onnx"), known_labels=("plastic_bottle",))


def test_check_reports_the_unmapped_class() -> None:
    from cell.vision.detectors import unmapped_classes_error

    model = str(FIX / "yolo11-obb.onnx")
    assert unmapped_classes_error("onnx", model, "", (("bottle", "plastic_bottle"), ("can", "metal_can")),
                                  ("plastic_bottle", "metal_can", "carton")) == ""
    msg = unmapped_classes_error("onnx", model, "", (), ("plastic_bottle", "metal_can", "carton"))
    assert "'bottle'" in msg and "'can'" in msg and "yolo11-obb.onnx" in msg and "vision.classes" in msg
    assert unmapped_classes_error("classical", "", "", (), ()) == ""


@pytest.mark.skipif(importlib.util.find_spec("ultralytics") is None,
                    reason="ultralytics not installed: the shipped reference predictions are used as they are "
                           "(pip install ultralytics to re-check them against its predictor)")
@pytest.mark.parametrize("path", REFS, ids=[p.stem for p in REFS])
def test_reference_still_matches_installed_ultralytics(path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Ultralytics' predictor, re-run on the shipped export, still gives the shipped reference."""
    spec = importlib.util.spec_from_file_location("make_ultralytics_fixtures",
                                                  ROOT / "tools" / "make_ultralytics_fixtures.py")
    tool = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    monkeypatch.setitem(sys.modules, spec.name, tool)  # its dataclasses look their module up
    spec.loader.exec_module(tool)  # type: ignore[union-attr]
    # the tool may stand a stub in for a broken torchvision: only for this test
    monkeypatch.setitem(sys.modules, "torchvision", sys.modules.get("torchvision"))
    if sys.modules["torchvision"] is None:
        del sys.modules["torchvision"]
    tool._torchvision_stub()
    ref = _ref(path)
    task = next(s for s in tool.SPECS if s.name == path.stem)
    again = tool.predict_reference(FIX / ref["model"], task, FIX / ref["image"], ref["conf"])
    assert len(again["detections"]) == len(ref["detections"])
    for a, b in zip(again["detections"], ref["detections"]):
        assert a["cls"] == b["cls"] and a["conf"] == pytest.approx(b["conf"], abs=2e-3)


def test_layout_without_metadata() -> None:
    from cell.vision.detect_onnx import V5, choose_layout

    assert choose_layout("", [(1, 7, 525)], 3) == V8
    assert choose_layout("", [(1, 525, 8)], 3) == V5
    assert choose_layout("", [(1, 8, 525)], 3) == OBB  # one channel more than 4 + C: the angle
    assert choose_layout("", [(1, 39, 525), (1, 32, 40, 40)], 3) == SEG
    with pytest.raises(ValueError, match="pose"):
        choose_layout("pose", [(1, 56, 525)], 1)


def test_rotated_nms_is_class_aware_fast_nms() -> None:
    from cell.vision.yolo_layouts import nms_rotated, probiou

    a = np.array([[50, 50, 40, 10, 0.3]], np.float32)
    assert probiou(a, a)[0, 0] == pytest.approx(1.0, abs=1e-3)
    turned = np.array([[50, 50, 40, 10, 0.3 + np.pi / 2]], np.float32)
    assert probiou(a, turned)[0, 0] < 0.5
    boxes = np.array([[50, 50, 40, 10, 0.3], [51, 50, 40, 10, 0.31], [51, 50, 40, 10, 0.31],
                      [150, 50, 40, 10, 0.0]], np.float32)
    keep = nms_rotated(boxes, np.array([0.9, 0.8, 0.7, 0.6]), np.array([0, 0, 1, 0]), 0.7)
    assert keep.tolist() == [0, 2, 3]  # the duplicate of another class stays
