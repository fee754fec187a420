"""The twin's executive backend brings a lock-step perception service; `surgex perceive`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.service import DEFAULT_ANCHOR_OFFSETS, PerceptionService
from sim.executive_backend import SimBackendOptions, create, perception_config
from sim.instruments import FBF_KEYPOINTS, PCH_KEYPOINTS
from sim.perceive import register_cli


def test_default_backend_offers_lockstep_scenes() -> None:
    backend = create({}, 0)
    try:
        service = backend.perception
        assert isinstance(service, PerceptionService)
        assert service.mode == "lockstep"
        assert service.period == pytest.approx(0.1)
        first = service.latest()
        assert first is not None
        assert first.has_boundary
        assert first.cloud is not None
        assert service.latest() is first  # no clock time has passed
        backend.twin.clock.sleep_until(0.1)
        second = service.latest()
        assert second is not None
        assert second.sequence > first.sequence
        assert second.stamp == pytest.approx(0.1)
        assert backend.extras()["perception_service"] is service
    finally:
        backend.close()


def test_anchor_offsets_are_the_twins_instrument_geometry() -> None:
    backend = create({"perception": "none"}, 0)
    try:
        assert backend.perception is None
        offsets = backend.anchor_offsets
        np.testing.assert_allclose(offsets["pch"], PCH_KEYPOINTS["CentralScrew"])
        np.testing.assert_allclose(offsets["fbf"], FBF_KEYPOINTS["Center"])
        assert np.linalg.norm(offsets["pch"]) == pytest.approx(0.0065, abs=1e-4)
        # perception's own defaults agree, so a config without them is still like with like
        for name, value in DEFAULT_ANCHOR_OFFSETS.items():
            np.testing.assert_allclose(offsets[name], value, atol=1e-12)
        # and so do the executive's visual correction's, which compare like with like
        from executive.visual import DEFAULT_ANCHOR_OFFSETS as EXECUTIVE_OFFSETS

        for name, value in EXECUTIVE_OFFSETS.items():
            np.testing.assert_allclose(offsets[name], value, atol=1e-12)
    finally:
        backend.close()


def test_options_are_validated_and_passed_on() -> None:
    with pytest.raises(ValueError, match="cloud"):
        create({"cloud": "lidar"}, 0)
    with pytest.raises(ValueError, match="perceptoin"):
        create({"perceptoin": "oracle"}, 0)
    config = perception_config(
        SimBackendOptions.model_validate({"cloud": "stereo", "perception_period": "50 ms"}), 7)
    assert config is not None
    assert config.cloud == "stereo"
    assert config.period == pytest.approx(0.05)
    assert config.mode == "lockstep"
    assert config.boundary.side == "right"
    assert config.segmentation.options["seed"] == 7
    assert config.keypoints is not None
    assert config.keypoints.options["seed"] == 7


def test_bias_override_reaches_both_arms() -> None:
    backend = create({"bias_mm": 4.0, "perception": "none"}, 0)
    try:
        for arm in ("psm1", "psm2"):
            bias = backend.twin.psm(arm).bias
            assert np.linalg.norm(bias.position) == pytest.approx(0.004)
    finally:
        backend.close()


def test_perceive_command_writes_scene_and_overlay(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    register_cli(parser.add_subparsers())
    args = parser.parse_args(["perceive", "--seed", "3", "--out", str(tmp_path)])
    assert args.func(args) == 0
    data = json.loads((tmp_path / "scene.json").read_text())
    assert data["frame"] == "ecm_left"
    assert data["units"] == "m"
    assert len(data["boundary_points"]) == data["quality"]["boundary_points"] > 100
    assert data["surface_frame"] is not None
    assert len(data["grasp_point"]) == 3
    assert data["boundary_deviation"] > 0
    assert set(data["instruments"]) == {"fbf", "pch"}
    assert set(data["report"]["timings_s"]) >= {"cloud", "boundary", "total"}
    image = cv2.imread(str(tmp_path / "overlay.png"))
    assert image is not None
    assert image.shape == (512, 640, 3)
    # The boundary is drawn in purple (BGR 255, 60, 170) along the extracted pixels.
    purple = np.all(np.abs(image.astype(int) - [255, 60, 170]) < 40, axis=2)
    assert purple.sum() > 200
