"""Kalman keypoint tracks, instrument tip estimates and the kinematic-bias estimator (DESIGN §9).

Each instrument keypoint lifted to 3D (:mod:`perception.lifting`) is filtered by its own
constant-velocity Kalman filter in ``ecm_left``:

* state ``x = [p, v]`` (metres, m/s), ``F(dt) = [[I, dt·I], [0, I]]``, ``H = [I, 0]``;
* process noise of a continuous white-noise acceleration with spectral density ``q``:
  ``Q(dt) = q·[[dt³/3·I, dt²/2·I], [dt²/2·I, dt·I]]``;
* measurement noise ``R = σ²·I``.

We build ``F``, ``H`` and ``Q`` ourselves rather than using filterpy's ``kinematic_kf`` helper:
in filterpy 2.0 that helper builds a wrong ``H`` for more than one dimension. The time step is
the difference of frame stamps, so a dropped frame gives a longer, correctly widened prediction.

Gating: a measurement whose squared Mahalanobis distance ``yᵀ S⁻¹ y`` exceeds the chi-square
quantile (3 DoF, 99 % by default: 11.34) is an outlier and counts as a miss, so a keypoint
detector jumping to the other instrument does not drag the track.

Track life cycle (:class:`~perception.scene.TrackState`): a new track is TENTATIVE; it becomes
CONFIRMED after ``confirm_hits`` accepted measurements; a confirmed track that misses COASTS on
its prediction and is LOST after ``max_missed`` consecutive misses (a tentative one after
``tentative_max_missed``). A measurement arriving for a LOST track starts a new tentative one.

filterpy's ``KalmanFilter`` is the reference implementation and the default. :class:`LeanKalman`
implements the same equations (Joseph-form update included) without filterpy's per-call copies;
tests check the two agree and ``benchmarks/bench_tracking.py`` measures both.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
import numpy.typing as npt
from filterpy.kalman import KalmanFilter
from pydantic import BaseModel, ConfigDict, Field
from scipy.stats import chi2

from perception.scene import (
    KEYPOINTS,
    TIP_ANCHOR,
    FloatArray,
    Instrument,
    InstrumentEstimate,
    KeypointTrack,
    TrackState,
)

__all__ = [
    "BiasEstimate",
    "BiasParams",
    "InstrumentTracker",
    "KeypointTracker",
    "KinematicBiasEstimator",
    "LeanKalman",
    "TrackingParams",
    "constant_velocity_model",
    "lean_predict_batch",
    "lean_update_batch",
    "measurement_matrix",
]

_I3 = np.eye(3)


class TrackingParams(BaseModel):
    """Kalman and track life-cycle settings (SI units)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    process_noise: float = Field(
        0.01,
        gt=0.0,
        description="white-noise acceleration spectral density q, m²/s³ (≈0.35 mm and "
        "18 mm/s of added std per 1/30 s step: instruments move ≤ 20 mm/s and turn gently)",
    )
    measurement_noise: float = Field(0.001, gt=0.0, description="stereo keypoint std, metres")
    initial_velocity_std: float = Field(0.02, gt=0.0, description="m/s, about the top speed")
    gate_probability: float = Field(0.99, gt=0.0, lt=1.0, description="chi-square gate, 3 DoF")
    max_speed: float = Field(
        0.03, gt=0.0,
        description="m/s: a measurement further from the track's last fix than this speed "
        "allows (plus jump_margin) is a misdetection, whatever the gate says. 1.5x the dVRK's "
        "20 mm/s repositioning cap (DESIGN §8.3)")
    jump_margin: float = Field(0.003, ge=0.0, description="metres, added to max_speed's reach")
    confirm_hits: int = Field(3, ge=1)
    max_missed: int = Field(5, ge=1, description="a confirmed track is LOST after this many")
    tentative_max_missed: int = Field(1, ge=1, description="a tentative track is LOST after")
    kalman: Literal["filterpy", "lean"] = "filterpy"

    @property
    def gate_threshold(self) -> float:
        """Squared Mahalanobis distance beyond which a measurement is rejected."""
        return float(chi2.ppf(self.gate_probability, df=3))


def constant_velocity_model(dt: float, process_noise: float) -> tuple[FloatArray, FloatArray]:
    """``(F, Q)`` of the 3D constant-velocity model for a step of ``dt`` seconds."""
    F = np.eye(6)
    F[:3, 3:] = dt * _I3
    Q = np.empty((6, 6))
    Q[:3, :3] = dt**3 / 3.0 * _I3
    Q[:3, 3:] = Q[3:, :3] = dt**2 / 2.0 * _I3
    Q[3:, 3:] = dt * _I3
    return F, process_noise * Q


def measurement_matrix() -> FloatArray:
    """``H = [I 0]``: the position is measured, the velocity is not."""
    H = np.zeros((3, 6))
    H[:, :3] = _I3
    return H


class _Kalman(Protocol):
    """The two interchangeable implementations behind a keypoint track."""

    @property
    def state(self) -> FloatArray: ...  # (6,)

    @property
    def covariance(self) -> FloatArray: ...  # (6, 6)

    def predict(self, F: FloatArray, Q: FloatArray) -> None: ...

    def update(self, z: FloatArray) -> None: ...


class _FilterpyKalman:
    """filterpy's KalmanFilter with our F, H, R (the reference)."""

    def __init__(self, x0: FloatArray, P0: FloatArray, R: FloatArray) -> None:
        self._kf = KalmanFilter(dim_x=6, dim_z=3)
        self._kf.x = np.asarray(x0, dtype=np.float64).reshape(6, 1)
        self._kf.P = np.array(P0, dtype=np.float64)
        self._kf.H = measurement_matrix()
        self._kf.R = np.array(R, dtype=np.float64)

    @property
    def state(self) -> FloatArray:
        return np.asarray(self._kf.x, dtype=np.float64).reshape(6)

    @property
    def covariance(self) -> FloatArray:
        return np.asarray(self._kf.P, dtype=np.float64)

    def predict(self, F: FloatArray, Q: FloatArray) -> None:
        self._kf.predict(F=F, Q=Q)

    def update(self, z: FloatArray) -> None:
        self._kf.update(np.asarray(z, dtype=np.float64).reshape(3, 1))


class LeanKalman:
    """The same filter in plain numpy, exploiting ``H = [I 0]`` (no H products, no copies).

    With ``H = [I 0]``: ``HP = P[:3]``, ``S = P[:3, :3] + R`` and ``K = P[:, :3] S⁻¹``. The
    update keeps filterpy's Joseph form ``(I-KH) P (I-KH)ᵀ + K R Kᵀ`` so both agree to rounding.
    """

    def __init__(self, x0: FloatArray, P0: FloatArray, R: FloatArray) -> None:
        self.x = np.array(x0, dtype=np.float64).reshape(6)
        self.P = np.array(P0, dtype=np.float64)
        self.R = np.array(R, dtype=np.float64)

    @property
    def state(self) -> FloatArray:
        return self.x

    @property
    def covariance(self) -> FloatArray:
        return self.P

    def predict(self, F: FloatArray, Q: FloatArray) -> None:
        self.x = F @ self.x
        self.P = F @ self.P @ F.T + Q

    def update(self, z: FloatArray) -> None:
        S = self.P[:3, :3] + self.R
        K = np.linalg.solve(S, self.P[:3, :]).T  # P Hᵀ S⁻¹, S symmetric
        self.x = self.x + K @ (np.asarray(z, dtype=np.float64).reshape(3) - self.x[:3])
        I_KH = np.eye(6)
        I_KH[:, :3] -= K
        self.P = I_KH @ self.P @ I_KH.T + K @ self.R @ K.T


def lean_predict_batch(
    x: FloatArray, P: FloatArray, F: FloatArray, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Predict K filters at once: ``x`` (K, 6), ``P`` (K, 6, 6) with a shared ``F`` and ``Q``."""
    return x @ F.T, F @ P @ F.T + Q


def lean_update_batch(
    x: FloatArray, P: FloatArray, z: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Update K filters at once with measurements ``z`` (K, 3) (Joseph form, as filterpy)."""
    S = P[:, :3, :3] + R
    K = np.swapaxes(np.linalg.solve(S, P[:, :3, :]), 1, 2)  # (K, 6, 3)
    x_new = x + np.einsum("kij,kj->ki", K, z - x[:, :3])
    I_KH = np.broadcast_to(np.eye(6), P.shape).copy()
    I_KH[:, :, :3] -= K
    P_new = I_KH @ P @ np.swapaxes(I_KH, 1, 2) + K @ R @ np.swapaxes(K, 1, 2)
    return x_new, P_new


def _finite_point(value: npt.ArrayLike | None) -> FloatArray | None:
    if value is None:
        return None
    point = np.asarray(value, dtype=np.float64).reshape(-1)
    if point.shape != (3,) or not np.all(np.isfinite(point)):
        return None
    return point


class KeypointTracker:
    """One keypoint's Kalman track and its life cycle; time comes from the frame stamps."""

    def __init__(self, name: str, params: TrackingParams | None = None) -> None:
        self.name = name
        self.params = params or TrackingParams()
        self._gate = self.params.gate_threshold
        self._R = self.params.measurement_noise**2 * _I3
        self._kf: _Kalman | None = None
        self._stamp: float | None = None
        self.state = TrackState.LOST
        self.hits = 0
        self.missed = 0
        self.last_gated = False  # the last measurement was rejected by the gate
        self.last_mahalanobis_sq: float | None = None
        self._model_dt = math.nan
        self._model = constant_velocity_model(0.0, self.params.process_noise)
        self._fix: tuple[float, FloatArray] | None = None  # stamp and position of the last update

    @property
    def track(self) -> KeypointTrack | None:
        """The current track; ``None`` before the first measurement."""
        if self._kf is None:
            return None
        x, P = self._kf.state, self._kf.covariance
        return KeypointTrack(
            name=self.name,
            position=x[:3].copy(),
            velocity=x[3:].copy(),
            covariance=P[:3, :3].copy(),
            state=self.state,
            missed_frames=self.missed,
        )

    def predicted(self, stamp: float) -> FloatArray | None:
        """Where a CONFIRMED track expects its keypoint at ``stamp`` (constant velocity), else None.

        Read-only: the filter is not advanced. Lifting uses it to pick, of a window holding two
        depth layers of the tool, the one the track is on (:mod:`perception.lifting`).
        """
        if self._kf is None or self.state != TrackState.CONFIRMED or self._stamp is None:
            return None
        x = self._kf.state
        return np.asarray(x[:3] + x[3:] * max(stamp - self._stamp, 0.0), dtype=np.float64)

    def _start(self, stamp: float, z: FloatArray) -> None:
        P0 = np.zeros((6, 6))
        P0[:3, :3] = self._R
        P0[3:, 3:] = self.params.initial_velocity_std**2 * _I3
        x0 = np.concatenate((z, np.zeros(3)))
        if self.params.kalman == "lean":
            self._kf = LeanKalman(x0, P0, self._R)
        else:
            self._kf = _FilterpyKalman(x0, P0, self._R)
        self._stamp = stamp
        self._fix = (stamp, z.copy())
        self.state = TrackState.CONFIRMED if self.params.confirm_hits <= 1 else TrackState.TENTATIVE
        self.hits, self.missed = 1, 0

    def step(self, stamp: float, measurement: npt.ArrayLike | None) -> KeypointTrack | None:
        """Advance to ``stamp`` and fold in ``measurement`` ((3,) metres; None/NaN = missed).

        A frame whose stamp is not newer than the last one is ignored (out of order or repeated).
        """
        z = _finite_point(measurement)
        self.last_gated = False
        self.last_mahalanobis_sq = None
        if self._kf is None or self.state == TrackState.LOST:
            if z is not None:
                self._start(stamp, z)
            return self.track
        if self._stamp is not None and stamp <= self._stamp:
            return self.track
        dt = stamp - (self._stamp if self._stamp is not None else stamp)
        self._stamp = stamp
        if dt != self._model_dt:  # frames mostly come at one rate: build F, Q once per dt
            self._model = constant_velocity_model(dt, self.params.process_noise)
            self._model_dt = dt
        F, Q = self._model
        self._kf.predict(F, Q)
        if z is not None:
            x, P = self._kf.state, self._kf.covariance
            innovation = z - x[:3]
            S = P[:3, :3] + self._R
            d2 = float(innovation @ np.linalg.solve(S, innovation))
            self.last_mahalanobis_sq = d2
            if d2 > self._gate or self._too_far(stamp, z):
                self.last_gated = True
                z = None
        if z is not None:
            self._kf.update(z)
            self._fix = (stamp, self._kf.state[:3].copy())
            self.hits += 1
            self.missed = 0
            if self.state == TrackState.COASTING or self.hits >= self.params.confirm_hits:
                self.state = TrackState.CONFIRMED
        else:
            self.missed += 1
            if self.state == TrackState.TENTATIVE:
                if self.missed >= self.params.tentative_max_missed:
                    self.state = TrackState.LOST
            elif self.missed >= self.params.max_missed:
                self.state = TrackState.LOST
            else:
                self.state = TrackState.COASTING
        return self.track


    def _too_far(self, stamp: float, z: FloatArray) -> bool:
        """Whether ``z`` lies further from the last fix than the instrument can have moved.

        The gate alone does not bound it: a coasting track's covariance grows with the
        constant-velocity model's process noise, and after four missed frames the 99 % gate
        spanned 60-70 mm. Twin seed 56: the hook's only tracked keypoint, TipHook, coasted
        0.4 s and then took a measurement 28.4 mm off (the window lifted onto what lay behind
        the tip); the vision/kinematics monitor stopped the run.
        """
        if self._fix is None:
            return False
        then, where = self._fix
        reach = self.params.max_speed * max(stamp - then, 0.0) + self.params.jump_margin
        return bool(np.linalg.norm(z - where) > reach)


class InstrumentTracker:
    """Keypoint tracks of one instrument and its tip, anchored on :data:`TIP_ANCHOR`."""

    def __init__(self, instrument: Instrument | str, params: TrackingParams | None = None) -> None:
        self.instrument = Instrument(instrument)
        self.names = KEYPOINTS[self.instrument]
        self.anchor = TIP_ANCHOR[self.instrument]
        self.params = params or TrackingParams()
        self.keypoints = {name: KeypointTracker(name, self.params) for name in self.names}

    def update(
        self,
        stamp: float,
        measurements: npt.ArrayLike | Mapping[str, npt.ArrayLike | None] | None,
    ) -> InstrumentEstimate:
        """Fold in one frame's 3D keypoints.

        Args:
            stamp: frame capture time, seconds.
            measurements: (K, 3) in :data:`KEYPOINTS` order (NaN rows = not detected), or a
                mapping name → (3,), or ``None`` when the instrument was not detected at all.
                An array of the wrong shape counts as no detection.
        """
        per_name: dict[str, npt.ArrayLike | None] = dict.fromkeys(self.names)
        if isinstance(measurements, Mapping):
            per_name.update({k: v for k, v in measurements.items() if k in per_name})
        elif measurements is not None:
            array = np.asarray(measurements, dtype=np.float64)
            if array.shape == (len(self.names), 3):
                per_name = {name: array[i] for i, name in enumerate(self.names)}
        for name, tracker in self.keypoints.items():
            tracker.step(stamp, per_name[name])
        return self.estimate()

    def predicted(self, stamp: float) -> FloatArray:
        """(K, 3) in :data:`KEYPOINTS` order: each confirmed track's prediction, NaN rows else."""
        out = np.full((len(self.names), 3), np.nan)
        for i, name in enumerate(self.names):
            position = self.keypoints[name].predicted(stamp)
            if position is not None:
                out[i] = position
        return out

    def estimate(self) -> InstrumentEstimate:
        """The current estimate; the tip is ``None`` when the anchor track is lost or absent."""
        tracks = {
            name: track
            for name, tracker in self.keypoints.items()
            if (track := tracker.track) is not None
        }
        anchor = tracks.get(self.anchor)
        if anchor is None or anchor.state == TrackState.LOST:
            return InstrumentEstimate(self.instrument, tracks, None, TrackState.LOST)
        return InstrumentEstimate(
            self.instrument, tracks, np.array(anchor.position), anchor.state
        )


# --------------------------------------------------------------------------------------------
# Kinematic bias
# --------------------------------------------------------------------------------------------


class BiasParams(BaseModel):
    """Online estimation of ``bias = tracked tip - kinematic tip`` (camera frame)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    smoothing: float = Field(
        0.05, gt=0.0, le=1.0, description="EMA weight once warmed up (≈ 1/α samples of memory)"
    )
    min_samples: int = Field(10, ge=1)
    converged_std_error: float = Field(
        0.0005, gt=0.0, description="converged when the bias' standard error is below, metres"
    )
    outlier_distance: float = Field(
        0.008, gt=0.0, description="residuals further than this from the bias are rejected, m"
    )


@dataclass(frozen=True)
class BiasEstimate:
    """The current bias estimate and how far it can be trusted.

    Attributes:
        bias: (3,) metres, camera frame, ``tracked - kinematic``; ``None`` before any sample.
        samples: accepted samples.
        rejected: samples rejected as outliers.
        spread: RMS distance of the residuals from the bias (their scatter), metres.
        standard_error: standard error of the bias estimate, metres.
        converged: enough samples and ``standard_error ≤ converged_std_error``.
    """

    bias: FloatArray | None
    samples: int
    rejected: int
    spread: float | None
    standard_error: float | None
    converged: bool


class KinematicBiasEstimator:
    """Recursive mean, then exponential mean, of the vision/kinematics tip residual of one arm.

    The first samples are averaged exactly (weight ``1/n``) so the estimate is unbiased from
    the start; after ``1/smoothing`` samples the weight stays at ``smoothing`` so a slowly
    drifting bias (cable stretch, warm-up) is followed. The scatter is tracked with the matching
    exponentially weighted variance, which gives the standard error and the convergence flag.
    Only measured (CONFIRMED) tips are used: a coasting tip is the filter's own prediction.
    """

    def __init__(self, params: BiasParams | None = None) -> None:
        self.params = params or BiasParams()
        self.reset()

    def reset(self) -> None:
        self._bias: FloatArray | None = None
        self._variance = 0.0  # of the residual, summed over the three axes, m²
        self._samples = 0
        self._rejected = 0

    def update(
        self,
        tracked_tip: npt.ArrayLike | None,
        kinematic_tip: npt.ArrayLike | None,
        tip_state: TrackState = TrackState.CONFIRMED,
    ) -> BiasEstimate:
        """Fold in one pair of tips (camera frame, metres); bad or unconfirmed pairs are skipped."""
        tracked, kinematic = _finite_point(tracked_tip), _finite_point(kinematic_tip)
        if tracked is None or kinematic is None or tip_state != TrackState.CONFIRMED:
            return self.estimate
        residual = tracked - kinematic
        if self._bias is None:
            self._bias, self._samples = residual, 1
            return self.estimate
        deviation = residual - self._bias
        if (
            self._samples >= self.params.min_samples
            and float(np.linalg.norm(deviation)) > self.params.outlier_distance
        ):
            self._rejected += 1
            return self.estimate
        self._samples += 1
        alpha = max(self.params.smoothing, 1.0 / self._samples)
        self._bias = self._bias + alpha * deviation
        # West's exponentially weighted variance; equals the running variance while α = 1/n.
        self._variance = (1.0 - alpha) * (self._variance + alpha * float(deviation @ deviation))
        return self.estimate

    @property
    def estimate(self) -> BiasEstimate:
        if self._bias is None:
            return BiasEstimate(None, 0, self._rejected, None, None, False)
        alpha = self.params.smoothing
        effective = min(float(self._samples), (2.0 - alpha) / alpha)
        spread = math.sqrt(max(self._variance, 0.0))
        standard_error = spread / math.sqrt(effective)
        converged = (
            self._samples >= self.params.min_samples
            and standard_error <= self.params.converged_std_error
        )
        return BiasEstimate(
            np.array(self._bias), self._samples, self._rejected, spread, standard_error, converged
        )

    def corrected(self, kinematic_tip: npt.ArrayLike) -> FloatArray | None:
        """``kinematic_tip + bias`` once converged, else ``None`` (no correction is a guess)."""
        estimate = self.estimate
        kinematic = _finite_point(kinematic_tip)
        if not estimate.converged or estimate.bias is None or kinematic is None:
            return None
        return kinematic + estimate.bias
