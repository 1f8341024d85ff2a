"""Ultralytics' oriented-box and segmentation ONNX layouts, decoded without Ultralytics.

A user's own export (``model.export(format="onnx")``) has one of these outputs:

- detect: ``(1, 4 + C, N)`` — handled by :mod:`cell.vision.detect_onnx`;
- obb: ``(1, 4 + C + 1, N)`` — ``cx, cy, w, h, class scores…, angle`` with the angle in
  radians (OpenCV's rotated-rect convention: edge ``w`` runs along the angle, image axes);
- segment: ``(1, 4 + C + M, N)`` and prototypes ``(1, M, H/4, W/4)`` — each candidate's
  ``M`` (32) coefficients weight the prototypes into mask logits.

The post-processing follows Ultralytics' own (``utils/nms.py``, ``utils/ops.py``) so the cell
finds what Ultralytics' predictor finds: best class only, class-aware suppression by offsetting
each class's centres by 7680 px, probabilistic IoU (Gaussian Bhattacharyya, arXiv 2106.06072)
with Fast-NMS for rotated boxes, and mask logits > 0 inside the box.  Everything is in the
letterboxed input's pixels until :class:`~cell.vision.detect_onnx.Letterbox` maps it back.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

# Ultralytics' per-class offset for class-aware NMS (``max_wh``).
_CLASS_OFFSET = 7680.0


@dataclass(frozen=True, slots=True)
class Candidates:
    """The candidates above the confidence threshold: best class each."""

    boxes: np.ndarray  # (K, 4) xywh (centre) in input pixels
    scores: np.ndarray  # (K,)
    class_ids: np.ndarray  # (K,) int64
    extra: np.ndarray  # (K, E): the angle (OBB) or the mask coefficients (segment)


def candidates(out: np.ndarray, n_classes: int, conf_thres: float) -> Candidates:
    """``(1, 4 + C + E, N)`` → the candidates whose best class score is above ``conf_thres``."""
    if out.ndim != 3 or out.shape[0] != 1:
        raise ValueError(f"unsupported YOLO output shape {out.shape}, expected (1, 4 + C + E, N)")
    if out.shape[1] < 4 + n_classes:
        raise ValueError(f"YOLO output {out.shape} has fewer than 4 + {n_classes} channels")
    pred = out[0].T  # (N, 4 + C + E)
    cls = pred[:, 4:4 + n_classes]
    ids = np.argmax(cls, axis=1)
    scores = cls[np.arange(len(cls)), ids]
    keep = scores > conf_thres  # strict, as Ultralytics
    return Candidates(boxes=pred[keep, :4].astype(np.float32), scores=scores[keep].astype(np.float32),
                      class_ids=ids[keep].astype(np.int64), extra=pred[keep, 4 + n_classes:].astype(np.float32))


def _covariance(xywhr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The rotated box as a Gaussian: covariance entries (a, b, c) of [[a, c], [c, b]]."""
    w2 = xywhr[:, 2].astype(np.float64) ** 2 / 12.0
    h2 = xywhr[:, 3].astype(np.float64) ** 2 / 12.0
    cos, sin = np.cos(xywhr[:, 4]), np.sin(xywhr[:, 4])
    return w2 * cos**2 + h2 * sin**2, w2 * sin**2 + h2 * cos**2, (w2 - h2) * cos * sin


def probiou(a: np.ndarray, b: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """Probabilistic IoU (1 − Hellinger distance) between rotated boxes (N, 5) and (M, 5) xywhr."""
    a1, b1, c1 = (v[:, None] for v in _covariance(a))
    a2, b2, c2 = (v[None, :] for v in _covariance(b))
    x1, y1 = a[:, 0:1].astype(np.float64), a[:, 1:2].astype(np.float64)
    x2, y2 = b[None, :, 0].astype(np.float64), b[None, :, 1].astype(np.float64)
    den = (a1 + a2) * (b1 + b2) - (c1 + c2) ** 2 + eps
    t1 = ((a1 + a2) * (y1 - y2) ** 2 + (b1 + b2) * (x1 - x2) ** 2) / den * 0.25
    t2 = ((c1 + c2) * (x2 - x1) * (y1 - y2)) / den * 0.5
    det1 = np.clip(a1 * b1 - c1**2, 0, None)
    det2 = np.clip(a2 * b2 - c2**2, 0, None)
    t3 = np.log(den / (4 * np.sqrt(det1 * det2) + eps) + eps) * 0.5
    bd = np.clip(t1 + t2 + t3, eps, 100.0)
    return 1.0 - np.sqrt(1.0 - np.exp(-bd) + eps)


def nms_rotated(xywhr: np.ndarray, scores: np.ndarray, class_ids: np.ndarray, iou_thres: float) -> np.ndarray:
    """Class-aware Fast-NMS on probabilistic IoU (Ultralytics' rotated NMS), best score first.

    Fast-NMS: a box goes if *any* higher-scored box overlaps it above the threshold, even one
    that was itself suppressed — not greedy NMS, and it keeps a different set near clusters.
    """
    if len(xywhr) == 0:
        return np.zeros(0, dtype=np.int64)
    b = xywhr.astype(np.float64, copy=True)
    b[:, :2] += class_ids[:, None].astype(np.float64) * _CLASS_OFFSET
    order = np.argsort(-scores, kind="stable")
    ious = np.triu(probiou(b[order], b[order]), k=1)
    pick = np.nonzero((ious > iou_thres).sum(0) <= 0)[0]
    return order[pick].astype(np.int64)


def rect_from_xywhr(x: float, y: float, w: float, h: float, r: float
                    ) -> tuple[tuple[float, float], tuple[float, float], float]:
    """An Ultralytics xywhr box as OpenCV's ``((cx, cy), (w, h), degrees)`` rotated rect."""
    return (x, y), (w, h), math.degrees(r)


def mask_in_frame(
    coeffs: np.ndarray, protos: np.ndarray, box: tuple[float, float, float, float],
    input_hw: tuple[int, int], scale: float, pad_x: float, pad_y: float,
) -> tuple[np.ndarray, int, int]:
    """One detection's binary mask in frame pixels, only over its frame box.

    Samples the prototype-resolution mask logits bilinearly at each frame pixel's centre
    (one warp instead of Ultralytics' upsample, un-pad and resize), keeps logits > 0
    (sigmoid > 0.5) and, as Ultralytics' ``crop_mask``, only pixels whose index lies in
    ``[x1, x2) × [y1, y2)`` of the frame box. Returns (mask uint8, x0, y0): the mask's origin.
    """
    m, ph, pw = protos.shape
    logits = (coeffs.astype(np.float32) @ protos.reshape(m, -1)).reshape(ph, pw)
    x0, y0 = max(0, math.ceil(box[0])), max(0, math.ceil(box[1]))
    x1, y1 = math.ceil(box[2]), math.ceil(box[3])
    if x1 <= x0 or y1 <= y0:
        return np.zeros((0, 0), np.uint8), x0, y0
    # frame pixel index u → input pixel centre (u + .5)·s + pad → prototype index (·/stride − .5)
    sx, sy = pw / input_hw[1], ph / input_hw[0]
    ax, ay = scale * sx, scale * sy
    warp = np.array([[ax, 0.0, ((x0 + 0.5) * scale + pad_x) * sx - 0.5],
                     [0.0, ay, ((y0 + 0.5) * scale + pad_y) * sy - 0.5]], dtype=np.float64)
    region = cv2.warpAffine(logits, warp, (x1 - x0, y1 - y0),
                            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return (region > 0).astype(np.uint8), x0, y0


def mask_rect(mask: np.ndarray, x0: int, y0: int
              ) -> tuple[tuple[tuple[float, float], tuple[float, float], float], int] | None:
    """The min-area rectangle of a mask's largest outer contour in frame pixels, and the mask's area.

    The largest piece only: a stray blob of a neighbour's mask must not widen the grasp.
    """
    if mask.size == 0:
        return None
    cs, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not cs:
        return None
    c = max(cs, key=cv2.contourArea).astype(np.float32) + np.array([x0, y0], np.float32)
    (cx, cy), (w, h), a = cv2.minAreaRect(c)
    return ((float(cx), float(cy)), (float(w), float(h)), float(a)), int(mask.sum())
