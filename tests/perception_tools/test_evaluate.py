"""COCO evaluation: oracle = 1.0, degraded backends score lower, edge cases are explicit."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from perception.coco import OKS_SIGMAS, load_coco
from perception.evaluate import (
    coco_scores,
    evaluate_keypoints,
    evaluate_segmentation,
    instances_from_segmentation,
)
from perception.keypoints import OracleKeypointNoise, OracleKeypoints
from perception.scene import StereoFrame
from perception.segmentation import OracleNoise, OracleSegmentation, SegmentationResult
from tests.perception_tools import synthetic_dataset as synthetic


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    return synthetic.write(tmp_path_factory.mktemp("coco"), frames=4)


def test_oracle_segmentation_scores_one(dataset: tuple[Path, Path, Path]) -> None:
    seg, _, images = dataset
    report = evaluate_segmentation(seg, images, "oracle")
    assert report.images == 4
    assert not report.errors
    for iou_type in ("bbox", "segm"):
        for name, scores in report.scores[iou_type].items():
            assert scores.ap == pytest.approx(1.0), (iou_type, name)
            assert scores.ap50 == pytest.approx(1.0)
        assert report.mean(iou_type) == pytest.approx((1.0, 1.0))
    assert report.scores["segm"]["liver_bed"].ground_truth == 3  # frame 0 has none


def test_degraded_segmentation_scores_lower(dataset: tuple[Path, Path, Path]) -> None:
    seg, _, images = dataset
    noisy = OracleSegmentation(OracleNoise(seed=1, boundary_jitter_px=4))
    report = evaluate_segmentation(seg, images, noisy, ground_truth=True)
    ap, ap50 = report.mean("segm")
    assert 0.0 < ap < 0.95
    assert ap50 >= ap
    # the annotations are not fed to a backend that did not ask for them
    blind = evaluate_segmentation(seg, images, OracleSegmentation())
    assert len(blind.errors) == 4
    assert blind.mean("segm") == (0.0, 0.0)


def test_category_without_ground_truth_is_nan(dataset: tuple[Path, Path, Path]) -> None:
    seg, _, _ = dataset
    coco = load_coco(seg)
    first = [a for a in coco.dataset["annotations"] if a["image_id"] == 1]
    document = {**coco.dataset, "images": [coco.imgs[1]], "annotations": first}
    scores = coco_scores(load_coco(document), [], "segm", ["liver", "liver_bed"])
    assert scores["liver"].ap == 0.0  # ground truth, nothing detected
    assert math.isnan(scores["liver_bed"].ap)  # no ground truth anywhere


def test_confidence_is_the_score_and_components_share_it() -> None:
    labels = synthetic.label_map(2)
    masks = {"liver": labels == 1, "gallbladder": labels == 2, "liver_bed": labels == 3}
    result = SegmentationResult(masks, {"liver": 0.9, "gallbladder": 0.8, "liver_bed": 0.7},
                                0.0, 1)
    by_class = instances_from_segmentation(result, 1)
    assert [d["score"] for d in by_class] == [0.9, 0.8, 0.7]
    by_component = instances_from_segmentation(result, 1, "component", min_area=4)
    beds = [d for d in by_component if d["category_id"] == 3]
    assert len(beds) == 2
    assert {d["score"] for d in beds} == {0.7}
    failed = SegmentationResult.failed(StereoFrame(np.zeros((4, 4, 3), np.uint8),
                                                   np.zeros((4, 4, 3), np.uint8), 0.0, 1), "x")
    assert instances_from_segmentation(failed, 1) == []


def test_oracle_keypoints_score_one(dataset: tuple[Path, Path, Path]) -> None:
    _, kpt, images = dataset
    report = evaluate_keypoints(kpt, images, "oracle")
    for iou_type in ("bbox", "keypoints"):
        for name, scores in report.scores[iou_type].items():
            assert scores.ap == pytest.approx(1.0), (iou_type, name)


def test_jittered_keypoints_score_lower_and_sigmas_matter(
    dataset: tuple[Path, Path, Path],
) -> None:
    _, kpt, images = dataset
    jitter = OracleKeypoints(OracleKeypointNoise(seed=2, pixel_std=2.0))
    strict = evaluate_keypoints(kpt, images, jitter, ground_truth=True)
    ap_strict, _ = strict.mean("keypoints")
    assert ap_strict < 0.9
    loose = {name: [4 * s for s in sigmas] for name, sigmas in OKS_SIGMAS.items()}
    lenient = evaluate_keypoints(kpt, images, jitter, ground_truth=True, sigmas=loose)
    assert lenient.mean("keypoints")[0] > ap_strict
    # boxes come from the annotation for a fed backend: jitter does not move them
    assert strict.mean("bbox")[0] == pytest.approx(1.0)


def test_report_serialises(dataset: tuple[Path, Path, Path]) -> None:
    seg, _, images = dataset
    report = evaluate_segmentation(seg, images, "oracle")
    data = report.to_dict()
    assert data["segm"]["mAP50-95"] == 1.0
    assert data["segm"]["categories"]["liver_bed"]["ground_truth"] == 3
    assert "liver_bed" in report.table()
