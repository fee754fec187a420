"""Helpers for perception on the twin: seeds 0–9 (the learned model's training avoids them)."""

from __future__ import annotations

from itertools import pairwise

import cv2
import numpy as np
import numpy.typing as npt

from executive.geometry import Pose
from sim.backend import SimBackend

cv2.setNumThreads(1)  # shared machines; results must not depend on how work is split

FloatArray = npt.NDArray[np.float64]


def densify(polyline: FloatArray, step: float = 1e-4) -> FloatArray:
    """Points along a 3D polyline, at most ``step`` apart (the true interface as a curve)."""
    out = [polyline[:1]]
    for a, b in pairwise(polyline):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def nearest(points: FloatArray, targets: FloatArray) -> FloatArray:
    """For each point, the distance to the nearest target."""
    d2 = ((points[:, None, :] - targets[None, :, :]) ** 2).sum(axis=2)
    return np.asarray(np.sqrt(d2.min(axis=1)), dtype=np.float64)


def facing_pose(twin: SimBackend, arm: str, position: FloatArray, face: str = "y") -> Pose:
    """A base-frame tool pose at ``position`` (camera frame) as a PSM would hold it there.

    The tool's z points from the arm's RCM through ``position`` (the shaft's line, so the shaft
    does not cross the view), rolled so that the tool's ``-face`` axis looks at the camera: the
    PCH's screws (tool -y) or the FBF's closed jaw side (tool -x).
    """
    registration = twin.registrations[arm]  # camera → base
    rcm = registration.inverse().apply(np.zeros(3))
    z = np.asarray(position, dtype=np.float64) - rcm
    z /= np.linalg.norm(z)
    away = np.array([0.0, 0.0, 1.0])
    y = away - z * (away @ z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    if face == "x":
        x, y = y, -x
    return registration @ Pose(np.asarray(position, dtype=np.float64), np.column_stack([x, y, z]))
