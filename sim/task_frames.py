"""Training frames from the task's own distribution: the task tree run in the twin.

Why. The builtin networks were trained on twin renders with the instruments placed at random
or "at work" (:mod:`sim.train_cli`, :mod:`sim.train_kpt_cli`), never in the poses the task's
skills put them in: the FBF aligned with the gallbladder's surface frame, descending along its
−x onto the grasp point with its jaws closed, then open 60°, then holding and pulling the
stretched sac; the PCH orthogonal to the surface, leaned 35° back, following the boundary.
On twin seed 30 with ``--perception builtin`` the segmentation labelled none of the 5×5 window
around the FBF's ``Center`` keypoint as instrument from t = 9.4 s on (the truth there is the
FBF), so ``Center`` was never lifted (lifting uses the tool's own mask pixels), its track was
lost and the approach failed six times. So some of the training frames now come from the task
itself.

How. :func:`collect_task_run` runs the task tree (``trees/cholecystectomy_dissection.yaml``,
``config/run.yaml``, autonomy ``full``) through :class:`executive.session.Session`, as
``surgex run`` does, with **oracle** perception (ground-truth masks and keypoints, so the run
goes as the executive's main job goes), for at most ``duration`` seconds of simulated time.
The perception service's camera is wrapped: every ``every``-th frame the service captures
anyway is kept with its ground truth (left RGB, label map, keypoints behind the depth test) and
the name of the tree node running then. Nothing extra is rendered, so the run is the same run
with or without the collection. The first ≈ 120 s of a run cover forceps alignment, approach,
grasp, pull, hook alignment and dissection rounds (:data:`DEFAULT_DURATION`).

Seeds. Training runs use seeds from :data:`TASK_SEED_START` (2000; training seeds are ≥ 1000,
and the renders use 1000 on), validation runs :data:`TASK_VALIDATION_SEEDS` (950–999, inside
the validation range 900–999); the tests use 0–99.

:func:`task_run_cached` keeps each run as a compressed ``.npz`` so that ``surgex train seg``
and ``surgex train kpt`` share one collection.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from perception.scene import StereoCalibration, StereoCamera, StereoFrame

__all__ = [
    "DEFAULT_DURATION",
    "DEFAULT_EVERY",
    "TASK_CONFIG",
    "TASK_SEED_START",
    "TASK_TREE",
    "TASK_VALIDATION_SEEDS",
    "TaskFrame",
    "TaskRun",
    "collect_task_run",
    "frames_of_runs",
    "task_digest",
    "task_run_cached",
    "task_run_path",
]

FloatArray = npt.NDArray[np.float64]
UInt8Array = npt.NDArray[np.uint8]

_REPO = Path(__file__).resolve().parent.parent
#: the task whose poses are collected: the twin's main job
TASK_TREE = _REPO / "trees" / "cholecystectomy_dissection.yaml"
TASK_CONFIG = _REPO / "config" / "run.yaml"

#: first seed of the training runs (training seeds are ≥ 1000; the renders start at 1000)
TASK_SEED_START = 2000
#: seeds of the validation runs, inside the validation range 900–999
TASK_VALIDATION_SEEDS = range(950, 1000)

#: keep every this-many-th perception frame (0.1 s apart in the twin): one each 2 s
DEFAULT_EVERY = 20
#: seconds of simulated time per run: align, approach, grasp, pull, hook alignment, rounds
DEFAULT_DURATION = 120.0


@dataclass(frozen=True)
class TaskFrame:
    """One kept camera frame of a task run, with the twin's ground truth.

    Attributes:
        time: simulated seconds since the run started.
        node: the leaf nodes (skills) running at the tick before the frame was captured, by
            the last segment of their path, ``+``-joined where a parallel runs several;
            ``""`` before the first tick.
        rgb: H×W×3 uint8 left image.
        labels: H×W uint8 label map (values of :data:`perception.scene.LABELS`).
        keypoints: instrument value → (K, 2) left-image pixels, NaN where not seen.
    """

    time: float
    node: str
    rgb: UInt8Array
    labels: UInt8Array
    keypoints: Mapping[str, FloatArray]


@dataclass(frozen=True)
class TaskRun:
    """The kept frames of one task run and how the run ended."""

    seed: int
    every: int
    duration: float
    outcome: str
    reason: str
    rounds: int
    frames: tuple[TaskFrame, ...]

    def nodes(self) -> dict[str, int]:
        """Kept frames per running node, in order of first appearance."""
        return dict(Counter(frame.node for frame in self.frames))

    def save(self, path: str | Path) -> None:
        """A compressed ``.npz`` (images, labels, keypoints, times, nodes and the outcome)."""
        from perception.scene import KEYPOINTS, Instrument

        count = len(self.frames)
        sizes = {frame.rgb.shape for frame in self.frames}
        if len(sizes) > 1:
            raise ValueError(f"frames of several sizes: {sorted(sizes)}")
        height, width = (self.frames[0].rgb.shape[:2] if count else (0, 0))
        keypoints = {
            i.value: (np.stack([np.asarray(f.keypoints[i.value]) for f in self.frames])
                      if count else np.zeros((0, len(KEYPOINTS[i]), 2)))
            for i in Instrument
        }
        info = {"seed": self.seed, "every": self.every, "duration": self.duration,
                "outcome": self.outcome, "reason": self.reason, "rounds": self.rounds,
                "nodes": [f.node for f in self.frames]}
        arrays: dict[str, npt.NDArray[Any]] = {
            "info": np.asarray(json.dumps(info)),
            "times": np.asarray([f.time for f in self.frames], dtype=np.float64),
            "rgb": (np.stack([f.rgb for f in self.frames]) if count
                    else np.zeros((0, height, width, 3), np.uint8)),
            "labels": (np.stack([f.labels for f in self.frames]) if count
                       else np.zeros((0, height, width), np.uint8)),
        }
        arrays.update({f"keypoints_{k}": v for k, v in keypoints.items()})
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(Path(path), allow_pickle=False, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> TaskRun:
        from perception.scene import Instrument

        with np.load(Path(path)) as data:
            # Each access of an .npz member reads (and decompresses) it again: read each once.
            arrays = {name: data[name] for name in data.files}
        info = json.loads(str(arrays["info"]))
        times, rgb, labels = arrays["times"], arrays["rgb"], arrays["labels"]
        keypoints = {i.value: arrays[f"keypoints_{i.value}"] for i in Instrument}
        frames = tuple(
            TaskFrame(
                time=float(times[n]),
                node=str(info["nodes"][n]),
                rgb=rgb[n],
                labels=labels[n],
                keypoints={name: points[n] for name, points in keypoints.items()},
            )
            for n in range(len(times))
        )
        return cls(int(info["seed"]), int(info["every"]), float(info["duration"]),
                   str(info["outcome"]), str(info["reason"]), int(info["rounds"]), frames)


class _KeepEvery:
    """A :class:`StereoCamera` that hands every ``every``-th frame it captures to ``keep``."""

    def __init__(self, camera: StereoCamera, every: int,
                 keep: Callable[[StereoFrame], None]) -> None:
        self._camera = camera
        self._every = every
        self._keep = keep
        self._captured = 0

    @property
    def calibration(self) -> StereoCalibration:
        return self._camera.calibration

    def capture(self) -> StereoFrame:
        frame = self._camera.capture()
        if self._captured % self._every == 0:
            self._keep(frame)
        self._captured += 1
        return frame


def _check(seed: int, every: int, duration: float) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1:
        raise ValueError(f"every must be an integer ≥ 1 (keep every N-th frame), got {every!r}")
    if not np.isfinite(duration) or duration <= 0:
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")


def collect_task_run(
    seed: int,
    every: int = DEFAULT_EVERY,
    duration: float = DEFAULT_DURATION,
    tree: str | Path = TASK_TREE,
    config: str | Path = TASK_CONFIG,
) -> TaskRun:
    """Run the task tree in the twin with oracle perception and keep every ``every``-th frame.

    Args:
        seed: the twin's seed (anatomy, camera, light, colours, noise) and the run's.
        every: keep perception frames 0, ``every``, 2·``every``… (the twin's perception period
            is 0.1 s, so the default keeps one each 2 s).
        duration: the run is stopped after this many seconds of simulated time (if it has not
            ended before).
        tree: the task tree.
        config: the run config; its backend must be the twin (``type: sim``). Autonomy is set
            to ``full`` and perception to ``oracle``, ``cloud: depth`` (the camera then renders
            depth, labels and keypoints for every frame, which the ground truth needs).

    Raises:
        ValueError: a bad argument, or a config whose backend is not the twin.
        FileNotFoundError: no such tree or config.
    """
    _check(seed, every, duration)
    for path in (Path(tree), Path(config)):
        if not path.is_file():
            raise FileNotFoundError(f"task frames: no such file {path}")
    from executive.config import RunConfig, load_run_config
    from executive.session import Session
    from perception.service import PerceptionService
    from sim.executive_backend import create as create_run_backend

    run_config = load_run_config(config)
    if run_config.backend.type != "sim":
        raise ValueError(f"{config}: task frames come from the twin; the backend is "
                         f"{run_config.backend.type!r}, not 'sim'")
    options = {**dict(run_config.backend.options), "perception": "oracle", "cloud": "depth"}
    run_config = RunConfig.model_validate({
        **run_config.model_dump(),
        "autonomy": "full",
        "max_duration": float(duration),
        "backend": {"type": "sim", "options": options},
    })
    os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa: one thread, the machines are shared
    backend = create_run_backend(options, int(seed))
    service = backend.perception
    if not isinstance(service, PerceptionService):  # oracle perception always builds one
        backend.close()
        raise RuntimeError("the twin backend built no perception service")
    kept: list[TaskFrame] = []
    running: list[Callable[[], str]] = [lambda: ""]
    start = backend.clock.now()

    def keep(frame: StereoFrame) -> None:
        if frame.labels is None or frame.keypoints is None:
            raise RuntimeError("the twin's camera gave no labels or keypoints")
        kept.append(TaskFrame(
            time=round(frame.stamp - start, 6),
            node=running[0](),
            rgb=np.asarray(frame.left, dtype=np.uint8),
            labels=np.asarray(frame.labels, dtype=np.uint8),
            keypoints={k: np.asarray(v, dtype=np.float64) for k, v in frame.keypoints.items()},
        ))

    service.camera = _KeepEvery(service.camera, int(every), keep)
    try:
        session = Session.create(tree, run_config, seed=int(seed), out=None, backend=backend)
    except BaseException:
        backend.close()
        raise

    def node() -> str:
        # The leaves running at the last tick (a parallel runs several): the skills at work.
        from py_trees.common import Status

        leaves = [b for b in session.built.tree.root.iterate()
                  if not b.children and b.status == Status.RUNNING]
        return "+".join(str(b.name).rsplit("/", 1)[-1] for b in leaves)

    running[0] = node
    state = session.run()  # closes the backend
    return TaskRun(
        seed=int(seed),
        every=int(every),
        duration=float(duration),
        outcome=state.value,
        reason=str(session.supervisor.reason or ""),
        rounds=int(session.runtime.round),
        frames=tuple(kept),
    )


def task_digest(tree: str | Path = TASK_TREE, config: str | Path = TASK_CONFIG) -> str:
    """The first 12 hex digits of the SHA-256 of the tree's (and its subtrees') and the
    config's bytes.

    Part of a cached run's name: a run collected with another tree (the hook leaned, then
    turned by ``view_tilt``) shows other poses, and must not be taken for this tree's.
    """
    digest = hashlib.sha256()
    # The subtrees a tree includes lie beside it (``trees/dissect_round.yaml``): all of its
    # folder's trees count, which renames a cache now and then for an unrelated edit, but never
    # keeps one across a change that matters.
    siblings = sorted(p for p in Path(tree).parent.glob("*.yaml") if p != Path(tree))
    for path in (Path(tree), *siblings, Path(config)):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def task_run_path(directory: Path, seed: int, every: int, duration: float) -> Path:
    """Where :func:`task_run_cached` keeps one run of the default tree and config."""
    return directory / f"task_run_{seed}_every{every}_{duration:g}s_{task_digest()}.npz"


def task_run_cached(
    seed: int,
    every: int,
    duration: float,
    cache: Path | None,
    log: Callable[[str], None] | None = None,
) -> TaskRun:
    """:func:`collect_task_run` with the default tree and config, kept in ``cache`` if given."""
    _check(seed, every, duration)
    path = None if cache is None else task_run_path(cache, seed, every, duration)
    if path is not None and path.exists():
        return TaskRun.load(path)
    run = collect_task_run(seed, every, duration)
    if log is not None:
        log(f"  task run {seed}: {len(run.frames)} frames, {run.outcome} after "
            f"{run.frames[-1].time if run.frames else 0.0:.0f} s, {run.rounds} rounds; "
            f"nodes {run.nodes()}")
    if path is not None:
        run.save(path)
    return run


def frames_of_runs(
    runs: Sequence[TaskRun], convert: Callable[[TaskFrame], Any]
) -> Callable[[int], list[Any]]:
    """A renderer for ``perception``'s ``render_dataset``: seed → the converted frames of the
    run of that seed, in a seeded shuffled order (so a run cut short by a frame count still
    spans the whole task)."""
    by_seed = {run.seed: run for run in runs}

    def renderer(seed: int) -> list[Any]:
        run = by_seed[seed]
        order = np.random.default_rng(np.random.SeedSequence([seed, 0x7A5C])).permutation(
            len(run.frames))
        return [convert(run.frames[k]) for k in order]

    return renderer
