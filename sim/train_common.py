"""What ``surgex train seg`` and ``surgex train kpt`` share: render, train, save, the options.

Each network's command (:mod:`sim.train_cli`, :mod:`sim.train_kpt_cli`) describes itself with a
:class:`TwinTraining` — its twin renderer, its ``perception`` training module's functions, its
provenance — and :func:`train_on_twin` runs the steps common to both:

* the training set from seeds ≥ :data:`TRAIN_SEED_START`, the validation set from
  :data:`VALIDATION_SEEDS` (the tests use 0–99), each rendered or read from ``--cache``;
* the network's training with the command's epochs and limits;
* the weights and their metadata, with the data's provenance.

Nothing here imports ``perception`` or torch: the commands hand their functions in, so
``surgex --help`` stays cheap.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

__all__ = [
    "TRAIN_SEED_START",
    "VALIDATION_SEEDS",
    "TwinDataset",
    "TwinTraining",
    "add_training_command",
    "train_on_twin",
]

TRAIN_SEED_START = 1000
VALIDATION_SEEDS = range(900, 1000)
_TRAIN_SEEDS = range(TRAIN_SEED_START, TRAIN_SEED_START + 100_000)

Log = Callable[[str], None]
Progress = Callable[[int, int], None]


class TwinDataset(Protocol):
    """What the orchestration needs of a ``perception`` data set."""

    seeds: npt.NDArray[np.int64]

    def save(self, path: str | Path) -> None: ...


DatasetT = TypeVar("DatasetT", bound=TwinDataset)
ConfigT = TypeVar("ConfigT")
ReportT = TypeVar("ReportT")


@dataclass(frozen=True)
class TwinTraining(Generic[DatasetT, ConfigT, ReportT]):
    """One network's part of :func:`train_on_twin`.

    Attributes:
        command: the ``surgex train`` subcommand; also names the cache files.
        data: provenance of the renders, for the metadata.
        load: reads a cached data set.
        render: (seeds, frames, progress) → a data set rendered from the twin.
        configure: (epochs, max_steps, max_seconds) → the training config.
        train: (train set, validation set, config, log) → the report.
        save: (report, weights path, config, provenance) → the weights and metadata paths.
        progress_every: frames between "rendered" lines.
        provenance: the network's own provenance, after ``frames_per_scene``.
    """

    command: str
    data: str
    load: Callable[[Path], DatasetT]
    render: Callable[[range, int, Progress], DatasetT]
    configure: Callable[[int, int | None, float | None], ConfigT]
    train: Callable[[DatasetT, DatasetT | None, ConfigT, Log], ReportT]
    save: Callable[[ReportT, Path, ConfigT, Mapping[str, Any]], tuple[Path, Path]]
    progress_every: int
    provenance: Mapping[str, Any] = field(default_factory=dict)


def train_on_twin(
    spec: TwinTraining[DatasetT, ConfigT, ReportT],
    frames: int,
    epochs: int,
    out: Path,
    validation_frames: int,
    frames_per_scene: int,
    cache: Path | None,
    max_minutes: float | None,
    max_steps: int | None,
    log: Log,
) -> dict[str, Any]:
    """Render, train and save; returns the metadata written beside the weights."""

    def progress(done: int, total: int) -> None:
        # A scene gives frames_per_scene frames at once, so done steps past the multiples.
        if done % spec.progress_every < frames_per_scene or done == total:
            log(f"  rendered {done}/{total}")

    def dataset(name: str, seeds: range, count: int) -> DatasetT:
        path = (
            None if cache is None
            else cache / f"{spec.command}_{name}_{count}x{frames_per_scene}.npz"
        )
        if path is not None and path.exists():
            log(f"{name}: {path} (cached)")
            return spec.load(path)
        started = time.perf_counter()
        log(f"{name}: rendering {count} frames from seeds {seeds.start}…")
        data = spec.render(seeds, count, progress)
        log(f"{name}: {time.perf_counter() - started:.0f} s")
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            data.save(path)
        return data

    train_set = dataset("train", _TRAIN_SEEDS, frames)
    validation_set = (
        dataset("validation", VALIDATION_SEEDS, validation_frames) if validation_frames else None
    )
    config = spec.configure(epochs, max_steps, None if max_minutes is None else 60.0 * max_minutes)
    report = spec.train(train_set, validation_set, config, log)
    used = sorted({int(s) for s in train_set.seeds})
    provenance = {
        "data": spec.data,
        "frames": frames,
        "frames_per_scene": frames_per_scene,
        **spec.provenance,
        "train_seeds": [used[0], used[-1]],
        "validation_frames": validation_frames,
        "validation_seeds": (
            [] if validation_set is None
            else [int(validation_set.seeds.min()), int(validation_set.seeds.max())]
        ),
        "command": f"surgex train {spec.command} --frames {frames} --epochs {epochs}",
    }
    weights, meta_path = spec.save(report, out, config, provenance)
    log(f"wrote {weights} ({weights.stat().st_size / 1024:.0f} KiB) and {meta_path}")
    metadata: dict[str, Any] = json.loads(meta_path.read_text())
    return metadata


class _Trainer(Protocol):
    """``train_segmentation`` / ``train_keypoints``: what a command's options are handed to."""

    def __call__(
        self,
        *,
        frames: int,
        epochs: int,
        out: Path,
        validation_frames: int,
        frames_per_scene: int,
        cache: Path | None,
        max_minutes: float | None,
        max_steps: int | None,
        log: Log,
    ) -> dict[str, Any]: ...


def _run(trainer: _Trainer, args: argparse.Namespace) -> int:
    # Mesa's llvmpipe renders with one thread per core by default; the build machines are
    # shared, so the renders use one, as the training does (torch.set_num_threads(1)).
    os.environ.setdefault("LP_NUM_THREADS", "1")
    trainer(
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


def add_training_command(
    subparsers: Any,
    name: str,
    help_text: str,
    trainer: _Trainer,
    *,
    frames: int,
    epochs: int,
    out: Path,
    validation_frames: int,
    frames_per_scene: int,
) -> argparse.ArgumentParser:
    """Add ``name`` to ``surgex train``'s subparsers, with the defaults of its network."""
    parser: argparse.ArgumentParser = subparsers.add_parser(name, help=help_text)
    parser.add_argument(
        "--frames", type=int, default=frames, help=f"training frames (seeds ≥ {TRAIN_SEED_START})"
    )
    parser.add_argument("--epochs", type=int, default=epochs)
    parser.add_argument("--out", type=Path, default=out, help="weights file (.pt)")
    parser.add_argument(
        "--val-frames",
        type=int,
        default=validation_frames,
        help=f"validation frames (seeds {VALIDATION_SEEDS.start}–{VALIDATION_SEEDS.stop - 1})",
    )
    parser.add_argument("--frames-per-scene", type=int, default=frames_per_scene)
    parser.add_argument("--cache", type=Path, default=None, help="keep rendered data sets here")
    parser.add_argument("--max-minutes", type=float, default=None, help="training time limit")
    parser.add_argument("--max-steps", type=int, default=None, help="optimiser step limit")
    parser.set_defaults(func=partial(_run, trainer))
    return parser
