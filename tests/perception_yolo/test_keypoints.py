"""YoloOnnxKeypoints on graphs with planted YOLO11-pose outputs.

Keypoints are planted in source pixels and mapped into the input by the test
(``x_in = x·s + pad``); the decoder must give them back to 1e-3 px.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from perception.keypoints import KeypointBackend
from perception.scene import KEYPOINTS, Instrument, StereoFrame
from perception.yolo_onnx import EngineName, YoloOnnxKeypoints

from .onnx_models import save_graph

WIDTH, HEIGHT = 640, 512
SIZE, SCALE, PAD = 320, 0.5, (0.0, 32.0)  # 640×512 in 320×320: s = 0.5, 32 rows on top
N = 48

FBF = np.array([[200.5, 150.25], [210.0, 160.0], [220.75, 170.5], [230.0, 180.0],
                [240.25, 190.0]])
FBF_VIS = np.array([0.9, 0.8, 0.3, 0.95, 0.7])  # Center (index 2) below keypoint_conf
PCH = np.array([[400.0, 300.0], [410.5, 310.0], [420.0, 320.25], [430.0, 330.0],
                [440.0, 340.5], [450.0, 350.0], [460.25, 360.0], [470.0, 370.0]])
PCH_VIS = np.array([0.99, 0.98, 0.97, 0.96, 0.95, 0.94, 0.93, 0.92])


def to_input(uv: np.ndarray, scale: float = SCALE, pad: tuple[float, float] = PAD) -> np.ndarray:
    out: np.ndarray = uv * scale + np.asarray(pad)
    return out


def frame(width: int = WIDTH, height: int = HEIGHT) -> StereoFrame:
    image = np.full((height, width, 3), 90, np.uint8)
    return StereoFrame(left=image, right=image, stamp=2.0, sequence=11)


def box_around(uv: np.ndarray, margin: float = 10.0) -> list[float]:
    x1, y1 = uv.min(axis=0) - margin
    x2, y2 = uv.max(axis=0) + margin
    return [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]


def plant(pred: np.ndarray, anchor: int, num_classes: int, cls: int, score: float,
          uv_source: np.ndarray, vis: np.ndarray | None, dims: int = 3,
          scale: float = SCALE, pad: tuple[float, float] = PAD) -> None:
    uv = to_input(uv_source, scale, pad)
    pred[0, :4, anchor] = box_around(uv)
    pred[0, 4 + cls, anchor] = score
    for k, (x, y) in enumerate(uv):
        base = 4 + num_classes + dims * k
        pred[0, base, anchor], pred[0, base + 1, anchor] = x, y
        if dims == 3 and vis is not None:
            pred[0, base + 2, anchor] = vis[k]


def combined_model(tmp_path: Path, metadata: bool = True, logits: bool = False) -> Path:
    """nc = 2 (0 fbf, 1 pch), K = 8 slots; fbf uses the first 5."""
    pred = np.zeros((1, 4 + 2 + 8 * 3, N), np.float32)
    if logits:  # background anchors of a logit export are very negative
        pred[0, 4 + 2 + 2::3] = -8.0

    def vis(p: np.ndarray) -> np.ndarray:
        return np.log(p / (1 - p)) if logits else p

    fbf8 = np.vstack([FBF, np.zeros((3, 2))])
    plant(pred, 5, 2, 0, 0.85, fbf8, vis(np.concatenate([FBF_VIS, [0.5, 0.5, 0.5]])))
    # A second, weaker FBF elsewhere (NMS keeps it): must not be the one reported.
    plant(pred, 30, 2, 0, 0.60, fbf8 + 150.0, vis(np.full(8, 0.9)))
    # PCH with its last keypoint outside the image (in the letterbox padding).
    pch = PCH.copy()
    pch[7] = (470.0, -20.0)
    plant(pred, 12, 2, 1, 0.95, pch, vis(PCH_VIS))
    # A PCH below conf, whose keypoints would be off by 5 px.
    plant(pred, 40, 2, 1, 0.10, PCH + 5.0, vis(np.full(8, 0.99)))
    meta = {"names": "{0: 'fbf', 1: 'pch'}", "kpt_shape": "[8, 3]",
            "imgsz": f"[{SIZE}, {SIZE}]", "task": "pose"} if metadata else None
    return save_graph(tmp_path / "pose.onnx", {"output0": pred}, (SIZE, SIZE), metadata=meta)


def check_combined(result_points: dict[str, np.ndarray], conf: dict[str, np.ndarray],
                   logits: bool = False) -> None:
    expected_fbf = FBF.copy()
    expected_fbf[2] = np.nan
    np.testing.assert_allclose(result_points["fbf"], expected_fbf, atol=1e-3)
    np.testing.assert_allclose(conf["fbf"], np.where(FBF_VIS < 0.5, 0.0, FBF_VIS), atol=1e-5)
    expected_pch = PCH.copy()
    expected_pch[7] = np.nan
    np.testing.assert_allclose(result_points["pch"], expected_pch, atol=1e-3)
    np.testing.assert_allclose(conf["pch"], np.concatenate([PCH_VIS[:7], [0.0]]), atol=1e-5)


def test_one_model_for_both_instruments(tmp_path: Path, engine: EngineName) -> None:
    backend = YoloOnnxKeypoints(combined_model(tmp_path), engine=engine)
    assert isinstance(backend, KeypointBackend)
    result = backend.detect(frame())
    assert result.ok, result.error
    assert backend.engines == (engine,)
    assert result.stamp == 2.0
    assert result.sequence == 11
    check_combined(dict(result.points), dict(result.confidence))
    assert result.detected("fbf") == 4
    assert result.detected("pch") == 7
    assert any(note.startswith("fbf: 2 detections") for note in result.notes)
    assert backend.layouts[0].num_keypoints == 8
    assert backend.layouts[0].num_classes == 2


def test_layout_from_options_without_metadata(tmp_path: Path) -> None:
    path = combined_model(tmp_path, metadata=False)
    for layout in ({"num_classes": 2}, {"kpt_shape": [8, 3]}):
        backend = YoloOnnxKeypoints.from_options({
            "model": str(path), "engine": "opencv", "instrument_map": {"0": "fbf", 1: "pch"},
            **layout,
        })
        result = backend.detect(frame())
        check_combined(dict(result.points), dict(result.confidence))
    # No metadata and no layout option: 30 rows could be 4 + 2 + 8·3 or 4 + 5 + 7·3.
    with pytest.raises(ValueError, match="num_classes or kpt_shape"):
        YoloOnnxKeypoints(path, {0: "fbf", 1: "pch"}, engine="opencv").load()
    # Names used as keys need names metadata.
    with pytest.raises(ValueError, match="no names metadata"):
        YoloOnnxKeypoints(path, {"fbf": "fbf"}, engine="opencv", num_classes=2).load()
    # A layout option that contradicts the rows is refused.
    with pytest.raises(ValueError, match="classes with kpt_shape"):
        YoloOnnxKeypoints(path, {0: "fbf"}, engine="opencv", num_classes=3,
                          kpt_shape=(8, 3)).load()


def test_logit_visibility_is_detected(tmp_path: Path, engine: EngineName) -> None:
    backend = YoloOnnxKeypoints(combined_model(tmp_path, logits=True), engine=engine)
    result = backend.detect(frame())
    check_combined(dict(result.points), dict(result.confidence))
    assert any("logits" in note for note in result.notes)
    # Declared probabilities: the negative logits read as confidence ≤ 0, nothing detected.
    declared = YoloOnnxKeypoints(combined_model(tmp_path, logits=True), engine=engine,
                                 visibility="probability")
    assert declared.detect(frame()).detected("pch") < 8


def test_one_model_per_instrument(tmp_path: Path, engine: EngineName) -> None:
    fbf = np.zeros((1, 4 + 1 + 5 * 3, N), np.float32)
    plant(fbf, 7, 1, 0, 0.7, FBF, np.full(5, 0.8))
    pch = np.zeros((1, 4 + 1 + 8 * 3, N), np.float32)
    plant(pch, 2, 1, 0, 0.6, PCH, np.full(8, 0.9))
    paths = {
        "fbf": save_graph(tmp_path / "fbf.onnx", {"output0": fbf}, (SIZE, SIZE)),
        "pch": save_graph(tmp_path / "pch.onnx", {"output0": pch}, (SIZE, SIZE)),
    }
    backend = YoloOnnxKeypoints.from_options({"model": {k: str(v) for k, v in paths.items()},
                                              "engine": engine})
    result = backend.detect(frame())
    np.testing.assert_allclose(result.points["fbf"], FBF, atol=1e-3)
    np.testing.assert_allclose(result.points["pch"], PCH, atol=1e-3)
    np.testing.assert_allclose(result.confidence["fbf"], 0.8, atol=1e-6)
    assert [layout.num_keypoints for layout in backend.layouts] == [5, 8]
    with pytest.raises(ValueError, match="instrument_map is for a single model"):
        YoloOnnxKeypoints(paths, {0: "fbf"})


def test_keypoint_slots_and_scaled_frames(tmp_path: Path) -> None:
    """An 800×600 frame in a 640 model (s = 0.8, 80 rows on top); the model's FBF slots in
    reverse order, picked out by keypoint_indices; an undetected PCH is all NaN."""
    scale, pad = 0.8, (0.0, 80.0)
    pred = np.zeros((1, 4 + 2 + 5 * 3, N), np.float32)
    uv = np.array([[100.0, 100.0], [333.3, 222.2], [500.0, 400.0], [640.5, 10.0],
                   [799.0, 599.0]])
    plant(pred, 9, 2, 0, 0.9, uv[::-1], np.full(5, 0.75), scale=scale, pad=pad)
    path = save_graph(tmp_path / "pose.onnx", {"output0": pred}, (640, 640),
                      metadata={"names": "{0: 'FBF', 1: 'Clip Applier'}"})  # FBF matched leniently
    backend = YoloOnnxKeypoints(path, engine="opencv", keypoint_indices={"fbf": [4, 3, 2, 1, 0]},
                                kpt_shape=(5, 3))
    result = backend.detect(frame(800, 600))
    np.testing.assert_allclose(result.points["fbf"], uv, atol=1e-3)
    assert np.isnan(result.points["pch"]).all()
    assert not result.confidence["pch"].any()
    assert dict(backend.class_maps[0]) == {0: "fbf"}
    with pytest.raises(ValueError, match="keypoint slots"):  # pch needs 8 slots, model has 5
        YoloOnnxKeypoints(path, {0: "fbf", 1: "pch"}, engine="opencv", kpt_shape=(5, 3)).load()


def test_keypoints_without_visibility_take_the_box_score(tmp_path: Path) -> None:
    pred = np.zeros((1, 4 + 1 + 5 * 2, N), np.float32)
    plant(pred, 1, 1, 0, 0.66, FBF, None, dims=2)
    path = save_graph(tmp_path / "fbf2.onnx", {"output0": pred}, (SIZE, SIZE),
                      metadata={"kpt_shape": "[5, 2]"})
    result = YoloOnnxKeypoints({"fbf": path}, engine="opencv").detect(frame())
    np.testing.assert_allclose(result.points["fbf"], FBF, atol=1e-3)
    np.testing.assert_allclose(result.confidence["fbf"], 0.66, atol=1e-6)


def test_bad_frame_answers_with_an_error(tmp_path: Path) -> None:
    backend = YoloOnnxKeypoints(combined_model(tmp_path), engine="opencv")
    bad = np.zeros((10, 10), np.uint8)
    result = backend.detect(StereoFrame(left=bad, right=bad, stamp=0.0, sequence=3))
    assert not result.ok
    assert "shape" in (result.error or "")
    assert result.points == {}


def test_every_instrument_is_reported(tmp_path: Path) -> None:
    pred = np.zeros((1, 4 + 2 + 8 * 3, N), np.float32)
    path = save_graph(tmp_path / "none.onnx", {"output0": pred}, (SIZE, SIZE),
                      metadata={"names": "{0: 'fbf', 1: 'pch'}", "kpt_shape": "[8, 3]"})
    result = YoloOnnxKeypoints(path, engine="opencv").detect(frame())
    assert result.ok
    for instrument in Instrument:
        k = len(KEYPOINTS[instrument])
        assert result.points[instrument.value].shape == (k, 2)
        assert np.isnan(result.points[instrument.value]).all()
    assert math.isclose(float(result.confidence["pch"].sum()), 0.0)
