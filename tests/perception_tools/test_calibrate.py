"""Stereo calibration on chessboards rendered through a known calibration (5 mm baseline)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from perception.calibrate import (
    CalibrationFailed,
    board_points,
    calibrate_stereo,
    calibrate_stereo_dirs,
    find_corners,
    parse_board,
)
from perception.calibration import load_calibration
from tests.perception_tools import synthetic_boards as boards


@pytest.fixture(scope="module")
def pairs() -> list[tuple[np.ndarray, np.ndarray]]:
    return boards.stereo_pairs(boards.truth(), count=10)


def test_recovers_the_known_calibration(pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
    truth = boards.truth()
    report = calibrate_stereo([p[0] for p in pairs], [p[1] for p in pairs], boards.BOARD,
                              boards.SQUARE)
    c = report.calibration
    assert len(report.pairs_used) == 10
    assert not report.rejected
    assert report.rms < 0.2
    assert c.image_size == boards.SIZE
    for K, K_true in ((c.K_left, truth.K_left), (c.K_right, truth.K_right)):
        np.testing.assert_allclose(np.diag(K)[:2], np.diag(K_true)[:2], rtol=0.005)
        np.testing.assert_allclose(K[:2, 2], K_true[:2, 2], atol=2.0)
    assert report.baseline == pytest.approx(0.005, abs=0.1e-3)
    np.testing.assert_allclose(c.T, truth.T, atol=0.25e-3)
    rotation_error, _ = cv2.Rodrigues(c.R @ truth.R.T)
    assert np.degrees(np.linalg.norm(rotation_error)) < 0.1
    # distortion: compare what it does where the boards were seen (≈ 150–500 × 120–380 px;
    # outside, any fit extrapolates), not the coefficients, which trade off against each other
    grid = np.array([[[u, v]] for u in (160.0, 320.0, 480.0) for v in (128.0, 256.0, 384.0)])
    ours = cv2.undistortPoints(grid, c.K_left, c.D_left, P=truth.K_left)
    true = cv2.undistortPoints(grid, truth.K_left, truth.D_left, P=truth.K_left)
    assert np.linalg.norm(ours - true, axis=2).max() < 1.5
    assert "baseline: 5.0" in report.summary()


def test_folders_yaml_and_rejected_pairs(
    pairs: list[tuple[np.ndarray, np.ndarray]], tmp_path: Path
) -> None:
    for side, index in (("left", 0), ("right", 1)):
        (tmp_path / side).mkdir()
        for i, pair in enumerate(pairs[:6]):
            cv2.imwrite(str(tmp_path / side / f"{i:03d}.png"), pair[index])
    blank = np.full_like(pairs[0][0], 128)
    cv2.imwrite(str(tmp_path / "right" / "003.png"), blank)  # board missing in one right image
    out = tmp_path / "config" / "camera.yaml"
    report = calibrate_stereo_dirs(tmp_path / "left", tmp_path / "right", boards.BOARD,
                                   1000 * boards.SQUARE, out)
    assert report.pairs_used == ("000.png", "001.png", "002.png", "004.png", "005.png")
    assert report.rejected == ("003.png: board not found in right",)
    loaded = load_calibration(out)
    np.testing.assert_allclose(loaded.T, report.calibration.T)
    assert loaded.baseline == pytest.approx(0.005, abs=0.15e-3)
    (tmp_path / "right" / "005.png").rename(tmp_path / "right" / "006.png")
    with pytest.raises(ValueError, match="same file names"):
        calibrate_stereo_dirs(tmp_path / "left", tmp_path / "right", boards.BOARD, 4.0)


def test_too_few_views_and_bad_boards(pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
    with pytest.raises(CalibrationFailed, match="found in both images of 2"):
        calibrate_stereo([p[0] for p in pairs[:2]], [p[1] for p in pairs[:2]], boards.BOARD,
                         boards.SQUARE)
    assert find_corners(pairs[0][0], (7, 7)) is None  # wrong pattern size: not found
    corners = find_corners(pairs[0][0], boards.BOARD)
    assert corners is not None
    assert corners.shape == (54, 1, 2)
    assert board_points(boards.BOARD, 2.0)[-1].tolist() == [16.0, 10.0, 0.0]
    assert parse_board("9x6") == (9, 6)
    assert parse_board("9×6") == (9, 6)
    for bad in ("9", "9x", "1x6", "axb"):
        with pytest.raises(ValueError, match="board"):
            parse_board(bad)
