"""The oracle segmentation backend: exact by default, noisy on request, always reproducible."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.scene import LABELS, StereoFrame
from perception.segmentation import (
    TISSUE_CLASSES,
    OracleNoise,
    OracleSegmentation,
    SegmentationBackend,
    SegmentationResult,
)

H, W = 120, 160


def _labels() -> np.ndarray:
    labels = np.zeros((H, W), dtype=np.uint8)
    labels[:, 80:] = LABELS["liver"]
    cv2.ellipse(labels, (80, 60), (40, 25), 0, 0, 360, LABELS["gallbladder"], -1)
    labels[10:30, 120:150] = LABELS["liver_bed"]
    labels[100:110, 10:20] = LABELS["pch"]
    return labels


def _frame(sequence: int = 7, labels: np.ndarray | None = None) -> StereoFrame:
    image = np.zeros((H, W, 3), dtype=np.uint8)
    return StereoFrame(image, image, stamp=1.5, sequence=sequence,
                       labels=_labels() if labels is None else labels)


def test_exact_oracle_returns_the_ground_truth() -> None:
    backend = OracleSegmentation()
    assert isinstance(backend, SegmentationBackend)
    result = backend.segment(_frame())
    assert result.ok
    assert result.stamp == 1.5
    assert result.sequence == 7
    assert set(result.masks) == set(TISSUE_CLASSES)
    for name in TISSUE_CLASSES:
        np.testing.assert_array_equal(result.masks[name], _labels() == LABELS[name])
        assert result.confidence[name] == 1.0
    with pytest.raises(ValueError, match="read-only"):
        result.masks["liver"][0, 0] = True


def test_no_labels_or_mismatched_labels_is_an_explicit_failure() -> None:
    image = np.zeros((H, W, 3), dtype=np.uint8)
    result = OracleSegmentation().segment(StereoFrame(image, image, stamp=0.0, sequence=0))
    assert not result.ok
    assert result.masks == {}
    assert "labels" in (result.error or "")
    result = OracleSegmentation().segment(_frame(labels=np.zeros((10, 10), dtype=np.uint8)))
    assert not result.ok
    assert result.masks == {}


def test_dropped_frames_fail_explicitly_at_the_configured_rate() -> None:
    backend = OracleSegmentation(OracleNoise(drop_probability=0.3, seed=4))
    results = [backend.segment(_frame(sequence=i)) for i in range(400)]
    dropped = [r for r in results if not r.ok]
    assert 0.22 < len(dropped) / len(results) < 0.38
    assert all(r.masks == {} and "dropped" in (r.error or "") for r in dropped)
    assert all(set(r.confidence.values()) == {0.0} for r in dropped)


def test_noise_is_reproducible_per_seed_and_frame() -> None:
    noise = OracleNoise(seed=3, boundary_jitter_px=3, confusion_probability=0.5)
    a = OracleSegmentation(noise)
    b = OracleSegmentation(noise)
    # Different call order, same answers per frame.
    first = {i: a.segment(_frame(sequence=i)) for i in range(10)}
    second = {i: b.segment(_frame(sequence=i)) for i in reversed(range(10))}
    for i in range(10):
        for name in TISSUE_CLASSES:
            np.testing.assert_array_equal(first[i].masks[name], second[i].masks[name])
    other = OracleSegmentation(OracleNoise(seed=4, boundary_jitter_px=3,
                                           confusion_probability=0.5))
    assert any(
        not np.array_equal(other.segment(_frame(sequence=i)).masks["gallbladder"],
                           first[i].masks["gallbladder"])
        for i in range(10)
    )


def test_boundary_jitter_stays_within_the_configured_radius() -> None:
    jitter = 3
    backend = OracleSegmentation(OracleNoise(seed=1, boundary_jitter_px=jitter))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * jitter + 1, 2 * jitter + 1))
    changed = 0
    for i in range(20):
        result = backend.segment(_frame(sequence=i))
        for name in TISSUE_CLASSES:
            truth = (_labels() == LABELS[name]).astype(np.uint8)
            mask = result.masks[name]
            assert not (mask & ~(cv2.dilate(truth, kernel) > 0)).any()
            assert not ((cv2.erode(truth, kernel) > 0) & ~mask).any()
            changed += int(not np.array_equal(mask, truth > 0))
            assert result.confidence[name] == pytest.approx(
                (mask & (truth > 0)).sum() / (mask | (truth > 0)).sum()
            )
    assert changed > 20


def test_class_confusion_relabels_a_disc_of_a_confusable_class() -> None:
    backend = OracleSegmentation(OracleNoise(seed=2, confusion_probability=1.0,
                                             confusion_radius_px=10))
    result: SegmentationResult = backend.segment(_frame())
    assert result.ok
    assert result.notes
    truth = {name: _labels() == LABELS[name] for name in TISSUE_CLASSES}
    moved = {name: int((truth[name] & ~result.masks[name]).sum()) for name in TISSUE_CLASSES}
    gained = {name: int((result.masks[name] & ~truth[name]).sum()) for name in TISSUE_CLASSES}
    assert sum(moved.values()) > 0
    assert sum(moved.values()) == sum(gained.values())
    assert sum(moved.values()) <= np.pi * 10**2 * 1.2
    assert min(result.confidence.values()) < 1.0


def test_oracle_passes_instruments_through_as_occluders() -> None:
    labels = np.zeros((40, 50), dtype=np.uint8)
    labels[5:10, 5:10] = LABELS["fbf"]
    labels[20:30, 20:25] = LABELS["pch"]
    labels[30:35, 30:40] = LABELS["gallbladder"]
    image = np.zeros((40, 50, 3), dtype=np.uint8)
    frame = StereoFrame(image, image, 0.0, 1, labels=labels)
    result = OracleSegmentation(OracleNoise(boundary_jitter_px=2, seed=3)).segment(frame)
    assert result.instruments is not None
    assert np.array_equal(result.instruments, (labels == 4) | (labels == 5))
    assert np.array_equal(result.instrument_masks["fbf"], labels == 4)
    assert np.array_equal(result.instrument_masks["pch"], labels == 5)
    assert not result.instruments.flags.writeable
