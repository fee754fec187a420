"""``surgex train seg``: train the builtin segmentation network on renders of the twin.

This lives in ``sim`` because it renders from the twin; the network, its training loop and its
inference stay in ``perception`` (:mod:`perception.train_seg`, which is handed
:func:`render_twin_scene` and never imports ``sim``).

Augmentation happens in the twin itself, through its public API only:

* the seed draws the anatomy, the colours and texture, the light and the endoscope pose;
* no attachment starts released (``anatomy.precut_attachments = 0``); then a seeded pattern
  of attachments is released **with the twin's own cut model** — the PCH electrode is put on
  the attachment and energised past the dwell time, as a dissection would — so liver bed
  appears in varied amounts and shapes (none, a run from the fundus, or a scattered subset);
* before each frame both instruments are moved to seeded poses over the tissue (tool axis
  from the arm's RCM, random roll, random jaw opening), so they occlude tissue as in surgery.

Seeds: training uses seeds ≥ 1000, validation 900–999; the tests use 0–99. Rendering, caching,
training and saving are the steps :mod:`sim.train_common` runs for both networks; with
``--task-runs`` they add frames of the task tree run in the twin (:mod:`sim.task_frames`): the
poses above never show the tools as the task's skills hold them, and the shipped weights are
trained on the mix (docs/perception.md).

The lead wires the command: ``train = "sim.train_cli:register_cli"`` in pyproject's
``surgex.commands`` entry-point group.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from sim.train_common import (
    TRAIN_SEED_START,
    VALIDATION_SEEDS,
    TaskData,
    TwinTraining,
    add_training_command,
    train_on_twin,
)

if TYPE_CHECKING:
    from sim.backend import SimBackend
    from sim.config import SimConfig
    from sim.task_frames import TaskFrame

__all__ = [
    "DEFAULT_WEIGHTS",
    "TRAIN_SEED_START",
    "VALIDATION_SEEDS",
    "register_cli",
    "render_twin_scene",
    "train_segmentation",
]

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]

DEFAULT_WEIGHTS = (
    Path(__file__).resolve().parent.parent / "perception" / "weights" / "seg_unet.pt"
)

_CUT_TIME = 0.25  # s of energised dwell per release; the cut model needs t_dwell (0.2 s)
_KEEP_ALIVE = 0.1  # s between ESU refreshes (the watchdog trips at 0.2 s)


def _twin_config(base: SimConfig | None) -> SimConfig:
    from sim.backend import DEFAULT_CONFIG
    from sim.config import SimConfig, load_config

    if base is None:
        base = load_config(DEFAULT_CONFIG) if DEFAULT_CONFIG.exists() else SimConfig()
    anatomy = base.anatomy.model_copy(update={"precut_attachments": 0})
    return base.model_copy(update={"anatomy": anatomy})


def _release_pattern(
    rng: np.random.Generator, cuttable: int, min_released: int
) -> list[int]:
    """Which attachments to release: none, a run from the fundus, or a scattered subset."""
    if cuttable <= 0:
        return []
    kind = rng.random()
    low = min(max(min_released, 1), cuttable)
    if kind < 0.15 and min_released == 0:
        return []
    count = int(rng.integers(low, cuttable + 1))
    if kind < 0.55:
        return list(range(count))
    return sorted(int(k) for k in rng.choice(cuttable, size=count, replace=False))


def _energise_at(backend: SimBackend, attachment: int) -> None:
    from executive.devices.interfaces import EnergyMode
    from executive.geometry import Pose

    world = backend.world
    where = world.attachment_locations()[attachment]
    down = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    world.set_tool_pose_world("pch", Pose(where, down))
    esu = backend.energy_unit
    esu.on(EnergyMode.CUT)
    end = backend.clock.now() + _CUT_TIME
    while backend.clock.now() < end - 1e-9:
        esu.keep_alive()
        backend.clock.sleep_until(min(end, backend.clock.now() + _KEEP_ALIVE))
    esu.off()


def _tool_rotation(axis: FloatArray, roll: float) -> FloatArray:
    z = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


def _place_instruments(backend: SimBackend, rng: np.random.Generator) -> None:
    """Seeded tool poses over the tissue (or, now and then, pulled back out of view)."""
    from executive.geometry import Pose

    world = backend.world
    anatomy = world.anatomy
    centre = anatomy.centre
    for tool, arm in (("fbf", world.fbf), ("pch", world.pch)):
        rcm = arm.base_in_world.position
        if rng.random() < 0.15:
            target = rcm + 0.35 * (centre - rcm)  # retracted toward the port, mostly unseen
        else:
            x = centre[0] + rng.uniform(-0.045, 0.045)
            y = centre[1] + rng.uniform(-0.035, 0.035)
            z = float(anatomy.liver_height(x, y)) + rng.uniform(0.003, 0.03)
            target = np.array([x, y, z])
        axis = target - rcm + rng.normal(scale=0.01, size=3)  # a little off the RCM line
        roll = rng.uniform(-math.pi, math.pi)
        world.set_tool_pose_world(tool, Pose(target, _tool_rotation(axis, roll)))
    world.fbf.jaw.servo_jp(float(np.radians(rng.uniform(5.0, 60.0))))


def render_twin_scene(
    seed: int,
    frames_per_scene: int = 2,
    config: SimConfig | None = None,
    min_released: int = 0,
) -> list[tuple[UInt8Array, UInt8Array]]:
    """Labelled frames of one seeded twin scene: [(H×W×3 RGB, H×W label map of LABELS)].

    Args:
        seed: the twin's seed (anatomy, camera, light, colours) and of the augmentation.
        frames_per_scene: frames with different instrument poses; released attachments stay.
        config: twin settings (default ``config/sim.yaml``); its ``precut_attachments`` is
            replaced by 0, the releases are drawn here.
        min_released: at least this many attachments released (tests ask for liver bed).
    """
    from sim.backend import create

    cfg = _twin_config(config)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5E6]))
    frames: list[tuple[UInt8Array, UInt8Array]] = []
    with create(cfg, seed) as backend:
        cuttable = len(backend.world.anatomy.boundary) - cfg.tissue.firm_neck_attachments
        for k in _release_pattern(rng, cuttable, min_released):
            _energise_at(backend, k)
        for _ in range(frames_per_scene):
            _place_instruments(backend, rng)
            backend.clock.sleep_until(backend.clock.now() + 0.1)  # jaw lag, tissue settles
            frame = backend.camera.capture(depth=False, labels=True, keypoints=False)
            if frame.labels is None:
                raise RuntimeError("the twin's camera returned no label map")
            frames.append((np.asarray(frame.left), np.asarray(frame.labels)))
    return frames


def train_segmentation(
    frames: int,
    epochs: int,
    out: Path,
    validation_frames: int = 48,
    frames_per_scene: int = 2,
    cache: Path | None = None,
    max_minutes: float | None = None,
    max_steps: int | None = None,
    log: Callable[[str], None] = print,
    task: TaskData | None = None,
) -> dict[str, Any]:
    """Render (and add ``task`` frames), train and save; returns the metadata written beside
    the weights."""
    from perception.train_seg import (
        SegmentationDataset,
        TrainConfig,
        render_dataset,
        save_weights,
        train,
    )

    def renderer(seed: int) -> list[tuple[UInt8Array, UInt8Array]]:
        return render_twin_scene(seed, frames_per_scene)

    def task_frame(frame: TaskFrame) -> tuple[UInt8Array, UInt8Array]:
        return frame.rgb, frame.labels

    spec = TwinTraining(
        command="seg",
        data="digital twin renders (sim.train_cli.render_twin_scene), 640x512",
        load=SegmentationDataset.load,
        render=lambda seeds, count, progress: render_dataset(
            renderer, seeds, count, progress=progress
        ),
        configure=lambda epochs, max_steps, max_seconds: TrainConfig(
            epochs=epochs, max_steps=max_steps, max_seconds=max_seconds
        ),
        train=train,
        save=save_weights,
        progress_every=50,
        render_from=lambda source, seeds, count: render_dataset(source, seeds, count),
        task_frame=task_frame,
        concatenate=SegmentationDataset.concatenate,
        # the sim backend refuses weights trained on another liver bed (check_segmentation_weights)
        provenance={"twin": {"config": "config/sim.yaml",
                             "liver_bed": _twin_config(None).cut.liver_bed}},
    )
    return train_on_twin(spec, frames, epochs, out, validation_frames, frames_per_scene, cache,
                         max_minutes, max_steps, log, task)


def register_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``train`` with its ``seg`` subcommand to an argparse subparsers object."""
    parser = subparsers.add_parser("train", help="train the builtin perception networks")
    commands = parser.add_subparsers(dest="train_command", required=True)
    add_training_command(
        commands,
        "seg",
        "train the segmentation network on renders of the digital twin",
        train_segmentation,
        frames=640,
        epochs=14,
        out=DEFAULT_WEIGHTS,
        validation_frames=48,
        frames_per_scene=2,
    )
    from sim.train_kpt_cli import register_kpt  # the keypoint network's own subcommand

    register_kpt(commands)
    return parser  # type: ignore[no-any-return]
