"""Stereo calibration files (``config/camera.yaml``).

The format is what OpenCV's ``stereoCalibrate``/``stereoRectify`` take and give, in YAML::

    image_size: [640, 512]          # width, height
    K_left: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    D_left: [k1, k2, p1, p2, k3]
    K_right: [[...], [...], [...]]
    D_right: [...]
    R: [[...], [...], [...]]        # left -> right rotation
    T: [tx, ty, tz]                 # left -> right translation, metres

The digital twin writes its exact calibration in this format, so perception and drivers work
with the numbers a real calibration would give.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from perception.scene import StereoCalibration

_FIELDS = ("K_left", "D_left", "K_right", "D_right", "R", "T")


class CalibrationError(ValueError):
    """A calibration file that cannot be used, with the file and the field."""


def calibration_from_dict(data: dict[str, Any], source: str = "<calibration>") -> StereoCalibration:
    missing = [f for f in ("image_size", *_FIELDS) if f not in data]
    if missing:
        raise CalibrationError(f"{source}: missing field(s) {', '.join(missing)}")
    unknown = sorted(set(data) - {"image_size", *_FIELDS})
    if unknown:
        raise CalibrationError(f"{source}: unknown field(s) {', '.join(unknown)}")
    try:
        width, height = (int(v) for v in data["image_size"])
        arrays = {f: np.asarray(data[f], dtype=np.float64) for f in _FIELDS}
        return StereoCalibration(image_size=(width, height), **arrays)
    except (TypeError, ValueError) as exc:
        raise CalibrationError(f"{source}: {exc}") from exc


def calibration_to_dict(calibration: StereoCalibration) -> dict[str, Any]:
    out: dict[str, Any] = {"image_size": list(calibration.image_size)}
    for f in _FIELDS:
        out[f] = np.asarray(getattr(calibration, f)).tolist()
    return out


def load_calibration(path: str | Path) -> StereoCalibration:
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise CalibrationError(f"{path}: {exc}") from exc
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a mapping at the top level")
    return calibration_from_dict(data, str(path))


def save_calibration(calibration: StereoCalibration, path: str | Path) -> None:
    Path(path).write_text(yaml.safe_dump(calibration_to_dict(calibration), sort_keys=False))
