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
                  conf: float = 0.25) -> Any:  # a cell.vision.detector.Detector
    """The detector named in ``cell.yaml`` (``vision.detector``)."""
    if kind == "classical":
        from cell.vision.detect_classical import ClassicalConfig, ClassicalDetector

        return ClassicalDetector(ClassicalConfig(model=model))
    if kind == "onnx":
        from cell.vision.detect_onnx import OnnxDetector

        return OnnxDetector(model or DEFAULT_ONNX, labels=labels or None,
                            intra_threads=threads, inter_threads=1, conf_thres=conf, refine=True)
    raise ValueError(f"unknown detector {kind!r}")
