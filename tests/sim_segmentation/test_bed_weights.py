"""Segmentation weights per liver-bed model (``cut.liver_bed``; docs/sim.md), and the check
that a twin run uses the weights trained on its own.

The default twin lays each cut attachment's bed over the fossa its vertex has left
(``fossa``); the twin before the eighteenth session laid a disc where the strand was cut
(``strand``). ``perception/weights/seg_unet.pt`` was trained on the fossa twin,
``seg_unet_strand.pt`` by the same command on the strand twin (``config/perception_strand.yaml``
selects it; each one's metadata names its twin). The strand weights find 0.63 of the fossa bed
beside a freed edge (fourteenth session). The set-up is the freed-edge test's
(``tests/sim/test_tissue.py``): grasp, pull 8 mm, cut half the edge, pull 4 mm more, so the bed
lies where the edge was drawn back from.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from perception.scene import LABELS
from perception.segmentation import BUILTIN_WEIGHTS, BuiltinSegmentation
from sim.backend import DEFAULT_CONFIG, create
from sim.config import SimConfig, load_config
from sim.executive_backend import (
    SimBackendOptions,
    check_segmentation_weights,
    perception_config,
)
from sim.executive_backend import create as create_run_backend
from tests.sim.conftest import grasp_at, grasp_target, pull

ROOT = Path(__file__).resolve().parents[2]
STRAND_WEIGHTS = ROOT / "perception" / "weights" / "seg_unet_strand.pt"
STRAND_PERCEPTION = ROOT / "config" / "perception_strand.yaml"


def _with_bed(liver_bed: str) -> SimConfig:
    config = load_config(DEFAULT_CONFIG)
    return config.model_copy(update={"cut": config.cut.model_copy(
        update={"liver_bed": liver_bed})})


def _freed_edge_bed_iou(weights: Path, seed: int) -> float:
    with create(_with_bed("fossa"), seed=seed) as backend:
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


def test_the_default_twin_lays_the_fossa_bed() -> None:
    assert load_config(DEFAULT_CONFIG).cut.liver_bed == "fossa"
    assert SimConfig().cut.liver_bed == "fossa"  # the model's default is the file's


def test_the_default_weights_find_the_fossa_bed_the_strand_ones_miss() -> None:
    fossa = _freed_edge_bed_iou(BUILTIN_WEIGHTS, seed=5)
    strand = _freed_edge_bed_iou(STRAND_WEIGHTS, seed=5)
    # measured 0.967 and 0.626 (2026-12-24)
    assert fossa >= 0.9
    assert strand < 0.8


@pytest.mark.parametrize("seed", [1, 3])
def test_they_find_the_fossa_bed_on_other_seeds(seed: int) -> None:
    # measured 0.974 (seed 1) and 0.971 (seed 3); the strand weights 0.955 and 0.922
    assert _freed_edge_bed_iou(BUILTIN_WEIGHTS, seed) >= 0.9


@pytest.mark.parametrize(("weights", "liver_bed"),
                         [(BUILTIN_WEIGHTS, "fossa"), (STRAND_WEIGHTS, "strand")])
def test_each_weights_metadata_names_its_twin(weights: Path, liver_bed: str) -> None:
    meta = json.loads(weights.with_suffix(".json").read_text())
    assert meta["training"]["twin"]["liver_bed"] == liver_bed
    assert weights.stat().st_size < 400_000


def test_the_strand_perception_config_selects_the_strand_weights() -> None:
    options = SimBackendOptions(perception="builtin", perception_config=STRAND_PERCEPTION)
    settings = perception_config(options, seed=0)
    assert settings is not None
    assert settings.segmentation.type == "builtin"
    assert (ROOT / settings.segmentation.options["weights"]).resolve() == STRAND_WEIGHTS
    check_segmentation_weights(settings, _with_bed("strand"))  # matching: accepted


def test_a_twin_run_refuses_weights_trained_on_the_other_bed(tmp_path: Path) -> None:
    strand_twin = tmp_path / "sim.yaml"
    text = DEFAULT_CONFIG.read_text()
    assert "  liver_bed: fossa " in text
    strand_twin.write_text(text.replace("  liver_bed: fossa ", "  liver_bed: strand "))
    # the default (fossa) weights on a strand twin, before anything is built
    with pytest.raises(ValueError, match=r"cut\.liver_bed: fossa.*this twin's is strand"):
        create_run_backend({"config": str(strand_twin), "perception": "builtin"}, seed=0)
    # and the strand weights on the default twin, named where they were selected
    settings = perception_config(SimBackendOptions(
        perception="builtin", perception_config=STRAND_PERCEPTION), seed=0)
    assert settings is not None
    with pytest.raises(ValueError, match=r"perception_strand\.yaml.*cut\.liver_bed: strand"):
        check_segmentation_weights(settings, load_config(DEFAULT_CONFIG), STRAND_PERCEPTION)


def test_weights_whose_metadata_names_no_twin_are_not_checked(tmp_path: Path) -> None:
    # a user's own weights, trained elsewhere: nothing to compare, the run starts
    own = tmp_path / "own.pt"
    shutil.copy(BUILTIN_WEIGHTS, own)
    meta = json.loads(BUILTIN_WEIGHTS.with_suffix(".json").read_text())
    del meta["training"]["twin"]
    own.with_suffix(".json").write_text(json.dumps(meta))
    settings = perception_config(SimBackendOptions(perception="builtin"), seed=0)
    assert settings is not None
    settings = settings.model_copy(update={"segmentation": settings.segmentation.model_copy(
        update={"options": {"weights": str(own)}})})
    check_segmentation_weights(settings, _with_bed("strand"))
