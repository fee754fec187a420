"""``surgex sim preview``: write one seeded scene's images for a quick look."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from perception.scene import LABELS
from sim.backend import create

#: Overlay colours (RGB) per label, as in the paper's figures where they exist.
LABEL_COLOURS = {
    "background": (0, 0, 0),
    "liver": (255, 140, 0),  # orange
    "gallbladder": (255, 105, 180),  # pink
    "liver_bed": (0, 200, 0),  # green
    "fbf": (0, 120, 255),
    "pch": (255, 255, 0),
}


def preview(seed: int, out: Path) -> list[Path]:
    """Render the scene of ``seed`` into ``out``: left, right, depth and label overlay PNGs."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with create(seed=seed) as backend:
        frame = backend.camera.capture(depth=True, labels=True, keypoints=True)
    assert frame.depth is not None
    assert frame.labels is not None
    paths = [out / n for n in ("left.png", "right.png", "depth.png", "labels.png")]
    cv2.imwrite(str(paths[0]), cv2.cvtColor(np.asarray(frame.left), cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(paths[1]), cv2.cvtColor(np.asarray(frame.right), cv2.COLOR_RGB2BGR))
    depth = np.asarray(frame.depth)
    valid = np.isfinite(depth)
    scaled = np.zeros(depth.shape, dtype=np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        scaled[valid] = np.clip(255 * (depth[valid] - lo) / max(hi - lo, 1e-9), 0, 255)
    coloured = cv2.applyColorMap(255 - scaled, cv2.COLORMAP_TURBO)
    coloured[~valid] = 0
    cv2.imwrite(str(paths[2]), coloured)
    overlay = np.asarray(frame.left).astype(np.float64)
    for name, value in LABELS.items():
        if name == "background":
            continue
        mask = np.asarray(frame.labels) == value
        overlay[mask] = 0.5 * overlay[mask] + 0.5 * np.array(LABEL_COLOURS[name])
    cv2.imwrite(str(paths[3]), cv2.cvtColor(overlay.astype(np.uint8), cv2.COLOR_RGB2BGR))
    return paths
