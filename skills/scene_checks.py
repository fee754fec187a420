"""What every perception-driven skill checks before it trusts a Scene.

Guards re-check freshness around a branch (DESIGN §3: "freshness is checked by guards, not
assumed"); a skill checks again for itself, because a skill can be placed under any guard or
none, and a target computed from a stale Scene is wrong whatever the tree says. The checks here
return a *reason* rather than raising, so that a skill fails with it (``self.fail(reason)``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from perception.scene import Scene, TrackState

#: DESIGN §8.2: perception freshness.
DEFAULT_MAX_SCENE_AGE = 0.3


def scene_problem(scene: Scene | None, now: float, max_age: float) -> str | None:
    """Why ``scene`` cannot be used now (none, stale), or ``None`` when it can."""
    if scene is None:
        return "no Scene yet"
    age = scene.age(now)
    if not math.isfinite(age) or age > max_age:
        return f"Scene is stale: {age * 1e3:.0f} ms old > {max_age * 1e3:.0f} ms"
    return None


def finite_points(points: np.ndarray) -> np.ndarray:
    """The rows of ``points`` that are finite (a NaN cloud makes NaN boundary points)."""
    if points.size == 0:
        return points
    return np.asarray(points[np.all(np.isfinite(points), axis=1)])


def instrument_of(handle: Any) -> str:
    """The instrument an arm carries: from its visual correction, else the mounted tool."""
    correction = handle.correction
    if correction is not None:
        return str(correction.instrument)
    return str(handle.driver.arm.tool)


def track_problem(scene: Scene, instrument: str, correction: Any = None) -> str | None:
    """Why the Scene's track of ``instrument``'s tip is unusable (lost), or ``None``.

    With the arm's visual correction, the tool counts as seen while any keypoint it can measure
    the bias through is tracked (:meth:`executive.visual.VisualCorrection.track_state`), not
    only the anchor: the PCH's anchor is hidden whenever the hook stands orthogonal to the
    surface, which is how it cuts.
    """
    estimate = scene.instruments.get(instrument)
    if estimate is None:
        return f"{instrument} is not tracked in the Scene"
    if correction is not None and (estimate.tip is None
                                   or estimate.tip_state is TrackState.LOST):
        if correction.track_state(scene) is not TrackState.LOST:
            return None
        return (f"{instrument} tip track lost ({estimate.tip_state.value}; no other keypoint "
                "with a known offset tracked)")
    if estimate.tip is None or estimate.tip_state is TrackState.LOST:
        return f"{instrument} tip track lost ({estimate.tip_state.value})"
    if not np.all(np.isfinite(estimate.tip)):
        return f"{instrument} tip track is not finite"
    return None


def measured_track(scene: Scene, instrument: str, correction: Any = None) -> bool:
    """Whether the Scene *measured* the instrument (a confirmed track, not a coast): its anchor,
    or with the arm's visual correction any keypoint that measures the bias."""
    if correction is not None:
        return bool(correction.track_state(scene) is TrackState.CONFIRMED)
    estimate = scene.instruments.get(instrument)
    return estimate is not None and estimate.tip_state is TrackState.CONFIRMED


def blind_travel_problem(correction: Any, points: Mapping[str, npt.ArrayLike],
                         last_tracked: npt.ArrayLike, limit: float) -> str | None:
    """Why a tool may not go on without its track (``""``: no blind travel allowed), or
    ``None`` when it may: a converged bias estimate (or no correction in the run), and each of
    ``points`` (name → position: the goal, the tip) within ``limit`` of where the track was
    last measured."""
    if limit <= 0:
        return ""
    if correction is not None and not correction.state.converged:
        return "; the bias estimate has not converged, so no blind travel"
    anchor = np.asarray(last_tracked, dtype=np.float64)
    for what, point in points.items():
        away = float(np.linalg.norm(np.asarray(point, dtype=np.float64) - anchor))
        if away > limit:
            return (f"; the {what} is {away * 1e3:.1f} mm from where the track was last "
                    f"measured > blind_travel {limit * 1e3:.1f} mm")
    return None


def gallbladder_cut_off(scene: Scene, border_px: int = 2) -> int:
    """Gallbladder pixels within ``border_px`` of the image's edge (0 without a mask): an organ
    that runs out of the image may be attached beyond it, where no boundary can be seen.

    Twin seed 65: the neck's attachment lay 48 px below the image; the map never held it and
    the run was called separated with it still holding.
    """
    mask = scene.masks.get("gallbladder")
    if mask is None or mask.ndim != 2 or min(mask.shape) <= 2 * border_px:
        return 0
    k = border_px
    inner = mask[k:-k, k:-k]
    return int(np.count_nonzero(mask)) - int(np.count_nonzero(inner))


def boundary_ends_from_edge(scene: Scene) -> float | None:
    """Pixels from the nearer end of the Scene's boundary to the image's edge (the masks'
    grid), 0 for an end beyond it; ``None`` when the Scene cannot say (no boundary, projection
    or gallbladder mask).

    An interface that runs on beyond the image ends at its edge; one whose ends both lie well
    inside it was seen whole, wherever else the organ reaches the edge.
    """
    mask = scene.masks.get("gallbladder")
    points = finite_points(np.asarray(scene.boundary_points, dtype=np.float64).reshape(-1, 3))
    if mask is None or mask.ndim != 2 or points.shape[0] == 0:
        return None
    uv = scene.project(points[[0, -1]])
    if uv is None or not np.all(np.isfinite(uv)):
        return None
    height, width = mask.shape
    u, v = uv[:, 0], uv[:, 1]
    inside = np.minimum(np.minimum(u, width - 1 - u), np.minimum(v, height - 1 - v))
    return max(0.0, float(np.min(inside)))  # an end beyond the image is at its edge


class SceneCounter:
    """Recognises *new* Scenes (by capture stamp): "each new Scene" means each frame once."""

    def __init__(self) -> None:
        self.last_stamp: float | None = None

    def is_new(self, scene: Scene, *, not_before: float | None = None) -> bool:
        """True the first time a Scene with this stamp is seen (and captured ≥ not_before)."""
        if self.last_stamp is not None and scene.stamp <= self.last_stamp:
            return False
        if not_before is not None and scene.stamp < not_before:
            return False
        self.last_stamp = scene.stamp
        return True
