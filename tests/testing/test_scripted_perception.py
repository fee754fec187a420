"""ScriptedPerception, make_scene, the bad-scene helpers and FakeCamera."""

from __future__ import annotations

import numpy as np
import pytest

from executive.testing import (
    FakeCamera,
    ManualClock,
    ScriptedPerception,
    empty_scene,
    make_scene,
    nan_cloud_scene,
    stale_scene,
)
from perception.scene import SceneSource, StereoCamera, StereoFrame


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


def test_straight_scene_has_zero_deviation_and_a_consistent_frame() -> None:
    scene = make_scene(1.0, n_points=12, centre=(0.01, 0.0, 0.09))
    assert scene.boundary_points.shape == (12, 3)
    assert scene.quality.boundary_points == 12
    assert scene.boundary_deviation == pytest.approx(0.0, abs=1e-12)
    assert scene.completed == pytest.approx(1.03)
    frame = scene.surface_frame
    assert frame is not None
    np.testing.assert_allclose(frame.axes.T @ frame.axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(frame.axes) == pytest.approx(1.0)  # right-handed
    assert frame.normal[2] < 0  # toward the camera
    assert frame.secondary[1] > 0  # skeleton → boundary
    assert scene.grasp_point is not None
    assert scene.grasp_point[1] < 0


def test_curved_scene_deviates_by_a_fraction_of_its_sagitta() -> None:
    scene = make_scene(0.0, shape="curved", sagitta=0.004)
    assert scene.boundary_deviation is not None
    assert scene.boundary_deviation_max is not None
    assert 0.0005 < scene.boundary_deviation < scene.boundary_deviation_max <= 0.004


def test_scene_with_tips_and_cloud() -> None:
    scene = make_scene(0.0, tips={"pch": (0.0, 0.001, 0.1)}, cloud_shape=(6, 8))
    tip = scene.tip("pch")
    assert tip is not None
    np.testing.assert_allclose(tip, [0.0, 0.001, 0.1])
    assert scene.tip("fbf") is None
    assert scene.cloud is not None
    assert scene.cloud.shape == (6, 8, 3)


def test_bad_scene_helpers() -> None:
    scene = make_scene(0.0, cloud_shape=(4, 4))
    stale = stale_scene(scene, age=0.5, now=2.0)
    assert stale.age(2.0) == pytest.approx(0.5)
    empty = empty_scene(1.0)
    assert not empty.has_boundary
    assert empty.errors
    broken = nan_cloud_scene(scene)
    assert broken.cloud is not None
    assert np.isnan(broken.cloud).all()
    assert np.isnan(broken.boundary_points).all()
    assert broken.errors == ()  # a silent pipeline fault: the guard must notice by itself


def test_script_offers_each_scene_from_its_completion_time(clock: ManualClock) -> None:
    scenes = [make_scene(0.0, sequence=0), make_scene(0.1, sequence=1)]
    perception = ScriptedPerception(clock, scenes)
    assert isinstance(perception, SceneSource)
    assert perception.latest() is None  # the first completes at 0.03
    clock.advance(0.05)
    assert perception.latest() is scenes[0]
    clock.advance(0.1)
    assert perception.latest() is scenes[1]


def test_function_script(clock: ManualClock) -> None:
    perception = ScriptedPerception(clock, lambda t: make_scene(t, latency=0.0))
    clock.advance(0.7)
    scene = perception.latest()
    assert scene is not None
    assert scene.stamp == 0.7


def test_injections_override_the_script_until_resume(clock: ManualClock) -> None:
    perception = ScriptedPerception(clock, lambda t: make_scene(t, latency=0.0))
    clock.advance(0.2)
    frozen = perception.go_stale()
    clock.advance(1.0)
    latest = perception.latest()
    assert latest is frozen
    assert latest is not None
    assert latest.age(clock.now()) == 1.0
    empty = perception.serve_empty("segmentation failed")
    assert perception.latest() is empty
    assert empty.errors == ("segmentation failed",)
    nan = perception.serve_nan_cloud()
    assert nan.cloud is not None
    assert np.isnan(nan.cloud).all()
    assert nan.stamp == clock.now()
    perception.resume()
    fresh = perception.latest()
    assert fresh is not None
    assert fresh.stamp == clock.now()


def test_camera_plays_frames_stamped_by_the_clock(clock: ManualClock) -> None:
    image = np.zeros((4, 6, 3), dtype=np.uint8)
    frames = [StereoFrame(image, image, stamp=-1.0, sequence=99) for _ in range(2)]
    camera = FakeCamera(clock, frames)
    assert isinstance(camera, StereoCamera)
    captured = []
    for _ in range(3):
        captured.append(camera.capture())
        clock.advance(0.1)
    assert [f.sequence for f in captured] == [0, 1, 2]
    assert [f.stamp for f in captured] == pytest.approx([0.0, 0.1, 0.2])
    assert camera.calibration.baseline == pytest.approx(0.005)


def test_camera_without_loop_freezes_on_its_last_frame(clock: ManualClock) -> None:
    camera = FakeCamera(clock, loop=False)
    first = camera.capture()
    clock.advance(1.0)
    assert camera.capture() is first  # same stamp: perception sees a frozen camera
