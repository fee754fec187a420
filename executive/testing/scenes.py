"""Scripted perception and a playback camera, for testing skills without a pipeline.

* :func:`make_scene` builds a plausible :class:`~perception.scene.Scene`: an ordered
  gallbladder/liver boundary (straight or curved) in the camera frame, a skeleton beside it, the
  PCA surface frame, the deviation, a grasp point and optional instrument tips — everything a
  guard or a skill reads, computed from the points so the numbers are consistent.
* :func:`stale_scene`, :func:`empty_scene` and :func:`nan_cloud_scene` make the three bad
  scenes guards must catch.
* :class:`ScriptedPerception` is a :class:`~perception.scene.SceneSource` that serves a script
  (a list of Scenes, each offered from its ``completed`` time, or a function of time) and can be
  told on demand to go stale, serve an empty scene or a NaN cloud.
* :class:`FakeCamera` is a :class:`~perception.scene.StereoCamera` that plays back frames.

All of it reads the injected clock; nothing sleeps.
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
from collections.abc import Callable, Mapping, Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt

from executive.clock import Clock
from perception.scene import (
    TIP_ANCHOR,
    Instrument,
    InstrumentEstimate,
    KeypointTrack,
    Scene,
    SceneQuality,
    StereoCalibration,
    StereoFrame,
    SurfaceFrame,
    TrackState,
    as_boundary_prior,
)

FloatArray = npt.NDArray[np.float64]

#: Skeleton-to-boundary distance of :func:`make_scene`, metres.
SKELETON_OFFSET = 0.01


def make_scene(
    t: float,
    *,
    shape: Literal["straight", "curved"] = "straight",
    n_points: int = 20,
    length: float = 0.03,
    centre: npt.ArrayLike = (0.0, 0.0, 0.1),
    sagitta: float = 0.004,
    latency: float = 0.03,
    sequence: int = 0,
    tips: Mapping[str, npt.ArrayLike] | None = None,
    cloud_shape: tuple[int, int] | None = None,
) -> Scene:
    """A consistent Scene with a boundary along the camera x axis at ``centre``.

    Args:
        t: capture stamp; the Scene completes at ``t + latency``.
        shape: ``straight`` (deviation 0) or ``curved`` (a parabola bowing ``sagitta`` metres
            toward -y, the gallbladder side, at its middle).
        n_points: boundary points, ordered along +x.
        length: boundary length along x, metres.
        centre: boundary centre in the camera frame (z is the depth).
        tips: tracked tips by instrument value (``"pch"``, ``"fbf"``), camera frame.
        cloud_shape: (H, W) to include an organised cloud (a plane at the boundary's depth).
    """
    if n_points < 2:
        raise ValueError("a boundary needs at least 2 points")
    c = np.asarray(centre, dtype=np.float64)
    u = np.linspace(-0.5, 0.5, n_points)
    bow = sagitta * (1.0 - (2.0 * u) ** 2) if shape == "curved" else np.zeros_like(u)
    boundary = np.column_stack([c[0] + u * length, c[1] - bow, np.full_like(u, c[2])])
    skeleton = boundary - np.array([0.0, SKELETON_OFFSET, 0.0])
    deviation, deviation_max, axis = _line_deviation(boundary)
    secondary = boundary.mean(axis=0) - skeleton.mean(axis=0)
    secondary -= axis * float(secondary @ axis)
    secondary /= np.linalg.norm(secondary)
    normal = np.array([0.0, 0.0, -1.0])  # toward the camera (optical z points away from it)
    normal -= axis * float(normal @ axis) + secondary * float(normal @ secondary)
    normal /= np.linalg.norm(normal)
    primary = np.cross(secondary, normal)  # so that (primary, secondary, normal) is right-handed
    frame = SurfaceFrame(origin=boundary.mean(axis=0), axes=np.column_stack([primary, secondary,
                                                                             normal]))
    grasp = 0.5 * (skeleton.mean(axis=0) + boundary.mean(axis=0))
    cloud = None
    if cloud_shape is not None:
        h, w = cloud_shape
        xs, ys = np.meshgrid(np.linspace(-0.03, 0.03, w), np.linspace(-0.02, 0.02, h))
        cloud = np.stack([c[0] + xs, c[1] + ys, np.full_like(xs, c[2])], axis=-1)
    instruments = {
        key: _tip_estimate(Instrument(key), np.asarray(tip, dtype=np.float64))
        for key, tip in (tips or {}).items()
    }
    return Scene(
        stamp=t,
        completed=t + latency,
        sequence=sequence,
        cloud=cloud,
        skeleton_points=skeleton,
        boundary_points=boundary,
        surface_frame=frame,
        boundary_deviation=deviation,
        boundary_deviation_max=deviation_max,
        grasp_point=grasp,
        instruments=instruments,
        quality=SceneQuality(
            boundary_points=n_points,
            skeleton_points=n_points,
            cloud_valid_fraction=1.0 if cloud is not None else 0.0,
        ),
    )


def _line_deviation(points: FloatArray) -> tuple[float, float, FloatArray]:
    """Mean and max distance of ``points`` from their PCA line, and the line's direction."""
    centred = points - points.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axis = vt[0] / np.linalg.norm(vt[0])
    if axis[0] < 0:
        axis = -axis  # the boundary is ordered along +x; keep the axis the same way round
    residual = centred - np.outer(centred @ axis, axis)
    distances = np.linalg.norm(residual, axis=1)
    return float(distances.mean()), float(distances.max()), axis


def _tip_estimate(instrument: Instrument, tip: FloatArray) -> InstrumentEstimate:
    anchor = TIP_ANCHOR[instrument]
    track = KeypointTrack(
        name=anchor,
        position=tip,
        velocity=np.zeros(3),
        covariance=np.eye(3) * 1e-8,
        state=TrackState.CONFIRMED,
    )
    return InstrumentEstimate(instrument, {anchor: track}, tip, TrackState.CONFIRMED)


def stale_scene(scene: Scene, age: float, now: float) -> Scene:
    """``scene`` as if its frame had been captured ``age`` seconds before ``now``."""
    latency = scene.completed - scene.stamp
    return dataclasses.replace(scene, stamp=now - age, completed=now - age + latency)


def empty_scene(now: float, *errors: str) -> Scene:
    """A Scene that measured nothing (errors default to one saying so)."""
    return Scene.empty(now, now, *(errors or ("scripted: nothing measured",)))


def nan_cloud_scene(scene: Scene, *, nan_points: bool = True) -> Scene:
    """``scene`` with an all-NaN cloud and, unless ``nan_points=False``, NaN skeleton and
    boundary points — a pipeline fault that did *not* say so in ``errors``, which is exactly
    what a guard has to catch on its own."""
    shape = scene.cloud.shape if scene.cloud is not None else (48, 64, 3)
    changes: dict[str, object] = {
        "cloud": np.full(shape, np.nan),
        "quality": dataclasses.replace(scene.quality, cloud_valid_fraction=0.0),
    }
    if nan_points:
        changes["boundary_points"] = np.full_like(scene.boundary_points, np.nan)
        changes["skeleton_points"] = np.full_like(scene.skeleton_points, np.nan)
        changes["grasp_point"] = None if scene.grasp_point is None else np.full(3, np.nan)
    return dataclasses.replace(scene, **changes)  # type: ignore[arg-type]


class ScriptedPerception:
    """A :class:`~perception.scene.SceneSource` playing a script on the injected clock.

    Args:
        clock: decides which scripted Scene is the latest.
        script: a sequence of Scenes (each offered once ``clock.now() >= scene.completed``;
            the newest such one is the latest), or a function ``(t) -> Scene | None``.

    An injected Scene (:meth:`push`, :meth:`serve_empty`, :meth:`serve_nan_cloud`,
    :meth:`go_stale`) overrides the script until :meth:`resume`.

    It takes the executive's advice on where the boundary is attached
    (:class:`~perception.scene.BoundaryPriorSink`) and records it in :attr:`boundary_priors`,
    so a test can check what a skill told perception; the script is not changed by it.
    """

    def __init__(
        self,
        clock: Clock,
        script: Sequence[Scene] | Callable[[float], Scene | None] = (),
    ) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._function: Callable[[float], Scene | None] | None = None
        self._scenes: list[Scene] = []
        if callable(script):
            self._function = script
        else:
            self._scenes = sorted(script, key=lambda s: s.completed)
        self._override: Scene | None = None
        #: How many times :meth:`latest` was called.
        self.calls = 0
        #: Every boundary prior set, as (clock time, (K, 3) points), oldest first.
        self.boundary_priors: list[tuple[float, FloatArray]] = []

    def latest(self) -> Scene | None:
        with self._lock:
            self.calls += 1
            if self._override is not None:
                return self._override
            return self._scripted(self._clock.now())

    def set_boundary_prior(self, points: npt.ArrayLike | None) -> None:
        """Record the advice (:class:`~perception.scene.BoundaryPriorSink`)."""
        prior = as_boundary_prior(points)
        with self._lock:
            self.boundary_priors.append((self._clock.now(), prior))

    def push(self, scene: Scene) -> None:
        """Serve ``scene`` from now on (until another injection or :meth:`resume`)."""
        with self._lock:
            self._override = scene

    def go_stale(self) -> Scene | None:
        """Freeze on the current Scene: it keeps being served while the clock moves on."""
        with self._lock:
            current = self._override or self._scripted(self._clock.now())
            self._override = current
            return current

    def serve_empty(self, *errors: str) -> Scene:
        scene = empty_scene(self._clock.now(), *errors)
        self.push(scene)
        return scene

    def serve_nan_cloud(self, *, nan_points: bool = True) -> Scene:
        """Serve the current Scene (or a fresh :func:`make_scene`) with a NaN cloud, now."""
        now = self._clock.now()
        with self._lock:
            base = self._override or self._scripted(now) or make_scene(now, latency=0.0)
        scene = nan_cloud_scene(dataclasses.replace(base, stamp=now, completed=now),
                                nan_points=nan_points)
        self.push(scene)
        return scene

    def resume(self) -> None:
        """Back to the script."""
        with self._lock:
            self._override = None

    def _scripted(self, now: float) -> Scene | None:
        if self._function is not None:
            return self._function(now)
        latest: Scene | None = None
        for scene in self._scenes:
            if scene.completed > now:
                break
            latest = scene
        return latest


def default_calibration(width: int = 64, height: int = 48) -> StereoCalibration:
    """A dVRK-like rectified stereo pair: 5 mm baseline, no distortion."""
    f = 1.2 * width
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    return StereoCalibration(
        image_size=(width, height),
        K_left=K,
        D_left=np.zeros(5),
        K_right=K.copy(),
        D_right=np.zeros(5),
        R=np.eye(3),
        T=np.array([-0.005, 0.0, 0.0]),
    )


class FakeCamera:
    """A :class:`~perception.scene.StereoCamera` playing back frames, stamped by the clock.

    Each :meth:`capture` returns the next frame with ``stamp = clock.now()`` and a sequence
    number that increases by one per capture. At the end it loops (``loop=True``) or, with
    ``loop=False``, keeps returning the last frame *as it was* (same stamp and sequence): a
    frozen camera, for freshness tests.

    Args:
        clock: stamps.
        frames: frames to play; by default a single mid-grey frame of the calibration's size.
        calibration: by default :func:`default_calibration`.
    """

    def __init__(
        self,
        clock: Clock,
        frames: Sequence[StereoFrame] | None = None,
        calibration: StereoCalibration | None = None,
        *,
        loop: bool = True,
    ) -> None:
        self._clock = clock
        self._calibration = calibration if calibration is not None else default_calibration()
        if frames is None:
            width, height = self._calibration.image_size
            grey = np.full((height, width, 3), 128, dtype=np.uint8)
            frames = [StereoFrame(grey, grey, stamp=0.0, sequence=0)]
        if not frames:
            raise ValueError("FakeCamera needs at least one frame")
        self._frames = list(frames)
        self._loop = loop
        self._lock = threading.Lock()
        self._order = itertools.cycle(self._frames) if loop else iter(self._frames)
        self._sequence = 0
        self._last: StereoFrame | None = None
        #: How many frames were captured.
        self.captures = 0

    @property
    def calibration(self) -> StereoCalibration:
        return self._calibration

    def capture(self) -> StereoFrame:
        with self._lock:
            self.captures += 1
            source = next(self._order, None)
            if source is None:
                assert self._last is not None  # at least one frame was played before
                return self._last
            frame = dataclasses.replace(source, stamp=self._clock.now(), sequence=self._sequence)
            self._sequence += 1
            self._last = frame
            return frame
