"""A small COCO dataset drawn with OpenCV (no twin): label maps, keypoints, images on disk."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from perception.coco import (
    CocoBuilder,
    keypoint_annotation,
    keypoint_categories,
    segmentation_annotations,
    segmentation_categories,
)
from perception.scene import KEYPOINTS, LABELS, Instrument

HEIGHT, WIDTH = 120, 160


def label_map(index: int) -> np.ndarray:
    """Liver with gallbladder on it, two liver-bed patches (none in frame 0), two tools."""
    labels = np.zeros((HEIGHT, WIDTH), np.uint8)
    labels[40:, :] = LABELS["liver"]
    cv2.ellipse(labels, (70 + 3 * index, 60), (35, 18), 10 * index, 0, 360,
                LABELS["gallbladder"], -1)
    if index:
        cv2.circle(labels, (20, 100), 6 + index, LABELS["liver_bed"], -1)
        cv2.rectangle(labels, (120, 95), (130 + index, 105), LABELS["liver_bed"], -1)
    cv2.line(labels, (0, 5), (40 + 5 * index, 50), LABELS["fbf"], 7)
    cv2.line(labels, (WIDTH - 1, 10), (115, 45 + 2 * index), LABELS["pch"], 6)
    return labels


def keypoints(index: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per instrument (points, visibility): along each tool, one hidden, one outside."""
    out = {}
    for name, start, end in (("fbf", (2.0, 6.0), (40.0 + 5 * index, 50.0)),
                             ("pch", (150.0, 12.0), (115.0, 45.0 + 2 * index))):
        k = len(KEYPOINTS[Instrument(name)])
        s = np.linspace(0.2, 1.0, k)[:, None]
        points = (1 - s) * np.array(start) + s * np.array(end)
        flags = np.full(k, 2)
        flags[1] = 1
        flags[0] = 0
        points[0] = np.nan
        out[name] = (points, flags)
    return out


def image(labels: np.ndarray) -> np.ndarray:
    colours = np.array([[0, 0, 0], [150, 60, 40], [90, 140, 60], [200, 90, 90],
                        [40, 40, 40], [180, 180, 180]], np.uint8)
    return colours[labels]


def write(root: Path, frames: int = 3) -> tuple[Path, Path, Path]:
    """Images and both annotation files under ``root``; returns (seg, kpt, images)."""
    images = root / "images"
    images.mkdir(parents=True, exist_ok=True)
    seg = CocoBuilder(segmentation_categories())
    kpt = CocoBuilder(keypoint_categories())
    for index in range(frames):
        labels = label_map(index)
        name = f"frame{index}.png"
        cv2.imwrite(str(images / name), cv2.cvtColor(image(labels), cv2.COLOR_RGB2BGR))
        seg_id = seg.add_image(name, WIDTH, HEIGHT)
        kpt_id = kpt.add_image(name, WIDTH, HEIGHT)
        seg.add_annotations(segmentation_annotations(labels, seg_id))
        for instrument, (points, flags) in keypoints(index).items():
            annotation = keypoint_annotation(instrument, kpt_id,
                                             labels == LABELS[instrument], points, flags)
            assert annotation is not None
            kpt.add_annotations([annotation])
    return (seg.save(root / "annotations_seg.json"), kpt.save(root / "annotations_kpt.json"),
            images)
