"""The segmentation weights for the twin's fossa bed (``cut.liver_bed: fossa``; docs/sim.md).

The shipped weights were trained on the default twin, whose cut attachments lay a disc of bed
at the strand; on a freed edge drawn back beside a fossa bed they find 0.63 of it on seed 5
(fourteenth session). ``perception/weights/seg_unet_fossa.pt`` was trained by the same command
on the fossa twin (its metadata says so) and ``config/perception_fossa.yaml`` selects it. The
set-up is the freed-edge test's (``tests/sim/test_tissue.py``): grasp, pull 8 mm, cut half the
edge, pull 4 mm more, so the bed lies where the edge was drawn back from.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from perception.scene import LABELS
from perception.segmentation import BuiltinSegmentation
from sim.backend import DEFAULT_CONFIG, create
from sim.config import load_config
from sim.executive_backend import SimBackendOptions, perception_config
from tests.sim.conftest import grasp_at, grasp_target, pull

ROOT = Path(__file__).resolve().parents[2]
FOSSA_WEIGHTS = ROOT / "perception" / "weights" / "seg_unet_fossa.pt"


def _freed_edge_bed_iou(weights: Path | None, seed: int) -> float:
    config = load_config(DEFAULT_CONFIG)
    config = config.model_copy(update={"cut": config.cut.model_copy(
        update={"liver_bed": "fossa"})})
    with create(config, seed=seed) as backend:
        world = backend.world
        grasp_at(backend, grasp_target(backend))
        pull(backend, np.array([0.0, -1.0, 0.0]), 0.008)
        n = len(world.anatomy.boundary)
        for k in range(3, n // 2 + 2):
            world.cut_attachment(k)
        pull(backend, np.array([0.0, -1.0, 0.0]), 0.004)
        frame = backend.camera.capture(depth=False, keypoints=False)
    result = BuiltinSegmentation(weights, threads=1).segment(frame)
    assert result.ok, result.error
    truth = frame.labels == LABELS["liver_bed"]
    found = result.masks["liver_bed"]
    assert truth.sum() > 2000  # the set-up exposes bed
    return float((truth & found).sum() / (truth | found).sum())


def test_the_fossa_weights_find_the_fossa_bed_the_shipped_ones_miss() -> None:
    fossa = _freed_edge_bed_iou(FOSSA_WEIGHTS, seed=5)
    shipped = _freed_edge_bed_iou(None, seed=5)
    # measured 0.967 and 0.626 (2026-12-24)
    assert fossa >= 0.9
    assert shipped < 0.8


def test_the_perception_config_selects_them_and_their_metadata_names_the_twin() -> None:
    options = SimBackendOptions(perception="builtin",
                                perception_config=ROOT / "config" / "perception_fossa.yaml")
    settings = perception_config(options, seed=0)
    assert settings is not None
    segmentation = settings.segmentation
    assert segmentation.type == "builtin"
    assert (ROOT / segmentation.options["weights"]).resolve() == FOSSA_WEIGHTS
    meta = json.loads(FOSSA_WEIGHTS.with_suffix(".json").read_text())
    assert "cut.liver_bed: fossa" in meta["training"]["twin"]["config"]
    assert FOSSA_WEIGHTS.stat().st_size < 400_000


@pytest.mark.parametrize("seed", [1, 3])
def test_they_still_find_the_fossa_bed_on_other_seeds(seed: int) -> None:
    # measured 0.974 (seed 1) and 0.971 (seed 3); the shipped weights 0.955 and 0.922
    assert _freed_edge_bed_iou(FOSSA_WEIGHTS, seed) >= 0.9
