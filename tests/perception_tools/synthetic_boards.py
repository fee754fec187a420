"""Chessboard pairs rendered through a known stereo calibration (for ``calibrate`` tests).

Every pixel of each (distorted) image is undistorted once per camera (``undistortPoints``),
giving its ray; per pose the ray meets the board plane through the board→image homography of
that camera, and the board's pattern is evaluated there on a 3×3 sub-pixel grid (box-filtered,
so edges are anti-aliased). The board has a white quiet zone one square wide and lies on a grey
background.
"""

from __future__ import annotations

import cv2
import numpy as np

from perception.scene import StereoCalibration

SIZE = (640, 512)  # width, height
BOARD = (9, 6)  # inner corners
SQUARE = 0.004  # m


def truth() -> StereoCalibration:
    """5 mm baseline, a slight rotation between the eyes, small distortion."""
    K_left = np.array([[600.0, 0.0, 322.0], [0.0, 602.0, 254.0], [0.0, 0.0, 1.0]])
    K_right = np.array([[598.0, 0.0, 317.0], [0.0, 599.0, 258.0], [0.0, 0.0, 1.0]])
    R, _ = cv2.Rodrigues(np.array([0.003, -0.008, 0.002]))
    return StereoCalibration(
        image_size=SIZE,
        K_left=K_left,
        D_left=np.array([-0.08, 0.05, 0.0005, -0.0003, 0.0]),
        K_right=K_right,
        D_right=np.array([-0.06, 0.03, -0.0004, 0.0002, 0.0]),
        R=R,
        T=np.array([-0.005, 0.00005, 0.0001]),
    )


def poses(count: int = 12, seed: int = 3) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses in the left camera: (R, t), board centred 80–120 mm away, tilted ≤ 35°."""
    rng = np.random.default_rng(seed)
    cols, rows = BOARD
    centre = np.array([(cols - 1) * SQUARE / 2, (rows - 1) * SQUARE / 2, 0.0])
    out = []
    for _ in range(count):
        tilt = rng.uniform(-0.6, 0.6, size=2)
        R, _ = cv2.Rodrigues(np.array([tilt[0], tilt[1], rng.uniform(-0.4, 0.4)]))
        position = np.array([rng.uniform(-0.012, 0.012), rng.uniform(-0.01, 0.01),
                             rng.uniform(0.08, 0.12)])
        out.append((R, position - R @ centre))
    return out


def _pattern(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    cols, rows = BOARD
    i = np.floor(x / SQUARE).astype(np.int64)
    j = np.floor(y / SQUARE).astype(np.int64)
    # squares -1..cols by -1..rows are the board; one more square each way is white
    on_board = (i >= -1) & (i <= cols - 1) & (j >= -1) & (j <= rows - 1)
    quiet = (i >= -2) & (i <= cols) & (j >= -2) & (j <= rows)
    black = on_board & ((i + j) % 2 == 0)
    value = np.full(x.shape, 120.0)
    value[quiet] = 235.0
    value[black] = 25.0
    return value


def pixel_rays(K: np.ndarray, D: np.ndarray) -> list[np.ndarray]:
    """Normalised undistorted rays (N, 2) of a 3×3 sub-pixel grid of every pixel."""
    width, height = SIZE
    offsets = (np.arange(3) - 1) / 3.0
    out = []
    for dy in offsets:
        for dx in offsets:
            u, v = np.meshgrid(np.arange(width) + dx, np.arange(height) + dy)
            pixels = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
            normalised = cv2.undistortPoints(pixels.astype(np.float64), K, D,
                                             criteria=(cv2.TERM_CRITERIA_COUNT
                                                       | cv2.TERM_CRITERIA_EPS, 20, 1e-9))
            out.append(normalised.reshape(-1, 2))
    return out


def render(rays: list[np.ndarray], R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Grey image of the board at (R, t) in the camera whose :func:`pixel_rays` are given."""
    width, height = SIZE
    acc = np.zeros(height * width)
    Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], t]))  # ray → board (x, y, 1)
    for n in rays:
        board = Hinv[:, :2] @ n.T + Hinv[:, 2:3]
        acc += _pattern(board[0] / board[2], board[1] / board[2])
    return np.clip(acc / len(rays), 0, 255).astype(np.uint8).reshape(height, width)


def stereo_pairs(
    calibration: StereoCalibration, count: int = 12
) -> list[tuple[np.ndarray, np.ndarray]]:
    """(left, right) grey images of the board in ``count`` poses."""
    pairs = []
    rays_left = pixel_rays(calibration.K_left, calibration.D_left)
    rays_right = pixel_rays(calibration.K_right, calibration.D_right)
    for R, t in poses(count):
        R_right = calibration.R @ R
        t_right = calibration.R @ t + calibration.T.reshape(3)
        left = render(rays_left, R, t)
        right = render(rays_right, R_right, t_right)
        pairs.append((left, right))
    return pairs
