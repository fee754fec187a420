"""``surgex dataset export`` on the twin, and the evaluation of backends on what it wrote."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.coco import keypoints_from_coco, label_map_from_coco, load_coco
from perception.evaluate import evaluate_keypoints, evaluate_segmentation
from perception.scene import KEYPOINTS, LABELS, Instrument
from sim.dataset_cli import ExportSummary, register_cli, render_labelled_scene


def test_export_writes_both_files(mini_dataset: ExportSummary) -> None:
    assert mini_dataset.images == 4
    seg = json.loads(mini_dataset.segmentation.read_text())
    kpt = json.loads(mini_dataset.keypoints.read_text())
    assert [i["file_name"] for i in seg["images"]] == [f"seed{s:04d}_f0.png" for s in range(4)]
    assert seg["images"] == kpt["images"]
    # one tissue annotation per class and frame (liver bed too: min_released=1)
    assert mini_dataset.annotations["liver"] == mini_dataset.annotations["gallbladder"] == 4
    assert mini_dataset.annotations["liver_bed"] == 4
    for annotation in kpt["annotations"]:
        name = {4: "fbf", 5: "pch"}[annotation["category_id"]]
        flags = annotation["keypoints"][2::3]
        assert len(flags) == len(KEYPOINTS[Instrument(name)])
        assert set(flags) <= {0, 1, 2}
        assert annotation["num_keypoints"] == sum(f > 0 for f in flags)
    assert any(2 in a["keypoints"][2::3] for a in kpt["annotations"])


def test_export_matches_the_training_renderer(mini_dataset: ExportSummary) -> None:
    """Same seed, same images and labels as sim.train_cli.render_twin_scene (reused steps)."""
    from sim.train_cli import render_twin_scene

    ((rgb, labels),) = render_twin_scene(1, frames_per_scene=1, min_released=1)
    images = mini_dataset.segmentation.parent / "images"
    written = cv2.cvtColor(cv2.imread(str(images / "seed0001_f0.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(written, rgb)
    tissue = np.where(labels <= LABELS["liver_bed"], labels, 0)
    np.testing.assert_array_equal(label_map_from_coco(load_coco(mini_dataset.segmentation), 2),
                                  tissue)


def test_visibility_follows_the_camera() -> None:
    (sample,) = render_labelled_scene(2, frames_per_scene=1, min_released=1)
    height, width = sample.labels.shape
    for name, uv in sample.keypoints.items():
        flags = sample.visibility[name]
        inside = np.isfinite(uv).all(axis=1)
        inside &= (uv[:, 0] >= 0) & (uv[:, 0] <= width - 1)
        inside &= (uv[:, 1] >= 0) & (uv[:, 1] <= height - 1)
        np.testing.assert_array_equal(flags > 0, inside)
        for (u, v), flag in zip(uv, flags, strict=True):
            if flag == 2:  # a visible keypoint lies on or next to its own tool
                r, c = round(v), round(u)
                patch = sample.labels[max(r - 3, 0):r + 4, max(c - 3, 0):c + 4]
                assert (patch == LABELS[name]).any()


def test_oracle_eval_is_one(mini_dataset: ExportSummary) -> None:
    images = mini_dataset.segmentation.parent / "images"
    seg = evaluate_segmentation(mini_dataset.segmentation, images, "oracle")
    kpt = evaluate_keypoints(mini_dataset.keypoints, images, "oracle")
    for report, types in ((seg, ("bbox", "segm")), (kpt, ("bbox", "keypoints"))):
        for iou_type in types:
            for name, scores in report.scores[iou_type].items():
                assert scores.ap == pytest.approx(1.0), (iou_type, name)
    read = keypoints_from_coco(load_coco(mini_dataset.keypoints), 1)
    assert read
    assert set(read) <= {"fbf", "pch"}


def test_builtin_segmentation_eval(mini_dataset: ExportSummary) -> None:
    images = mini_dataset.segmentation.parent / "images"
    report = evaluate_segmentation(mini_dataset.segmentation, images, "builtin")
    print("\n" + report.table())
    assert not report.errors
    masks = report.scores["segm"]
    assert masks["liver"].ap > 0.8
    assert masks["gallbladder"].ap > 0.8
    assert masks["liver_bed"].ap > 0.5
    assert all(s.ap50 > 0.9 for s in masks.values())


def test_dataset_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser(prog="surgex")
    register_cli(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["dataset", "export", "--frames", "1", "--seed", "5",
                              "--out", str(tmp_path)])
    assert args.func(args) == 0
    assert (tmp_path / "images" / "seed0005_f0.png").is_file()
    assert json.loads((tmp_path / "annotations_kpt.json").read_text())["categories"][0][
        "skeleton"]
    assert "wrote 1 images" in capsys.readouterr().out
