"""Build the Ultralytics export fixtures that tests/vision/test_ultralytics.py checks the cell against.

    pip install ultralytics torch          # offline tool only (see the licence note below)
    python tools/make_ultralytics_fixtures.py [--out tests/vision/fixtures/ultralytics] [--epochs 60]
    python tools/make_ultralytics_fixtures.py --predict-only   # keep the .onnx, redo belt.png + JSON

For each layout a user may bring — detection from the YOLOv5u and YOLOv8 model definitions,
YOLO11 oriented boxes (OBB) and segmentation, and YOLO26 detection, OBB and segmentation
exported end to end (``nms=False``: ``(1, 300, 6 + extra)`` rows, no NMS) — this

1. builds a small model from Ultralytics' own model YAML (no downloaded weights), with the
   width multiplier cut to 1/8 so each export is 0.6–1.5 MB and the fixtures (7.9 MB) can ship;
2. trains it for 60 epochs on CPU (one to two minutes each) on a synthetic belt (grey ground,
   three kinds of coloured shapes: ``bottle``, ``can``, ``carton``), written in each task's
   label format, so the model makes real, separated detections with real angles and masks —
   random weights score every candidate ~0.001 (Ultralytics' head bias initialisation) and
   give nothing to compare;
3. exports it to ONNX exactly as a user would (``model.export(format="onnx")``, opset 17,
   no simplifier), with Ultralytics' metadata (``task``, ``names``, ``imgsz``, ``stride``);
4. runs Ultralytics' own predictor *on the exported ONNX file* (its letterbox, its NMS, its
   mask and rotated-box post-processing) over a fixed test image, and writes what it found
   to ``<name>.json``: boxes xyxy, class, confidence; OBB xywhr (angle in radians as
   Ultralytics reports it) and corners; for masks, each mask's area and the
   ``cv2.minAreaRect`` of its largest contour in original-image pixels.

What "YOLOv5" gives: Ultralytics 8.x only builds the anchor-free ``yolov5u`` head
(``cfg/models/v5/yolov5.yaml`` uses ``Detect``), so its export has the v8/11 layout
``(1, 4 + C, N)``; the anchor-based ``(1, N, 5 + C)`` layout comes only from the old
ultralytics/yolov5 repository's ``export.py`` and is covered by tests/vision/test_onnx.py.

Licence: Ultralytics is AGPL-3.0. It is used here only as an offline fixture generator (and
may be used as an offline training tool); the cell never imports it — the fixtures are plain
ONNX files, a PNG and JSON, and the cell decodes them with its own code on onnxruntime.
Install it only where this tool runs (``pip install ultralytics``); it is not a dependency of
the cell, nor of its tests (they read the shipped fixtures). The weights in the fixtures are our
own (trained here on synthetic images), but the graphs are Ultralytics' architectures, which
Ultralytics holds to be AGPL-3.0 too: they are test data, not part of the installed package.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import types
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

NAMES = {0: "bottle", 1: "can", 2: "carton"}
IMGSZ = 160
# Small enough to ship: depth 1/3, width 1/8 of the full model, channels capped at 256 before
# the width multiplier (so at most 32 channels).
SCALE = [0.33, 0.125, 256]


@dataclass(frozen=True)
class Spec:
    name: str  # fixture file stem
    yaml: str  # model definition, relative to ultralytics/cfg/models
    task: str  # detect | obb | segment
    # ``export(nms=False)``: YOLO26's NMS-free head exported end to end, (1, 300, 6 + extra) rows
    end2end: bool = False


SPECS = (
    Spec("yolov5u-detect", "v5/yolov5.yaml", "detect"),
    Spec("yolov8-detect", "v8/yolov8.yaml", "detect"),
    Spec("yolo11-obb", "11/yolo11-obb.yaml", "obb"),
    Spec("yolo11-seg", "11/yolo11-seg.yaml", "segment"),
    Spec("yolo26-detect-e2e", "26/yolo26.yaml", "detect", end2end=True),
    Spec("yolo26-obb-e2e", "26/yolo26-obb.yaml", "obb", end2end=True),
    Spec("yolo26-seg-e2e", "26/yolo26-seg.yaml", "segment", end2end=True),
)


def _torchvision_stub() -> None:
    """Let Ultralytics run where torchvision's compiled ops do not load (CPU torch wheels).

    Ultralytics imports torchvision only to use ``torchvision.ops.nms``; its own
    ``TorchNMS.nms`` is documented to match torchvision exactly, so stand it in.
    """
    try:
        import torchvision  # noqa: F401
        return
    except Exception:  # noqa: BLE001 - a broken binary raises RuntimeError, not ImportError
        for k in [k for k in sys.modules if k.startswith("torchvision")]:
            del sys.modules[k]

    def nms(boxes, scores, iou):  # type: ignore[no-untyped-def]
        from ultralytics.utils.nms import TorchNMS

        return TorchNMS.nms(boxes, scores, iou)

    stub = types.ModuleType("torchvision")
    stub.ops = types.SimpleNamespace(nms=nms)  # type: ignore[attr-defined]
    sys.modules["torchvision"] = stub


# --- the synthetic belt -------------------------------------------------------------------

COLOURS = {0: (60, 190, 60), 1: (60, 60, 200), 2: (200, 140, 50)}  # BGR per class
ASPECT = {0: (3.0, 3.6), 1: (1.0, 1.3), 2: (1.6, 2.0)}  # long/short per class


def _shape_polygon(cls: int, cx: float, cy: float, short: float, ang: float) -> np.ndarray:
    """The outline of one object: a rotated rectangle (bottle, carton) or ellipse (can)."""
    long_ = short * (ASPECT[cls][0] + ASPECT[cls][1]) / 2.0
    if cls == 1:
        t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        pts = np.column_stack([long_ / 2 * np.cos(t), short / 2 * np.sin(t)])
    else:
        pts = np.array([[-long_ / 2, -short / 2], [long_ / 2, -short / 2],
                        [long_ / 2, short / 2], [-long_ / 2, short / 2]])
    c, s = math.cos(ang), math.sin(ang)
    return pts @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])


def _scene(rng: np.random.Generator, h: int, w: int, n: int) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """A grey belt with ``n`` non-overlapping objects; returns the image and (class, polygon)."""
    img = np.full((h, w, 3), 128, np.uint8)
    img = np.clip(img.astype(np.int16) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
    objs: list[tuple[int, np.ndarray]] = []
    occupied = np.zeros((h, w), np.uint8)
    tries = 0
    while len(objs) < n and tries < 200:
        tries += 1
        cls = int(rng.integers(0, 3))
        short = float(rng.uniform(0.08, 0.14) * min(h, w))
        poly = _shape_polygon(cls, rng.uniform(0.15, 0.85) * w, rng.uniform(0.15, 0.85) * h,
                              short, float(rng.uniform(0, np.pi)))
        if poly[:, 0].min() < 2 or poly[:, 1].min() < 2 or poly[:, 0].max() > w - 3 or poly[:, 1].max() > h - 3:
            continue
        m = np.zeros_like(occupied)
        cv2.fillPoly(m, [np.round(poly).astype(np.int32)], 1)
        if (m & cv2.dilate(occupied, np.ones((7, 7), np.uint8))).any():
            continue
        occupied |= m
        cv2.fillPoly(img, [np.round(poly).astype(np.int32)], COLOURS[cls], lineType=cv2.LINE_AA)
        objs.append((cls, poly))
    return img, objs


def _label_line(task: str, cls: int, poly: np.ndarray, h: int, w: int) -> str:
    if task == "detect":
        x1, y1 = poly.min(0)
        x2, y2 = poly.max(0)
        v = [(x1 + x2) / 2 / w, (y1 + y2) / 2 / h, (x2 - x1) / w, (y2 - y1) / h]
    elif task == "obb":
        corners = cv2.boxPoints(cv2.minAreaRect(poly.astype(np.float32)))
        v = [c for x, y in corners for c in (x / w, y / h)]
    else:
        v = [c for x, y in poly for c in (x / w, y / h)]
    return " ".join([str(cls)] + [f"{c:.6f}" for c in v])


def write_dataset(root: Path, task: str, n_images: int, seed: int) -> Path:
    """An Ultralytics dataset (images/, labels/, data.yaml) of synthetic belts for ``task``."""
    rng = np.random.default_rng(seed)
    (root / "images" / "train").mkdir(parents=True, exist_ok=True)
    (root / "labels" / "train").mkdir(parents=True, exist_ok=True)
    for i in range(n_images):
        img, objs = _scene(rng, IMGSZ, IMGSZ, int(rng.integers(2, 6)))
        cv2.imwrite(str(root / "images" / "train" / f"{i:04d}.png"), img)
        lines = [_label_line(task, c, p, IMGSZ, IMGSZ) for c, p in objs]
        (root / "labels" / "train" / f"{i:04d}.txt").write_text("\n".join(lines) + "\n")
    data = root / "data.yaml"
    data.write_text(json.dumps({"path": str(root), "train": "images/train", "val": "images/train",
                                "names": NAMES}))
    return data


# The test image's objects: (class, cx, cy, short edge, angle °) — each class, several angles,
# elongated ones so the angle is well defined, on a non-square frame so the letterbox pads it.
TEST_OBJECTS = ((0, 50, 50, 22, 30), (0, 200, 140, 20, 105), (1, 200, 45, 30, 0),
                (2, 120, 120, 28, -25), (2, 60, 150, 24, 60))


def test_image() -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """The fixed image the predictions are made on."""
    rng = np.random.default_rng(1234)
    img = np.full((192, 256, 3), 128, np.uint8)
    img = np.clip(img.astype(np.int16) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
    objs = []
    for cls, cx, cy, short, ang in TEST_OBJECTS:
        poly = _shape_polygon(cls, cx, cy, short, math.radians(ang))
        cv2.fillPoly(img, [np.round(poly).astype(np.int32)], COLOURS[cls], lineType=cv2.LINE_AA)
        objs.append((cls, poly))
    return img, objs


# --- build, train, export, predict --------------------------------------------------------

def build_yaml(spec: Spec, work: Path) -> Path:
    import ultralytics
    import yaml

    src = Path(ultralytics.__file__).parent / "cfg" / "models" / spec.yaml
    d = yaml.safe_load(src.read_text())
    d["nc"] = len(NAMES)
    d["scales"] = {"n": SCALE}
    # Ultralytics reads the scale letter from the file name ("yolov8n…", "yolo11n-obb…").
    stem = Path(spec.yaml).stem.replace("yolov5", "yolov5n").replace("yolov8", "yolov8n").replace("yolo11", "yolo11n").replace("yolo26", "yolo26n")
    out = work / f"{stem}.yaml"
    out.write_text(yaml.safe_dump(d, sort_keys=False))
    return out


def _mask_summary(mask: np.ndarray) -> dict:
    """Area and the min-area rectangle of a binary mask's largest contour (its pixels)."""
    m = (mask > 0).astype(np.uint8)
    cs, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return {"area": 0}
    c = max(cs, key=cv2.contourArea)
    (cx, cy), (w, h), a = cv2.minAreaRect(c)
    return {"area": int(m.sum()), "rect": [[cx, cy], [w, h], a], "short_edge": min(w, h)}


def predict_reference(onnx_path: Path, spec: Spec, image_path: Path, conf: float) -> dict:
    """Ultralytics' predictor on the exported ONNX file: what the cell must reproduce."""
    from ultralytics import YOLO

    model = YOLO(str(onnx_path), task=spec.task)
    r = model.predict(str(image_path), imgsz=IMGSZ, conf=conf, iou=0.7, max_det=50,
                      retina_masks=True, verbose=False, device="cpu")[0]
    dets = []
    if spec.task == "obb":
        xywhr = r.obb.xywhr.numpy()
        for k in range(len(xywhr)):
            dets.append({"cls": int(r.obb.cls[k]), "conf": float(r.obb.conf[k]),
                         "xywhr": [float(v) for v in xywhr[k]],
                         "corners": r.obb.xyxyxyxy[k].numpy().tolist()})
    else:
        for k in range(len(r.boxes)):
            d = {"cls": int(r.boxes.cls[k]), "conf": float(r.boxes.conf[k]),
                 "xyxy": [float(v) for v in r.boxes.xyxy[k]]}
            if spec.task == "segment":
                d["mask"] = _mask_summary(r.masks.data[k].numpy())
            dets.append(d)
    return {"model": onnx_path.name, "task": spec.task, "imgsz": IMGSZ, "conf": conf, "iou": 0.7,
            "names": NAMES, "image": image_path.name, "detections": dets}


def make(spec: Spec, out: Path, work: Path, epochs: int, image_path: Path, conf: float,
         reuse: bool = False) -> dict:
    """Build, train and export one model (or, with ``reuse``, keep its export) and predict."""
    import torch
    from ultralytics import YOLO

    onnx_path = out / f"{spec.name}.onnx"
    if reuse and onnx_path.exists():  # only the reference predictions again
        ref = predict_reference(onnx_path, spec, image_path, conf)
        (out / f"{spec.name}.json").write_text(json.dumps(ref, indent=1) + "\n")
        return ref
    torch.manual_seed(0)
    data = write_dataset(work / f"data-{spec.task}", spec.task, 96, seed=7)
    model = YOLO(str(build_yaml(spec, work)), task=spec.task)
    model.train(data=str(data), epochs=epochs, imgsz=IMGSZ, batch=16, workers=0, device="cpu",
                plots=False, val=False, amp=False, seed=0, deterministic=True, pretrained=False,
                project=str(work / "runs"), name=spec.name, exist_ok=True, verbose=False,
                mosaic=0.5, close_mosaic=max(1, epochs // 4))
    trained = YOLO(str(work / "runs" / spec.name / "weights" / "last.pt"), task=spec.task)
    extra = {"nms": False} if spec.end2end else {}
    onnx_tmp = Path(trained.export(format="onnx", imgsz=IMGSZ, opset=17, simplify=False,
                                   dynamic=False, device="cpu", **extra))
    shutil.copyfile(onnx_tmp, onnx_path)
    ref = predict_reference(onnx_path, spec, image_path, conf)
    (out / f"{spec.name}.json").write_text(json.dumps(ref, indent=1) + "\n")
    return ref


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "tests" / "vision" / "fixtures" / "ultralytics"))
    ap.add_argument("--epochs", type=int, default=60)  # what the shipped fixtures used
    ap.add_argument("--conf", type=float, default=0.25)
    ap.add_argument("--only", default="", help="comma-separated fixture names (default: all)")
    ap.add_argument("--predict-only", action="store_true",
                    help="keep the existing .onnx files; only redraw belt.png and re-run the predictor")
    args = ap.parse_args(argv)
    _torchvision_stub()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    img, _ = test_image()
    image_path = out / "belt.png"
    cv2.imwrite(str(image_path), img)
    only = {s for s in args.only.split(",") if s}
    with tempfile.TemporaryDirectory() as tmp:
        for spec in SPECS:
            if only and spec.name not in only:
                continue
            ref = make(spec, out, Path(tmp), args.epochs, image_path, args.conf, args.predict_only)
            size = (out / f"{spec.name}.onnx").stat().st_size
            print(f"{spec.name}: {len(ref['detections'])} detections, {size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
