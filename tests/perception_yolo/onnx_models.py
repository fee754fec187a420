"""Tiny ONNX graphs with exactly the output layouts of Ultralytics' YOLO11 exports.

Every output is a known constant plus ``mean(R channel of the input) × probe`` (``probe`` zero
unless a test plants one), so the graph depends on its input — neither engine folds it away —
and a planted probe shows what the engine was fed (letterboxed, RGB, /255).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest

# The graphs are built with the onnx package (a dev dependency; the backends never need it).
onnx = pytest.importorskip("onnx", reason="the onnx package builds the test graphs (dev extra)")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402


def save_graph(
    path: Path,
    outputs: Mapping[str, np.ndarray],
    input_size: tuple[int, int],
    *,
    metadata: Mapping[str, str] | None = None,
    probes: Mapping[str, np.ndarray] | None = None,
    dynamic: bool = False,
    half: bool = False,
) -> Path:
    """Write a graph ``images`` (1, 3, H, W) → ``outputs`` (name → constant array)."""
    width, height = input_size
    shape: list[int | str] = ["batch", 3, "height", "width"] if dynamic else [1, 3, height,
                                                                               width]
    nodes = []
    source = "images"
    if half:
        nodes.append(helper.make_node("Cast", ["images"], ["images_f"], to=TensorProto.FLOAT))
        source = "images_f"
    nodes += [
        helper.make_node("Slice", [source, "c_start", "c_end", "c_axis"], ["red"]),
        helper.make_node("ReduceMean", ["red"], ["red_mean"], keepdims=0),
    ]
    initializers = [
        numpy_helper.from_array(np.array([0], np.int64), "c_start"),
        numpy_helper.from_array(np.array([1], np.int64), "c_end"),
        numpy_helper.from_array(np.array([1], np.int64), "c_axis"),
    ]
    graph_outputs = []
    for name, value in outputs.items():
        value = np.asarray(value, dtype=np.float32)
        probe = np.zeros_like(value) if probes is None or name not in probes else np.asarray(
            probes[name], np.float32)
        initializers += [numpy_helper.from_array(value, f"{name}_c"),
                         numpy_helper.from_array(probe, f"{name}_p")]
        nodes += [helper.make_node("Mul", ["red_mean", f"{name}_p"], [f"{name}_m"]),
                  helper.make_node("Add", [f"{name}_c", f"{name}_m"], [name])]
        graph_outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT,
                                                           list(value.shape)))
    graph = helper.make_graph(
        nodes, "yolo11-layout",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT16 if half else
                                       TensorProto.FLOAT, shape)],
        graph_outputs, initializer=initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if metadata:
        helper.set_model_props(model, dict(metadata))
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path
