"""Kalman predict + update per keypoint: filterpy (the reference) against the lean versions.

Measures, on one core, the cost of one constant-velocity predict + update for one keypoint:

* filterpy ``KalmanFilter.predict(F, Q)`` + ``update(z)`` — the reference the tracker uses;
* :class:`perception.tracking.LeanKalman` — the same equations in plain numpy, one keypoint;
* ``lean_predict_batch`` + ``lean_update_batch`` over all 13 keypoints of both instruments,
  reported per keypoint;
* a whole :meth:`KeypointTracker.step` (gating, life cycle, track snapshot) with each backend.

Every figure is the median of several timed blocks, each block many calls. Run:

    .venv/bin/python benchmarks/bench_tracking.py [--calls 20000]

Goal: ≤ 20 µs per keypoint for predict + update.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from filterpy.kalman import KalmanFilter  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.scene import KEYPOINTS  # noqa: E402
from perception.tracking import (  # noqa: E402
    KeypointTracker,
    LeanKalman,
    TrackingParams,
    constant_velocity_model,
    lean_predict_batch,
    lean_update_batch,
    measurement_matrix,
)

DT = 1.0 / 30.0
N_KEYPOINTS = sum(len(names) for names in KEYPOINTS.values())  # 13


def _per_call(block: Callable[[int], None], calls: int, blocks: int = 7) -> float:
    """Median seconds per call over ``blocks`` timed blocks of ``calls`` calls each."""
    block(min(calls, 200))  # warm-up
    times = []
    for _ in range(blocks):
        start = time.perf_counter()
        block(calls)
        times.append((time.perf_counter() - start) / calls)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=20000)
    args = parser.parse_args()
    params = TrackingParams()
    F, Q = constant_velocity_model(DT, params.process_noise)
    R = params.measurement_noise**2 * np.eye(3)
    P0 = np.diag([1e-6] * 3 + [4e-4] * 3)
    rng = np.random.default_rng(0)
    measurements = 0.1 + rng.normal(0.0, 0.001, (1024, 3))

    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P, kf.H, kf.R = np.zeros((6, 1)), P0.copy(), measurement_matrix(), R.copy()
    columns = [z.reshape(3, 1) for z in measurements]

    def filterpy_block(calls: int) -> None:
        for i in range(calls):
            kf.predict(F=F, Q=Q)
            kf.update(columns[i & 1023])

    lean = LeanKalman(np.zeros(6), P0, R)

    def lean_block(calls: int) -> None:
        for i in range(calls):
            lean.predict(F, Q)
            lean.update(measurements[i & 1023])

    xb = np.zeros((N_KEYPOINTS, 6))
    Pb = np.broadcast_to(P0, (N_KEYPOINTS, 6, 6)).copy()
    zb = [measurements[i : i + N_KEYPOINTS] for i in range(0, 1024 - N_KEYPOINTS)]

    def batch_block(calls: int) -> None:
        x, P = xb, Pb
        for i in range(calls):
            x, P = lean_predict_batch(x, P, F, Q)
            x, P = lean_update_batch(x, P, zb[i % len(zb)], R)

    def tracker_block(kalman: str) -> Callable[[int], None]:
        tracker = KeypointTracker("Center", TrackingParams(kalman=kalman))  # type: ignore[arg-type]
        clock = [0.0]

        def block(calls: int) -> None:
            for i in range(calls):
                clock[0] += DT
                tracker.step(clock[0], measurements[i & 1023])

        return block

    calls = args.calls
    rows = [
        ("filterpy KalmanFilter predict+update", _per_call(filterpy_block, calls)),
        ("LeanKalman predict+update", _per_call(lean_block, calls)),
        (f"lean batch of {N_KEYPOINTS}, per keypoint",
         _per_call(batch_block, max(1, calls // 4)) / N_KEYPOINTS),
        ("KeypointTracker.step, filterpy", _per_call(tracker_block("filterpy"), calls)),
        ("KeypointTracker.step, lean", _per_call(tracker_block("lean"), calls)),
    ]
    reference = rows[0][1]
    print("constant-velocity Kalman, 1 thread, per keypoint")
    print(f"{'implementation':42s} {'us/keypoint':>11s} {'vs filterpy':>11s}")
    for name, seconds in rows:
        print(f"{name:42s} {seconds * 1e6:11.2f} {reference / seconds:10.1f}x")
    print(f"goal <= 20 us per keypoint: filterpy {'met' if reference <= 20e-6 else 'NOT met'}, "
          f"lean {'met' if rows[1][1] <= 20e-6 else 'NOT met'}, "
          f"batched {'met' if rows[2][1] <= 20e-6 else 'NOT met'}")


if __name__ == "__main__":
    main()
