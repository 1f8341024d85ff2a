"""The detector a configuration names (``vision.detector``, ``vision.model``, ``vision.labels``).

One place for the cell, the vision worker, the benchmarks and the tools; module-level, so a
``functools.partial`` of it is picklable for the worker process.  The detector modules are
imported only when one is built (onnxruntime only for ``onnx``).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

MODELS = Path(__file__).with_name("models")
DEFAULT_ONNX = MODELS / "sim-yolo.onnx"


def make_detector(kind: str, model: str = "", labels: str = "", threads: int = 1,
                  conf: float = 0.25, classes: tuple[tuple[str, str], ...] = (),
                  known_labels: tuple[str, ...] | None = None) -> Any:  # a cell.vision.detector.Detector
    """The detector named in ``cell.yaml`` (``vision.detector``).

    ``classes`` is ``vision.classes`` (model class name → recipe label); with ``known_labels``
    (every recipe's labels) an ONNX model naming a class no recipe claims is refused
    (:class:`cell.vision.detect_onnx.UnmappedClassError`).
    """
    if kind == "classical":
        from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector

        return ClassicalDetector(ClassicalConfig(model=model))
    if kind == "onnx":
        from cell.vision.detect_onnx import OnnxDetector

        return OnnxDetector(model or DEFAULT_ONNX, labels=labels or None, label_map=dict(classes),
                            known_labels=known_labels, intra_threads=threads, inter_threads=1,
                            conf_thres=conf, refine=True)
    raise ValueError(f"unknown detector {kind!r}")


def unmapped_classes_error(kind: str, model: str, labels: str, classes: tuple[tuple[str, str], ...],
                           known_labels: tuple[str, ...]) -> str:
    """For ``cell check``: the unmapped-class error an ONNX model would raise at start, or ""."""
    if kind != "onnx":
        return ""
    from cell.vision.detect_onnx import UnmappedClassError

    try:
        make_detector(kind, model, labels, classes=classes, known_labels=known_labels)
    except UnmappedClassError as e:
        return str(e)
    return ""
