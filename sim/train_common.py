"""What ``surgex train seg`` and ``surgex train kpt`` share: render, train, save, the options.

Each network's command (:mod:`sim.train_cli`, :mod:`sim.train_kpt_cli`) describes itself with a
:class:`TwinTraining` — its twin renderer, its ``perception`` training module's functions, its
provenance — and :func:`train_on_twin` runs the steps common to both:

* the training set from seeds ≥ :data:`TRAIN_SEED_START`, the validation set from
  :data:`VALIDATION_SEEDS` (the tests use 0–99), each rendered or read from ``--cache``;
* optionally (``--task-runs N``, ``--task-val-runs M``) frames from the task's own
  distribution added to both: the task tree run in the twin with oracle perception
  (:mod:`sim.task_frames`), every ``--task-every``-th perception frame of its first
  ``--task-duration`` seconds, each run cached in ``--cache``/``task_runs`` and shared by
  both networks;
* the network's training with the command's epochs and limits;
* the weights and their metadata, with the data's provenance.

Nothing here imports ``perception`` or torch: the commands hand their functions in, so
``surgex --help`` stays cheap.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar

import numpy as np
import numpy.typing as npt

from sim.task_frames import (
    DEFAULT_DURATION,
    DEFAULT_EVERY,
    TASK_SEED_START,
    TASK_VALIDATION_SEEDS,
    frames_of_runs,
    task_digest,
    task_run_cached,
)

if TYPE_CHECKING:
    from sim.task_frames import TaskFrame, TaskRun

__all__ = [
    "TRAIN_SEED_START",
    "VALIDATION_SEEDS",
    "TaskData",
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

#: a renderer as ``perception``'s ``render_dataset`` takes it: seed → that seed's frames
FrameSource = Callable[[int], Sequence[Any]]


@dataclass(frozen=True)
class TaskData:
    """Task-pose frames to add to the renders (:mod:`sim.task_frames`).

    Attributes:
        runs: training runs, seeds from :data:`sim.task_frames.TASK_SEED_START`; 0 = none.
        validation_runs: validation runs, seeds from
            :data:`sim.task_frames.TASK_VALIDATION_SEEDS`.
        every: keep every this-many-th perception frame (0.1 s apart).
        duration: seconds of simulated time per run.
    """

    runs: int = 0
    validation_runs: int = 0
    every: int = DEFAULT_EVERY
    duration: float = DEFAULT_DURATION

    def __post_init__(self) -> None:
        if self.runs < 0 or self.validation_runs < 0:
            raise ValueError("task runs cannot be negative")
        if self.validation_runs > len(TASK_VALIDATION_SEEDS):
            raise ValueError(f"at most {len(TASK_VALIDATION_SEEDS)} task validation runs "
                             f"(seeds {TASK_VALIDATION_SEEDS.start}–"
                             f"{TASK_VALIDATION_SEEDS.stop - 1}), got {self.validation_runs}")
        if self.every < 1:
            raise ValueError(f"task every must be ≥ 1, got {self.every}")
        if not math.isfinite(self.duration) or self.duration <= 0:
            raise ValueError(f"task duration must be positive seconds, got {self.duration}")

    def options(self) -> str:
        """The command-line options that give these settings ("" when no runs)."""
        if not (self.runs or self.validation_runs):
            return ""
        return (f" --task-runs {self.runs} --task-val-runs {self.validation_runs}"
                f" --task-every {self.every} --task-duration {self.duration:g}")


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
        render_from: (renderer, seeds, frames) → a data set of ``frames`` frames from the
            renderer over ``seeds`` (``perception``'s ``render_dataset``); task frames only.
        task_frame: a :class:`sim.task_frames.TaskFrame` as the renderer's frame tuple.
        concatenate: two data sets as one.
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
    render_from: Callable[[FrameSource, Sequence[int], int], DatasetT] | None = None
    task_frame: Callable[[TaskFrame], Any] | None = None
    concatenate: Callable[[DatasetT, DatasetT], DatasetT] | None = None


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
    task: TaskData | None = None,
) -> dict[str, Any]:
    """Render, add the task frames, train and save; returns the metadata written beside the
    weights."""
    task = task or TaskData()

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

    def task_dataset(name: str, seeds: Sequence[int]) -> tuple[DatasetT, dict[str, Any]]:
        render_from, task_frame = spec.render_from, spec.task_frame
        if render_from is None or task_frame is None:
            raise ValueError(f"surgex train {spec.command} cannot take task frames")
        started = time.perf_counter()
        log(f"{name}: task runs {seeds[0]}–{seeds[-1]} ({task.duration:g} s each, every "
            f"{task.every}th frame)…")
        runs: list[TaskRun] = []
        for seed in seeds:
            runs.append(task_run_cached(seed, task.every, task.duration,
                                        None if cache is None else cache / "task_runs", log))
        count = sum(len(run.frames) for run in runs)
        data = render_from(frames_of_runs(runs, task_frame), [run.seed for run in runs], count)
        log(f"{name}: {count} task frames, {time.perf_counter() - started:.0f} s")
        nodes: dict[str, int] = {}
        for run in runs:
            for node, n in run.nodes().items():
                nodes[node] = nodes.get(node, 0) + n
        summary = {
            "runs": len(runs),
            "seeds": [runs[0].seed, runs[-1].seed],
            "frames": count,
            "outcomes": {str(run.seed): f"{run.outcome}, {run.rounds} rounds" for run in runs},
            "frames_per_node": nodes,
        }
        return data, summary

    train_set = dataset("train", _TRAIN_SEEDS, frames)
    validation_set = (
        dataset("validation", VALIDATION_SEEDS, validation_frames) if validation_frames else None
    )
    task_provenance: dict[str, Any] = {}
    if task.runs or task.validation_runs:
        concatenate = spec.concatenate
        if concatenate is None:
            raise ValueError(f"surgex train {spec.command} cannot take task frames")
        task_provenance = {
            "tree": "trees/cholecystectomy_dissection.yaml",
            "config": "config/run.yaml, autonomy full, perception oracle, cloud depth",
            "tree_and_config_sha256": task_digest(),
            "every": task.every,
            "duration_s": task.duration,
        }
        if task.runs:
            extra, task_provenance["train"] = task_dataset(
                "train", range(TASK_SEED_START, TASK_SEED_START + task.runs))
            train_set = concatenate(train_set, extra)
        if task.validation_runs:
            extra, task_provenance["validation"] = task_dataset(
                "validation", TASK_VALIDATION_SEEDS[: task.validation_runs])
            validation_set = (extra if validation_set is None
                              else concatenate(validation_set, extra))
    config = spec.configure(epochs, max_steps, None if max_minutes is None else 60.0 * max_minutes)
    report = spec.train(train_set, validation_set, config, log)
    used = sorted({int(s) for s in train_set.seeds})
    rendered = sorted(s for s in used if not task.runs or s < TASK_SEED_START)
    provenance: dict[str, Any] = {
        "data": spec.data,
        "frames": frames,
        "frames_per_scene": frames_per_scene,
        **spec.provenance,
        "train_seeds": [used[0], used[-1]],
        "render_seeds": [rendered[0], rendered[-1]] if rendered else [],
        "validation_frames": validation_frames,
        "validation_seeds": (
            [] if validation_set is None
            else [int(validation_set.seeds.min()), int(validation_set.seeds.max())]
        ),
    }
    if task_provenance:
        provenance["task_frames"] = task_provenance
    provenance["command"] = (f"surgex train {spec.command} --frames {frames} --epochs {epochs}"
                             f"{task.options()}")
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
        task: TaskData | None = None,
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
        task=TaskData(runs=args.task_runs, validation_runs=args.task_val_runs,
                      every=args.task_every, duration=args.task_duration),
    )
    return 0


def _count(text: str) -> int:
    """argparse type: an integer ≥ 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {value}")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be ≥ 1, got {value}")
    return value


def _seconds(text: str) -> float:
    value = float(text)
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return value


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
    task = parser.add_argument_group(
        "task frames",
        "frames from the task's own distribution, added to the renders: the task tree "
        "(trees/cholecystectomy_dissection.yaml) run in the twin with oracle perception "
        "(sim.task_frames); each run cached in --cache/task_runs, shared by seg and kpt",
    )
    task.add_argument("--task-runs", type=_count, default=0, metavar="N",
                      help=f"training task runs, seeds {TASK_SEED_START}… "
                           "(default 0: renders only)")
    task.add_argument("--task-val-runs", type=_count, default=0, metavar="M",
                      help=f"validation task runs, seeds {TASK_VALIDATION_SEEDS.start}…")
    task.add_argument("--task-every", type=_positive_int, default=DEFAULT_EVERY, metavar="K",
                      help="keep every K-th perception frame (0.1 s apart; "
                           f"default {DEFAULT_EVERY})")
    task.add_argument("--task-duration", type=_seconds, default=DEFAULT_DURATION, metavar="S",
                      help=f"simulated seconds per run (default {DEFAULT_DURATION:g}: align, "
                           "approach, grasp, pull, hook alignment, dissection rounds)")
    parser.set_defaults(func=partial(_run, trainer))
    return parser
