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

Neither placement bends the wrist: the tool axis lies on the line from the RCM (± ≈ 0.01 rad),
while ``align``'s ``view_tilt`` turns the hook up to 40° off that line to show its keypoints
to the camera. The network trained on straight wrists lost the turned hook (builtin seed 96:
no PCH track from the start), so each tool, with :data:`WRIST_BEND_PROBABILITY` per frame, is
then bent at the wrist by up to :data:`MAX_WRIST_BEND` about a random axis across its shaft
(the shaft still runs from the RCM to the wrist, as the twin draws it).

Neither placement is a pose the task's skills give (the FBF descending along the surface
frame's −x onto the grasp point, jaws closed then open 60°, then pulling; the PCH orthogonal
to the surface with a 35° lean, following the boundary), so with ``--task-runs`` frames of the
task tree run in the twin are added (:mod:`sim.task_frames`; docs/perception-keypoints.md).

Seeds: training ≥ 1000, validation 900–999, tests 0–99. Rendering, caching, training and
saving are the steps :mod:`sim.train_common` runs for both networks; ``surgex train``
(:func:`sim.train_cli.register_cli`) adds this subcommand with :func:`register_kpt`.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from sim.train_common import TaskData, TwinTraining, add_training_command, train_on_twin

if TYPE_CHECKING:
    from sim.backend import SimBackend
    from sim.config import SimConfig
    from sim.task_frames import TaskFrame

__all__ = [
    "DEFAULT_KPT_WEIGHTS",
    "FACING_PROBABILITY",
    "FACING_ROLL_JITTER",
    "MAX_WRIST_BEND",
    "WORKING_PROBABILITY",
    "WRIST_BEND_PROBABILITY",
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

#: per tool and frame: bend the wrist off the RCM line (after either placement)
WRIST_BEND_PROBABILITY = 0.5
#: the largest wrist bend, radians (``align``'s ``view_tilt`` turns the hook up to 40°)
MAX_WRIST_BEND = math.radians(45.0)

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


def _bend_wrists(backend: SimBackend, rng: np.random.Generator) -> None:
    """Bend each tool, with :data:`WRIST_BEND_PROBABILITY`, by up to :data:`MAX_WRIST_BEND`.

    The bend is a rotation of the tool frame about an axis across the shaft (uniform in
    direction); the tip stays where it is, the twin redraws the shaft from the RCM.
    """
    from executive.geometry import Pose

    world = backend.world
    for tool, arm in (("fbf", world.fbf), ("pch", world.pch)):
        # Three draws per tool whether it bends or not: each frame's draws stay where they are.
        bend = rng.random() < WRIST_BEND_PROBABILITY
        angle = rng.uniform(0.0, MAX_WRIST_BEND)
        direction = rng.uniform(-math.pi, math.pi)
        if not bend:
            continue
        pose = arm.true_pose_world
        x, y = pose.rotation[:, 0], pose.rotation[:, 1]
        across = math.cos(direction) * x + math.sin(direction) * y
        bent = Pose.from_rotvec(np.zeros(3), angle * across).rotation @ pose.rotation
        world.set_tool_pose_world(tool, Pose(pose.position, bent))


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
    bending = np.random.default_rng(np.random.SeedSequence([seed, 0xB0D]))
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
            _bend_wrists(backend, bending)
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
    log: Callable[[str], None] = print,
    task: TaskData | None = None,
) -> dict[str, Any]:
    """Render (and add ``task`` frames), train and save; returns the metadata written beside
    the weights."""
    from perception.train_kpt import (
        KeypointDataset,
        KeypointTrainConfig,
        render_dataset,
        save_weights,
        train,
    )

    def renderer(seed: int) -> list[tuple[UInt8Array, dict[str, FloatArray]]]:
        return render_keypoint_scene(seed, frames_per_scene)

    def task_frame(frame: TaskFrame) -> tuple[UInt8Array, dict[str, FloatArray]]:
        return frame.rgb, dict(frame.keypoints)

    spec = TwinTraining(
        command="kpt",
        data="digital twin renders (sim.train_kpt_cli.render_keypoint_scene), 640x512",
        load=KeypointDataset.load,
        render=lambda seeds, count, progress: render_dataset(
            renderer, seeds, count, progress=progress
        ),
        configure=lambda epochs, max_steps, max_seconds: KeypointTrainConfig(
            epochs=epochs, max_steps=max_steps, max_seconds=max_seconds
        ),
        train=train,
        save=save_weights,
        progress_every=100,
        provenance={"facing_probability": FACING_PROBABILITY,
                    "wrist_bend_probability": WRIST_BEND_PROBABILITY,
                    "max_wrist_bend_deg": round(math.degrees(MAX_WRIST_BEND), 3)},
        render_from=lambda source, seeds, count: render_dataset(source, seeds, count),
        task_frame=task_frame,
        concatenate=KeypointDataset.concatenate,
    )
    return train_on_twin(spec, frames, epochs, out, validation_frames, frames_per_scene, cache,
                         max_minutes, max_steps, log, task)


def register_kpt(train_subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``kpt`` subcommand to ``surgex train``'s subparsers object."""
    return add_training_command(
        train_subparsers,
        "kpt",
        "train the keypoint heatmap network on renders of the digital twin",
        train_keypoints,
        frames=1200,
        epochs=12,
        out=DEFAULT_KPT_WEIGHTS,
        validation_frames=64,
        frames_per_scene=4,
    )
