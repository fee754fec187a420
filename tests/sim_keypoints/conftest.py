"""Builtin keypoint tests: held-out twin scenes, one thread for OpenCV, Mesa and torch.

The evaluation frames are rendered as the training data (:func:`sim.train_kpt_cli.
render_keypoint_scene`) from seeds 0–7 (training used seeds ≥ 1000, validation 900–999).
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from perception.keypoints_builtin import BuiltinKeypoints
from perception.scene import StereoFrame

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer: the machines are shared
cv2.setNumThreads(1)

#: held-out seeds of the quality tests
EVALUATION_SEEDS = tuple(range(8))
FRAMES_PER_SEED = 4


@pytest.fixture(scope="session")
def keypoint_frames() -> list[StereoFrame]:
    """Four frames per held-out seed, instruments placed as in training, ground-truth keypoints
    (NaN where the camera does not see them)."""
    from sim.train_kpt_cli import render_keypoint_scene

    frames = []
    for seed in EVALUATION_SEEDS:
        for index, (rgb, keypoints) in enumerate(render_keypoint_scene(seed, FRAMES_PER_SEED)):
            frames.append(StereoFrame(rgb, rgb.copy(), stamp=0.1 * index,
                                      sequence=FRAMES_PER_SEED * seed + index,
                                      keypoints={k: np.asarray(v) for k, v in keypoints.items()}))
    return frames


@pytest.fixture(scope="session")
def builtin_keypoints() -> BuiltinKeypoints:
    return BuiltinKeypoints(device="cpu", threads=1)
