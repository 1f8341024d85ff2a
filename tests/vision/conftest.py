"""Helpers shared by the vision tests: tiny ONNX graphs that emit a known tensor."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


def const_yolo_model(path: Path, out: np.ndarray, names: str | None = None,
                     size: tuple[int, int] = (640, 640)) -> Path:
    """A graph whose output is ``out`` (+ 0 × mean(input), so the input is really used)."""
    h, w = size
    inp = helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, h, w])
    outv = helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(out.shape))
    nodes = [
        helper.make_node("Constant", [], ["c"], value=numpy_helper.from_array(
            out.astype(np.float32), "cval")),
        helper.make_node("ReduceMean", ["images"], ["m"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=numpy_helper.from_array(
            np.array(0.0, np.float32), "z")),
        helper.make_node("Mul", ["m", "zero"], ["m0"]),
        helper.make_node("Add", ["c", "m0"], ["output0"]),
    ]
    g = helper.make_graph(nodes, "yolo_const", [inp], [outv])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    if names is not None:
        p = m.metadata_props.add()
        p.key, p.value = "names", names
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path
