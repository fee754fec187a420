"""YoloOnnxSegmentation on graphs with planted YOLO11-seg outputs.

Each scene is laid out in *source* pixels; the test itself maps it into the model's input
(``x_in = x·s + pad``, s and pad written out per case) and into prototype cells (``/4``), and
computes the expected masks by geometry on the source pixel centres — nothing of the decoder's
is used to build the expectation.

Planted, in one output0 of 64 anchors (the rest score 0):

* A  gallbladder 0.90, mask = prototype 0 (a ±10 step rectangle) cropped by A's box;
* B  gallbladder 0.80, box overlapping A (IoU > 0.7), mask = the whole box: NMS must drop it;
* C  liver, score 0.1 + 0.5·mean(R of the blob) (the probe), mask = its whole box, which
  overlaps A's mask: exclusive masks give the overlap to A;
* D  liver bed 0.20, below conf: must not appear;
* E  an unmapped class 0.60: ignored (with a note);
* F  liver bed 0.50, mask = prototype 3 holding a smooth disc (2·(r − distance) logits).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.scene import StereoFrame
from perception.segmentation import SegmentationBackend
from perception.yolo_onnx import EngineName, YoloOnnxSegmentation

from .onnx_models import save_graph

RGB = (200, 100, 30)
NAMES = "{0: 'liver', 1: 'gallbladder', 2: 'liver_bed', 3: 'fat'}"


@dataclass(frozen=True)
class Case:
    source: tuple[int, int]  # (W, H)
    model: int  # square input side
    scale: float
    pad: tuple[int, int]


CASES = {
    "640x512-in-320": Case((640, 512), 320, 0.5, (0, 32)),
    "800x600-in-640": Case((800, 600), 640, 0.8, (0, 80)),
    "512x640-in-320": Case((512, 640), 320, 0.5, (32, 0)),
}


@dataclass
class Scene:
    path: Path
    case: Case
    image: np.ndarray
    boxes: dict[str, tuple[float, float, float, float]]  # source pixels
    expected: dict[str, np.ndarray]  # per tissue class
    probe_score: float


def frame(image: np.ndarray, sequence: int = 7) -> StereoFrame:
    return StereoFrame(left=image, right=image, stamp=1.5, sequence=sequence)


def pixel_centres(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    return np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)


def in_box(xs: np.ndarray, ys: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    return (xs >= box[0]) & (xs < box[2]) & (ys >= box[1]) & (ys < box[3])


def build_scene(tmp_path: Path, case: Case, names: str | None = NAMES) -> Scene:
    width, height = case.source
    s, (px, py) = case.scale, case.pad
    size = case.model
    proto_side = size // 4

    def to_input(x: float, y: float) -> tuple[float, float]:
        return x * s + px, y * s + py

    def proto_to_source(p: float, axis: int) -> float:
        return (4 * p - case.pad[axis]) / s

    boxes = {
        "A": (0.15 * width, 0.25 * height, 0.45 * width, 0.55 * height),
        "B": (0.16 * width, 0.26 * height, 0.47 * width, 0.57 * height),
        "C": (0.28 * width, 0.15 * height, 0.90 * width, 0.80 * height),
        "D": (0.05 * width, 0.05 * height, 0.30 * width, 0.20 * height),
        "E": (0.60 * width, 0.82 * height, 0.95 * width, 0.97 * height),
    }
    radius = 0.1 * min(width, height)
    disc_centre = (0.2 * width, 0.8 * height)
    boxes["F"] = (disc_centre[0] - 1.3 * radius, disc_centre[1] - 1.3 * radius,
                  disc_centre[0] + 1.3 * radius, disc_centre[1] + 1.3 * radius)
    rows = 4 + 4 + 32
    n = 64
    pred = np.zeros((1, rows, n), np.float32)
    probe = np.zeros_like(pred)
    anchors = {"A": 40, "B": 3, "C": 17, "D": 60, "E": 25, "F": 9}
    planted = {  # class, score, mask channel
        "A": (1, 0.90, 0), "B": (1, 0.80, 2), "C": (0, 0.10, 1), "D": (2, 0.20, 2),
        "E": (3, 0.60, 2), "F": (2, 0.50, 3),
    }
    for name, (cls, score, channel) in planted.items():
        x1, y1 = to_input(*boxes[name][:2])
        x2, y2 = to_input(*boxes[name][2:])
        a = anchors[name]
        pred[0, :4, a] = [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]
        pred[0, 4 + cls, a] = score
        pred[0, 8 + channel, a] = 1.0
    probe[0, 4 + 0, anchors["C"]] = 0.5  # liver's score += 0.5 · mean(R)

    protos = np.full((1, 32, proto_side, proto_side), -10.0, np.float32)
    # Prototype 0: a rectangle on whole prototype cells, sticking out of A's box on the left
    # and bottom (there the box crops it) and ending inside it on the right and top.
    a_cells = [(c * s + case.pad[i % 2]) / 4 for i, c in enumerate(boxes["A"])]
    cx1, cy1 = int(np.floor(a_cells[0])) - 2, int(np.ceil(a_cells[1])) + 3
    cx2 = int(np.floor(a_cells[0] + 0.6 * (a_cells[2] - a_cells[0])))
    cy2 = int(np.ceil(a_cells[3])) + 2
    protos[0, 0, cy1:cy2, cx1:cx2] = 10.0
    protos[0, 1] = protos[0, 2] = 10.0
    # Prototype 3: smooth disc logits in cells.
    gx, gy = np.meshgrid(np.arange(proto_side) + 0.5, np.arange(proto_side) + 0.5)
    centre_cells = ((disc_centre[0] * s + px) / 4, (disc_centre[1] * s + py) / 4)
    radius_cells = radius * s / 4
    protos[0, 3] = 2.0 * (radius_cells - np.hypot(gx - centre_cells[0], gy - centre_cells[1]))

    metadata = {"imgsz": f"[{size}, {size}]", "stride": "32", "task": "segment"}
    if names is not None:
        metadata["names"] = names
    path = save_graph(tmp_path / "seg.onnx", {"output0": pred, "output1": protos},
                      (size, size), metadata=metadata, probes={"output0": probe})

    image = np.empty((height, width, 3), np.uint8)
    image[...] = RGB
    resized_area = round(width * s) * round(height * s)
    mean_red = (RGB[0] * resized_area + 114 * (size * size - resized_area)) / (size * size)
    probe_score = 0.1 + 0.5 * mean_red / 255.0

    xs, ys = pixel_centres(width, height)
    rect = ((xs >= proto_to_source(cx1, 0)) & (xs < proto_to_source(cx2, 0))
            & (ys >= proto_to_source(cy1, 1)) & (ys < proto_to_source(cy2, 1)))
    gallbladder = rect & in_box(xs, ys, boxes["A"])
    liver = in_box(xs, ys, boxes["C"]) & ~gallbladder
    liver_bed = (np.hypot(xs - disc_centre[0], ys - disc_centre[1]) < radius) & in_box(
        xs, ys, boxes["F"])
    expected = {"gallbladder": gallbladder, "liver": liver, "liver_bed": liver_bed}
    return Scene(path, case, image, boxes, expected, probe_score)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int(np.count_nonzero(a | b))
    return int(np.count_nonzero(a & b)) / max(1, union)


@pytest.mark.parametrize("case", list(CASES.values()), ids=list(CASES))
def test_planted_masks_and_scores(tmp_path: Path, engine: EngineName, case: Case) -> None:
    scene = build_scene(tmp_path, case)
    backend = YoloOnnxSegmentation(scene.path, engine=engine)  # class map from names
    assert isinstance(backend, SegmentationBackend)
    result = backend.segment(frame(scene.image))
    assert result.ok, result.error
    assert backend.engine == engine
    assert result.stamp == 1.5
    assert result.sequence == 7
    assert set(result.masks) == {"liver", "gallbladder", "liver_bed"}
    for name, expected in scene.expected.items():
        mask = result.masks[name]
        assert mask.shape == case.source[::-1]
        assert expected.sum() > 2000, name  # the scene plants a real mask
        assert iou(mask, expected) >= 0.99, (name, iou(mask, expected))
    # B (suppressed by NMS) would have filled its whole box; D (below conf) its own.
    width, height = case.source
    xs, ys = pixel_centres(width, height)
    b_only = in_box(xs, ys, scene.boxes["B"]) & ~scene.expected["gallbladder"]
    b_only &= ~scene.expected["liver"]
    assert not (result.masks["gallbladder"] & b_only).any()
    assert not result.masks["liver_bed"][in_box(xs, ys, scene.boxes["D"])].any()
    assert result.confidence["gallbladder"] == pytest.approx(0.90, abs=1e-6)
    assert result.confidence["liver_bed"] == pytest.approx(0.50, abs=1e-6)
    # The probe: the engine saw the letterboxed, RGB, /255 blob.
    assert result.confidence["liver"] == pytest.approx(scene.probe_score, abs=1e-4)
    assert any("unmapped" in note for note in result.notes)


def test_masks_overlap_when_not_exclusive(tmp_path: Path, engine: EngineName) -> None:
    scene = build_scene(tmp_path, CASES["640x512-in-320"])
    backend = YoloOnnxSegmentation(scene.path, engine=engine, exclusive=False)
    result = backend.segment(frame(scene.image))
    overlap = result.masks["liver"] & result.masks["gallbladder"]
    width, height = scene.case.source
    xs, ys = pixel_centres(width, height)
    expected_overlap = scene.expected["gallbladder"] & in_box(xs, ys, scene.boxes["C"])
    assert expected_overlap.sum() > 500
    assert iou(overlap, expected_overlap) >= 0.99


def test_class_map_by_index_and_name(tmp_path: Path) -> None:
    scene = build_scene(tmp_path, CASES["640x512-in-320"], names=None)
    # No names metadata: indices (ints or digit strings, as YAML/JSON give them).
    backend = YoloOnnxSegmentation.from_options({
        "model": str(scene.path), "engine": "opencv",
        "class_map": {"0": "liver", 1: "gallbladder", "2": None},
    })
    result = backend.segment(frame(scene.image))
    assert dict(backend.class_map) == {0: "liver", 1: "gallbladder"}
    assert not result.masks["liver_bed"].any()
    assert result.confidence["liver_bed"] == 0.0
    assert iou(result.masks["gallbladder"], scene.expected["gallbladder"]) >= 0.99
    # Swapping classes through the map swaps the masks.
    swapped = YoloOnnxSegmentation(scene.path, {0: "gallbladder", 1: "liver"}, engine="opencv",
                                   exclusive=False)
    masks = swapped.segment(frame(scene.image)).masks
    assert iou(masks["liver"], scene.expected["gallbladder"]) >= 0.99


def test_thresholds_are_applied(tmp_path: Path) -> None:
    scene = build_scene(tmp_path, CASES["640x512-in-320"])
    strict = YoloOnnxSegmentation(scene.path, conf=0.85, engine="opencv")
    result = strict.segment(frame(scene.image))
    assert result.masks["gallbladder"].any()
    assert not result.masks["liver"].any()
    assert not result.masks["liver_bed"].any()
    assert result.confidence["liver"] == 0.0
    # With NMS off in effect (IoU 1), B survives and widens the gallbladder mask.
    loose = YoloOnnxSegmentation(scene.path, iou=1.0, engine="opencv")
    wide = loose.segment(frame(scene.image)).masks["gallbladder"]
    assert wide.sum() > 1.2 * scene.expected["gallbladder"].sum()


@pytest.mark.parametrize(
    ("image", "problem"),
    [
        (np.zeros((64, 64), np.uint8), "shape"),
        (np.zeros((64, 64, 3), np.float32), "float32"),
        (np.zeros((4, 64, 3), np.uint8), "too small"),
    ],
)
def test_bad_frames_answer_with_an_error(tmp_path: Path, image: np.ndarray,
                                         problem: str) -> None:
    scene = build_scene(tmp_path, CASES["640x512-in-320"])
    backend = YoloOnnxSegmentation(scene.path, engine="opencv")
    result = backend.segment(StereoFrame(left=image, right=image, stamp=0.0, sequence=1))
    assert not result.ok
    assert problem in (result.error or "")
    assert result.masks == {}


def test_empty_frame_is_a_measurement_of_nothing(tmp_path: Path) -> None:
    pred = np.zeros((1, 4 + 3 + 32, 16), np.float32)
    protos = np.zeros((1, 32, 80, 80), np.float32)
    path = save_graph(tmp_path / "empty.onnx", {"output0": pred, "output1": protos}, (320, 320),
                      metadata={"names": "{0: 'liver', 1: 'gallbladder', 2: 'liver_bed'}"})
    result = YoloOnnxSegmentation(path, engine="opencv").segment(
        frame(np.zeros((512, 640, 3), np.uint8)))
    assert result.ok
    assert all(not m.any() for m in result.masks.values())
    assert dict(result.confidence) == {"liver": 0.0, "gallbladder": 0.0, "liver_bed": 0.0}


def test_matches_a_dense_reference_on_random_prototypes(tmp_path: Path) -> None:
    """Against the straightforward way (Ultralytics' retina masks): the whole prototype grid's
    sigmoid, the letterbox padding cut off, resized to the frame, cropped to the box."""
    rng = np.random.default_rng(3)
    width, height, size = 640, 512, 640  # s = 1, 64 rows on top = 16 prototype cells
    n = 12
    pred = np.zeros((1, 4 + 3 + 32, n), np.float32)
    centres = rng.uniform(100, 540, (2, n))
    sizes = rng.uniform(30, 250, (2, n))
    pred[0, 0], pred[0, 1] = centres[0], centres[1] * (height / width) + 64
    pred[0, 2], pred[0, 3] = sizes
    pred[0, 4 + rng.integers(0, 3, n), np.arange(n)] = rng.uniform(0.3, 1.0, n)
    pred[0, 7:] = rng.normal(0, 1, (32, n))
    protos = rng.normal(0, 2, (1, 32, size // 4, size // 4)).astype(np.float32)
    path = save_graph(tmp_path / "random.onnx", {"output0": pred, "output1": protos},
                      (size, size),
                      metadata={"names": "{0: 'liver', 1: 'gallbladder', 2: 'liver_bed'}"})
    backend = YoloOnnxSegmentation(path, engine="opencv", exclusive=False, iou=1.0)
    image = np.zeros((height, width, 3), np.uint8)
    result = backend.segment(frame(image))

    xs, ys = pixel_centres(width, height)
    expected = {name: np.zeros((height, width), bool) for name in ("liver", "gallbladder",
                                                                   "liver_bed")}
    names = ["liver", "gallbladder", "liver_bed"]
    for j in range(n):
        cls = int(np.argmax(pred[0, 4:7, j]))
        logits = np.tensordot(pred[0, 7:, j], protos[0], axes=1)
        probability = 1.0 / (1.0 + np.exp(-logits))
        unpadded = probability[16:16 + height // 4].astype(np.float32)
        full = cv2.resize(unpadded, (width, height), interpolation=cv2.INTER_LINEAR)
        cx, cy, w, h = pred[0, :4, j]
        box = (cx - w / 2, cy - 64 - h / 2, cx + w / 2, cy - 64 + h / 2)
        expected[names[cls]] |= (full > 0.5) & in_box(xs, ys, box)
    for name, mask in expected.items():
        assert mask.sum() > 1000, name
        assert iou(result.masks[name], mask) >= 0.99, (name, iou(result.masks[name], mask))
