"""Boundary extraction at 640×512: the production extractor against the naive baseline.

Both run the same pipeline (perception/boundary.py); the baseline computes Lee's skeleton on the
full frame, without crop or downsampling, as a straightforward implementation would. Timed on
one core (OpenCV and BLAS threads set to 1 before they are imported), interleaved so that both
see the same machine state, median over repetitions. Run:

    .venv/bin/python benchmarks/bench_boundary.py [--repeats 50]

Goals: median ≤ 5 ms for the production extractor, and ≥ 5× faster than the baseline.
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

import cv2  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests" / "perception"))  # the synthetic scenes of the tests

from perception_synthetic import SyntheticScene, coverage, make_scene, mean_error  # noqa: E402

from perception.boundary import (  # noqa: E402
    BoundaryResult,
    extract_boundary,
    extract_boundary_naive,
)

Extractor = Callable[..., BoundaryResult]

SCENES: dict[str, dict[str, object]] = {
    "vertical, plane": {},
    "tilted, curved, liver bed": {
        "angle_deg": 30.0, "tilt": (0.3, -0.2), "curvature": 3.0, "bed_band_px": 10,
    },
    "large, liver under free edge": {
        "semi_axes": (140.0, 70.0), "angle_deg": 110.0, "free_side": "lifted_liver",
    },
    "small, straight interface": {"semi_axes": (85.0, 40.0), "angle_deg": 60.0, "shape": "d"},
    "near, 80 mm": {"depth": 0.08, "semi_axes": (140.0, 60.0), "angle_deg": 75.0, "attach": -1},
}


def _time(extract: Extractor, scene: SyntheticScene) -> float:
    start = time.perf_counter()
    extract(scene.gallbladder, scene.liver, scene.liver_bed, scene.cloud)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    cv2.setNumThreads(1)

    print(f"boundary extraction, 640x512, 1 thread, median of {args.repeats} runs")
    print(f"{'scene':32s} {'optimised ms':>12s} {'naive ms':>9s} {'ratio':>6s} "
          f"{'coverage':>8s} {'error mm':>8s}")
    fast_all: list[float] = []
    naive_all: list[float] = []
    ratios: list[float] = []
    for name, kwargs in SCENES.items():
        scene = make_scene(**kwargs)  # type: ignore[arg-type]
        for extract in (extract_boundary, extract_boundary_naive):  # warm-up
            extract(scene.gallbladder, scene.liver, scene.liver_bed, scene.cloud)
        fast: list[float] = []
        naive: list[float] = []
        for _ in range(args.repeats):
            fast.append(_time(extract_boundary, scene))
            naive.append(_time(extract_boundary_naive, scene))
        result = extract_boundary(scene.gallbladder, scene.liver, scene.liver_bed, scene.cloud)
        baseline = extract_boundary_naive(scene.gallbladder, scene.liver, scene.liver_bed,
                                          scene.cloud)
        if not (result.ok and baseline.ok):
            raise SystemExit(f"{name}: no boundary ({result.error}, {baseline.error})")
        f_ms, n_ms = statistics.median(fast) * 1e3, statistics.median(naive) * 1e3
        fast_all += fast
        naive_all += naive
        ratios.append(n_ms / f_ms)
        print(f"{name:32s} {f_ms:12.2f} {n_ms:9.2f} {n_ms / f_ms:6.1f} "
              f"{coverage(result.boundary_points, scene.interface):8.3f} "
              f"{mean_error(result.boundary_points, scene.interface) * 1e3:8.3f}")
        print(f"{'  (naive baseline accuracy)':32s} {'':12s} {'':9s} {'':6s} "
              f"{coverage(baseline.boundary_points, scene.interface):8.3f} "
              f"{mean_error(baseline.boundary_points, scene.interface) * 1e3:8.3f}")
    f_med, n_med = statistics.median(fast_all) * 1e3, statistics.median(naive_all) * 1e3
    print(f"{'all scenes':32s} {f_med:12.2f} {n_med:9.2f} {n_med / f_med:6.1f}")
    print(f"goal: optimised median <= 5 ms: {'met' if f_med <= 5.0 else 'NOT met'} "
          f"({f_med:.2f} ms); median ratio >= 5x: {'met' if n_med / f_med >= 5.0 else 'NOT met'} "
          f"({n_med / f_med:.1f}x; per scene {min(ratios):.1f}x to {max(ratios):.1f}x, lowest "
          "for small organs, whose full-frame skeleton is cheap too)")


if __name__ == "__main__":
    main()
