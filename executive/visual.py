"""Visual correction of kinematic bias (the paper's case for vision over raw kinematics).

An uncalibrated dVRK's forward kinematics are off by millimetres (2–5 mm, a few degrees). The
perception service tracks each instrument's anchor keypoint in the camera frame; comparing it
with where the kinematics put the same anchor gives the arm's bias, estimated online by
:class:`perception.tracking.KinematicBiasEstimator`. A skill that wants the *true* tool point at
a camera-frame target then commands the kinematic goal ``target - bias``.

Like with like: the tracked anchor (the PCH's ``CentralScrew``) is not the tool's control point
(the hook), so the kinematic anchor is ``measured_cp ∘ anchor_offset`` with the offset given in
the tool frame per tool in the run config. And then with then: the Scene describes the frame
captured at ``scene.stamp``, so the kinematic anchor is taken from a short history at that
stamp, not from the latest measurement (the arm moved in between).

Only the translation is corrected; the rotational part of the bias (≈ 2°) moves the tip by
≈ 0.35 mm at 10 mm lever arm and is left to the closed visual loop of the skills.

``enabled=False`` (``--no-visual-correction``) still estimates and logs the bias but corrects
nothing, which is the paper's ablation.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from executive.geometry import Pose
from executive.motion import ArmDriver
from perception.scene import Scene, TrackState
from perception.tracking import BiasEstimate, BiasParams, KinematicBiasEstimator

FloatArray = npt.NDArray[np.float64]

#: Offsets of each tool's tracked anchor keypoint from its control point, in the tool frame, as
#: the twin's instruments are built (docs/sim.md); a real tool's come from its calibration.
DEFAULT_ANCHOR_OFFSETS: dict[str, tuple[float, float, float]] = {
    "fbf": (0.0, 0.0, 0.0),  # anchor Center is the control point
    "pch": (0.0, -0.0026, -0.006),  # CentralScrew, behind and beside the hook
}


@dataclass(frozen=True)
class CorrectionState:
    bias: FloatArray | None
    converged: bool
    samples: int
    enabled: bool


class VisualCorrection:
    """One arm's bias estimate and the target correction it implies."""

    def __init__(
        self,
        driver: ArmDriver,
        instrument: str,
        anchor_offset: npt.ArrayLike = (0.0, 0.0, 0.0),
        *,
        enabled: bool = True,
        params: BiasParams | None = None,
        history: int = 64,
    ) -> None:
        self.driver = driver
        self.instrument = instrument
        self.anchor_offset = np.asarray(anchor_offset, dtype=np.float64)
        self.enabled = enabled
        self.estimator = KinematicBiasEstimator(params)
        self._stamps: deque[float] = deque(maxlen=history)
        self._anchors: deque[FloatArray] = deque(maxlen=history)
        self._last_scene_stamp: float | None = None

    def kinematic_anchor(self, pose: Pose) -> FloatArray:
        return pose.apply(self.anchor_offset)

    def record_kinematics(self) -> None:
        """Remember where the kinematics put the anchor now (called every tick)."""
        measured = self.driver.measured_cp_camera()
        if self._stamps and measured.stamp <= self._stamps[-1]:
            return
        self._stamps.append(measured.stamp)
        self._anchors.append(self.kinematic_anchor(measured.value))

    def update(self, scene: Scene | None) -> BiasEstimate:
        """Fold in a new Scene's tracked anchor (each Scene once)."""
        self.record_kinematics()
        if scene is None or scene.stamp == self._last_scene_stamp:
            return self.estimator.estimate
        self._last_scene_stamp = scene.stamp
        estimate = scene.instruments.get(self.instrument)
        kinematic = self._anchor_at(scene.stamp)
        if estimate is None or estimate.tip is None or kinematic is None:
            return self.estimator.estimate
        return self.estimator.update(estimate.tip, kinematic, estimate.tip_state)

    def _anchor_at(self, stamp: float) -> FloatArray | None:
        """The kinematic anchor at ``stamp``, linearly interpolated in the history."""
        if not self._stamps:
            return None
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp)
        if i == 0:
            return self._anchors[0] if abs(stamps[0] - stamp) < 0.2 else None
        if i >= len(stamps):
            return self._anchors[-1] if stamp - stamps[-1] < 0.2 else None
        t0, t1 = stamps[i - 1], stamps[i]
        w = (stamp - t0) / (t1 - t0) if t1 > t0 else 0.0
        out: FloatArray = (1.0 - w) * self._anchors[i - 1] + w * self._anchors[i]
        return out

    @property
    def state(self) -> CorrectionState:
        estimate = self.estimator.estimate
        return CorrectionState(estimate.bias, estimate.converged, estimate.samples, self.enabled)

    def _bias(self) -> FloatArray:
        estimate = self.estimator.estimate
        if not self.enabled or estimate.bias is None or not estimate.converged:
            return np.zeros(3)
        return np.asarray(estimate.bias, dtype=np.float64)

    def true_tip(self) -> Pose:
        """Best estimate of the tool's true pose in the camera frame (kinematics + bias)."""
        measured = self.driver.measured_cp_camera().value
        return measured.with_position(measured.position + self._bias())

    def command_for(self, target: Pose) -> Pose:
        """The kinematic goal that brings the true tool point to ``target``."""
        return target.with_position(target.position - self._bias())

    def tracked(self, scene: Scene | None) -> FloatArray | None:
        """The Scene's tracked anchor, if it is a measurement (not a coast)."""
        if scene is None:
            return None
        estimate = scene.instruments.get(self.instrument)
        if estimate is None or estimate.tip is None or estimate.tip_state is not (
            TrackState.CONFIRMED
        ):
            return None
        return np.asarray(estimate.tip, dtype=np.float64)
