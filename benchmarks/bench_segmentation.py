"""Builtin segmentation: inference cost per 640×512 frame, working resolution against full.

Measures :meth:`perception.segmentation.BuiltinSegmentation.segment` end to end (resize to the
working resolution, the batch-norm-folded channels-last network, bilinear upsampling of the
logits, per-class masks and confidences) on twin frames, with torch on 1 and on 2 threads, and
the same network run directly at the full 640×512 (no resize, no upsampling) as the baseline.

Every figure is the median of ``--repeats`` timed calls after a warm-up. Run:

    .venv/bin/python benchmarks/bench_segmentation.py [--repeats 30]

Goal: ≤ 40 ms per frame on one CPU core at the working resolution.
"""

from __future__ import annotations

import os

os.environ.setdefault("LP_NUM_THREADS", "1")
for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "2")

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.scene import StereoFrame  # noqa: E402
from perception.segmentation import BuiltinSegmentation  # noqa: E402
from sim.train_cli import render_twin_scene  # noqa: E402


def _median_ms(backend: BuiltinSegmentation, frames: list[StereoFrame], repeats: int) -> float:
    for frame in frames:  # warm-up: first calls allocate and pick kernels
        backend.segment(frame)
    times = []
    for i in range(repeats):
        frame = frames[i % len(frames)]
        start = time.perf_counter()
        backend.segment(frame)
        times.append(time.perf_counter() - start)
    return 1000.0 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()
    frames = []
    for seed in range(4):
        ((rgb, _labels),) = render_twin_scene(seed, frames_per_scene=1, min_released=2)
        frames.append(StereoFrame(rgb, rgb, 0.0, seed))
    width, height = frames[0].left.shape[1], frames[0].left.shape[0]
    working = BuiltinSegmentation(device="cpu")
    full = BuiltinSegmentation(device="cpu", input_size=(width, height))
    print(f"frames {width}x{height}, working resolution "
          f"{working.info.input_size[0]}x{working.info.input_size[1]}, torch {torch.__version__}")
    print(f"{'threads':>8} {'working ms':>11} {'full-res ms':>12} {'ratio':>7}")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        cv2.setNumThreads(threads)
        w = _median_ms(working, frames, args.repeats)
        f = _median_ms(full, frames, max(5, args.repeats // 3))
        print(f"{threads:>8} {w:>11.1f} {f:>12.1f} {f / w:>6.1f}x")


if __name__ == "__main__":
    main()
