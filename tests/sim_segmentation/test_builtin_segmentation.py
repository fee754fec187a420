"""The builtin segmentation network: quality on held-out twin scenes, contract, training path.

Quality is the pooled IoU per class over the held-out frames (intersections and unions summed
over the frames, at the full 640×512 resolution) against the twin's label map; instruments
count as background for the tissue masks.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from perception.scene import LABELS, StereoFrame
from perception.segmentation import (
    BUILTIN_WEIGHTS,
    TISSUE_CLASSES,
    BuiltinSegmentation,
    SegmentationBackend,
)

REPO = Path(__file__).resolve().parents[2]

#: the issue's bars (issue 4 §2); never lowered to fit a result
BARS = {"gallbladder": 0.90, "liver": 0.85, "liver_bed": 0.75}


@pytest.fixture(scope="module")
def backend() -> BuiltinSegmentation:
    return BuiltinSegmentation(device="cpu", threads=1)


@pytest.fixture(scope="module")
def pooled_iou(
    backend: BuiltinSegmentation, evaluation_frames: list[StereoFrame]
) -> dict[str, float]:
    inter = dict.fromkeys(TISSUE_CLASSES, 0)
    union = dict.fromkeys(TISSUE_CLASSES, 0)
    for frame in evaluation_frames:
        result = backend.segment(frame)
        assert result.ok, result.error
        assert frame.labels is not None
        for name in TISSUE_CLASSES:
            truth = frame.labels == LABELS[name]
            mask = result.masks[name]
            inter[name] += int(np.count_nonzero(mask & truth))
            union[name] += int(np.count_nonzero(mask | truth))
    return {name: inter[name] / union[name] for name in TISSUE_CLASSES}


def test_evaluation_frames_show_every_tissue_class(
    evaluation_frames: list[StereoFrame],
) -> None:
    for frame in evaluation_frames:
        assert frame.labels is not None
        for name in TISSUE_CLASSES:
            assert np.count_nonzero(frame.labels == LABELS[name]) > 100, (frame.sequence, name)


@pytest.mark.parametrize("name", sorted(BARS))
def test_iou_on_held_out_scenes_meets_the_bar(name: str, pooled_iou: dict[str, float]) -> None:
    assert pooled_iou[name] >= BARS[name], f"{name} IoU {pooled_iou[name]:.3f} < {BARS[name]}"


def test_result_contract(
    backend: BuiltinSegmentation, evaluation_frames: list[StereoFrame]
) -> None:
    assert isinstance(backend, SegmentationBackend)
    frame = evaluation_frames[0]
    result = backend.segment(frame)
    assert result.ok
    assert (result.stamp, result.sequence) == (frame.stamp, frame.sequence)
    assert set(result.masks) == set(TISSUE_CLASSES)
    assert set(result.confidence) == set(TISSUE_CLASSES)
    for name in TISSUE_CLASSES:
        mask = result.masks[name]
        assert mask.dtype == np.bool_
        assert mask.shape == frame.left.shape[:2]
        assert 0.0 <= result.confidence[name] <= 1.0
    # One label per pixel: tissue masks never overlap.
    overlap = sum(result.masks[name].astype(int) for name in TISSUE_CLASSES)
    assert int(overlap.max()) == 1
    assert backend.device == "cpu"


def test_confidence_is_lower_on_an_image_unlike_the_training_data(
    backend: BuiltinSegmentation, evaluation_frames: list[StereoFrame]
) -> None:
    frame = evaluation_frames[1]
    clean = backend.segment(frame)
    rng = np.random.default_rng(0)
    noise_image = rng.integers(0, 256, size=frame.left.shape, dtype=np.uint8)
    noisy = backend.segment(StereoFrame(noise_image, noise_image, 0.0, 99))
    assert min(clean.confidence.values()) > 0.8
    assert np.mean(list(noisy.confidence.values())) < np.mean(list(clean.confidence.values()))


def test_bad_frames_give_an_error_not_an_exception(backend: BuiltinSegmentation) -> None:
    grey = np.zeros((64, 80), dtype=np.uint8)
    result = backend.segment(StereoFrame(grey, grey, 1.0, 3))
    assert not result.ok
    assert result.masks == {}
    assert result.sequence == 3
    floats = np.zeros((64, 80, 3), dtype=np.float32)
    assert not backend.segment(StereoFrame(floats, floats, 1.0, 4)).ok  # type: ignore[arg-type]
    tiny = np.zeros((4, 4, 3), dtype=np.uint8)
    assert not backend.segment(StereoFrame(tiny, tiny, 1.0, 5)).ok


def test_other_image_sizes_are_resized_and_masks_come_back_at_that_size(
    backend: BuiltinSegmentation, evaluation_frames: list[StereoFrame]
) -> None:
    import cv2

    left = cv2.resize(np.asarray(evaluation_frames[2].left), (400, 320))
    result = backend.segment(StereoFrame(left, left, 0.0, 7))
    assert result.ok
    assert result.masks["liver"].shape == (320, 400)
    assert result.masks["liver"].mean() > 0.2


def test_missing_weights_is_a_set_up_error(tmp_path: Path) -> None:
    backend = BuiltinSegmentation(tmp_path / "absent.pt")  # construction does no I/O
    image = np.zeros((64, 80, 3), dtype=np.uint8)
    with pytest.raises(FileNotFoundError, match=r"absent\.pt"):
        backend.segment(StereoFrame(image, image, 0.0, 0))


def test_shipped_weights_are_small_and_described() -> None:
    assert BUILTIN_WEIGHTS.is_file()
    assert BUILTIN_WEIGHTS.stat().st_size < 2 * 1024 * 1024
    meta = json.loads(BUILTIN_WEIGHTS.with_suffix(".json").read_text())
    assert meta["classes"][:4] == ["background", "liver", "gallbladder", "liver_bed"]
    assert meta["input_size"] == [320, 256]
    training = meta["training"]
    # Disjoint from the tests' seeds (0–99): training ≥ 1000, validation 900–999.
    assert training["train_seeds"][0] >= 1000
    assert 900 <= training["validation_seeds"][0] <= training["validation_seeds"][1] <= 999
    import hashlib

    assert hashlib.sha256(BUILTIN_WEIGHTS.read_bytes()).hexdigest() == meta["weights_sha256"]


def test_importing_perception_does_not_import_torch() -> None:
    code = (
        "import sys\n"
        "import perception, perception.segmentation, perception.train_seg\n"
        "from perception.segmentation import BuiltinSegmentation\n"
        "BuiltinSegmentation()\n"
        "import sim.train_cli\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


def test_twin_scenes_are_reproducible_and_release_attachments() -> None:
    from sim.train_cli import render_twin_scene

    (a,) = render_twin_scene(3, frames_per_scene=1, min_released=3)
    (b,) = render_twin_scene(3, frames_per_scene=1, min_released=3)
    assert np.array_equal(a[0], b[0])
    assert np.array_equal(a[1], b[1])
    assert np.count_nonzero(a[1] == LABELS["liver_bed"]) > 500


def test_training_smoke_through_the_cli(tmp_path: Path) -> None:
    """2 frames, 1 optimiser step, 1 validation frame: the whole path, weights loadable."""
    from sim.train_cli import register_cli

    parser = argparse.ArgumentParser(prog="surgex")
    register_cli(parser.add_subparsers(dest="command"))
    out = tmp_path / "seg.pt"
    args = parser.parse_args(
        ["train", "seg", "--frames", "2", "--epochs", "1", "--max-steps", "1",
         "--val-frames", "1", "--out", str(out)]
    )
    assert args.func(args) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["training"]["steps"] == 1
    assert meta["training"]["frames"] == 2
    assert set(meta["training"]["validation_iou"]) >= set(TISSUE_CLASSES)
    # the twin it was trained on, which the sim backend checks the weights against
    assert meta["training"]["twin"]["liver_bed"] == "fossa"
    image = np.zeros((512, 640, 3), dtype=np.uint8)
    result = BuiltinSegmentation(out, device="cpu").segment(StereoFrame(image, image, 0.0, 1))
    assert result.ok


@pytest.mark.parametrize("seed", range(5))
def test_edge_band_upsampling_equals_the_full_argmax(seed: int) -> None:
    """The cheap upsampling gives exactly the argmax of every bilinearly upsampled pixel."""
    import cv2

    from perception.segmentation import upsampled_argmax

    rng = np.random.default_rng(seed)
    # Smooth random logits (blobs, as a network gives), 5 classes at 40×32 → 80×64 and 100×70.
    coarse = rng.normal(size=(8, 10, 5)).astype(np.float32)
    logits = cv2.resize(coarse, (40, 32), interpolation=cv2.INTER_CUBIC).reshape(32, 40, 5)
    winner = logits.argmax(axis=2).astype(np.uint8)
    for size in ((80, 64), (100, 70)):
        full = cv2.resize(logits, size, interpolation=cv2.INTER_LINEAR).reshape(
            size[1], size[0], 5
        )
        expected = full.argmax(axis=2)
        assert np.array_equal(upsampled_argmax(logits, winner, size), expected)
