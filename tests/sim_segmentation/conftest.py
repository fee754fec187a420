"""Builtin segmentation tests: held-out twin scenes, one thread for OpenCV and torch.

The evaluation scenes use seeds 0–7 (training used seeds ≥ 1000, validation 900–999), with at
least two attachments released by the twin's cut model so that every frame shows liver bed.
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from perception.scene import StereoFrame

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer: the machines are shared
cv2.setNumThreads(1)

#: held-out seeds of the quality tests
EVALUATION_SEEDS = tuple(range(8))


@pytest.fixture(scope="session")
def evaluation_frames() -> list[StereoFrame]:
    """One frame per held-out seed, with liver bed exposed and instruments placed (seeded)."""
    from sim.train_cli import render_twin_scene

    frames = []
    for seed in EVALUATION_SEEDS:
        ((rgb, labels),) = render_twin_scene(seed, frames_per_scene=1, min_released=2)
        frames.append(StereoFrame(rgb, rgb.copy(), stamp=0.1 * seed, sequence=seed,
                                  labels=np.asarray(labels)))
    return frames
