"""ONNX YOLO detector through onnxruntime (YOLOv5 and YOLOv8/11 output layouts).

A user drops in their own exported model; the layout is read from the output shape:

- YOLOv5: ``(1, N, 5 + C)`` rows ``cx, cy, w, h, objectness, class scores…``
- YOLOv8/11: ``(1, 4 + C, N)`` columns ``cx, cy, w, h, class scores…`` (no objectness)

Boxes are in the letterboxed input's pixels and are mapped back to the frame.
"""
from __future__ import annotations

import ast
import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cell.vision.detector import RawDetection, StageTimes, from_box

V5 = "v5"
V8 = "v8"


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


class OnnxDetector:
    """YOLO (v5 or v8/11 layout) on onnxruntime's CPU provider."""

    def __init__(
        self,
        model_path: str | os.PathLike[str],
        *,
        conf_thres: float = 0.25,
        iou_thres: float = 0.45,
        intra_threads: int = 1,
        inter_threads: int = 1,
        labels: str | os.PathLike[str] | tuple[str, ...] | None = None,
        label_map: dict[str, str] | None = None,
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
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.input_dtype = np.float16 if "float16" in inp.type else np.float32
        shp = inp.shape
        h = shp[2] if isinstance(shp[2], int) else 640
        w = shp[3] if isinstance(shp[3], int) else 640
        self.input_size = (int(h), int(w))
        if isinstance(labels, tuple):
            names = labels
        elif labels is not None:
            names = read_labels_file(labels)
        else:
            meta = self.session.get_modelmeta().custom_metadata_map
            names = parse_names(meta["names"]) if "names" in meta else ()
        # A user's own model's labels are mapped to the cell's (recipes) label names.
        lm = label_map or {}
        self.names: tuple[str, ...] = tuple(lm.get(n, n) for n in names)
        out_shape = self.session.get_outputs()[0].shape
        self.layout: str | None = None
        if all(isinstance(s, int) for s in out_shape):
            self.layout = detect_layout(tuple(out_shape), len(self.names) or None)
        self.conf_thres = float(conf_thres)
        self.iou_thres = float(iou_thres)
        self.max_det = int(max_det)
        self.last_times = StageTimes()
        # Axis-aligned boxes carry no orientation; the refiner finds each object's turned
        # rectangle in its box (see cell.vision.refine).
        self.refiner = None
        if refine:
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
        out = self.session.run(None, {self.input_name: x})[0]
        t2 = time.perf_counter_ns()
        out = np.asarray(out, dtype=np.float32)
        layout = self.layout or detect_layout(out.shape, len(self.names) or None)
        boxes, scores, ids = decode(out, layout, self.conf_thres)
        keep = nms(boxes, scores, ids, self.iou_thres)[: self.max_det]
        h0, w0 = frame_bgr.shape[:2]
        fb = lb.unmap(boxes[keep]) if len(keep) else np.zeros((0, 4), np.float32)
        fb[:, 0::2] = np.clip(fb[:, 0::2], 0, w0)
        fb[:, 1::2] = np.clip(fb[:, 1::2], 0, h0)
        dets = [
            from_box(*map(float, fb[k]), self._name(int(ids[i])), float(scores[i]), int(ids[i]))
            for k, i in enumerate(keep)
        ]
        if self.refiner is not None:
            dets = self.refiner.refine(frame_bgr, dets)
        t3 = time.perf_counter_ns()
        self.last_times = StageTimes(pre_ns=t1 - t0, infer_ns=t2 - t1, post_ns=t3 - t2)
        return dets
