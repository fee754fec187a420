"""Pooled IoU per tissue class of builtin segmentation weights on the segmentation tests'
held-out frames (seeds 0-7, at least two attachments released; tests/sim_segmentation), on
the twin with either liver-bed model, with the lowest frame's IoU beside it.

    .venv/bin/python scripts/seg_iou.py --liver-bed fossa \\
        --weights perception/weights/seg_unet.pt perception/weights/seg_unet_strand.pt
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer, as the tests run it

import cv2
import numpy as np

from perception.scene import LABELS, StereoFrame
from perception.segmentation import TISSUE_CLASSES, BuiltinSegmentation
from sim.backend import DEFAULT_CONFIG
from sim.config import load_config
from sim.train_cli import render_twin_scene


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, nargs="+", required=True)
    parser.add_argument("--liver-bed", choices=["fossa", "strand"], default="fossa")
    parser.add_argument("--seeds", type=int, default=8, help="held-out seeds 0..N-1")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    config = load_config(DEFAULT_CONFIG)
    config = config.model_copy(update={"cut": config.cut.model_copy(
        update={"liver_bed": args.liver_bed})})
    frames = []
    for seed in range(args.seeds):
        ((rgb, labels),) = render_twin_scene(seed, frames_per_scene=1, min_released=2,
                                             config=config)
        frames.append(StereoFrame(rgb, rgb.copy(), stamp=0.1 * seed, sequence=seed,
                                  labels=np.asarray(labels)))
    for weights in args.weights:
        backend = BuiltinSegmentation(weights, device="cpu", threads=1)
        inter = dict.fromkeys(TISSUE_CLASSES, 0)
        union = dict.fromkeys(TISSUE_CLASSES, 0)
        lowest = dict.fromkeys(TISSUE_CLASSES, 1.0)
        for frame in frames:
            result = backend.segment(frame)
            if not result.ok:
                raise SystemExit(f"{weights}: {result.error}")
            for name in TISSUE_CLASSES:
                truth = frame.labels == LABELS[name]
                mask = result.masks[name]
                i, u = int(np.count_nonzero(mask & truth)), int(np.count_nonzero(mask | truth))
                inter[name] += i
                union[name] += u
                lowest[name] = min(lowest[name], i / u)
        print(f"{args.liver_bed} twin, {weights}: " + ", ".join(
            f"{n} {inter[n] / union[n]:.3f} (lowest {lowest[n]:.3f})" for n in TISSUE_CLASSES))


if __name__ == "__main__":
    main()
