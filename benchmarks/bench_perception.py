"""Full perception frame rate at 640×512 on 2 cores: SGBM cloud and rendered-depth cloud.

One frame = cloud (SGBM on the rectified pair, or the twin's rendered depth) + segmentation +
boundary + keypoints + lifting + Kalman tracks (oracle masks and keypoints, or with
``--perception builtin`` the shipped U-Net and heatmap network on the CPU), i.e.
``PerceptionPipeline.process`` as the service calls it. Frames are rendered by the twin
beforehand (rendering is the camera's cost, not perception's) with both tools in view, then
processed in order, the two cloud sources interleaved frame by frame so both see the same
machine state. OpenCV gets 2 threads (the machine's share). Run:

    .venv/bin/python benchmarks/bench_perception.py [--frames 10] [--repeats 5] [--seed 2]
                                                    [--perception oracle|builtin]

Goal: ≥ 10 Hz for the SGBM pipeline. With ``builtin`` each pipeline processes one frame before
the timing starts (the first call loads the weights).
The ratio printed is SGBM-pipeline time over depth-pipeline time (the baseline of this run).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "2"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from perception.scene import StereoFrame  # noqa: E402
from perception.service import PerceptionPipeline  # noqa: E402
from sim.executive_backend import SimBackendOptions, create, perception_config  # noqa: E402
from tests.sim_perception.conftest import facing_pose  # noqa: E402

STAGES = ("cloud", "segmentation", "boundary", "keypoints", "tracking", "total")


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t


def render(seed: int, frames: int) -> tuple[list[StereoFrame], object]:
    backend = create({"perception": "none"}, seed)
    twin = backend.twin
    centre = np.median(twin.ground_truth.boundary(), axis=0)
    twin.psm("psm1").teleport(facing_pose(twin, "psm1", centre + [0.006, 0.0, -0.018]))
    twin.psm("psm2").teleport(facing_pose(twin, "psm2", centre + [-0.012, -0.005, -0.018], "x"))
    out = []
    for k in range(frames):
        twin.clock.sleep_until(0.1 * (k + 1))
        out.append(twin.camera.capture())
    calibration = twin.camera.calibration
    backend.close()
    return out, calibration


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--perception", choices=("oracle", "builtin"), default="oracle")
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)
    frames, calibration = render(args.seed, args.frames)
    pipelines = {}
    for cloud in ("stereo", "depth"):
        options = SimBackendOptions.model_validate({"cloud": cloud, "perception": args.perception})
        config = perception_config(options, args.seed)
        assert config is not None
        pipelines[cloud] = PerceptionPipeline.from_config(config, calibration)  # type: ignore[arg-type]
        pipelines[cloud].process(frames[0], _Clock())  # loads the weights, outside the timing
    timings: dict[str, dict[str, list[float]]] = {c: {s: [] for s in STAGES} for c in pipelines}
    errors: dict[str, set[str]] = {c: set() for c in pipelines}
    clock = _Clock()
    for _ in range(args.repeats):
        for p in pipelines.values():
            p.reset_tracks()
        for frame in frames:
            clock.t = frame.stamp
            for cloud, pipeline in pipelines.items():
                scene = pipeline.process(frame, clock)
                errors[cloud].update(scene.errors)
                assert pipeline.last_report is not None
                for stage in STAGES:
                    timings[cloud][stage].append(pipeline.last_report.timings[stage])
    print(f"{args.perception} perception at "
          f"{calibration.image_size[0]}×{calibration.image_size[1]}, "  # type: ignore[attr-defined]
          f"{args.threads} OpenCV threads, seed {args.seed}, "
          f"{args.frames} frames × {args.repeats}; median ms per stage")
    print(f"{'cloud':8s}" + "".join(f"{s:>13s}" for s in STAGES) + f"{'rate':>10s}")
    medians = {}
    for cloud, stages in timings.items():
        medians[cloud] = {s: statistics.median(v) for s, v in stages.items()}
        row = "".join(f"{medians[cloud][s] * 1e3:13.2f}" for s in STAGES)
        print(f"{cloud:8s}{row}{1.0 / medians[cloud]['total']:8.1f} Hz")
    ratio = medians["stereo"]["total"] / medians["depth"]["total"]
    print(f"SGBM pipeline / depth pipeline: {ratio:.2f}×;  goal ≥ 10 Hz (SGBM): "
          f"{'met' if medians['stereo']['total'] <= 0.1 else 'NOT met'}")
    for cloud, seen in errors.items():
        if seen:
            print(f"{cloud} scene errors seen: {sorted(seen)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
