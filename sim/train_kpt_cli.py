"""``surgex train kpt``: train the builtin keypoint network on renders of the twin.

The network, its training loop and its inference live in ``perception``
(:mod:`perception.train_kpt`, handed :func:`render_keypoint_scene`; it never imports ``sim``).

The scenes are built as the segmentation's training data (:mod:`sim.train_cli`, through its own
steps: twin config, release pattern, cuts with the twin's cut model, instrument placement), and
the keypoints are the camera's ground truth (:meth:`sim.camera.SimStereoCamera.capture` with
``keypoints=True``: projected sites, NaN where outside the image or hidden, by the depth test).
Only seen keypoints are supervised; an unseen one is a target of "nothing here".

Two changes to the placement, because with the segmentation's poses alone (tool axis from the
RCM, uniformly random roll) the PCH is mostly seen from behind its own shaft and its
keypoints are seen in few frames (CentralScrew, the tip anchor, in ≈ 8 %):

* with :data:`WORKING_PROBABILITY` per frame, both tools are placed "at work": up to 2.5 cm
  across the view from the interface's centre and 0.5–3 cm in front of it, shaft from the RCM,
  keypoint side toward the camera ± :data:`FACING_ROLL_JITTER` (as surgeons hold them, and as
  the tip-accuracy tests place them), FBF jaw 0–40°;
* otherwise the segmentation's placement is kept, and each tool, with
  :data:`FACING_PROBABILITY`, is rolled about its own axis so that its keypoint side (the PCH's
  screws, tool −y; the FBF's jaw side, tool −x) looks at the camera ± the same jitter.

With both, CentralScrew is seen in 26 % of the training frames; StartHook and CentralHook in
0.0 and 0.2 % (the hook hides them), so the network practically never reports them.

Seeds: training ≥ 1000, validation 900–999, tests 0–99.

The lead hooks the command into ``surgex train`` (:func:`sim.train_cli.register_cli`) with one
line after the ``seg`` subcommand: ``register_kpt(commands)``.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from sim.backend import SimBackend
    from sim.config import SimConfig

__all__ = [
    "DEFAULT_KPT_WEIGHTS",
    "FACING_PROBABILITY",
    "FACING_ROLL_JITTER",
    "WORKING_PROBABILITY",
    "register_kpt",
    "render_keypoint_scene",
    "train_keypoints",
]

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]

DEFAULT_KPT_WEIGHTS = (
    Path(__file__).resolve().parent.parent / "perception" / "weights" / "kpt_heatmap.pt"
)

#: per frame: both tools placed at work near the interface (else as the segmentation's data)
WORKING_PROBABILITY = 0.5
#: per tool and frame: roll the tool so that its keypoint side faces the camera
FACING_PROBABILITY = 0.5
#: ± this much roll (radians) about the facing orientation
FACING_ROLL_JITTER = 0.7

#: the tool axis that looks at the camera when the tool "faces" it (tool frame, negated)
_FACE_AXIS = {"pch": 1, "fbf": 0}


def _facing_rotation(position: FloatArray, axis: FloatArray, camera: FloatArray, tool: str,
                     roll: float) -> FloatArray | None:
    """Tool rotation with z along ``axis`` and the keypoint side toward ``camera``, ± ``roll``."""
    z = axis / np.linalg.norm(axis)
    to_camera = camera - position
    across = to_camera - z * float(z @ to_camera)
    if np.linalg.norm(across) < 1e-9:
        return None  # looking down the shaft: every roll shows the same
    toward = across / np.linalg.norm(across)
    if _FACE_AXIS[tool] == 1:  # −y toward the camera
        y = -toward
        x = np.cross(y, z)
    else:  # −x toward the camera
        x = -toward
        y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    out: FloatArray = np.column_stack([c * x + s * y, -s * x + c * y, z])
    return out


def _place_at_work(backend: SimBackend, rng: np.random.Generator) -> None:
    """Both tools near the interface, shaft from the RCM, keypoint side toward the camera.

    As the surgeon works and as the tip-accuracy tests place them: up to 2.5 cm across the view
    from the interface's centre and 0.5–3 cm in front of it (camera frame).
    """
    from executive.geometry import Pose

    world = backend.world
    camera = backend.camera
    boundary = backend.ground_truth.boundary()
    centre = (np.median(boundary, axis=0) if len(boundary)
              else camera.to_camera(world.anatomy.centre).reshape(3))
    for tool, arm in (("fbf", world.fbf), ("pch", world.pch)):
        offset = np.array([rng.uniform(-0.025, 0.025), rng.uniform(-0.02, 0.02),
                           rng.uniform(-0.03, -0.005)])
        roll = rng.uniform(-FACING_ROLL_JITTER, FACING_ROLL_JITTER)
        target = camera.pose_world.apply(centre + offset).reshape(3)
        axis = target - arm.base_in_world.position
        rotation = _facing_rotation(target, axis, camera.pose_world.position, tool, roll)
        if rotation is not None:
            world.set_tool_pose_world(tool, Pose(target, rotation))
    world.fbf.jaw.servo_jp(float(np.radians(rng.uniform(0.0, 40.0))))


def _face_camera(backend: SimBackend, rng: np.random.Generator) -> None:
    """Re-roll each tool, with :data:`FACING_PROBABILITY`, to show its keypoints."""
    from executive.geometry import Pose

    world = backend.world
    camera = backend.camera.pose_world.position
    for tool, arm in (("fbf", world.fbf), ("pch", world.pch)):
        face = rng.random() < FACING_PROBABILITY
        jitter = rng.uniform(-FACING_ROLL_JITTER, FACING_ROLL_JITTER)
        if not face:
            continue
        pose = arm.true_pose_world
        rotation = _facing_rotation(pose.position, pose.rotation[:, 2], camera, tool, jitter)
        if rotation is not None:
            world.set_tool_pose_world(tool, Pose(pose.position, rotation))


def render_keypoint_scene(
    seed: int,
    frames_per_scene: int = 4,
    config: SimConfig | None = None,
) -> list[tuple[UInt8Array, dict[str, FloatArray]]]:
    """Frames of one seeded twin scene: [(H×W×3 RGB, instrument → (K, 2) seen keypoints)].

    Args:
        seed: the twin's seed (anatomy, camera, light, colours) and of the augmentation.
        frames_per_scene: frames with different instrument poses; building the scene (twin,
            cuts) costs about as much as three frames, so a few frames per scene pay.
        config: twin settings (default ``config/sim.yaml``).
    """
    from sim.backend import create
    from sim.train_cli import _energise_at, _place_instruments, _release_pattern, _twin_config

    cfg = _twin_config(config)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E6]))
    facing = np.random.default_rng(np.random.SeedSequence([seed, 0xFACE]))
    frames: list[tuple[UInt8Array, dict[str, FloatArray]]] = []
    with create(cfg, seed) as backend:
        cuttable = len(backend.world.anatomy.boundary) - cfg.tissue.firm_neck_attachments
        for k in _release_pattern(rng, cuttable, 0):
            _energise_at(backend, k)
        for _ in range(frames_per_scene):
            _place_instruments(backend, rng)
            if facing.random() < WORKING_PROBABILITY:
                _place_at_work(backend, facing)
            else:
                _face_camera(backend, facing)
            backend.clock.sleep_until(backend.clock.now() + 0.1)  # jaw lag, tissue settles
            frame = backend.camera.capture(depth=True, labels=False, keypoints=True)
            if frame.keypoints is None:
                raise RuntimeError("the twin's camera returned no keypoints")
            frames.append((np.asarray(frame.left),
                           {k: np.asarray(v) for k, v in frame.keypoints.items()}))
    return frames


def train_keypoints(
    frames: int,
    epochs: int,
    out: Path,
    validation_frames: int = 64,
    frames_per_scene: int = 4,
    cache: Path | None = None,
    max_minutes: float | None = None,
    max_steps: int | None = None,
    log: Any = print,
) -> dict[str, Any]:
    """Render, train and save; returns the metadata written beside the weights."""
    import json

    from perception.train_kpt import (
        KeypointDataset,
        KeypointTrainConfig,
        render_dataset,
        save_weights,
        train,
    )
    from sim.train_cli import TRAIN_SEED_START, VALIDATION_SEEDS

    def renderer(seed: int) -> list[tuple[UInt8Array, dict[str, FloatArray]]]:
        return render_keypoint_scene(seed, frames_per_scene)

    def progress(done: int, total: int) -> None:
        if done % 100 < frames_per_scene or done == total:
            log(f"  rendered {done}/{total}")

    def dataset(name: str, seeds: range, count: int) -> KeypointDataset:
        path = None if cache is None else cache / f"kpt_{name}_{count}x{frames_per_scene}.npz"
        if path is not None and path.exists():
            log(f"{name}: {path} (cached)")
            return KeypointDataset.load(path)
        started = time.perf_counter()
        log(f"{name}: rendering {count} frames from seeds {seeds.start}…")
        data = render_dataset(renderer, seeds, count, progress=progress)
        log(f"{name}: {time.perf_counter() - started:.0f} s")
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            data.save(path)
        return data

    train_seeds = range(TRAIN_SEED_START, TRAIN_SEED_START + 100_000)
    train_set = dataset("train", train_seeds, frames)
    validation_set = (
        dataset("validation", VALIDATION_SEEDS, validation_frames) if validation_frames else None
    )
    config = KeypointTrainConfig(
        epochs=epochs,
        max_steps=max_steps,
        max_seconds=None if max_minutes is None else 60.0 * max_minutes,
    )
    report = train(train_set, validation_set, config, log=log)
    used = sorted({int(s) for s in train_set.seeds})
    provenance = {
        "data": "digital twin renders (sim.train_kpt_cli.render_keypoint_scene), 640x512",
        "frames": frames,
        "frames_per_scene": frames_per_scene,
        "facing_probability": FACING_PROBABILITY,
        "train_seeds": [used[0], used[-1]],
        "validation_frames": validation_frames,
        "validation_seeds": (
            [] if validation_set is None
            else [int(validation_set.seeds.min()), int(validation_set.seeds.max())]
        ),
        "command": f"surgex train kpt --frames {frames} --epochs {epochs}",
    }
    weights, meta_path = save_weights(report, out, config, provenance)
    log(f"wrote {weights} ({weights.stat().st_size / 1024:.0f} KiB) and {meta_path}")
    metadata: dict[str, Any] = json.loads(meta_path.read_text())
    return metadata


def _train_kpt(args: argparse.Namespace) -> int:
    # One Mesa thread, as ``surgex train seg``: the build machines are shared.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    train_keypoints(
        frames=args.frames,
        epochs=args.epochs,
        out=args.out,
        validation_frames=args.val_frames,
        frames_per_scene=args.frames_per_scene,
        cache=args.cache,
        max_minutes=args.max_minutes,
        max_steps=args.max_steps,
        log=lambda line: print(line, file=sys.stderr, flush=True),
    )
    return 0


def register_kpt(train_subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``kpt`` subcommand to ``surgex train``'s subparsers object."""
    kpt = train_subparsers.add_parser(
        "kpt", help="train the keypoint heatmap network on renders of the digital twin"
    )
    kpt.add_argument("--frames", type=int, default=1200, help="training frames (seeds ≥ 1000)")
    kpt.add_argument("--epochs", type=int, default=12)
    kpt.add_argument("--out", type=Path, default=DEFAULT_KPT_WEIGHTS, help="weights file (.pt)")
    kpt.add_argument(
        "--val-frames", type=int, default=64, help="validation frames (seeds 900–999)"
    )
    kpt.add_argument("--frames-per-scene", type=int, default=4)
    kpt.add_argument("--cache", type=Path, default=None, help="keep rendered data sets here")
    kpt.add_argument("--max-minutes", type=float, default=None, help="training time limit")
    kpt.add_argument("--max-steps", type=int, default=None, help="optimiser step limit")
    kpt.set_defaults(func=_train_kpt)
    return kpt  # type: ignore[no-any-return]
