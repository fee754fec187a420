"""Stereo calibration from chessboard image pairs (``surgex calibrate``).

Procedure (OpenCV's, in the order its documentation recommends):

1. ``findChessboardCorners`` (adaptive threshold + normalisation) on each grey image, refined
   with ``cornerSubPix`` (11×11 window, 30 iterations or 0.001 px). A pair is used only if the
   board is found in **both** images; the others are listed in the report.
2. ``calibrateCamera`` per camera: intrinsics and distortion, each from its own images (every
   image where the board was found, not only the paired ones).
3. ``stereoCalibrate`` over the pairs with ``CALIB_USE_INTRINSIC_GUESS``, refining both
   cameras' intrinsics together with ``R``, ``T``.

``k3`` is fixed at 0 by default (``fix_k3``): an endoscope's small field of view leaves the
sixth-order term unobservable from a dozen views, where it only trades off against ``k1``/``k2``.

The board is given as COLS×ROWS **inner** corners (OpenCV's ``patternSize``) and the square's
side in millimetres; everything written is SI (``T`` in metres), in the calibration YAML of
:mod:`perception.calibration`. The reprojection RMS is in pixels (OpenCV's, over both images of
every pair); the baseline is ``|T|``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from perception.calibration import save_calibration
from perception.scene import StereoCalibration

__all__ = [
    "IMAGE_SUFFIXES",
    "CalibrationFailed",
    "StereoCalibrationReport",
    "board_points",
    "calibrate_stereo",
    "calibrate_stereo_dirs",
    "find_corners",
    "parse_board",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

_SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)
_STEREO = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-6)


class CalibrationFailed(RuntimeError):
    """Too few usable views, or OpenCV could not calibrate; the message says which."""


@dataclass(frozen=True)
class StereoCalibrationReport:
    """The calibration and how well it fits.

    Attributes:
        calibration: the result (``T`` in metres).
        rms: stereo reprojection RMS, pixels (``stereoCalibrate``'s).
        rms_left, rms_right: per-camera RMS of ``calibrateCamera``, pixels.
        pairs_used: names (or indices) of the pairs used by the stereo step.
        rejected: names of images or pairs left out, with the reason.
    """

    calibration: StereoCalibration
    rms: float
    rms_left: float
    rms_right: float
    pairs_used: tuple[str, ...]
    rejected: tuple[str, ...] = field(default=())

    @property
    def baseline(self) -> float:
        return self.calibration.baseline

    def summary(self) -> str:
        c = self.calibration
        lines = [
            f"pairs used: {len(self.pairs_used)}"
            + (f", rejected: {len(self.rejected)}" if self.rejected else ""),
            f"reprojection RMS: stereo {self.rms:.3f} px (left {self.rms_left:.3f}, "
            f"right {self.rms_right:.3f})",
            f"baseline: {1000 * self.baseline:.3f} mm  T = "
            + ", ".join(f"{1000 * v:.3f}" for v in c.T.reshape(-1)) + " mm",
            f"left:  fx {c.K_left[0, 0]:.2f} fy {c.K_left[1, 1]:.2f} "
            f"cx {c.K_left[0, 2]:.2f} cy {c.K_left[1, 2]:.2f}",
            f"right: fx {c.K_right[0, 0]:.2f} fy {c.K_right[1, 1]:.2f} "
            f"cx {c.K_right[0, 2]:.2f} cy {c.K_right[1, 2]:.2f}",
        ]
        lines += [f"  rejected {r}" for r in self.rejected]
        return "\n".join(lines)


def parse_board(text: str) -> tuple[int, int]:
    """``"9x6"`` → (9, 6) inner corners; :class:`ValueError` with the expected form."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        cols, rows = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"board {text!r}: expected COLSxROWS of inner corners, e.g. 9x6") from None
    if cols < 2 or rows < 2:
        raise ValueError(f"board {text!r}: needs at least 2x2 inner corners")
    return cols, rows


def board_points(board: tuple[int, int], square: float) -> np.ndarray:
    """(N, 3) float32 corner positions on the board plane (z = 0), row by row, in ``square``'s
    unit — the order ``findChessboardCorners`` reports them in."""
    cols, rows = board
    grid = np.zeros((rows * cols, 3), np.float32)
    grid[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
    return grid


def find_corners(image: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """(N, 1, 2) float32 sub-pixel corners of ``board`` in an image, or ``None``."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, board, flags=flags)
    if not found or corners is None:
        return None
    refined = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), _SUBPIX)
    return np.asarray(refined, dtype=np.float32).reshape(-1, 1, 2)


def calibrate_stereo(
    left_images: Sequence[np.ndarray],
    right_images: Sequence[np.ndarray],
    board: tuple[int, int],
    square: float,
    names: Sequence[str] | None = None,
    fix_k3: bool = True,
    min_pairs: int = 3,
) -> StereoCalibrationReport:
    """Calibrate from paired images (same order); ``square`` in metres.

    Raises:
        ValueError: the lists differ in length, or images differ in size.
        CalibrationFailed: fewer than ``min_pairs`` pairs show the board in both images.
    """
    if len(left_images) != len(right_images):
        raise ValueError(f"{len(left_images)} left and {len(right_images)} right images")
    names = [str(i) for i in range(len(left_images))] if names is None else list(names)
    sizes = {img.shape[:2] for img in (*left_images, *right_images)}
    if len(sizes) != 1:
        raise ValueError(f"images differ in size: {sorted(sizes)}")
    height, width = next(iter(sizes))
    size = (width, height)
    template = board_points(board, square)

    left_corners: list[np.ndarray | None] = [find_corners(img, board) for img in left_images]
    right_corners: list[np.ndarray | None] = [find_corners(img, board) for img in right_images]
    rejected = []
    for name, lc, rc in zip(names, left_corners, right_corners, strict=True):
        missing = [side for side, c in (("left", lc), ("right", rc)) if c is None]
        if missing:
            rejected.append(f"{name}: board not found in {' and '.join(missing)}")
    pairs = [i for i in range(len(names))
             if left_corners[i] is not None and right_corners[i] is not None]
    if len(pairs) < min_pairs:
        raise CalibrationFailed(
            f"the board {board[0]}x{board[1]} was found in both images of {len(pairs)} pair(s); "
            f"at least {min_pairs} are needed"
        )

    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0

    def mono(corners: list[np.ndarray | None]) -> tuple[float, np.ndarray, np.ndarray]:
        views = [c for c in corners if c is not None]
        rms, K, D, _, _ = cv2.calibrateCamera(
            [template] * len(views), views, size, None, None, flags=flags
        )
        return float(rms), np.asarray(K), np.asarray(D)

    rms_left, K1, D1 = mono(left_corners)
    rms_right, K2, D2 = mono(right_corners)
    left_views = [c for i, c in enumerate(left_corners) if i in pairs and c is not None]
    right_views = [c for i, c in enumerate(right_corners) if i in pairs and c is not None]
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        [template] * len(pairs),
        left_views,
        right_views,
        K1, D1, K2, D2, size,
        criteria=_STEREO,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS | flags,
    )
    calibration = StereoCalibration(
        image_size=size,
        K_left=np.asarray(K1, dtype=np.float64),
        D_left=np.asarray(D1, dtype=np.float64).reshape(-1),
        K_right=np.asarray(K2, dtype=np.float64),
        D_right=np.asarray(D2, dtype=np.float64).reshape(-1),
        R=np.asarray(R, dtype=np.float64),
        T=np.asarray(T, dtype=np.float64).reshape(-1),
    )
    return StereoCalibrationReport(
        calibration=calibration,
        rms=float(rms),
        rms_left=rms_left,
        rms_right=rms_right,
        pairs_used=tuple(names[i] for i in pairs),
        rejected=tuple(rejected),
    )


def _images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise FileNotFoundError(f"not a folder: {folder}")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def calibrate_stereo_dirs(
    left_dir: str | Path,
    right_dir: str | Path,
    board: tuple[int, int],
    square_mm: float,
    out: str | Path | None = None,
    fix_k3: bool = True,
) -> StereoCalibrationReport:
    """Calibrate from two folders of images, paired by file name; optionally write the YAML.

    Both folders must hold the same file names (``left/007.png`` ↔ ``right/007.png``): pairing
    by sort order would silently mis-pair after one dropped frame.
    """
    left_dir, right_dir = Path(left_dir), Path(right_dir)
    left = {p.name: p for p in _images(left_dir)}
    right = {p.name: p for p in _images(right_dir)}
    if set(left) != set(right):
        only_left = sorted(set(left) - set(right))
        only_right = sorted(set(right) - set(left))
        raise ValueError(f"left and right folders must hold the same file names; only left: "
                         f"{only_left[:5]}, only right: {only_right[:5]}")
    if not left:
        raise FileNotFoundError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {left_dir}")
    names = sorted(left)

    def read(path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise FileNotFoundError(f"cannot read image {path}")
        return np.asarray(image)

    report = calibrate_stereo([read(left[n]) for n in names], [read(right[n]) for n in names],
                              board, square_mm / 1000.0, names=names, fix_k3=fix_k3)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        save_calibration(report.calibration, out)
    return report

