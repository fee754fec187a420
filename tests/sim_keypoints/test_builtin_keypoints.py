"""The builtin keypoint network: accuracy on held-out twin scenes, the contract, training path.

Pixel errors are measured at the endoscope's 640×512 against the twin camera's ground truth
(projected keypoint sites that pass its depth test); a keypoint counts where the camera sees it.
Run with ``-s`` to see the per-keypoint figures (they are in docs/perception-keypoints.md).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from perception.keypoints import INSTRUMENTS, KeypointBackend
from perception.keypoints_builtin import BUILTIN_KEYPOINT_WEIGHTS, BuiltinKeypoints
from perception.models.heatmap import decode_heatmaps, heatmap_to_image, image_to_heatmap
from perception.scene import KEYPOINTS, Instrument, StereoFrame

REPO = Path(__file__).resolve().parents[2]

#: the issue's bars (issue 4 §4); never lowered to fit a result
MEDIAN_PIXEL_ERROR = 3.0
#: a keypoint is scored where the held-out frames see it at least this often
MIN_SEEN = 5


@pytest.fixture(scope="module")
def pixel_figures(
    builtin_keypoints: BuiltinKeypoints, keypoint_frames: list[StereoFrame]
) -> dict[str, dict[str, float]]:
    """Per ``instrument.keypoint``: seen, detected, false detections, median error (px)."""
    out: dict[str, dict[str, float]] = {}
    errors: dict[str, list[float]] = {}
    for frame in keypoint_frames:
        result = builtin_keypoints.detect(frame)
        assert result.ok, result.error
        assert frame.keypoints is not None
        for name in INSTRUMENTS:
            truth = np.asarray(frame.keypoints[name])
            found = result.points[name]
            for j, keypoint in enumerate(KEYPOINTS[Instrument(name)]):
                key = f"{name}.{keypoint}"
                row = out.setdefault(key, {"seen": 0, "detected": 0, "false": 0, "unseen": 0})
                seen = bool(np.isfinite(truth[j]).all())
                hit = bool(np.isfinite(found[j]).all())
                if seen:
                    row["seen"] += 1
                    if hit:
                        row["detected"] += 1
                        errors.setdefault(key, []).append(
                            float(np.linalg.norm(found[j] - truth[j])))
                else:
                    row["unseen"] += 1
                    row["false"] += int(hit)
    print(f"\n{'keypoint':<22}{'seen':>5}{'det':>5}{'false':>6}{'median px':>10}{'p90 px':>8}")
    for key, row in out.items():
        e = np.asarray(errors.get(key, []))
        row["median"] = float(np.median(e)) if e.size else math.nan
        row["p90"] = float(np.percentile(e, 90)) if e.size else math.nan
        print(f"{key:<22}{row['seen']:>5.0f}{row['detected']:>5.0f}{row['false']:>6.0f}"
              f"{row['median']:>10.2f}{row['p90']:>8.2f}")
    return out


def _scored(figures: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    return {k: v for k, v in figures.items() if v["seen"] >= MIN_SEEN}


def test_held_out_frames_see_the_tip_anchors(pixel_figures: dict[str, dict[str, float]]) -> None:
    assert pixel_figures["fbf.Center"]["seen"] >= MIN_SEEN
    assert pixel_figures["pch.CentralScrew"]["seen"] >= MIN_SEEN
    assert len(_scored(pixel_figures)) >= 8


#: keypoints the held-out frames see at least MIN_SEEN times (the others — FBF Head, PCH
#: StartHook, CentralHook and, since the renders bend the wrists (2026-12-22), RightScrewBottom
#: — are hidden by the tool itself in almost every pose; the bent wrists show TipHook)
SCORED = ("fbf.Edge", "fbf.Center", "fbf.TipLeft", "fbf.TipRight", "pch.LeftScrewBottom",
          "pch.LeftScrewTop", "pch.CentralScrew", "pch.TipHook", "pch.RightScrewTop")

_BOTTOM_SCREWS = pytest.mark.xfail(strict=True, reason=(
    "measured median 8.18 px (LeftScrewBottom, 5 of 7 seen detected) on seeds 0-7 with the "
    "wrist-bent renders + view_tilt task frames weights (2026-12-22; the weights before on the "
    "same frames: 9.20 px); validation 6.37 px; the bottom screws are seen in about a quarter "
    "of the rendered training frames, the top screws in more than half"))


@pytest.mark.parametrize("key", [
    pytest.param(k, marks=_BOTTOM_SCREWS) if k.endswith("ScrewBottom") else k for k in SCORED
])
def test_median_pixel_error_of_seen_keypoints(
    key: str, pixel_figures: dict[str, dict[str, float]],
) -> None:
    row = pixel_figures[key]
    assert row["seen"] >= MIN_SEEN, row
    assert row["median"] <= MEDIAN_PIXEL_ERROR, (key, row)


def test_the_scored_keypoints_are_the_ones_seen_often_enough(
    pixel_figures: dict[str, dict[str, float]],
) -> None:
    assert set(_scored(pixel_figures)) == set(SCORED)


def test_seen_keypoints_are_detected(pixel_figures: dict[str, dict[str, float]]) -> None:
    seen = sum(row["seen"] for row in pixel_figures.values())
    detected = sum(row["detected"] for row in pixel_figures.values())
    print(f"\nrecall {detected / seen:.3f}")
    assert detected / seen >= 0.85


@pytest.mark.xfail(strict=True, reason=(
    "measured 33 of 262 unseen keypoints reported (0.126; validation 0.143) at the shipped "
    "threshold 0.3 with the wrist-bent renders + view_tilt task frames weights (2026-12-22; "
    "the weights before on the same frames: 0.125), keypoints the twin's depth test hides; "
    "for the renders-only weights threshold 0.45 gave 0.026 but recall 0.80 and lost the FBF "
    "and PCH anchors on seed 1"))
def test_unseen_keypoints_are_not_invented(pixel_figures: dict[str, dict[str, float]]) -> None:
    unseen = sum(row["unseen"] for row in pixel_figures.values())
    false = sum(row["false"] for row in pixel_figures.values())
    print(f"\nfalse detections {false / unseen:.3f}")
    assert false / unseen <= 0.05


def test_result_contract(
    builtin_keypoints: BuiltinKeypoints, keypoint_frames: list[StereoFrame]
) -> None:
    assert isinstance(builtin_keypoints, KeypointBackend)
    frame = keypoint_frames[0]
    result = builtin_keypoints.detect(frame)
    assert result.ok
    assert (result.stamp, result.sequence) == (frame.stamp, frame.sequence)
    assert set(result.points) == set(INSTRUMENTS)
    for name in INSTRUMENTS:
        uv = result.points[name]
        confidence = result.confidence[name]
        found = np.isfinite(uv).all(axis=1)
        assert np.isnan(uv[~found]).all()  # both coordinates or neither
        assert (confidence[~found] == 0).all()
        assert (confidence[found] >= builtin_keypoints.threshold).all()
        assert (confidence <= 1).all()
        assert (uv[found] >= 0).all()
        assert (uv[found, 0] <= 639).all()
        assert (uv[found, 1] <= 511).all()
    assert builtin_keypoints.device == "cpu"


def test_an_image_without_instruments_gives_no_keypoints(
    builtin_keypoints: BuiltinKeypoints,
) -> None:
    grey = np.full((512, 640, 3), 90, dtype=np.uint8)
    result = builtin_keypoints.detect(StereoFrame(grey, grey, 0.0, 1))
    assert result.ok
    assert all(result.detected(name) == 0 for name in INSTRUMENTS)


def test_bad_frames_give_an_error_not_an_exception(builtin_keypoints: BuiltinKeypoints) -> None:
    grey = np.zeros((64, 80), dtype=np.uint8)
    result = builtin_keypoints.detect(StereoFrame(grey, grey, 1.0, 3))
    assert not result.ok
    assert result.points == {}
    assert result.sequence == 3
    floats = np.zeros((64, 80, 3), dtype=np.float32)
    assert not builtin_keypoints.detect(
        StereoFrame(floats, floats, 1.0, 4)).ok  # type: ignore[arg-type]
    tiny = np.zeros((4, 4, 3), dtype=np.uint8)
    assert not builtin_keypoints.detect(StereoFrame(tiny, tiny, 1.0, 5)).ok


def test_options_and_set_up_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown builtin keypoint option"):
        BuiltinKeypoints.from_options({"treshold": 0.5})
    with pytest.raises(ValueError, match="threshold"):
        BuiltinKeypoints.from_options({"threshold": 1.5})
    assert BuiltinKeypoints.from_options({"threshold": 0.5}).threshold == 0.5
    backend = BuiltinKeypoints(tmp_path / "absent.pt")  # construction does no I/O
    image = np.zeros((64, 80, 3), dtype=np.uint8)
    with pytest.raises(FileNotFoundError, match=r"absent\.pt"):
        backend.detect(StereoFrame(image, image, 0.0, 0))
    (tmp_path / "bad.pt").write_bytes(b"")
    (tmp_path / "bad.json").write_text(json.dumps({"keypoints": {"fbf": ["Head"]}}))
    with pytest.raises(ValueError, match="malformed keypoint metadata"):
        BuiltinKeypoints(tmp_path / "bad.pt").load()


def test_shipped_weights_are_small_and_described() -> None:
    assert BUILTIN_KEYPOINT_WEIGHTS.is_file()
    assert BUILTIN_KEYPOINT_WEIGHTS.stat().st_size < 1024 * 1024
    meta = json.loads(BUILTIN_KEYPOINT_WEIGHTS.with_suffix(".json").read_text())
    assert meta["keypoints"] == {i.value: list(KEYPOINTS[i]) for i in Instrument}
    assert meta["input_size"] == [320, 256]
    training = meta["training"]
    assert training["train_seeds"][0] >= 1000
    assert all(900 <= s <= 999 for s in training["validation_seeds"])
    assert training["seconds"] <= 15 * 60
    import hashlib

    digest = hashlib.sha256(BUILTIN_KEYPOINT_WEIGHTS.read_bytes()).hexdigest()
    assert meta["weights_sha256"] == digest


def test_importing_perception_does_not_import_torch() -> None:
    code = (
        "import sys, perception, perception.keypoints_builtin, perception.train_kpt\n"
        "from perception.keypoints_builtin import BuiltinKeypoints\n"
        "BuiltinKeypoints()\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO)


# ------------------------------------------------------------------------------ decoding


@pytest.mark.parametrize("centre", [(40.3, 21.7), (10.0, 50.45), (0.2, 63.0), (79.5, 0.1)])
def test_peak_decoding_recovers_a_gaussian_to_a_fraction_of_a_pixel(
    centre: tuple[float, float],
) -> None:
    ys, xs = np.mgrid[0:64, 0:80]
    gaussian = np.exp(-((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2) / 2.0)
    maps = np.stack([0.9 * gaussian, 0.1 * gaussian])
    peaks = decode_heatmaps(maps, threshold=0.3)
    assert np.isnan(peaks.xy[1]).all()  # below the threshold: not a guess
    assert peaks.peak[0] == pytest.approx(0.9 * gaussian.max())
    # Inside: the log-quadratic fit is exact; at the border the step along that axis is 0.
    inside = np.array([1.0 <= c <= n - 2.0 for c, n in zip(centre, (80, 64), strict=True)])
    error = np.abs(peaks.xy[0] - np.asarray(centre))
    assert (error[inside] < 1e-6).all()
    assert (error[~inside] <= 0.5).all()


def test_heatmap_and_image_coordinates_round_trip() -> None:
    uv = np.array([[0.0, 0.0], [639.0, 511.0], [123.4, 77.7]])
    xy = image_to_heatmap(uv, (640, 512), (160, 128))
    assert xy[0] == pytest.approx([-0.375, -0.375])  # pixel centres, stride 4
    assert np.allclose(heatmap_to_image(xy, (640, 512), (160, 128)), uv)


# ------------------------------------------------------------------------------ training


def test_training_smoke_through_the_cli(tmp_path: Path) -> None:
    from perception.train_kpt import KeypointDataset, render_dataset
    from sim.train_kpt_cli import register_kpt, render_keypoint_scene

    def renderer(seed: int) -> list[tuple[np.ndarray, dict[str, np.ndarray]]]:
        return render_keypoint_scene(seed, frames_per_scene=2)

    cache = tmp_path / "cache"
    cache.mkdir()
    # Two frames of a training seed and two of a validation seed, cached as the CLI names them.
    render_dataset(renderer, [1000], 2).save(cache / "kpt_train_2x2.npz")
    render_dataset(renderer, [900], 2).save(cache / "kpt_validation_2x2.npz")
    assert len(KeypointDataset.load(cache / "kpt_train_2x2.npz")) == 2

    parser = argparse.ArgumentParser()
    register_kpt(parser.add_subparsers(dest="command", required=True))
    out = tmp_path / "kpt.pt"
    args = parser.parse_args(["kpt", "--frames", "2", "--val-frames", "2", "--epochs", "1",
                              "--frames-per-scene", "2", "--max-steps", "1", "--cache",
                              str(cache), "--out", str(out)])
    assert args.func(args) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["training"]["steps"] == 1
    backend = BuiltinKeypoints(out, device="cpu")
    rgb, _ = renderer(1000)[0]
    result = backend.detect(StereoFrame(rgb, rgb, 0.0, 0))
    assert result.ok
    assert set(result.points) == set(INSTRUMENTS)
