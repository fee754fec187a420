"""COCO files: written here, read back by pycocotools itself, masks and keypoints identical."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pycocotools.coco import COCO

from perception.coco import (
    OKS_SIGMAS,
    SKELETONS,
    decode_mask,
    encode_mask,
    keypoint_annotation,
    keypoint_categories,
    keypoints_from_coco,
    label_map_from_coco,
    load_coco,
    mask_instances,
    segmentation_annotations,
)
from perception.scene import KEYPOINTS, LABELS, Instrument
from tests.perception_tools import synthetic_dataset as synthetic


def test_segmentation_round_trip_through_pycocotools(tmp_path: Path) -> None:
    seg_path, _, _ = synthetic.write(tmp_path, frames=3)
    coco = COCO(str(seg_path))  # pycocotools' own reader, not ours
    assert sorted(c["name"] for c in coco.loadCats(coco.getCatIds())) == [
        "gallbladder", "liver", "liver_bed"]
    for image_id in coco.getImgIds():
        labels = synthetic.label_map(image_id - 1)
        annotations = coco.loadAnns(coco.getAnnIds(imgIds=image_id))
        # one annotation per class present (the paper's counting); frame 0 has no liver bed
        names = sorted(coco.cats[a["category_id"]]["name"] for a in annotations)
        expected = ["gallbladder", "liver"] + (["liver_bed"] if image_id > 1 else [])
        assert names == expected
        for annotation in annotations:
            truth = labels == annotation["category_id"]
            decoded = coco.annToMask(annotation).astype(bool)
            np.testing.assert_array_equal(decoded, truth)
            assert annotation["area"] == int(truth.sum())
            rows, cols = np.nonzero(truth)
            assert annotation["bbox"] == [cols.min(), rows.min(), cols.max() - cols.min() + 1,
                                          rows.max() - rows.min() + 1]
        # our reader paints the same label map back (instruments are not in this file)
        tissue = np.where(labels <= LABELS["liver_bed"], labels, 0)
        np.testing.assert_array_equal(label_map_from_coco(load_coco(seg_path), image_id), tissue)


def test_component_mode_cuts_one_annotation_per_component() -> None:
    labels = synthetic.label_map(2)  # two separate liver-bed patches
    by_class = segmentation_annotations(labels, 1, "class")
    by_component = segmentation_annotations(labels, 1, "component")
    bed = LABELS["liver_bed"]
    assert sum(a["category_id"] == bed for a in by_class) == 1
    parts = [a for a in by_component if a["category_id"] == bed]
    assert len(parts) == 2
    assert parts[0]["area"] >= parts[1]["area"]  # largest first
    assert sum(a["area"] for a in parts) == int((labels == bed).sum())
    assert mask_instances(labels == bed, "component", min_area=10_000) == []
    with pytest.raises(ValueError, match="instance mode"):
        mask_instances(labels == bed, "blob")  # type: ignore[arg-type]


def test_rle_survives_json_and_decodes_polygons() -> None:
    mask = synthetic.label_map(1) == LABELS["gallbladder"]
    rle = json.loads(json.dumps(encode_mask(mask)))
    np.testing.assert_array_equal(decode_mask(rle, *mask.shape), mask)
    square = [[10.0, 10.0, 30.0, 10.0, 30.0, 20.0, 10.0, 20.0]]
    decoded = decode_mask(square, 40, 50)
    assert decoded[12:19, 11:29].all()
    assert not decoded[25:, :].any()


def test_keypoint_round_trip_and_categories(tmp_path: Path) -> None:
    _, kpt_path, _ = synthetic.write(tmp_path, frames=2)
    raw = json.loads(kpt_path.read_text())
    by_name = {c["name"]: c for c in raw["categories"]}
    for instrument in Instrument:
        category = by_name[instrument.value]
        assert category["id"] == LABELS[instrument.value]
        assert category["keypoints"] == list(KEYPOINTS[instrument])
        assert category["skeleton"] == [list(p) for p in SKELETONS[instrument.value]]
        k = len(KEYPOINTS[instrument])
        assert all(1 <= i <= k for pair in category["skeleton"] for i in pair)
        assert len(OKS_SIGMAS[instrument.value]) == k
    coco = COCO(str(kpt_path))
    for image_id in coco.getImgIds():
        labels = synthetic.label_map(image_id - 1)
        truth = synthetic.keypoints(image_id - 1)
        read = keypoints_from_coco(load_coco(kpt_path), image_id)
        for annotation in coco.loadAnns(coco.getAnnIds(imgIds=image_id)):
            name = coco.cats[annotation["category_id"]]["name"]
            points, flags = truth[name]
            triples = np.asarray(annotation["keypoints"]).reshape(-1, 3)
            np.testing.assert_array_equal(triples[:, 2], flags)
            assert annotation["num_keypoints"] == int((flags > 0).sum())
            assert triples[0].tolist() == [0, 0, 0]  # not labelled
            # COCO coordinates: pixel centre + 0.5
            np.testing.assert_allclose(triples[flags > 0, :2], points[flags > 0] + 0.5,
                                       atol=1e-3)
            mask = labels == LABELS[name]
            assert annotation["area"] == int(mask.sum())
            np.testing.assert_array_equal(coco.annToMask(annotation).astype(bool), mask)
            np.testing.assert_allclose(read[name].points[flags > 0], points[flags > 0],
                                       atol=1e-3)
            assert np.isnan(read[name].points[0]).all()
            np.testing.assert_array_equal(read[name].visibility, flags)


def test_keypoint_annotation_rejects_bad_input() -> None:
    mask = np.zeros((10, 10), bool)
    mask[2:5, 2:5] = True
    points = np.zeros((5, 2))
    with pytest.raises(ValueError, match=r"shape|need"):
        keypoint_annotation("fbf", 1, mask, np.zeros((8, 2)), [2] * 8)
    with pytest.raises(ValueError, match="0, 1 or 2"):
        keypoint_annotation("fbf", 1, mask, points, [3, 2, 2, 2, 2])
    nan = points.copy()
    nan[1] = np.nan
    with pytest.raises(ValueError, match="no coordinates"):
        keypoint_annotation("fbf", 1, mask, nan, [2, 2, 2, 2, 2])
    assert keypoint_annotation("fbf", 1, np.zeros((10, 10), bool), points, [2] * 5) is None
    assert {c["name"] for c in keypoint_categories()} == {"fbf", "pch"}
