"""Training frames from the task's own distribution (sim/task_frames.py), and the builtin
networks on them.

One short run of the task tree (twin seed 30, the seed on which ``--perception builtin`` lost
the FBF's track, held out from training) gives the frames: the forceps' alignment and the start
of its approach to the grasp point, every 5th perception frame.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest

from perception.scene import KEYPOINTS, LABELS, Instrument, StereoFrame
from sim.task_frames import (
    TASK_SEED_START,
    TaskRun,
    collect_task_run,
    frames_of_runs,
    task_run_path,
)
from sim.train_common import TaskData

SEED = 30
EVERY = 5
DURATION = 14.0  # s: align_forceps ends ≈ 9.3 s, the approach runs on past 14 s
CENTER = KEYPOINTS[Instrument.FBF].index("Center")


@pytest.fixture(scope="module")
def short_run() -> TaskRun:
    return collect_task_run(SEED, every=EVERY, duration=DURATION)


def _window(image: np.ndarray, uv: np.ndarray, half: int = 2) -> np.ndarray:
    u, v = (round(float(c)) for c in uv)
    return image[max(v - half, 0) : v + half + 1, max(u - half, 0) : u + half + 1]


def _approach(run: TaskRun) -> list[int]:
    return [k for k, f in enumerate(run.frames) if "approach_grasp_point" in f.node]


# ------------------------------------------------------------------------- the collection


def test_a_short_run_keeps_every_kth_frame_of_the_task(short_run: TaskRun) -> None:
    assert short_run.outcome == "aborted"  # stopped at the duration, not failed
    assert "max duration" in short_run.reason
    times = np.array([f.time for f in short_run.frames])
    assert len(times) == math.floor(DURATION / (0.1 * EVERY)) + 1
    np.testing.assert_allclose(times, 0.1 * EVERY * np.arange(len(times)), atol=1e-6)
    nodes = [f.node for f in short_run.frames]
    assert nodes[0] == ""  # captured before the first tick
    first = {name: nodes.index(name) for name in ("align_forceps", "approach_grasp_point")}
    assert first["align_forceps"] < first["approach_grasp_point"]
    assert short_run.nodes()["approach_grasp_point"] >= 3


def test_frames_show_both_tools_with_their_ground_truth(short_run: TaskRun) -> None:
    for frame in short_run.frames:
        assert frame.rgb.shape == (512, 640, 3)
        assert frame.rgb.dtype == np.uint8
        assert frame.labels.shape == (512, 640)
        assert np.count_nonzero(frame.labels == LABELS["fbf"]) > 500, frame.time
        assert np.count_nonzero(frame.labels == LABELS["pch"]) > 500, frame.time
        assert np.count_nonzero(frame.labels == LABELS["gallbladder"]) > 5000, frame.time
        for instrument in Instrument:
            assert frame.keypoints[instrument.value].shape == (len(KEYPOINTS[instrument]), 2)


def test_approach_frames_show_the_forceps_center_on_the_forceps(short_run: TaskRun) -> None:
    """The diagnosed pose: descending onto the grasp point, the FBF's Center keypoint is seen
    and the 5×5 window round it is the forceps' own pixels (what lifting needs)."""
    approach = _approach(short_run)
    for k in approach:
        frame = short_run.frames[k]
        center = frame.keypoints["fbf"][CENTER]
        assert np.isfinite(center).all(), frame.time
        window = _window(frame.labels, center)
        assert np.mean(window == LABELS["fbf"]) >= 0.9, (frame.time, window)


def test_a_run_is_saved_and_loaded_whole(short_run: TaskRun, tmp_path: Path) -> None:
    path = tmp_path / "run.npz"
    short_run.save(path)
    loaded = TaskRun.load(path)
    assert (loaded.seed, loaded.every, loaded.duration, loaded.outcome, loaded.rounds) == (
        short_run.seed, short_run.every, short_run.duration, short_run.outcome,
        short_run.rounds)
    assert loaded.nodes() == short_run.nodes()
    for a, b in zip(loaded.frames, short_run.frames, strict=True):
        assert a.time == b.time
        assert np.array_equal(a.rgb, b.rgb)
        assert np.array_equal(a.labels, b.labels)
        for name in b.keypoints:
            np.testing.assert_array_equal(a.keypoints[name], b.keypoints[name])


def test_frames_of_runs_gives_each_run_whole_in_a_seeded_order(short_run: TaskRun) -> None:
    renderer = frames_of_runs([short_run], lambda f: f.time)
    first, again = renderer(SEED), renderer(SEED)
    assert first == again
    assert sorted(first) == [f.time for f in short_run.frames]
    assert first != [f.time for f in short_run.frames]  # shuffled: a cut run spans the task
    with pytest.raises(KeyError):
        renderer(SEED + 1)


def test_bad_arguments_are_refused_before_anything_runs(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="every must be an integer ≥ 1"):
        collect_task_run(SEED, every=0)
    with pytest.raises(ValueError, match="every must be an integer"):
        collect_task_run(SEED, every=2.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="duration must be a positive"):
        collect_task_run(SEED, duration=0.0)
    with pytest.raises(ValueError, match="duration must be a positive"):
        collect_task_run(SEED, duration=math.nan)
    with pytest.raises(ValueError, match="seed must be a non-negative integer"):
        collect_task_run(-1)
    with pytest.raises(FileNotFoundError, match=r"absent\.yaml"):
        collect_task_run(SEED, tree=tmp_path / "absent.yaml")
    fake = tmp_path / "fake.yaml"
    fake.write_text("backend: {type: fake}\n")
    with pytest.raises(ValueError, match=r"come from the twin.*'fake'"):
        collect_task_run(SEED, config=fake)
    with pytest.raises(ValueError, match="task every must be ≥ 1"):
        TaskData(runs=1, every=0)
    with pytest.raises(ValueError, match="negative"):
        TaskData(runs=-1)
    with pytest.raises(ValueError, match="at most 50 task validation runs"):
        TaskData(validation_runs=51)


@pytest.mark.parametrize(("option", "value", "message"), [
    ("--task-runs", "-1", "must be ≥ 0"),
    ("--task-every", "0", "must be ≥ 1"),
    ("--task-duration", "0", "positive number of seconds"),
    ("--task-duration", "inf", "positive number of seconds"),
])
def test_training_commands_refuse_bad_task_options(
    option: str, value: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from sim.train_cli import register_cli

    parser = argparse.ArgumentParser(prog="surgex")
    register_cli(parser.add_subparsers(dest="command"))
    for network in ("seg", "kpt"):
        with pytest.raises(SystemExit):
            parser.parse_args(["train", network, option, value])
        assert message in capsys.readouterr().err


def test_training_takes_cached_task_runs_and_records_them(
    short_run: TaskRun, tmp_path: Path
) -> None:
    """``--task-runs 1`` with the run already in the cache: mixed in, recorded in provenance."""
    from sim.train_cli import register_cli

    cache = tmp_path / "cache"
    stored = dataclasses.replace(short_run, seed=TASK_SEED_START)
    stored.save(task_run_path(cache / "task_runs", TASK_SEED_START, EVERY, DURATION))
    parser = argparse.ArgumentParser(prog="surgex")
    register_cli(parser.add_subparsers(dest="command"))
    for network, extra in (("seg", []), ("kpt", ["--frames-per-scene", "2"])):
        out = tmp_path / f"{network}.pt"
        args = parser.parse_args(
            ["train", network, "--frames", "2", "--epochs", "1", "--max-steps", "1",
             "--val-frames", "0", "--task-runs", "1", "--task-every", str(EVERY),
             "--task-duration", str(DURATION), "--cache", str(cache), "--out", str(out),
             *extra])
        assert args.func(args) == 0
        training = json.loads(out.with_suffix(".json").read_text())["training"]
        task = training["task_frames"]
        assert task["train"]["frames"] == len(short_run.frames)
        assert task["train"]["seeds"] == [TASK_SEED_START, TASK_SEED_START]
        assert task["train"]["frames_per_node"] == short_run.nodes()
        assert (task["every"], task["duration_s"]) == (EVERY, DURATION)
        assert training["train_seeds"] == [1000, TASK_SEED_START]
        assert training["render_seeds"] == [1000, 1000]
        assert f"--task-runs 1 --task-val-runs 0 --task-every {EVERY}" in training["command"]


# ------------------------------------------------------------- the builtin networks on them


def test_builtin_segmentation_covers_the_forceps_center_window(short_run: TaskRun) -> None:
    """The diagnosis: lifting needs ≥ ``min_own_fraction`` (25 %) own pixels in the window
    round the keypoint; the network used to label 0 % of it instrument from t = 9.4 s on."""
    from perception.lifting import LiftingParams
    from perception.segmentation import BuiltinSegmentation

    needed = LiftingParams().min_own_fraction
    backend = BuiltinSegmentation(device="cpu", threads=1)
    fractions = []
    for k in _approach(short_run):
        frame = short_run.frames[k]
        result = backend.segment(StereoFrame(frame.rgb, frame.rgb, frame.time, k))
        assert result.ok, result.error
        assert result.instruments is not None
        fractions.append(float(_window(result.instruments, frame.keypoints["fbf"][CENTER]).mean()))
    print(f"\ninstrument fraction of the FBF Center window, approach frames: {fractions}")
    assert min(fractions) >= needed, fractions


def test_builtin_keypoints_find_the_forceps_center_while_it_approaches(
    short_run: TaskRun,
) -> None:
    from perception.keypoints_builtin import BuiltinKeypoints

    backend = BuiltinKeypoints(device="cpu", threads=1)
    errors = []
    for k in _approach(short_run):
        frame = short_run.frames[k]
        result = backend.detect(StereoFrame(frame.rgb, frame.rgb, frame.time, k))
        assert result.ok, result.error
        found = result.points["fbf"][CENTER]
        errors.append(float(np.linalg.norm(found - frame.keypoints["fbf"][CENTER]))
                      if np.isfinite(found).all() else math.inf)
    print(f"\nFBF Center error, approach frames (px): {np.round(errors, 2).tolist()}")
    assert np.median(errors) <= 3.0, errors  # the keypoint bar (tests/sim_keypoints)
    assert np.isfinite(errors).all(), errors  # detected in every frame


def test_a_cached_run_of_another_tree_is_not_taken_for_this_trees(tmp_path: Path) -> None:
    """The cache name carries the tree's and config's digest: runs of the leaned-hook tree
    (before ``view_tilt``) must not train a network for the turned hook."""
    from sim.task_frames import TASK_CONFIG, TASK_TREE, task_digest

    other = tmp_path / "tree.yaml"
    other.write_text(TASK_TREE.read_text() + "# the same tree, edited\n")
    assert task_digest(other, TASK_CONFIG) != task_digest()
    # a subtree beside it counts too
    same = tmp_path / "same" / TASK_TREE.name
    same.parent.mkdir()
    same.write_text(TASK_TREE.read_text())
    (same.parent / "dissect_round.yaml").write_text("# another round\n")
    assert task_digest(same, TASK_CONFIG) != task_digest()
    assert task_digest() in task_run_path(tmp_path, TASK_SEED_START, EVERY, DURATION).name
