"""The perception pipeline and service on fake frames (no twin): errors, staleness, modes."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import threading

import cv2
import numpy as np
import pytest
from perception_synthetic import HEIGHT, WIDTH, K, coverage, make_scene, mean_error

from perception.keypoints import (
    KeypointDetections,
    OracleKeypointNoise,
    OracleKeypoints,
)
from perception.scene import (
    KEYPOINTS,
    LABELS,
    BoundaryPriorSink,
    Instrument,
    Scene,
    SceneSource,
    StereoCalibration,
    StereoFrame,
    TrackState,
)
from perception.segmentation import OracleNoise, OracleSegmentation, SegmentationResult
from perception.service import (
    KeypointConfig,
    PerceptionConfig,
    PerceptionPipeline,
    PerceptionService,
    _LeftRectifier,
)
from perception.stereo import rectification_maps

CALIBRATION = StereoCalibration(
    image_size=(WIDTH, HEIGHT), K_left=K, D_left=np.zeros(5), K_right=K.copy(),
    D_right=np.zeros(5), R=np.eye(3), T=np.array([-0.005, 0.0, 0.0]),
)
SCENE = make_scene(semi_axes=(120.0, 60.0), angle_deg=80.0)


class Clock:
    """A clock that moves only when told."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t


def _keypoints(sequence: int) -> dict[str, np.ndarray]:
    """FBF keypoints on the organ (moving 1 px per frame), PCH out of view."""
    fbf = np.array([[300.0, 200.0], [305.0, 210.0], [310.0, 220.0], [306.0, 232.0],
                    [316.0, 230.0]]) + [sequence, 0.0]
    return {"fbf": fbf, "pch": np.full((8, 2), np.nan)}


def make_frame(stamp: float, sequence: int) -> StereoFrame:
    rng = np.random.default_rng(sequence)
    image = rng.integers(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    labels = np.zeros((HEIGHT, WIDTH), np.uint8)
    labels[SCENE.liver] = LABELS["liver"]
    labels[SCENE.gallbladder] = LABELS["gallbladder"]
    # The FBF's own pixels under its keypoints (lifting measures only those).
    for u, v in np.rint(_keypoints(sequence)["fbf"]).astype(int):
        labels[v - 2 : v + 3, u - 2 : u + 3] = LABELS["fbf"]
    return StereoFrame(image, image, stamp=stamp, sequence=sequence, depth=SCENE.cloud[..., 2],
                       labels=labels, keypoints=_keypoints(sequence))


class ClockedCamera:
    """Captures a new frame stamped by the clock (or ``lag`` earlier) at each call."""

    calibration = CALIBRATION

    def __init__(self, clock: Clock, lag: float = 0.0) -> None:
        self.clock, self.lag, self.sequence = clock, lag, 0

    def capture(self) -> StereoFrame:
        self.sequence += 1
        return make_frame(self.clock.now() - self.lag, self.sequence)


def pipeline(**kwargs: object) -> PerceptionPipeline:
    args: dict[str, object] = {
        "segmentation": OracleSegmentation(),
        "keypoints": OracleKeypoints(),
        "cloud": "depth",
    }
    args.update(kwargs)
    return PerceptionPipeline(CALIBRATION, **args)  # type: ignore[arg-type]


# -------------------------------------------------------------------------- one frame


def test_a_frame_fills_every_scene_field() -> None:
    clock = Clock(1.0)
    scene = pipeline().process(make_frame(1.0, 1), clock)
    assert scene.errors == ("pch: tip not tracked (CentralScrew lost; not detected)",)
    assert scene.stamp == 1.0
    assert scene.completed == 1.0
    assert scene.sequence == 1
    assert set(scene.masks) == {"liver", "gallbladder", "liver_bed"}
    assert scene.cloud is not None
    assert scene.cloud.shape == (HEIGHT, WIDTH, 3)
    assert scene.has_boundary
    assert scene.skeleton_points.shape[0] > 10
    assert mean_error(scene.boundary_points, SCENE.interface) < 0.001
    assert coverage(scene.boundary_points, SCENE.interface) >= 0.9
    assert scene.surface_frame is not None
    assert scene.grasp_point is not None
    assert scene.boundary_deviation is not None
    assert scene.boundary_deviation_max is not None
    assert scene.quality.boundary_points == scene.boundary_points.shape[0]
    assert scene.quality.skeleton_points == scene.skeleton_points.shape[0]
    assert scene.quality.cloud_valid_fraction == 1.0
    assert scene.quality.mask_confidence["gallbladder"] == 1.0
    fbf = scene.instruments["fbf"]
    assert fbf.tip is not None
    assert fbf.tip_state == TrackState.TENTATIVE
    # The Center keypoint lies on the organ: its lifted tip is the cloud under its pixel.
    u, v = _keypoints(1)["fbf"][2].astype(int)
    np.testing.assert_allclose(fbf.tip, SCENE.cloud[v, u], atol=2e-4)
    assert scene.instruments["pch"].tip is None
    assert isinstance(scene, Scene)


def test_tracks_confirm_over_frames() -> None:
    p, clock = pipeline(), Clock()
    for k in range(1, 5):
        clock.t = 0.1 * k
        scene = p.process(make_frame(clock.t, k), clock)
    assert scene.instruments["fbf"].tip_state == TrackState.CONFIRMED


def test_the_boundary_prior_reaches_the_extractor_and_the_scene_says_so() -> None:
    p, clock = pipeline(), Clock(1.0)
    plain = p.process(make_frame(1.0, 1), clock)
    assert plain.quality.boundary_prior_points == 0
    assert plain.quality.boundary_prior_support == 0
    service = PerceptionService(ClockedCamera(clock), p, clock, mode="lockstep")
    assert isinstance(service, BoundaryPriorSink)
    service.set_boundary_prior(plain.boundary_points)
    advised = p.process(make_frame(1.0, 2), clock)
    assert advised.quality.boundary_prior_points == plain.boundary_points.shape[0]
    assert advised.quality.boundary_prior_support == advised.boundary_points.shape[0]
    assert np.array_equal(advised.boundary_points, plain.boundary_points)
    # Bad advice is refused at once, and the advice given before stays.
    with pytest.raises(ValueError, match="shape"):
        service.set_boundary_prior(np.zeros((3, 2)))
    kept = p.process(make_frame(1.0, 3), clock)
    assert kept.quality.boundary_prior_points == plain.boundary_points.shape[0]
    service.set_boundary_prior(None)
    cleared = p.process(make_frame(1.0, 4), clock)
    assert cleared.quality.boundary_prior_points == 0


def test_a_stale_frame_is_flagged() -> None:
    clock = Clock(5.0)
    scene = pipeline(max_frame_age=0.3).process(make_frame(4.5, 1), clock)
    assert scene.age(clock.now()) == pytest.approx(0.5)
    assert any(e.startswith("stale frame: captured 500 ms ago (> 300 ms)") for e in scene.errors)
    fresh = pipeline(max_frame_age=0.3).process(make_frame(4.9, 1), clock)
    assert not any("stale" in e for e in fresh.errors)


class Exploding:
    def segment(self, frame: StereoFrame) -> SegmentationResult:
        raise RuntimeError("model crashed")

    def detect(self, frame: StereoFrame) -> KeypointDetections:
        raise ValueError("bad heatmap")


def test_a_backend_exception_becomes_a_scene_error() -> None:
    clock = Clock(1.0)
    p = pipeline(segmentation=Exploding())
    scene = p.process(make_frame(1.0, 1), clock)
    assert "segmentation: RuntimeError: model crashed" in scene.errors
    assert "boundary: not computed, no gallbladder mask and no liver mask" in scene.errors
    assert not scene.masks
    assert not scene.has_boundary
    assert scene.surface_frame is None
    assert scene.cloud is not None  # the rest is still measured
    assert scene.instruments["fbf"].tip is not None
    assert p.exceptions == 1

    p = pipeline(keypoints=Exploding())
    scene = p.process(make_frame(1.0, 1), clock)
    assert "keypoints: ValueError: bad heatmap" in scene.errors
    assert scene.has_boundary
    assert scene.instruments["fbf"].tip is None


def test_failed_backends_give_errors_not_guesses() -> None:
    clock = Clock(0.0)
    frame = dataclasses.replace(make_frame(0.0, 1), depth=None, labels=None, keypoints=None)
    scene = pipeline().process(frame, clock)
    assert "cloud: frame has no rendered depth (cloud: depth)" in scene.errors
    assert "segmentation: frame has no ground-truth labels" in scene.errors
    assert "keypoints: frame has no ground-truth keypoints" in scene.errors
    assert scene.cloud is None
    assert not scene.masks
    assert not scene.has_boundary
    assert all(e.tip is None for e in scene.instruments.values())


# -------------------------------------------------------------------------- rectification


def test_rectification_moves_masks_and_keypoints_alike() -> None:
    """With a real rotation between the eyes, a keypoint and the mask pixel under it stay
    together on the rectified grid (identity is not assumed)."""
    rotation, _ = cv2.Rodrigues(np.array([0.0, 0.03, 0.01]))
    calibration = dataclasses.replace(CALIBRATION, R=rotation,
                                      D_left=np.array([-0.05, 0.01, 0.0, 0.0, 0.0]))
    rectifier = _LeftRectifier(calibration, rectification_maps(calibration))
    assert not rectifier.identity
    mask = np.zeros((HEIGHT, WIDTH), bool)
    uv = np.array([[420.0, 150.0], [150.0, 380.0], [np.nan, np.nan]])
    for u, v in uv[:2].astype(int):
        mask[v - 3:v + 4, u - 3:u + 4] = True
    moved_mask = rectifier.mask(mask)
    moved = rectifier.pixels(uv)
    assert np.isnan(moved[2]).all()
    for u, v in np.round(moved[:2]).astype(int):
        assert moved_mask[v, u]
    assert np.linalg.norm(moved[0] - uv[0]) > 2.0  # it did move
    assert _LeftRectifier(CALIBRATION, rectification_maps(CALIBRATION)).identity


# -------------------------------------------------------------------------- oracle keypoints


def test_oracle_keypoints_noise_is_seeded_per_frame() -> None:
    frame = make_frame(0.0, 7)
    exact = OracleKeypoints().detect(frame)
    np.testing.assert_array_equal(exact.points["fbf"], _keypoints(7)["fbf"])
    np.testing.assert_array_equal(exact.confidence["fbf"], np.ones(5))
    np.testing.assert_array_equal(exact.confidence["pch"], np.zeros(8))
    noisy = OracleKeypoints(OracleKeypointNoise(seed=3, pixel_std=1.0, drop_probability=0.4))
    a, b = noisy.detect(frame), noisy.detect(frame)
    np.testing.assert_array_equal(a.points["fbf"], b.points["fbf"])
    dropped = np.isnan(a.points["fbf"]).any(axis=1)
    assert np.all(a.confidence["fbf"][dropped] == 0.0)
    kept = ~dropped
    error = np.abs(a.points["fbf"][kept] - _keypoints(7)["fbf"][kept])
    assert 0.0 < error.max() < 5.0
    other = noisy.detect(make_frame(0.0, 8))
    assert not np.array_equal(other.points["fbf"] - [1.0, 0.0], a.points["fbf"],
                              equal_nan=True)
    gone = OracleKeypoints(OracleKeypointNoise(frame_drop_probability=1.0)).detect(frame)
    assert gone.error == "frame dropped (oracle noise)"
    assert not gone.points
    assert a.detected(Instrument.PCH) == 0


# -------------------------------------------------------------------------- lock step


def test_lockstep_processes_a_frame_only_when_one_is_due() -> None:
    clock = Clock(0.0)
    camera = ClockedCamera(clock)
    service = PerceptionService(camera, pipeline(), clock, period=0.1, mode="lockstep")
    assert isinstance(service, SceneSource)
    first = service.latest()
    assert first is not None
    assert first.sequence == 1
    clock.t = 0.05
    assert service.latest() is first  # not due: the same Scene
    clock.t = 0.1
    second = service.latest()
    assert second is not None
    assert second.sequence == 2
    assert second.stamp == 0.1
    clock.t = 0.35  # late: one frame, and the grid is kept (next due at 0.4)
    assert service.latest().sequence == 3  # type: ignore[union-attr]
    clock.t = 0.39
    assert service.latest().sequence == 3  # type: ignore[union-attr]
    clock.t = 0.4
    assert service.latest().sequence == 4  # type: ignore[union-attr]
    stats = service.stats
    assert stats.captures == 4
    assert stats.frames_processed == 4
    assert stats.frames_dropped == 0
    assert stats.latency_max == 0.0
    assert stats.processing_mean is not None


def _run(seed: int) -> list[Scene]:
    clock = Clock(0.0)
    noise = OracleNoise(seed=seed, boundary_jitter_px=2, confusion_probability=0.3)
    p = pipeline(segmentation=OracleSegmentation(noise),
                 keypoints=OracleKeypoints(OracleKeypointNoise(seed=seed, pixel_std=1.5,
                                                               drop_probability=0.2)))
    service = PerceptionService(ClockedCamera(clock), p, clock, period=0.1, mode="lockstep")
    scenes = []
    for k in range(8):
        clock.t = 0.1 * k
        scene = service.latest()
        assert scene is not None
        scenes.append(scene)
    return scenes


def _equal(x: np.ndarray | None, y: np.ndarray | None) -> bool:
    if x is None or y is None:
        return x is y
    return bool(np.array_equal(x, y, equal_nan=True))


def _same(a: Scene, b: Scene) -> bool:
    arrays = ("skeleton_points", "boundary_points", "grasp_point", "cloud")
    if any(not _equal(getattr(a, n), getattr(b, n)) for n in arrays):
        return False
    if a.masks.keys() != b.masks.keys() or any(
        not np.array_equal(a.masks[k], b.masks[k]) for k in a.masks
    ):
        return False
    for name in a.instruments:
        ta, tb = a.instruments[name], b.instruments[name]
        if ta.tip_state != tb.tip_state or not _equal(ta.tip, tb.tip):
            return False
    return (a.stamp, a.sequence, a.errors, a.boundary_deviation) == (
        b.stamp, b.sequence, b.errors, b.boundary_deviation)


def test_lockstep_is_deterministic() -> None:
    one, two, other = _run(4), _run(4), _run(5)
    assert all(_same(a, b) for a, b in zip(one, two, strict=True))
    assert not all(_same(a, b) for a, b in zip(one, other, strict=True))


# -------------------------------------------------------------------------- thread mode


class EventCamera:
    """A camera driven by the test: ``publish`` makes frames; ``capture`` waits for a new one.

    ``capture`` returns the newest frame (older unread ones are lost, as with a real camera
    whose driver keeps one buffer) and blocks until there is one newer than the last it gave.
    """

    calibration = CALIBRATION

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._newest: StereoFrame | None = None
        self._given = 0
        self.closed = False

    def publish(self, *sequences: int) -> None:
        with self._cond:  # several frames at once: the reader can only see the last
            for s in sequences:
                self._newest = make_frame(float(s) * 0.01, s)
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    def capture(self) -> StereoFrame:
        with self._cond:
            self._cond.wait_for(lambda: self.closed or (
                self._newest is not None and self._newest.sequence > self._given))
            if self.closed:
                raise ConnectionError("camera closed")
            assert self._newest is not None
            self._given = self._newest.sequence
            return self._newest


def test_thread_mode_counts_dropped_frames() -> None:
    camera = EventCamera()
    clock = Clock(0.0)
    service = PerceptionService(camera, pipeline(), clock, period=0.0, mode="thread")
    with service:
        assert service.running
        camera.publish(1)
        assert service.wait_for(1, timeout=30.0) is not None
        camera.publish(2, 3, 4)  # the service sees 4 only: 2 and 3 are dropped
        scene = service.wait_for(4, timeout=30.0)
        assert scene is not None
        assert scene.sequence == 4
        assert service.latest() is scene
        camera.publish(5)
        assert service.wait_for(5, timeout=30.0) is not None
        camera.close()  # unblock the thread's capture so stop() returns
    assert not service.running
    stats = service.stats
    assert stats.frames_processed == 3
    assert stats.frames_dropped == 2
    assert stats.capture_errors <= 1  # the close, if the thread got back to capture first


def test_a_camera_failure_is_a_scene_error_with_the_old_stamp() -> None:
    class Broken:
        calibration = CALIBRATION

        def __init__(self) -> None:
            self.calls = 0

        def capture(self) -> StereoFrame:
            self.calls += 1
            if self.calls > 1:
                raise OSError("usb unplugged")
            return make_frame(0.0, 1)

    clock = Clock(0.0)
    service = PerceptionService(Broken(), pipeline(), clock, period=0.1, mode="lockstep")
    assert service.latest() is not None
    clock.t = 0.1
    scene = service.latest()
    assert scene is not None
    assert scene.errors == ("camera: OSError: usb unplugged",)
    assert scene.stamp == 0.0
    assert scene.age(clock.now()) == pytest.approx(0.1)
    assert service.stats.capture_errors == 1


# -------------------------------------------------------------------------- config


def test_config_parses_units_and_names_unknown_backends() -> None:
    config = PerceptionConfig.model_validate(
        {"period": "50 ms", "max_frame_age": 0.2, "cloud": "depth",
         "segmentation": {"type": "oracle", "options": {"boundary_jitter_px": 2}},
         "anchor_offsets": {"pch": ["0 mm", "-2.6 mm", "-6 mm"]}}
    )
    assert config.period == pytest.approx(0.05)
    np.testing.assert_allclose(config.anchor_offset("pch"), [0.0, -0.0026, -0.006])
    np.testing.assert_allclose(config.anchor_offset("fbf"), [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="did you mean 'oracle'"):
        PerceptionConfig.model_validate({"segmentation": {"type": "oracel"}})
    with pytest.raises(ValueError, match="known: builtin, oracle, yolo-onnx"):
        KeypointConfig(type="yolo")
    with pytest.raises(ValueError, match="not a duration"):
        PerceptionConfig.model_validate({"period": "3 mm"})
    with pytest.raises(ValueError, match="boundary_jiter_px"):
        PerceptionConfig.model_validate(
            {"segmentation": {"options": {"boundary_jiter_px": 2}}})
    with pytest.raises(ValueError, match="Extra inputs"):
        PerceptionConfig.model_validate({"clouds": "depth"})
    built = PerceptionPipeline.from_config(config, CALIBRATION)
    assert isinstance(built.segmentation, OracleSegmentation)
    assert built.segmentation.noise.boundary_jitter_px == 2
    # the oracle path never imports a model framework (checked in a fresh interpreter, since
    # other tests in this process may have loaded torch for the learned backends)
    code = ("import sys\nfrom perception.service import PerceptionConfig\n"
            "config = PerceptionConfig()\n"
            "config.segmentation.build(); config.keypoints.build()\n"
            "print('torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    assert result.stdout.strip() == "False"


def test_keypoint_detections_validate_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        KeypointDetections({"fbf": np.zeros((4, 2))}, {}, 0.0, 0)
    d = KeypointDetections({"fbf": np.full((5, 2), np.nan)}, {"fbf": np.ones(5)}, 0.0, 0)
    np.testing.assert_array_equal(d.confidence["fbf"], np.zeros(5))  # NaN: not detected
    assert len(KEYPOINTS[Instrument.PCH]) == 8
