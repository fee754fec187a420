"""Kalman keypoint tracks, track life cycle, instrument tips and the kinematic-bias estimator."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.scene import KEYPOINTS, TIP_ANCHOR, Instrument, TrackState
from perception.tracking import (
    BiasParams,
    InstrumentTracker,
    KeypointTracker,
    KinematicBiasEstimator,
    LeanKalman,
    TrackingParams,
    constant_velocity_model,
    lean_predict_batch,
    lean_update_batch,
    measurement_matrix,
)

DT = 1.0 / 30.0
START = np.array([0.01, -0.005, 0.1])


def _confirmed(params: TrackingParams, frames: int = 10) -> tuple[KeypointTracker, float]:
    tracker = KeypointTracker("Center", params)
    t = 0.0
    for _ in range(frames):
        tracker.step(t, START)
        t += DT
    assert tracker.state is TrackState.CONFIRMED
    return tracker, t


def test_model_matrices() -> None:
    F, Q = constant_velocity_model(0.1, 2.0)
    x = np.array([1.0, 2.0, 3.0, 0.5, -1.0, 2.0])
    np.testing.assert_allclose(F @ x, [1.05, 1.9, 3.2, 0.5, -1.0, 2.0])
    np.testing.assert_allclose(Q, Q.T)
    assert Q[0, 0] == pytest.approx(2.0 * 0.1**3 / 3)
    assert Q[0, 3] == pytest.approx(2.0 * 0.01 / 2)
    assert Q[3, 3] == pytest.approx(0.2)
    assert Q[0, 1] == 0.0
    assert Q[0, 4] == 0.0
    H = measurement_matrix()
    np.testing.assert_array_equal(H @ x, x[:3])


@pytest.mark.parametrize("kalman", ["filterpy", "lean"])
def test_one_kalman_step_matches_a_hand_computation(kalman: str) -> None:
    """Per axis the filter is 2×2 (position, velocity): written out by hand here."""
    params = TrackingParams(
        process_noise=0.3, measurement_noise=0.002, initial_velocity_std=0.05, kalman=kalman
    )
    z0, z1, dt = np.array([0.01, 0.02, 0.1]), np.array([0.012, 0.019, 0.103]), 0.1
    tracker = KeypointTracker("Center", params)
    tracker.step(0.0, z0)
    track = tracker.step(dt, z1)
    assert track is not None
    r, s, q = 0.002**2, 0.05**2, 0.3
    p11 = r + dt**2 * s + q * dt**3 / 3  # F P0 Fᵀ + Q with P0 = diag(r, s)
    p12 = dt * s + q * dt**2 / 2
    p22 = s + q * dt
    k1, k2 = p11 / (p11 + r), p12 / (p11 + r)
    innovation = z1 - z0  # the prediction of a zero-velocity start is z0
    np.testing.assert_allclose(track.position, z0 + k1 * innovation, rtol=1e-12)
    np.testing.assert_allclose(track.velocity, k2 * innovation, rtol=1e-12)
    np.testing.assert_allclose(track.covariance, (1 - k1) * p11 * np.eye(3), rtol=1e-12)
    assert tracker.last_mahalanobis_sq == pytest.approx(float(innovation @ innovation) / (p11 + r))
    del p22  # the velocity variance is checked through the lean/filterpy agreement below


@settings(max_examples=30, deadline=None, derandomize=True)
@given(st.integers(0, 2**31 - 1))
def test_lean_kalman_and_batch_match_filterpy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    reference = KeypointTracker("Center", TrackingParams(kalman="filterpy"))
    lean = KeypointTracker("Center", TrackingParams(kalman="lean"))
    t, position, velocity = 0.0, START.copy(), rng.normal(0.0, 0.01, 3)
    for _ in range(25):
        t += float(rng.uniform(0.02, 0.1))
        position = position + velocity * 0.03
        z = None if rng.random() < 0.2 else position + rng.normal(0.0, 0.0007, 3)
        a, b = reference.step(t, z), lean.step(t, z)
        assert (a is None) == (b is None)
        if a is None or b is None:  # no measurement yet: neither invents a track
            continue
        assert a.state is b.state
        np.testing.assert_allclose(b.position, a.position, atol=1e-12)
        np.testing.assert_allclose(b.velocity, a.velocity, atol=1e-10)
        np.testing.assert_allclose(b.covariance, a.covariance, atol=1e-15)
    # The batched functions compute the same as K single filters.
    F, Q = constant_velocity_model(0.05, 0.01)
    R = 1e-6 * np.eye(3)
    x = rng.normal(0.0, 0.05, (4, 6))
    A = rng.normal(0.0, 0.01, (4, 6, 6))
    P = A @ np.swapaxes(A, 1, 2) + 1e-6 * np.eye(6)
    z = rng.normal(0.0, 0.05, (4, 3))
    xb, Pb = lean_update_batch(*lean_predict_batch(x, P, F, Q), z, R)
    for k in range(4):
        single = LeanKalman(x[k], P[k], R)
        single.predict(F, Q)
        single.update(z[k])
        np.testing.assert_allclose(xb[k], single.state, atol=1e-12)
        np.testing.assert_allclose(Pb[k], single.covariance, atol=1e-15)


@pytest.mark.parametrize("kalman", ["filterpy", "lean"])
def test_a_20_mm_outlier_is_gated_out(kalman: str) -> None:
    tracker, t = _confirmed(TrackingParams(kalman=kalman))
    before = tracker.track
    assert before is not None
    track = tracker.step(t, START + np.array([0.02, 0.0, 0.0]))
    assert tracker.last_gated
    assert tracker.last_mahalanobis_sq is not None
    assert tracker.last_mahalanobis_sq > TrackingParams().gate_threshold
    assert track is not None
    assert track.state is TrackState.COASTING
    assert track.missed_frames == 1
    assert np.linalg.norm(track.position - before.position) < 1e-4
    # A good measurement next frame is accepted again.
    track = tracker.step(t + DT, START + 0.0003)
    assert not tracker.last_gated
    assert track is not None
    assert track.state is TrackState.CONFIRMED


def test_a_nearby_measurement_passes_the_gate() -> None:
    tracker, t = _confirmed(TrackingParams())
    tracker.step(t, START + np.array([0.0015, 0.0, 0.0]))
    assert not tracker.last_gated
    assert TrackingParams().gate_threshold == pytest.approx(11.3449, abs=1e-3)


def test_coasts_through_three_missed_frames_and_is_lost_after_the_configured_number() -> None:
    params = TrackingParams(max_missed=5)
    velocity = np.array([0.01, 0.0, 0.0])  # 10 mm/s
    tracker = KeypointTracker("CentralScrew", params)
    t = 0.0
    for _ in range(30):
        tracker.step(t, START + velocity * t)
        t += DT
    for missed in (1, 2, 3):
        track = tracker.step(t, None)
        assert track is not None
        assert track.state is TrackState.COASTING
        assert track.missed_frames == missed
        # Coasting follows the constant velocity.
        assert np.linalg.norm(track.position - (START + velocity * t)) < 0.0005
        t += DT
    track = tracker.step(t, START + velocity * t)
    assert track is not None
    assert track.state is TrackState.CONFIRMED
    assert track.missed_frames == 0
    t += DT
    states = []
    for _ in range(5):
        track = tracker.step(t, np.full(3, np.nan))  # NaN = not detected
        assert track is not None
        states.append(track.state)
        t += DT
    assert states == [TrackState.COASTING] * 4 + [TrackState.LOST]


@pytest.mark.parametrize("max_missed", [1, 2, 7])
def test_lost_after_exactly_max_missed(max_missed: int) -> None:
    tracker, t = _confirmed(TrackingParams(max_missed=max_missed))
    for i in range(1, max_missed + 1):
        track = tracker.step(t + i * DT, None)
        assert track is not None
        assert (track.state is TrackState.LOST) == (i == max_missed)


def test_tentative_confirmed_lost_and_restarted() -> None:
    params = TrackingParams(confirm_hits=3, tentative_max_missed=1)
    tracker = KeypointTracker("Head", params)
    assert tracker.track is None  # nothing is invented before the first measurement
    assert tracker.step(0.0, None) is None
    states = [tracker.step(i * DT, START).state for i in range(4)]  # type: ignore[union-attr]
    assert states == [TrackState.TENTATIVE, TrackState.TENTATIVE, TrackState.CONFIRMED,
                      TrackState.CONFIRMED]
    # A tentative track that misses is dropped...
    fresh = KeypointTracker("Head", params)
    fresh.step(0.0, START)
    lost = fresh.step(DT, None)
    assert lost is not None
    assert lost.state is TrackState.LOST
    # ...and a measurement after LOST starts a new tentative track where it was seen.
    far = START + np.array([0.03, 0.0, 0.0])
    restarted = fresh.step(2 * DT, far)
    assert restarted is not None
    assert restarted.state is TrackState.TENTATIVE
    np.testing.assert_allclose(restarted.position, far)


def test_repeated_or_out_of_order_frames_are_ignored() -> None:
    tracker, t = _confirmed(TrackingParams())
    before = tracker.track
    after = tracker.step(t - 2 * DT, START + 0.01)
    assert before is not None
    assert after is not None
    np.testing.assert_array_equal(after.position, before.position)
    assert after.state is before.state
    assert after.missed_frames == before.missed_frames


@pytest.mark.parametrize("instrument", list(Instrument))
def test_instrument_tip_is_the_anchor_track(instrument: Instrument) -> None:
    names = KEYPOINTS[instrument]
    anchor = names.index(TIP_ANCHOR[instrument])
    tracker = InstrumentTracker(instrument, TrackingParams(confirm_hits=2))
    points = START + 0.002 * np.arange(len(names))[:, None]
    estimate = tracker.update(0.0, points)
    assert estimate.tip_state is TrackState.TENTATIVE
    estimate = tracker.update(DT, points)
    assert estimate.tip_state is TrackState.CONFIRMED
    assert estimate.tip is not None
    np.testing.assert_allclose(estimate.tip, points[anchor], atol=1e-9)
    assert set(estimate.tracks) == set(names)
    # The anchor alone undetected: the tip coasts; then lost after max_missed frames.
    missing = points.copy()
    missing[anchor] = np.nan
    t = DT
    for _ in range(TrackingParams().max_missed - 1):
        t += DT
        estimate = tracker.update(t, missing)
        assert estimate.tip_state is TrackState.COASTING
        assert estimate.tip is not None
    estimate = tracker.update(t + DT, missing)
    assert estimate.tip is None
    assert estimate.tip_state is TrackState.LOST
    other = next(n for n in names if n != TIP_ANCHOR[instrument])
    assert estimate.tracks[other].state is TrackState.CONFIRMED


def test_instrument_not_detected_or_malformed_input_counts_as_a_miss() -> None:
    tracker = InstrumentTracker("fbf")
    assert tracker.update(0.0, None).tip is None  # never seen: no tip, no tracks
    assert tracker.update(0.0, None).tracks == {}
    tracker.update(DT, {"Center": START})
    estimate = tracker.update(2 * DT, np.zeros((2, 3)))  # wrong shape
    assert estimate.tip is None
    assert estimate.tip_state is TrackState.LOST


# --------------------------------------------------------------------------------------------
# Kinematic bias
# --------------------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None, derandomize=True)
@given(
    st.tuples(*(st.floats(-0.005, 0.005),) * 3).filter(lambda b: np.linalg.norm(b) >= 0.002),
    st.integers(0, 2**31 - 1),
)
def test_bias_estimate_converges_to_the_true_bias(
    bias: tuple[float, float, float], seed: int
) -> None:
    rng = np.random.default_rng(seed)
    true_bias = np.asarray(bias)
    estimator = KinematicBiasEstimator(BiasParams(smoothing=0.05))
    first = None
    for i in range(300):
        kinematic = START + rng.uniform(-0.02, 0.02, 3)
        tracked = kinematic + true_bias + rng.normal(0.0, 0.0007, 3)
        if i % 17 == 5:  # occasional gross detector error, 15 mm off
            tracked = tracked + np.array([0.015, 0.0, 0.0])
        estimate = estimator.update(tracked, kinematic)
        if i == 3:
            first = estimate
    assert first is not None
    assert not first.converged
    assert estimate.converged
    assert estimate.bias is not None
    assert np.linalg.norm(estimate.bias - true_bias) <= 0.0005
    assert estimate.rejected >= 15
    assert estimate.spread is not None
    assert 0.0005 < estimate.spread < 0.002
    corrected = estimator.corrected(START)
    assert corrected is not None
    np.testing.assert_allclose(corrected, START + estimate.bias)


def test_bias_uses_only_measured_tips_and_follows_a_drift() -> None:
    estimator = KinematicBiasEstimator(BiasParams(smoothing=0.1, min_samples=5))
    assert estimator.estimate.bias is None
    assert estimator.corrected(START) is None
    estimator.update(START + 0.003, START, TrackState.COASTING)
    estimator.update(None, START)
    estimator.update(np.full(3, np.nan), START)
    assert estimator.estimate.samples == 0
    for _ in range(60):
        estimator.update(START + 0.003, START)
    assert np.allclose(estimator.estimate.bias, 0.003)  # type: ignore[arg-type]
    for _ in range(80):  # the bias drifts by 2 mm: well inside the outlier distance
        estimator.update(START + np.array([0.005, 0.003, 0.003]), START)
    assert np.allclose(estimator.estimate.bias, [0.005, 0.003, 0.003], atol=1e-5)  # type: ignore[arg-type]
    estimator.reset()
    assert estimator.estimate.bias is None
    assert estimator.estimate.samples == 0


def test_only_a_confirmed_track_predicts_and_prediction_does_not_advance_the_filter() -> None:
    tracker = KeypointTracker("Center", TrackingParams(confirm_hits=3))
    assert tracker.predicted(0.0) is None  # no track yet
    velocity = np.array([0.01, 0.0, 0.0])  # 10 mm/s
    for i in range(2):
        tracker.step(i * DT, START + velocity * i * DT)
    assert tracker.state is TrackState.TENTATIVE
    assert tracker.predicted(2 * DT) is None  # not trusted yet
    for i in range(2, 30):
        tracker.step(i * DT, START + velocity * i * DT)
    last = 29 * DT
    before = tracker.track
    assert before is not None
    expected = START + velocity * (last + 0.1)
    predicted = tracker.predicted(last + 0.1)
    assert predicted is not None
    assert np.linalg.norm(predicted - expected) < 2e-4
    after = tracker.track
    assert after is not None
    np.testing.assert_array_equal(after.position, before.position)  # read-only


def test_an_instruments_predictions_are_nan_where_no_track_is_confirmed() -> None:
    tracker = InstrumentTracker(Instrument.FBF, TrackingParams(confirm_hits=2))
    names = KEYPOINTS[Instrument.FBF]
    measured = {names[0]: START}
    for i in range(3):
        tracker.update(i * DT, measured)
    predicted = tracker.predicted(3 * DT)
    assert predicted.shape == (len(names), 3)
    np.testing.assert_allclose(predicted[0], START, atol=1e-6)
    assert np.isnan(predicted[1:]).all()


def test_a_coasting_track_does_not_jump_further_than_the_instrument_can_move() -> None:
    """Twin seed 56: TipHook, the hook's only tracked keypoint, coasted 0.4 s, then took a
    measurement 28.4 mm off; the gate, widened by the coast, let it in, and the
    vision/kinematics monitor stopped the run."""
    params = TrackingParams()
    tracker = KeypointTracker("TipHook", params)
    here = np.array([0.0, 0.0, 0.1])
    for k in range(5):
        tracker.step(0.1 * k, here)
    for k in range(5, 8):  # three frames hidden
        tracker.step(0.1 * k, None)
    assert tracker.state is TrackState.COASTING
    tracker.step(0.8, here + [0.0, 0.0, -0.020])
    assert tracker.last_gated  # 20 mm in 0.4 s: 50 mm/s, beyond what the tool can do
    assert tracker.last_mahalanobis_sq is not None
    assert tracker.last_mahalanobis_sq < params.gate_threshold  # the gate alone let it in
    tracker.step(0.9, here + [0.002, 0.0, 0.0])  # where the tool can be: taken
    assert tracker.state is TrackState.CONFIRMED
    assert not tracker.last_gated
