"""Reading ONNX files, choosing engines, options and set-up errors; NMS on its own."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pydantic
import pytest

from perception.scene import StereoFrame
from perception.yolo_onnx import (
    YoloOnnxKeypoints,
    YoloOnnxSegmentation,
    YoloOnnxSegmentationOptions,
    nms,
    read_onnx_header,
)

from .conftest import HAVE_ORT
from .onnx_models import save_graph

REPO = Path(__file__).resolve().parents[2]
SEG_NAMES = "{0: 'liver', 1: 'gallbladder', 2: 'liver_bed'}"


def seg_outputs(size: int = 320, n: int = 8) -> dict[str, np.ndarray]:
    pred = np.zeros((1, 4 + 3 + 32, n), np.float32)
    # One gallbladder box filling most of the input, mask = prototype 0 = everywhere.
    pred[0, :4, 0] = [size / 2, size / 2, size * 0.8, size * 0.8]
    pred[0, 5, 0] = 0.9
    pred[0, 7, 0] = 1.0
    protos = np.full((1, 32, size // 4, size // 4), 10.0, np.float32)
    return {"output0": pred, "output1": protos}


def frame(width: int = 640, height: int = 512) -> StereoFrame:
    image = np.zeros((height, width, 3), np.uint8)
    return StereoFrame(left=image, right=image, stamp=0.0, sequence=0)


def test_header_reads_inputs_outputs_and_metadata(tmp_path: Path) -> None:
    path = save_graph(tmp_path / "m.onnx", seg_outputs(), (320, 320),
                      metadata={"names": SEG_NAMES, "imgsz": "[320, 256]", "stride": "32",
                                "kpt_shape": "[8, 3]"})
    header = read_onnx_header(path)
    assert [(i.name, i.shape) for i in header.inputs] == [("images", (1, 3, 320, 320))]
    assert header.inputs[0].elem_type == 1
    assert header.inputs[0].static
    assert [(o.name, o.shape) for o in header.outputs] == [
        ("output0", (1, 39, 8)), ("output1", (1, 32, 80, 80))]
    assert header.names == {0: "liver", 1: "gallbladder", 2: "liver_bed"}
    assert header.imgsz == (256, 320)  # Ultralytics writes [h, w]; we say (w, h)
    assert header.stride == 32
    assert header.kpt_shape == (8, 3)


def test_header_of_a_dynamic_half_model(tmp_path: Path) -> None:
    path = save_graph(tmp_path / "d.onnx", seg_outputs(), (320, 320), dynamic=True, half=True)
    header = read_onnx_header(path)
    assert header.inputs[0].shape == ("batch", 3, "height", "width")
    assert header.inputs[0].elem_type == 10
    assert not header.inputs[0].static
    assert header.names is None
    assert dict(header.metadata) == {}


def test_header_refuses_what_is_not_onnx(tmp_path: Path) -> None:
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"\xff" * 64)
    with pytest.raises(ValueError, match="ONNX"):
        read_onnx_header(junk)
    text = tmp_path / "text.onnx"
    text.write_text("hello")
    with pytest.raises(ValueError, match="ONNX"):
        read_onnx_header(text)


def test_dynamic_input_needs_a_size(tmp_path: Path) -> None:
    bare = save_graph(tmp_path / "bare.onnx", seg_outputs(), (320, 320), dynamic=True,
                      metadata={"names": SEG_NAMES})
    with pytest.raises(ValueError, match="give input_size"):
        YoloOnnxSegmentation(bare, engine="opencv").load()
    with pytest.raises(ValueError, match="multiples of the stride"):
        YoloOnnxSegmentation(bare, engine="opencv", input_size=(300, 320)).load()
    backend = YoloOnnxSegmentation(bare, engine="opencv", input_size=(320, 320))
    assert backend.input_size == (320, 320)
    assert backend.segment(frame()).masks["gallbladder"].any()
    with_meta = save_graph(tmp_path / "meta.onnx", seg_outputs(), (320, 320), dynamic=True,
                           metadata={"names": SEG_NAMES, "imgsz": "[320, 320]"})
    assert YoloOnnxSegmentation(with_meta, engine="opencv").input_size == (320, 320)


def test_fixed_input_refuses_another_size(tmp_path: Path) -> None:
    path = save_graph(tmp_path / "m.onnx", seg_outputs(), (320, 320),
                      metadata={"names": SEG_NAMES})
    with pytest.raises(ValueError, match="fixed at 320x320"):
        YoloOnnxSegmentation(path, engine="opencv", input_size=(640, 640)).load()


@pytest.mark.skipif(not HAVE_ORT, reason="onnxruntime is not installed (optional engine)")
def test_half_precision_input_through_onnxruntime(tmp_path: Path) -> None:
    path = save_graph(tmp_path / "h.onnx", seg_outputs(), (320, 320), half=True,
                      metadata={"names": SEG_NAMES})
    backend = YoloOnnxSegmentation(path, engine="onnxruntime")
    result = backend.segment(frame())
    # The box covers input 32..288, i.e. source x 64..576, y 0..512 (s = 0.5, 32 rows pad).
    mask = result.masks["gallbladder"]
    assert mask[:, 64:576].all()
    assert not mask[:, :64].any()
    assert not mask[:, 576:].any()


def test_auto_engine_prefers_onnxruntime(tmp_path: Path) -> None:
    path = save_graph(tmp_path / "m.onnx", seg_outputs(), (320, 320),
                      metadata={"names": SEG_NAMES})
    expected = "onnxruntime" if HAVE_ORT else "opencv"
    assert YoloOnnxSegmentation(path).engine == expected


def test_construction_does_no_io_and_set_up_errors_raise_at_load(tmp_path: Path) -> None:
    missing = YoloOnnxSegmentation(tmp_path / "nowhere.onnx")  # no error yet
    with pytest.raises(FileNotFoundError, match=r"nowhere\.onnx"):
        missing.segment(frame())
    pose = np.zeros((1, 4 + 2 + 24, 8), np.float32)
    pose_path = save_graph(tmp_path / "pose.onnx", {"output0": pose}, (320, 320),
                           metadata={"names": "{0: 'fbf', 1: 'pch'}", "kpt_shape": "[8, 3]"})
    with pytest.raises(ValueError, match="two outputs"):
        YoloOnnxSegmentation(pose_path, engine="opencv").load()
    seg_path = save_graph(tmp_path / "seg.onnx", seg_outputs(), (320, 320),
                          metadata={"names": SEG_NAMES})
    with pytest.raises(ValueError, match="one output"):
        YoloOnnxKeypoints(seg_path, engine="opencv").load()
    with pytest.raises(ValueError, match="did you mean 'gallbladder'"):
        YoloOnnxSegmentation(seg_path, {"galbladder": "gallbladder"}, engine="opencv").load()
    with pytest.raises(ValueError, match="did you mean 'liver_bed'"):
        YoloOnnxSegmentation(seg_path, {2: "liverbed"}, engine="opencv").load()
    with pytest.raises(ValueError, match="outside the model's 3 classes"):
        YoloOnnxSegmentation(seg_path, {5: "liver"}, engine="opencv").load()
    unnamed = save_graph(tmp_path / "unnamed.onnx", seg_outputs(), (320, 320),
                         metadata={"names": "{0: 'a', 1: 'b', 2: 'c'}"})
    with pytest.raises(ValueError, match="none of the model's classes"):
        YoloOnnxSegmentation(unnamed, engine="opencv").load()


def test_options_are_validated() -> None:
    with pytest.raises(pydantic.ValidationError, match="extra"):
        YoloOnnxSegmentation.from_options({"model": "m.onnx", "confidence": 0.3})
    with pytest.raises(pydantic.ValidationError, match="model"):
        YoloOnnxSegmentation.from_options({"conf": 0.3})
    with pytest.raises(pydantic.ValidationError, match="engine"):
        YoloOnnxSegmentation.from_options({"model": "m.onnx", "engine": "tensorrt"})
    with pytest.raises(pydantic.ValidationError, match="per-instrument keys"):
        YoloOnnxKeypoints.from_options({"model": {"scissors": "s.onnx"}})
    with pytest.raises(pydantic.ValidationError, match="5 distinct slots"):
        YoloOnnxKeypoints.from_options({"model": "m.onnx", "keypoint_indices": {"fbf": [0, 1]}})
    options = YoloOnnxSegmentationOptions.model_validate(
        {"model": "m.onnx", "class_map": {"0": "liver"}, "input_size": [640, 480]})
    assert options.input_size == (640, 480)
    assert options.conf == 0.25  # Ultralytics' defaults
    assert options.iou == 0.7


def test_nms_keeps_the_best_of_each_cluster_per_class() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [0, 0, 10, 10], [20, 20, 30, 30],
                      [0, 0, 10, 5]], dtype=float)
    scores = np.array([0.9, 0.8, 0.7, 0.6, 0.95])
    classes = np.array([0, 0, 1, 0, 0])
    # IoU: 1 with 0 = 81/119 = 0.68; 4 with 0 = 0.5; 4 with 1 = 36/114 = 0.32.
    assert nms(boxes, scores, 0.7, classes).tolist() == [4, 0, 1, 2, 3]
    assert nms(boxes, scores, 0.6, classes).tolist() == [4, 0, 2, 3]
    assert nms(boxes, scores, 0.45, classes).tolist() == [4, 1, 2, 3]  # 4 takes 0, not 1
    assert nms(boxes, scores, 0.6).tolist() == [4, 0, 3]  # class-agnostic: 2 goes too
    assert nms(boxes, scores, 0.6, classes, max_det=2).tolist() == [4, 0]
    assert nms(np.zeros((0, 4)), np.zeros(0), 0.5).tolist() == []


def test_no_ultralytics_and_lazy_onnxruntime() -> None:
    """Importing the backends pulls in neither ultralytics nor onnxruntime (nor torch)."""
    code = (
        "import sys; import perception.yolo_onnx as m; "
        "bad = [n for n in ('ultralytics', 'onnxruntime', 'torch', 'onnx') if n in sys.modules]; "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=60, check=False)
    assert done.returncode == 0, done.stdout + done.stderr
    source = (REPO / "perception" / "yolo_onnx.py").read_text()
    assert "import ultralytics" not in source
    assert "from ultralytics" not in source


@pytest.mark.parametrize(
    ("entry", "protocol"),
    [("perception.yolo_onnx:YoloOnnxSegmentation", "SegmentationBackend"),
     ("perception.yolo_onnx:YoloOnnxKeypoints", "KeypointBackend")],
)
def test_backend_table_entries_resolve(tmp_path: Path, entry: str, protocol: str) -> None:
    """The ``"module:Class"`` strings for the perception config's ``type: yolo-onnx``, built
    the way the backend table builds entries (import, attribute, ``from_options``)."""
    import importlib

    from perception.keypoints import KeypointBackend
    from perception.segmentation import SegmentationBackend

    module, _, attribute = entry.partition(":")
    factory = getattr(importlib.import_module(module), attribute).from_options
    if protocol == "SegmentationBackend":
        path = save_graph(tmp_path / "s.onnx", seg_outputs(), (320, 320),
                          metadata={"names": SEG_NAMES})
        backend = factory({"model": str(path), "engine": "opencv"})
        assert isinstance(backend, SegmentationBackend)
        assert backend.segment(frame()).ok
    else:
        pose = np.zeros((1, 4 + 2 + 24, 8), np.float32)
        path = save_graph(tmp_path / "p.onnx", {"output0": pose}, (320, 320),
                          metadata={"names": "{0: 'fbf', 1: 'pch'}", "kpt_shape": "[8, 3]"})
        backend = factory({"model": str(path), "engine": "opencv"})
        assert isinstance(backend, KeypointBackend)
        assert backend.detect(frame()).ok
