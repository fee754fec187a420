"""Boundary points hidden by an instrument are carried over from earlier frames, for a while.

The hook works *on* the boundary, so it hides the stretch it is about to cut: in the twin the
PCH covered the first 5 mm of the boundary as it arrived at the boundary's start, and the
Scene's "first boundary point" jumped 5 mm ahead, away from the hook that had just reached it
(the energy interlock then read "tip 5.06 mm from the boundary"). What an instrument hides
cannot be confirmed or refuted by this frame, and the tissue under a holding forceps moves
millimetres per second at most, so the best estimate of a hidden stretch is where it was last
seen. Points seen in earlier frames whose pixels now lie under an instrument (dilated by
``occluder_dilate_px``) and that no current boundary pixel accounts for are kept, each for at
most ``max_age`` after it was last measured. A point that becomes visible again is judged by
the new frame alone: if the boundary is no longer there (it was cut), it is gone.

Carried points are placed into the ordered boundary by their order in the previous boundary:
each measured point takes the index of the nearest previous point (made monotone along the
measured order), and a carried point goes where its own previous index falls.

Only the boundary *points* are carried; the deviation, the surface frame and the grasp point
remain measurements of the visible boundary. The Scene says how many points were carried
(:attr:`perception.scene.SceneQuality.carried_boundary_points`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


class BoundaryMemoryParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = True
    max_age: float = Field(
        3.0, ge=0.0, le=10.0,
        description="seconds: a hidden point is carried at most this long after it was last "
                    "measured")
    occluder_dilate_px: int = Field(3, ge=0, le=30,
                                    description="instrument mask grown by this, pixels")
    match_px: float = Field(3.0, gt=0.0,
                            description="a measured pixel this close accounts for a hidden one")


@dataclass(frozen=True)
class MergedBoundary:
    points: FloatArray  # (M, 3) ordered
    carried: int  # how many of them were carried from earlier frames


class BoundaryMemory:
    """The previous boundary (points, pixels, when each was last measured)."""

    def __init__(self, params: BoundaryMemoryParams | None = None) -> None:
        self.params = params or BoundaryMemoryParams()
        self.reset()

    def reset(self) -> None:
        self._points = np.zeros((0, 3))
        self._pixels = np.zeros((0, 2))
        self._measured_at = np.zeros(0)

    def merge(
        self,
        stamp: float,
        points: npt.ArrayLike,
        pixels: npt.ArrayLike,
        occluders: BoolArray | None,
    ) -> MergedBoundary:
        """This frame's measured boundary (ordered points and their pixels) with the hidden
        points of the previous one; remembers the result for the next frame.

        No boundary at all (no points) clears the memory: the carried points exist to fill a
        gap in a boundary that is seen, never to stand in for one that is not.
        """
        new = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        new_px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not self.params.enabled or new.shape[0] == 0 or occluders is None:
            self._remember(new, new_px, np.full(new.shape[0], stamp))
            return MergedBoundary(new, 0)
        # Squared pixel distances, measured (rows) to remembered (columns): used both to find
        # what the measurement accounts for and to place what it does not.
        d2 = ((new_px[:, None, :] - self._pixels[None, :, :]) ** 2).sum(axis=2)
        keep = self._hidden(stamp, d2, occluders)
        if not keep.any():
            self._remember(new, new_px, np.full(new.shape[0], stamp))
            return MergedBoundary(new, 0)
        # Order: measured points keep theirs; each carried point goes where its index in the
        # previous boundary falls among the measured points' (monotone) previous indices.
        new_keys = np.maximum.accumulate(np.argmin(d2, axis=1))
        carried_idx = np.flatnonzero(keep)
        slots = np.searchsorted(new_keys, carried_idx, side="left")
        merged_points = np.insert(new, slots, self._points[carried_idx], axis=0)
        merged_px = np.insert(new_px, slots, self._pixels[carried_idx], axis=0)
        merged_at = np.insert(np.full(new.shape[0], stamp), slots, self._measured_at[carried_idx])
        self._remember(merged_points, merged_px, merged_at)
        return MergedBoundary(merged_points, int(carried_idx.size))

    def _hidden(self, stamp: float, d2: FloatArray, occluders: BoolArray) -> npt.NDArray[
            np.bool_]:
        """Which remembered points are hidden now, unaccounted for, and young enough."""
        n = self._points.shape[0]
        if n == 0:
            return np.zeros(0, dtype=bool)
        k = self.params.occluder_dilate_px
        mask = occluders.astype(np.uint8)
        if k:
            mask = np.asarray(cv2.dilate(mask, np.ones((2 * k + 1, 2 * k + 1), np.uint8)),
                              dtype=np.uint8)
        h, w = mask.shape
        u = np.rint(self._pixels[:, 0]).astype(int)
        v = np.rint(self._pixels[:, 1]).astype(int)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        hidden = np.zeros(n, dtype=bool)
        hidden[inside] = mask[v[inside], u[inside]] > 0
        young = stamp - self._measured_at <= self.params.max_age
        unaccounted = d2.min(axis=0) > self.params.match_px**2
        finite = np.all(np.isfinite(self._points), axis=1)
        out: npt.NDArray[np.bool_] = hidden & young & unaccounted & finite
        return out

    def _remember(self, points: FloatArray, pixels: FloatArray, measured_at: FloatArray) -> None:
        self._points, self._pixels, self._measured_at = points, pixels, measured_at
