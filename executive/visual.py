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
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from executive.geometry import Pose
from executive.motion import ArmDriver
from perception.scene import TIP_ANCHOR, Instrument, Scene, TrackState
from perception.tracking import BiasEstimate, BiasParams, KinematicBiasEstimator

FloatArray = npt.NDArray[np.float64]

#: Every keypoint that is rigid in the tool frame, per tool, as the twin builds them
#: (``sim/instruments.py``; a test keeps the two equal). The FBF's tips ride on the jaws and are
#: left out. When the anchor is hidden (the PCH's ``CentralScrew`` faces away from the camera
#: once the hook stands orthogonal to the surface) the tool counts as seen through whichever of
#: these vision confirms, and the bias is measured through them (see ``consensus_residual``)
#: except those of :data:`DEFAULT_TRACK_ONLY`.
DEFAULT_KEYPOINT_OFFSETS: dict[str, dict[str, tuple[float, float, float]]] = {
    "fbf": {
        "Head": (0.0, 0.0, -0.012),
        "Edge": (0.0, 0.0026, -0.006),
        "Center": (0.0, 0.0, 0.0),
    },
    "pch": {
        "LeftScrewBottom": (-0.0016, -0.0026, -0.0085),
        "LeftScrewTop": (-0.0016, -0.0026, -0.0045),
        "CentralScrew": (0.0, -0.0026, -0.006),
        "StartHook": (0.0, 0.0, -0.0035),
        "CentralHook": (0.0, 0.0, 0.0),
        "TipHook": (0.0, 0.002, 0.0008),
        "RightScrewTop": (0.0016, -0.0026, -0.0045),
        "RightScrewBottom": (0.0016, -0.0026, -0.0085),
    },
}

#: Keypoints that show the tool is seen but do not measure its bias, because vision does not
#: measure them where they are: the twin's ``StartHook`` (3.5 mm behind the bend) lies inside
#: the clevis' rounded end, so the cloud under it is the clevis surface, 2.6-2.9 mm nearer the
#: camera (seed 12: with the CentralScrew hidden it and CentralHook were the only samples, and
#: their mean put the hook 1.7 mm deeper than believed, in the tissue). Left out of the table
#: altogether, the hook counted as lost in every pose where only it was seen.
DEFAULT_TRACK_ONLY: dict[str, frozenset[str]] = {"pch": frozenset({"StartHook"})}

#: Offsets of each tool's tracked anchor keypoint from its control point, in the tool frame, as
#: the twin's instruments are built (docs/sim.md); a real tool's come from its calibration.
#: FBF Center is the control point; the PCH's CentralScrew sits behind and beside the hook.
DEFAULT_ANCHOR_OFFSETS: dict[str, tuple[float, float, float]] = {
    tool: DEFAULT_KEYPOINT_OFFSETS[tool][TIP_ANCHOR[Instrument(tool)]] for tool in ("fbf", "pch")
}

#: How far one keypoint's bias sample may lie from the samples' median (metres). A keypoint
#: lifted onto another part of its own tool reads millimetres nearer the camera (twin: the PCH's
#: bottom screws on the shaft's rim, 1.8-2.8 mm; StartHook on the clevis, 2.6-2.9 mm): one bad
#: sample among agreeing ones. The kinematic orientation's ≈ 2° error moves these keypoints by
#: ≈ 0.35 mm over their lever arms; 1 mm leaves room for that and for lifting noise.
DEFAULT_MAX_SPREAD = 0.001

#: How near the converged bias a sample must lie to settle a disagreement between keypoints
#: (metres): the bias drifts by far less between Scenes, and a misread keypoint is millimetres
#: off (builtin seed 71: a LeftScrew lifted 7 mm off, beside a TipHook within 0.4 mm).
DEFAULT_PRIOR_GATE = 0.002


#: How far a lone keypoint's bias sample may lie from the sample of a confirmed track-only
#: keypoint (metres). A track-only keypoint is measured off its site (the twin's StartHook on
#: the clevis, 2.6-2.9 mm nearer the camera), so it cannot measure the bias, but it still
#: *witnesses* where the tool is: a lone sample further than its known error plus
#: ``max_spread`` from it is a misread, not the tool (builtin seed 30: a RightScrewTop lifted
#: 7.5 mm behind the tool, beside a StartHook where the kinematics put it).
DEFAULT_WITNESS_GATE = 0.004


def consensus_residual(samples: list[FloatArray], max_spread: float) -> FloatArray | None:
    """The mean of the bias samples within ``max_spread`` of their (per-axis) median.

    One sample is taken as it is; two that disagree by more than twice ``max_spread`` leave no
    consensus, and the Scene gives no measurement (``None``) rather than a guess between them.
    """
    if not samples:
        return None
    stacked = np.asarray(samples, dtype=np.float64).reshape(-1, 3)
    median = np.median(stacked, axis=0)
    keep = np.linalg.norm(stacked - median, axis=1) <= max_spread
    if not keep.any():
        return None
    out: FloatArray = stacked[keep].mean(axis=0)
    return out


#: Best first: the state that describes an instrument seen through several keypoints.
_STATE_RANK = {TrackState.CONFIRMED: 0, TrackState.COASTING: 1, TrackState.TENTATIVE: 2,
               TrackState.LOST: 3}


@dataclass(frozen=True)
class CorrectionState:
    bias: FloatArray | None
    converged: bool
    samples: int
    enabled: bool


def _anchor_name(instrument: str) -> str | None:
    try:
        return TIP_ANCHOR[Instrument(instrument)]
    except ValueError:  # an instrument perception does not know: only its anchor offset
        return None


class VisualCorrection:
    """One arm's bias estimate and the target correction it implies.

    Args:
        driver: the arm.
        instrument: perception's name for the arm's instrument.
        anchor_offset: the tracked anchor keypoint in the tool frame.
        keypoint_offsets: more keypoints rigid in the tool frame (name → offset). Every
            confirmed keypoint, the anchor and these, gives a sample of the same bias,
            ``tracked_k - measured_cp ∘ offset_k``; samples further than ``max_spread`` from
            their median are dropped and the mean of the rest is folded in (see
            :func:`consensus_residual`).
        max_spread: how far a keypoint's sample may lie from the samples' median, metres.
        track_only: keypoints of ``keypoint_offsets`` that count for :meth:`track_state` but
            give no bias sample.
        prior_gate: when the keypoints disagree (no consensus) and the bias has converged, the
            samples within this distance of it decide, metres.
        witness_gate: a lone sample further than this from a confirmed track-only keypoint's
            sample is not believed (it becomes suspect), metres.
        bias_frame: the frame the bias is constant in. ``camera`` (the default): a translation
            of the camera frame, as a registration error is. ``tool``: a translation of the
            tool frame, which turns with the tool, as the twin's bias does (the tool truly is
            at ``measured_cp ∘ bias``, ``sim/psm.py``) and as an error rigid in the
            instrument does (tool length, adapter, wrist offsets). Each Scene's samples are
            taken into the tool frame of the kinematics at the Scene's stamp, and the bias is
            turned back with the tool's kinematic rotation where it is applied. Builtin seed
            109 (tenth session): `align` turned the hook, its camera-frame bias went from
            (-0.8, -2.8, -0.7) to (1.0, 2.8, -0.5) mm, and with no measurement for 16 s the
            believed tip stayed 3.7 mm off (``scripts/bias_truth.py``).

    A keypoint whose sample lay further than ``max_spread`` from a Scene's consensus is
    *suspect*: it gives no sample until a consensus finds it agreeing again or its track is
    lost or new, or until, with a converged bias, it is read within ``prior_gate`` of where
    that bias puts its site. Without that memory a keypoint outvoted while others were seen is
    believed
    as soon as it is the only one: builtin seed 71 lifted a PCH screw 7 mm off for two
    seconds, outvoted beside the TipHook, and when the TipHook coasted the screw alone put the
    hook 8.4 mm from its kinematics and the vision/kinematics monitor faulted the run. A true
    shift of the kinematics moves every keypoint alike, so they agree and are measured.

    A track-only keypoint gives no sample but *witnesses* a lone one: when a single keypoint
    is left to measure and it lies more than ``witness_gate`` from a confirmed track-only
    keypoint, it is suspect and the Scene measures nothing (builtin seed 30: a RightScrewTop
    lifted 7.5 mm behind the tool was confirmed as a new track beside the StartHook, the only
    other keypoint seen, and alone put the hook 9.3 mm from its kinematics: the monitor
    faulted the run mid-round). A true shift moves the witness alike, and is measured.

    A new track (started, restarted after it was lost, or confirmed again after it coasted) is
    on *probation* until another keypoint or a witness agrees with it, or, with a converged
    bias, it reads within ``prior_gate`` of where that bias puts its site. On probation it
    still counts for :meth:`track_state` and joins every consensus, but alone it measures
    nothing: builtin seeds 108, 109 and 112 each faulted when a track restarted on a misread
    keypoint (the FBF's Center 6.9 and 34 mm off on the tissue between the jaws, a PCH screw
    7.2 mm off) was confirmed the moment the good keypoint was lost and was the only sample.
    The price: a true shift seen by one new keypoint alone is not measured until a second
    keypoint sees the tool (several new tracks that agree are measured at once); before the
    bias has converged nothing is on probation.
    """

    def __init__(
        self,
        driver: ArmDriver,
        instrument: str,
        anchor_offset: npt.ArrayLike = (0.0, 0.0, 0.0),
        *,
        keypoint_offsets: Mapping[str, npt.ArrayLike] | None = None,
        enabled: bool = True,
        params: BiasParams | None = None,
        history: int = 64,
        max_spread: float = DEFAULT_MAX_SPREAD,
        track_only: Collection[str] = (),
        prior_gate: float = DEFAULT_PRIOR_GATE,
        witness_gate: float = DEFAULT_WITNESS_GATE,
        bias_frame: Literal["camera", "tool"] = "camera",
    ) -> None:
        self.driver = driver
        self.instrument = instrument
        self.anchor_offset = np.asarray(anchor_offset, dtype=np.float64)
        self.anchor = _anchor_name(instrument)
        self.keypoint_offsets = {
            name: np.asarray(offset, dtype=np.float64)
            for name, offset in (keypoint_offsets or {}).items()
            if name != self.anchor
        }
        self.enabled = enabled
        self.max_spread = float(max_spread)
        self.track_only = frozenset(track_only)
        self.prior_gate = float(prior_gate)
        self.witness_gate = float(witness_gate)
        if bias_frame not in ("camera", "tool"):
            raise ValueError(f"bias_frame must be 'camera' or 'tool', not {bias_frame!r}")
        self.bias_frame = bias_frame
        #: keypoints last seen disagreeing with a consensus (see the class docstring)
        self.suspect: set[str] = set()
        #: keypoints whose track is new (started, restarted, or confirmed again after it
        #: coasted) and has not yet agreed with another keypoint, a witness or the converged
        #: bias: on probation (see the class docstring)
        self.probation: set[str] = set()
        self.estimator = KinematicBiasEstimator(params)
        self._stamps: deque[float] = deque(maxlen=history)
        self._poses: deque[Pose] = deque(maxlen=history)
        self._last_scene_stamp: float | None = None
        #: the residual of the Scene last folded in (None: it measured nothing), which
        #: :meth:`tracked` reads: the suspect and probation sets change only once per Scene
        self._scene_residual: FloatArray | None = None
        #: The newest measured vision/kinematics residual (tracked − kinematic), camera frame,
        #: and the Scene stamp it belongs to; what a consistency monitor (DESIGN §8.11) reads.
        self.last_residual: FloatArray | None = None
        self.last_residual_stamp: float | None = None

    def kinematic_anchor(self, pose: Pose) -> FloatArray:
        return pose.apply(self.anchor_offset)

    def record_kinematics(self) -> None:
        """Remember where the kinematics put the tool now (called every tick)."""
        measured = self.driver.measured_cp_camera()
        if self._stamps and measured.stamp <= self._stamps[-1]:
            return
        self._stamps.append(measured.stamp)
        self._poses.append(measured.value)

    def update(self, scene: Scene | None) -> BiasEstimate:
        """Fold in a new Scene's measured residual (each Scene once)."""
        self.record_kinematics()
        if scene is None or scene.stamp == self._last_scene_stamp:
            return self.estimator.estimate
        self._last_scene_stamp = scene.stamp
        residual = self._residual(scene)
        self._scene_residual = residual
        if residual is None:
            return self.estimator.estimate
        # The monitor reads the residual in the camera frame whatever frame the bias is in.
        self.last_residual = self._to_camera(residual, self._rotation_at(scene.stamp))
        self.last_residual_stamp = scene.stamp
        return self.estimator.update(residual, np.zeros(3), TrackState.CONFIRMED)

    def _rotation_at(self, stamp: float) -> FloatArray:
        """The kinematic rotation of the tool at ``stamp`` (the nearest in the history),
        camera frame; the identity when the bias is a camera-frame translation."""
        if self.bias_frame == "camera" or not self._stamps:
            return np.eye(3)
        stamps = list(self._stamps)
        i = min(bisect.bisect_left(stamps, stamp), len(stamps) - 1)
        if i > 0 and stamp - stamps[i - 1] < stamps[i] - stamp:
            i -= 1
        return np.asarray(self._poses[i].rotation, dtype=np.float64)

    def _to_camera(self, bias: FloatArray, rotation: FloatArray) -> FloatArray:
        """A vector of the bias frame in the camera frame, for the tool turned by
        ``rotation``."""
        if self.bias_frame == "camera":
            return bias
        out: FloatArray = rotation @ bias
        return out

    def _residual(self, scene: Scene) -> FloatArray | None:
        """``tracked - kinematic`` for this Scene: the consensus of the confirmed keypoints."""
        estimate = scene.instruments.get(self.instrument)
        if estimate is None:
            return None
        anchor = self.anchor or "anchor"
        states = {name: track.state for name, track in estimate.tracks.items()}
        states.setdefault(anchor, estimate.tip_state if estimate.tip is not None
                          else TrackState.LOST)
        for name in (*self.keypoint_offsets, anchor):
            state = states.get(name, TrackState.LOST)
            if state in (TrackState.LOST, TrackState.TENTATIVE):
                self.suspect.discard(name)  # a new track: a new measurement, on probation
            if state is not TrackState.CONFIRMED:
                # A coasting track that is confirmed again took its measurement by a
                # prediction that drifted while it coasted: builtin seed 109 (tenth session),
                # the FBF's Center coasted 7.5 mm off and was confirmed again on a misread
                # 6.9 mm off, the only sample; the monitor faulted at 9.9 mm.
                self.probation.add(name)
        samples: dict[str, FloatArray] = {}
        witnesses: list[FloatArray] = []
        if estimate.tip is not None and estimate.tip_state is TrackState.CONFIRMED:
            kinematic = self._point_at(scene.stamp, self.anchor_offset)
            if kinematic is not None and np.all(np.isfinite(estimate.tip)):
                samples[anchor] = np.asarray(estimate.tip, dtype=np.float64) - kinematic
        for name, offset in self.keypoint_offsets.items():
            track = estimate.tracks.get(name)
            if track is None or track.state is not TrackState.CONFIRMED:
                continue
            kinematic = self._point_at(scene.stamp, offset)
            if kinematic is not None and np.all(np.isfinite(track.position)):
                sample = np.asarray(track.position, dtype=np.float64) - kinematic
                if name in self.track_only:
                    witnesses.append(sample)
                else:
                    samples[name] = sample
        if self.bias_frame == "tool":
            into_tool = self._rotation_at(scene.stamp).T
            samples = {name: into_tool @ sample for name, sample in samples.items()}
            witnesses = [into_tool @ sample for sample in witnesses]
        prior = self.estimator.estimate
        if prior.converged and prior.bias is not None:
            # A suspect read where the converged bias puts its site is read right again: builtin
            # seed 109 (2026-12-22) had three screws, outvoted for a moment while `align` turned
            # the hook, stay suspect while read within a millimetre of their sites, and a
            # TipHook lifted 7 mm off on the tissue behind the hook's thin tip was the lone
            # trusted sample: the vision/kinematics monitor faulted the run at 8.9 mm before its
            # first round. A true shift of the kinematics moves every keypoint off the old bias
            # alike, so this re-admits none of them then.
            for name, sample in samples.items():
                if np.linalg.norm(sample - prior.bias) <= self.prior_gate:
                    self.suspect.discard(name)
                    self.probation.discard(name)
        lone = [name for name in samples if name not in self.suspect]
        if len(lone) == 1 and any(np.linalg.norm(samples[lone[0]] - witness) > self.witness_gate
                                  for witness in witnesses):
            self.suspect.add(lone[0])
            return None
        if len(lone) == 1 and witnesses:
            self.probation.discard(lone[0])  # a witness agrees with it (within its gate)
        if (len(lone) == 1 and lone[0] in self.probation and prior.converged
                and prior.bias is not None):
            # A new track alone, off the converged bias (it would have left probation above):
            # builtin seeds 108, 109 and 112 (2026-12-23) each faulted on a track restarted on
            # a misread keypoint — the FBF's Center 6.9 and 34 mm off on the tissue between the
            # jaws, a PCH LeftScrewTop 7.2 mm off — confirmed the moment the good keypoint was
            # lost, and believed as the only sample. It measures once another keypoint agrees
            # with it (a true shift moves every keypoint alike) or it reads where the bias puts
            # its site.
            return None
        trusted = [sample for name, sample in samples.items() if name not in self.suspect]
        residual = consensus_residual(trusted, self.max_spread)
        if residual is None and len(trusted) >= 2 and prior.converged and prior.bias is not None:
            near = [sample for sample in trusted
                    if np.linalg.norm(sample - prior.bias) <= self.prior_gate]
            residual = consensus_residual(near, self.max_spread)
        if residual is not None and len(samples) >= 2:
            for name, sample in samples.items():
                if np.linalg.norm(sample - residual) > self.max_spread:
                    self.suspect.add(name)
                else:
                    self.suspect.discard(name)
                    self.probation.discard(name)
        return residual

    def _point_at(self, stamp: float, offset: FloatArray) -> FloatArray | None:
        """Where the kinematics put the tool-frame point ``offset`` at ``stamp`` (linearly
        interpolated in the history)."""
        if not self._stamps:
            return None
        stamps = list(self._stamps)
        i = bisect.bisect_left(stamps, stamp)
        if i == 0:
            return self._poses[0].apply(offset) if abs(stamps[0] - stamp) < 0.2 else None
        if i >= len(stamps):
            return self._poses[-1].apply(offset) if stamp - stamps[-1] < 0.2 else None
        t0, t1 = stamps[i - 1], stamps[i]
        w = (stamp - t0) / (t1 - t0) if t1 > t0 else 0.0
        out: FloatArray = ((1.0 - w) * self._poses[i - 1].apply(offset)
                           + w * self._poses[i].apply(offset))
        return out

    @property
    def state(self) -> CorrectionState:
        estimate = self.estimator.estimate
        return CorrectionState(estimate.bias, estimate.converged, estimate.samples, self.enabled)

    def track_state(self, scene: Scene | None) -> TrackState:
        """How well vision sees the tool in ``scene``: the anchor's track state while it has
        one; otherwise the best state among the other keypoints of :attr:`keypoint_offsets`."""
        if scene is None:
            return TrackState.LOST
        estimate = scene.instruments.get(self.instrument)
        if estimate is None:
            return TrackState.LOST
        if estimate.tip is not None and estimate.tip_state is not TrackState.LOST:
            return estimate.tip_state
        states = [track.state for name, track in estimate.tracks.items()
                  if name in self.keypoint_offsets]
        return min(states, key=_STATE_RANK.__getitem__, default=TrackState.LOST)

    def _bias(self, rotation: npt.ArrayLike) -> FloatArray:
        """The converged bias in the camera frame, for the tool turned by ``rotation`` (unused
        for a camera-frame bias)."""
        estimate = self.estimator.estimate
        if not self.enabled or estimate.bias is None or not estimate.converged:
            return np.zeros(3)
        return self._to_camera(np.asarray(estimate.bias, dtype=np.float64),
                               np.asarray(rotation, dtype=np.float64))

    def true_tip(self) -> Pose:
        """Best estimate of the tool's true pose in the camera frame (kinematics + bias)."""
        measured = self.driver.measured_cp_camera().value
        return measured.with_position(
            measured.position + self._bias(measured.rotation))

    def true_at(self, goal: Pose) -> Pose:
        """Where the true tool point stands when kinematics reach ``goal`` (the inverse of
        :meth:`command_for`): the goal plus the bias turned as the tool will stand there."""
        return goal.with_position(goal.position + self._bias(goal.rotation))

    def command_for(self, target: Pose) -> Pose:
        """The kinematic goal that brings the true tool point to ``target`` (a tool-frame
        bias turned as the tool will stand there: the goal's rotation is the target's)."""
        return target.with_position(
            target.position - self._bias(target.rotation))

    def tracked(self, scene: Scene | None) -> FloatArray | None:
        """Where vision measured the anchor in this Scene (not a coast): the anchor's track,
        else the other confirmed keypoints carried to the anchor through the kinematic
        orientation (whose ≈ 2° error moves them by ≈ 0.3 mm over these lever arms)."""
        if scene is None:
            return None
        estimate = scene.instruments.get(self.instrument)
        if estimate is None:
            return None
        if estimate.tip is not None and estimate.tip_state is TrackState.CONFIRMED:
            return np.asarray(estimate.tip, dtype=np.float64)
        # The Scene :meth:`update` folded in is read, not measured again: the metrics call
        # this after every tick, and a second pass over the same Scene must not move the
        # suspect and probation sets (on builtin seed 30 it never did, in 3094 Scenes).
        residual = (self._scene_residual if scene.stamp == self._last_scene_stamp
                    else self._residual(scene))
        kinematic = self._point_at(scene.stamp, self.anchor_offset)
        if residual is None or kinematic is None:
            return None
        out: FloatArray = kinematic + self._to_camera(residual, self._rotation_at(scene.stamp))
        return out
