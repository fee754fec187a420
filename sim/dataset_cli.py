"""``surgex dataset export``: COCO datasets of the digital twin (the paper's formats).

Frames are rendered exactly as the builtin network's training data (:mod:`sim.train_cli`): per
seed the anatomy, colours, light and endoscope pose; a seeded pattern of attachments released
with the twin's cut model (so liver bed appears in varied amounts: none in ≈ 15 % of scenes,
as ≈ 17 % of the paper's frames have none); instruments moved to seeded poses before each frame.
The same seed gives the same images and label maps as ``render_twin_scene`` (tested), plus
what a keypoint dataset needs: the projected keypoints and their visibility.

Output (``--out DIR``)::

    images/seed0000_f0.png      left RGB images
    annotations_seg.json        liver, gallbladder, liver_bed (perception.coco)
    annotations_kpt.json        fbf, pch keypoints with visibility flags

Visibility: 2 where the twin's camera sees the keypoint (its depth test), 1 where it projects
inside the image but is hidden (by tissue or the tool itself), 0 outside the image.

The lead wires the command: ``dataset = "sim.dataset_cli:register_cli"`` in pyproject's
``surgex.commands`` entry-point group.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from perception.coco import InstanceMode
    from sim.config import SimConfig

__all__ = ["ExportSummary", "TwinSample", "export_dataset", "register_cli",
           "render_labelled_scene"]

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class TwinSample:
    """One rendered frame with everything both datasets need.

    Attributes:
        rgb: H×W×3 left image.
        labels: H×W label map (``LABELS`` values).
        keypoints: per instrument value, (K, 2) projected pixel-centre coordinates (NaN
            behind the camera).
        visibility: per instrument value, (K,) COCO flags 0/1/2.
    """

    rgb: UInt8Array
    labels: UInt8Array
    keypoints: dict[str, FloatArray]
    visibility: dict[str, npt.NDArray[np.int64]]


def render_labelled_scene(
    seed: int,
    frames_per_scene: int = 1,
    config: SimConfig | None = None,
    min_released: int = 0,
) -> list[TwinSample]:
    """Frames of one seeded twin scene with label maps, keypoints and their visibility.

    The scene is built by :mod:`sim.train_cli`'s own steps (twin config, release pattern, cut,
    instrument placement) in the same order with the same random stream as
    :func:`sim.train_cli.render_twin_scene`, so images and labels are the training data's; this
    function only asks the camera for more (depth for the keypoints' occlusion test).
    """
    from sim.backend import create
    from sim.train_cli import _energise_at, _place_instruments, _release_pattern, _twin_config

    cfg = _twin_config(config)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E6]))
    samples: list[TwinSample] = []
    with create(cfg, seed) as backend:
        camera = backend.camera
        cuttable = len(backend.world.anatomy.boundary) - cfg.tissue.firm_neck_attachments
        for k in _release_pattern(rng, cuttable, min_released):
            _energise_at(backend, k)
        for _ in range(frames_per_scene):
            _place_instruments(backend, rng)
            backend.clock.sleep_until(backend.clock.now() + 0.1)  # as render_twin_scene
            frame = camera.capture(depth=True, labels=True, keypoints=True)
            if frame.labels is None or frame.keypoints is None:
                raise RuntimeError("the twin's camera returned no labels or keypoints")
            keypoints: dict[str, FloatArray] = {}
            visibility: dict[str, npt.NDArray[np.int64]] = {}
            for name, points in camera.keypoints_3d().items():
                uv = camera.project(points)
                inside = np.isfinite(uv).all(axis=1)
                inside &= (uv[:, 0] >= 0) & (uv[:, 0] <= camera.width - 1)
                inside &= (uv[:, 1] >= 0) & (uv[:, 1] <= camera.height - 1)
                seen = np.isfinite(np.asarray(frame.keypoints[name])).all(axis=1)
                flags = np.where(seen, 2, np.where(inside, 1, 0)).astype(np.int64)
                keypoints[name] = uv
                visibility[name] = flags
            samples.append(TwinSample(np.asarray(frame.left), np.asarray(frame.labels),
                                      keypoints, visibility))
    return samples


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_dataset` wrote."""

    images: int
    segmentation: Path
    keypoints: Path
    annotations: dict[str, int]  # category → annotations


def export_dataset(
    out: str | Path,
    frames: int,
    seed: int = 0,
    frames_per_scene: int = 1,
    min_released: int = 0,
    instances: InstanceMode = "class",
    config: SimConfig | None = None,
    log: Callable[[str], Any] | None = None,
) -> ExportSummary:
    """Render ``frames`` frames from seeds ``seed, seed + 1, …`` and write the COCO dataset."""
    import cv2

    from perception.coco import (
        CocoBuilder,
        keypoint_annotation,
        keypoint_categories,
        segmentation_annotations,
        segmentation_categories,
    )
    from perception.scene import LABELS

    if instances not in ("class", "component"):
        raise ValueError(f"instances must be 'class' or 'component', got {instances!r}")
    if frames < 1 or frames_per_scene < 1:
        raise ValueError("frames and frames_per_scene must be at least 1")
    out = Path(out)
    image_dir = out / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    seg = CocoBuilder(segmentation_categories(), "surgex digital twin: tissue instances")
    kpt = CocoBuilder(keypoint_categories(), "surgex digital twin: instrument keypoints")
    written = 0
    scene_seed = seed
    while written < frames:
        samples = render_labelled_scene(scene_seed, frames_per_scene, config, min_released)
        for index, sample in enumerate(samples[: frames - written]):
            name = f"seed{scene_seed:04d}_f{index}.png"
            if not cv2.imwrite(str(image_dir / name),
                               cv2.cvtColor(sample.rgb, cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {image_dir / name}")
            height, width = sample.labels.shape
            meta = {"seed": scene_seed, "frame": index}
            seg_id = seg.add_image(name, width, height, **meta)
            kpt_id = kpt.add_image(name, width, height, **meta)
            seg.add_annotations(segmentation_annotations(sample.labels, seg_id, instances))
            for instrument, uv in sample.keypoints.items():
                annotation = keypoint_annotation(instrument, kpt_id,
                                                 sample.labels == LABELS[instrument], uv,
                                                 sample.visibility[instrument])
                if annotation is not None:
                    kpt.add_annotations([annotation])
            written += 1
        if log is not None:
            log(f"  seed {scene_seed}: {written}/{frames} frames")
        scene_seed += 1
    counts: dict[str, int] = {}
    for builder in (seg, kpt):
        names = {c["id"]: c["name"] for c in builder.categories}
        for annotation in builder.annotations:
            key = names[annotation["category_id"]]
            counts[key] = counts.get(key, 0) + 1
    return ExportSummary(written, seg.save(out / "annotations_seg.json"),
                         kpt.save(out / "annotations_kpt.json"), counts)


def _export(args: argparse.Namespace) -> int:
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer: the machines are shared
    summary = export_dataset(
        args.out, args.frames, args.seed, args.frames_per_scene, args.min_released,
        args.instances, log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    print(f"wrote {summary.images} images to {Path(args.out) / 'images'}")
    print(f"wrote {summary.segmentation} and {summary.keypoints}")
    print("annotations: " + ", ".join(f"{k} {v}" for k, v in sorted(summary.annotations.items())))
    return 0


def register_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``dataset`` with its ``export`` subcommand to an argparse subparsers object."""
    parser = subparsers.add_parser("dataset", help="COCO datasets rendered from the twin")
    commands = parser.add_subparsers(dest="dataset_command", required=True)
    export = commands.add_parser(
        "export", help="render twin frames; write images/ and COCO annotations"
    )
    export.add_argument("--frames", type=int, required=True, help="frames to write")
    export.add_argument("--out", type=Path, required=True, help="output folder")
    export.add_argument("--seed", type=int, default=0,
                        help="first scene seed (tests use 0–99, training ≥ 1000)")
    export.add_argument("--frames-per-scene", type=int, default=1)
    export.add_argument("--min-released", type=int, default=0,
                        help="at least this many attachments released per scene")
    export.add_argument("--instances", choices=("class", "component"), default="class",
                        help="one annotation per class (the paper's) or per component")
    export.set_defaults(func=_export)
    return parser  # type: ignore[no-any-return]
