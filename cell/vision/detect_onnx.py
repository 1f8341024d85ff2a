"""ONNX YOLO detector through onnxruntime: a user's own Ultralytics export, unmodified.

The layout is read from the model's metadata (Ultralytics writes ``task``, ``names`` and
``imgsz``) and the output shapes:

- YOLOv5: ``(1, N, 5 + C)`` rows ``cx, cy, w, h, objectness, class scores…``
- YOLOv8/11 (and v5u) detect: ``(1, 4 + C, N)`` columns ``cx, cy, w, h, class scores…``
- oriented boxes (``task: obb``): ``(1, 4 + C + 1, N)``, the angle in radians last — the
  grasp angle comes from the model, no belt-background model is needed;
- segmentation (``task: segment``): ``(1, 4 + C + 32, N)`` and prototypes ``(1, 32, H/4, W/4)``
  — the grasp angle and short edge come from each mask's min-area rectangle;
- end to end (metadata ``end2end: True``, YOLO26 exported with ``nms=False``): ``(1, K, 6 + E)``
  rows ``x1, y1, x2, y2, score, class, extra…`` (OBB: ``cx, cy, w, h, score, class, angle``),
  already suppressed — only the confidence threshold applies.

Boxes are in the letterboxed input's pixels and are mapped back to the frame.  The decoding of
the oriented and segmentation layouts is in :mod:`cell.vision.yolo_layouts`.
"""
from __future__ import annotations

import ast
import json
import os
import time
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cell.vision import yolo_layouts as yl
from cell.vision.detector import RawDetection, StageTimes, from_box, from_min_area_rect

V5 = "v5"
V8 = "v8"
OBB = "obb"
SEG = "segment"


class UnmappedClassError(ValueError):
    """The model names a class that no recipe claims and ``vision.classes`` does not map."""


@dataclass(frozen=True, slots=True)
class Letterbox:
    """How a frame was fitted into the network input: ``input = frame * scale + pad``."""

    scale: float
    pad_x: float
    pad_y: float

    def unmap(self, xy: np.ndarray) -> np.ndarray:
        """Network-input pixel coordinates (..., 2·k) back to frame pixels."""
        out = xy.astype(np.float32, copy=True)
        out[..., 0::2] = (out[..., 0::2] - self.pad_x) / self.scale
        out[..., 1::2] = (out[..., 1::2] - self.pad_y) / self.scale
        return out


def letterbox(
    frame: np.ndarray, size: tuple[int, int], color: int = 114
) -> tuple[np.ndarray, Letterbox]:
    """Resize keeping the aspect ratio and pad to ``size`` = (height, width), centred."""
    h0, w0 = frame.shape[:2]
    hn, wn = size
    scale = min(hn / h0, wn / w0)
    w1, h1 = int(round(w0 * scale)), int(round(h0 * scale))
    if (w1, h1) != (w0, h0):
        frame = cv2.resize(frame, (w1, h1), interpolation=cv2.INTER_LINEAR)
    dw, dh = (wn - w1) / 2.0, (hn - h1) / 2.0
    top, left = int(round(dh - 0.1)), int(round(dw - 0.1))
    bottom, right = hn - h1 - top, wn - w1 - left
    out = cv2.copyMakeBorder(frame, top, bottom, left, right, cv2.BORDER_CONSTANT,
                             value=(color, color, color))
    return out, Letterbox(scale=scale, pad_x=float(left), pad_y=float(top))


def detect_layout(shape: tuple[int, ...], n_classes: int | None = None) -> str:
    """Tell v5 ``(1, N, 5+C)`` from v8 ``(1, 4+C, N)`` by the output shape.

    With a known class count the attribute dimension decides; otherwise the attribute
    dimension is the smaller one (models emit far more candidates than attributes).
    """
    if len(shape) != 3 or shape[0] != 1:
        raise ValueError(f"unsupported YOLO output shape {shape}, expected (1, a, b)")
    a, b = int(shape[1]), int(shape[2])
    if n_classes:
        v8 = a == 4 + n_classes
        v5 = b == 5 + n_classes
        if v8 and not v5:
            return V8
        if v5 and not v8:
            return V5
    return V8 if a < b else V5


def decode(
    out: np.ndarray, layout: str, conf_thres: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw output → (boxes xyxy (K, 4), scores (K,), class ids (K,)) above ``conf_thres``."""
    pred = out[0]
    if layout == V8:
        pred = pred.T  # (N, 4 + C)
        cls = pred[:, 4:]
        obj = None
    else:
        cls = pred[:, 5:]
        obj = pred[:, 4]
    if cls.shape[1] == 0:
        raise ValueError("YOLO output has no class columns")
    ids = np.argmax(cls, axis=1)
    scores = cls[np.arange(cls.shape[0]), ids]
    if obj is not None:
        scores = scores * obj
    keep = scores >= conf_thres
    c = pred[keep, :4]
    boxes = np.empty_like(c)
    boxes[:, 0] = c[:, 0] - c[:, 2] / 2
    boxes[:, 1] = c[:, 1] - c[:, 3] / 2
    boxes[:, 2] = c[:, 0] + c[:, 2] / 2
    boxes[:, 3] = c[:, 1] + c[:, 3] / 2
    return boxes.astype(np.float32), scores[keep].astype(np.float32), ids[keep].astype(np.int64)


def nms_numpy(
    boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_thres: float
) -> np.ndarray:
    """Class-aware greedy NMS: boxes of different classes never suppress each other."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    # Offsetting each class far apart turns class-aware NMS into one plain NMS.
    off = class_ids.astype(np.float64)[:, None] * (float(np.abs(boxes).max()) + 1.0) * 2.0
    b = boxes.astype(np.float64) + off
    x1, y1, x2, y2 = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    area = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        xx1 = np.maximum(x1[i], x1[rest])
        yy1 = np.maximum(y1[i], y1[rest])
        xx2 = np.minimum(x2[i], x2[rest])
        yy2 = np.minimum(y2[i], y2[rest])
        inter = np.clip(xx2 - xx1, 0, None) * np.clip(yy2 - yy1, 0, None)
        iou = inter / np.maximum(area[i] + area[rest] - inter, 1e-9)
        order = rest[iou <= iou_thres]
    return np.array(keep, dtype=np.int64)


def nms(
    boxes: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_thres: float,
    use_cv2: bool = True,
) -> np.ndarray:
    """Class-aware NMS; uses ``cv2.dnn.NMSBoxesBatched`` when OpenCV has it."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    fn = getattr(cv2.dnn, "NMSBoxesBatched", None) if use_cv2 else None
    if fn is None:
        return nms_numpy(boxes, scores, class_ids, iou_thres)
    xywh = np.column_stack([boxes[:, 0], boxes[:, 1],
                            boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]])
    idx = fn(xywh.astype(np.float64).tolist(), scores.astype(float).tolist(),
             class_ids.astype(int).tolist(), 0.0, float(iou_thres))
    return np.asarray(idx, dtype=np.int64).reshape(-1)


def parse_names(text: str) -> tuple[str, ...]:
    """Class names from model metadata: ``{0: 'a', 1: 'b'}`` (Ultralytics), a JSON list or map."""
    text = text.strip()
    try:
        val = json.loads(text)
    except ValueError:
        val = ast.literal_eval(text)
    if isinstance(val, dict):
        return tuple(str(val[k]) for k in sorted(val, key=lambda k: int(k)))
    if isinstance(val, (list, tuple)):
        return tuple(str(v) for v in val)
    raise ValueError(f"cannot read class names from {text[:60]!r}")


def read_labels_file(path: str | os.PathLike[str]) -> tuple[str, ...]:
    """One label per line; blank lines and ``#`` comments are ignored."""
    names = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    return tuple(names)


def parse_imgsz(text: str) -> tuple[int, int] | None:
    """Ultralytics' ``imgsz`` metadata, ``[h, w]`` or ``640``, as (height, width)."""
    try:
        val = ast.literal_eval(text.strip())
    except (ValueError, SyntaxError):
        return None
    if isinstance(val, int):
        return (val, val)
    if isinstance(val, (list, tuple)) and len(val) == 2 and all(isinstance(v, int) for v in val):
        return (int(val[0]), int(val[1]))
    return None


def choose_layout(task: str, out_shapes: list[tuple[int | str, ...]], n_classes: int | None) -> str | None:
    """The output layout from the metadata's ``task`` and the output shapes (None: decide per frame).

    A second, 4-D output is the segmentation prototypes; ``task: obb`` (or, without metadata,
    exactly one channel more than ``4 + C`` for a known class count) is an oriented-box model.
    """
    if task not in ("", "detect", "obb", "segment"):  # pose, classify, …: other outputs entirely
        raise ValueError(f"unsupported Ultralytics task {task!r} (detect, obb or segment)")
    if task == "segment" or (len(out_shapes) > 1 and len(out_shapes[1]) == 4):
        return SEG
    shape = out_shapes[0]
    if task == "obb":
        return OBB
    if not all(isinstance(v, int) for v in shape):
        return None
    if n_classes and len(shape) == 3 and int(shape[1]) == 5 + n_classes and int(shape[2]) > int(shape[1]):
        return OBB
    return detect_layout(tuple(int(v) for v in shape), n_classes)


def map_classes(
    names: tuple[str, ...], classes: Mapping[str, str], known: Collection[str] | None, model: str
) -> tuple[str, ...]:
    """The model's class names → the labels recipes use, through ``vision.classes`` in cell.yaml.

    A name the table does not map stays as it is; with ``known`` (the recipes' labels) given,
    a name that ends up as no recipe's label is an error naming the class, the model and the
    option to add — a class the cell cannot sort must not pass silently as "unknown".
    """
    out = tuple(classes.get(n, n) for n in names)
    if known is not None:
        bad = [n for n, m in zip(names, out) if m not in known]
        if bad:
            sample = ", ".join(f"{n}: <label>" for n in bad)
            raise UnmappedClassError(
                f"{model}: the model's class{'es' if len(bad) > 1 else ''} "
                f"{', '.join(repr(n) for n in bad)} {'are' if len(bad) > 1 else 'is'} not a recipe label; "
                f"map {'them' if len(bad) > 1 else 'it'} in cell.yaml, option vision.classes "
                f"(classes: {{{sample}}} with a recipe label: {', '.join(sorted(known))}), "
                f"or add {'them' if len(bad) > 1 else 'it'} to a recipe's labels")
    return out


class OnnxDetector:
    """An Ultralytics-style YOLO export (v5, v8/11 detect, OBB, segment) on onnxruntime's CPU provider."""

    def __init__(
        self,
        model_path: str | os.PathLike[str],
        *,
        conf_thres: float = 0.25,
        iou_thres: float = 0.45,
        intra_threads: int = 1,
        inter_threads: int = 1,
        labels: str | os.PathLike[str] | tuple[str, ...] | None = None,
        label_map: Mapping[str, str] | None = None,
        known_labels: Collection[str] | None = None,
        max_det: int = 300,
        refine: bool = False,
    ) -> None:
        import onnxruntime as ort  # only the ONNX path needs it

        so = ort.SessionOptions()
        # Explicit thread counts so inference never takes every core from the scan.
        so.intra_op_num_threads = int(intra_threads)
        so.inter_op_num_threads = int(inter_threads)
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        self.session = ort.InferenceSession(str(model_path), sess_options=so,
                                            providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.input_dtype = np.float16 if "float16" in inp.type else np.float32
        shp = inp.shape
        # A dynamic-shape export runs at the size it was trained for (metadata), else 640.
        hw = parse_imgsz(meta.get("imgsz", "")) or (640, 640)
        h = shp[2] if isinstance(shp[2], int) else hw[0]
        w = shp[3] if isinstance(shp[3], int) else hw[1]
        self.input_size = (int(h), int(w))
        if isinstance(labels, tuple):
            names = labels
        elif labels is not None:
            names = read_labels_file(labels)
        else:
            names = parse_names(meta["names"]) if "names" in meta else ()
        # A user's own model's class names are mapped to the cell's (recipes') labels.
        self.model_names: tuple[str, ...] = tuple(names)
        self.names: tuple[str, ...] = map_classes(self.model_names, label_map or {}, known_labels,
                                                  str(model_path))
        self.task = str(meta.get("task", ""))
        out_shapes = [tuple(o.shape) for o in self.session.get_outputs()]
        try:
            self.layout: str | None = choose_layout(self.task, out_shapes, len(self.names) or None)
        except ValueError as e:  # the file is named, and what the cell does take
            raise ValueError(f"{Path(model_path).name}: {e}; export a detect, obb or segment model for "
                             "vision.model") from None
        # ``export(nms=False)`` of an NMS-free head (YOLO26): rows ``x1 y1 x2 y2 score class extra…``
        # (OBB: ``cx cy w h score class angle``), already the final detections.
        self.end2end = meta.get("end2end", "False") == "True"
        if self.end2end and self.layout not in (OBB, SEG):
            self.layout = V8  # Ultralytics' detect family; the rows need no layout guess
        if self.layout in (OBB, SEG) and not self.names and not self.end2end:
            raise ValueError(f"{Path(model_path).name}: an {self.layout} model needs its class names "
                             "(Ultralytics metadata or vision.labels) to split the output's channels")
        self.conf_thres = float(conf_thres)
        self.iou_thres = float(iou_thres)
        self.max_det = int(max_det)
        self.last_times = StageTimes()
        # Axis-aligned boxes carry no orientation; the refiner finds each object's turned
        # rectangle in its box (see cell.vision.refine). Oriented boxes and masks carry their own.
        self.refiner = None
        if refine and self.layout not in (OBB, SEG):
            from cell.vision.refine import BoxRefiner

            self.refiner = BoxRefiner()

    def _name(self, cid: int) -> str:
        return self.names[cid] if 0 <= cid < len(self.names) else f"class{cid}"

    def detect(self, frame_bgr: np.ndarray) -> list[RawDetection]:
        t0 = time.perf_counter_ns()
        img, lb = letterbox(frame_bgr, self.input_size)
        x = cv2.dnn.blobFromImage(img, 1.0 / 255.0, swapRB=True)  # NCHW RGB float32
        if self.input_dtype != np.float32:
            x = x.astype(self.input_dtype)
        t1 = time.perf_counter_ns()
        outs = self.session.run(None, {self.input_name: x})
        t2 = time.perf_counter_ns()
        out = np.asarray(outs[0], dtype=np.float32)
        layout = self.layout or detect_layout(out.shape, len(self.names) or None)
        hw = frame_bgr.shape[:2]
        protos = np.asarray(outs[1], dtype=np.float32) if layout == SEG else None
        if self.end2end:
            dets = self._end2end(out, layout, protos, lb, hw)
        elif layout == OBB:
            c = yl.candidates(out, len(self.names), self.conf_thres)
            if c.extra.shape[1] != 1:
                raise ValueError(f"OBB output {out.shape} should have 4 + {len(self.names)} + 1 channels")
            xywhr = np.column_stack([c.boxes, c.extra[:, :1]])
            keep = yl.nms_rotated(xywhr, c.scores, c.class_ids, self.iou_thres)[: self.max_det]
            dets = self._obb(xywhr[keep], c.scores[keep], c.class_ids[keep], lb)
        elif layout == SEG:
            assert protos is not None
            c = yl.candidates(out, len(self.names), self.conf_thres)
            b = c.boxes
            xyxy = np.column_stack([b[:, 0] - b[:, 2] / 2, b[:, 1] - b[:, 3] / 2,
                                    b[:, 0] + b[:, 2] / 2, b[:, 1] + b[:, 3] / 2]).astype(np.float32)
            keep = nms(xyxy, c.scores, c.class_ids, self.iou_thres)[: self.max_det]
            dets = self._seg(xyxy[keep], c.scores[keep], c.class_ids[keep], c.extra[keep], protos, lb, hw)
        else:
            boxes, scores, ids = decode(out, layout, self.conf_thres)
            keep = nms(boxes, scores, ids, self.iou_thres)[: self.max_det]
            dets = self._boxes(boxes[keep], scores[keep], ids[keep], lb, hw)
        if self.refiner is not None:
            dets = self.refiner.refine(frame_bgr, dets)
        t3 = time.perf_counter_ns()
        self.last_times = StageTimes(pre_ns=t1 - t0, infer_ns=t2 - t1, post_ns=t3 - t2)
        return dets

    @staticmethod
    def _frame_boxes(boxes: np.ndarray, lb: Letterbox, hw: tuple[int, int]) -> np.ndarray:
        """Input-pixel xyxy boxes → frame pixels, clipped to the frame (as Ultralytics' ``scale_boxes``)."""
        fb = lb.unmap(boxes) if len(boxes) else np.zeros((0, 4), np.float32)
        fb[:, 0::2] = np.clip(fb[:, 0::2], 0, hw[1])
        fb[:, 1::2] = np.clip(fb[:, 1::2], 0, hw[0])
        return fb

    def _end2end(self, out: np.ndarray, layout: str, protos: np.ndarray | None, lb: Letterbox,
                 hw: tuple[int, int]) -> list[RawDetection]:
        """An NMS-free export's rows: only the confidence threshold and ``max_det`` (as Ultralytics)."""
        if out.ndim != 3 or out.shape[0] != 1 or out.shape[2] < 6:
            raise ValueError(f"end-to-end output {out.shape} should be (1, K, 6 + extra) rows")
        rows = out[0]
        rows = rows[rows[:, 4] > self.conf_thres][: self.max_det]
        scores, ids = rows[:, 4], rows[:, 5].astype(np.int64)
        if layout == OBB:
            return self._obb(np.column_stack([rows[:, :4], rows[:, 6]]), scores, ids, lb)
        if layout == SEG:
            assert protos is not None
            return self._seg(rows[:, :4], scores, ids, rows[:, 6:], protos, lb, hw)
        return self._boxes(rows[:, :4], scores, ids, lb, hw)

    def _boxes(self, xyxy: np.ndarray, scores: np.ndarray, ids: np.ndarray, lb: Letterbox,
               hw: tuple[int, int]) -> list[RawDetection]:
        """Axis-aligned boxes: no orientation (the refiner may find one)."""
        fb = self._frame_boxes(xyxy, lb, hw)
        return [from_box(*map(float, fb[k]), self._name(int(ids[k])), float(scores[k]), int(ids[k]))
                for k in range(len(fb))]

    def _obb(self, xywhr: np.ndarray, scores: np.ndarray, ids: np.ndarray, lb: Letterbox
             ) -> list[RawDetection]:
        """Oriented boxes (input pixels, radians): the model's angle is the grasp direction's source."""
        dets = []
        for k in range(len(xywhr)):
            x, y, w, h, r = map(float, xywhr[k])
            cx, cy = lb.unmap(np.array([x, y], np.float32))
            rect = yl.rect_from_xywhr(float(cx), float(cy), w / lb.scale, h / lb.scale, r)
            cid = int(ids[k])
            dets.append(from_min_area_rect(rect, self._name(cid), float(scores[k]), cid))
        return dets

    def _seg(self, xyxy: np.ndarray, scores: np.ndarray, ids: np.ndarray, coeffs: np.ndarray,
             protos: np.ndarray, lb: Letterbox, hw: tuple[int, int]) -> list[RawDetection]:
        """Boxes with masks: the grasp angle and short edge come from each mask's min-area rectangle."""
        if protos.ndim != 4 or coeffs.shape[1] != protos.shape[1]:
            raise ValueError(f"segmentation outputs disagree: {coeffs.shape[1]} mask coefficients per box, "
                             f"prototypes {protos.shape}")
        fb = self._frame_boxes(xyxy, lb, hw)
        dets = []
        for k in range(len(fb)):
            box = (float(fb[k, 0]), float(fb[k, 1]), float(fb[k, 2]), float(fb[k, 3]))
            mask, x0, y0 = yl.mask_in_frame(coeffs[k], protos[0], box, self.input_size,
                                            lb.scale, lb.pad_x, lb.pad_y)
            found = yl.mask_rect(mask, x0, y0)
            if found is None:  # Ultralytics drops a detection whose mask is empty
                continue
            cid = int(ids[k])
            dets.append(from_min_area_rect(found[0], self._name(cid), float(scores[k]), cid, box=box))
        return dets
