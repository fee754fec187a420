"""Online target selection along the gallbladder/liver boundary (paper, Section III-D).

Pure functions over arrays, so the rule can be tested on synthetic boundaries without a robot:

* :func:`first_target` — the first point of the boundary, which perception orders clockwise
  from the centre;
* :func:`select_next_target` — on reaching a target, the *furthest* boundary point within
  ``lookahead`` (1 cm) of the tip, more than ``min_distance`` (1 mm) away and within ``cone``
  (60°) of the direction of motion; ``None`` when there is none, which ends the round ("no
  boundary point sufficiently distant");
* :func:`boundary_direction` — the local direction of the boundary near a point, oriented to
  agree with the direction of motion (or, with none yet, with the boundary's own order);
* :func:`target_problem` — the safety check of DESIGN §8.5, run on every target before the
  hook moves toward it: ≤ 10 mm from the tip and within ±60° of the boundary direction;
* :func:`distance_to_boundary` — the tip's distance from the boundary polyline, for the
  energy interlock (§8.7: tip within 2 mm of the boundary);
* :func:`grasp_away_from` — a grasp on the gallbladder's skeleton far from what is left to cut,
  for a regrasp when every attachment left lies beside the forceps.

Nothing here depends on the order of the points except :func:`first_target` and the fallback
orientation of :func:`boundary_direction`: a boundary served in reverse order gives the same
next target for the same tip and direction of motion. A gap in the boundary (a stretch already
cut, or a missed detection) is stepped over when the far side lies within ``lookahead``;
otherwise the round ends at the gap and the next round starts again from the first point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TargetChoice:
    """A selected boundary point: its index in the boundary, position, distance and angle."""

    index: int
    point: FloatArray
    distance: float  # metres from the tip
    angle: float  # radians from the direction of motion


def _points(boundary: npt.ArrayLike) -> FloatArray:
    points = np.asarray(boundary, dtype=np.float64).reshape(-1, 3)
    return points[np.all(np.isfinite(points), axis=1)]


def _unit(vector: npt.ArrayLike) -> FloatArray | None:
    v = np.asarray(vector, dtype=np.float64)
    norm = float(np.linalg.norm(v))
    if not math.isfinite(norm) or norm < 1e-12:
        return None
    return np.asarray(v / norm, dtype=np.float64)


def angle_between(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Angle between two vectors, radians in [0, π]; π for a zero vector (never "ahead")."""
    ua, ub = _unit(a), _unit(b)
    if ua is None or ub is None:
        return math.pi
    return float(np.arccos(np.clip(float(ua @ ub), -1.0, 1.0)))


#: A round does not start on a fragment shorter than this, cut off from the rest by a gap
#: larger than :data:`FRAGMENT_GAP`: what such a fragment shows is the edge of a stretch
#: already cut (still beside the liver bed it lay on, so still "adjacent") or a stray
#: detection. In the twin (seed 4) a 2-point fragment 16 mm before the boundary made every
#: round from the third on start there and end at once: nothing lay within the 10 mm lookahead.
MIN_START_RUN = 0.003
FRAGMENT_GAP = 0.003


def min_distances(points: npt.ArrayLike, others: npt.ArrayLike) -> FloatArray:
    """For each of ``points`` (N, 3), the distance to the nearest of ``others`` (M, 3); +inf
    for all of them when ``others`` is empty. Blocks of ``points`` bound the memory used."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    q = np.asarray(others, dtype=np.float64).reshape(-1, 3)
    out = np.full(p.shape[0], np.inf)
    if q.shape[0] == 0:
        return out
    step = max(1, 200_000 // q.shape[0])
    for start in range(0, p.shape[0], step):
        block = p[start:start + step]
        out[start:start + step] = np.sqrt(
            ((block[:, None, :] - q[None, :, :]) ** 2).sum(axis=2).min(axis=1))
    return out


def clear_of(points: npt.ArrayLike, avoid: npt.ArrayLike | None,
             clearance: float) -> FloatArray:
    """The (finite) ``points`` at least ``clearance`` from every point of ``avoid`` (another
    tool's points); all of them without ``avoid`` or with a zero clearance."""
    kept = _points(points)
    if avoid is None or clearance <= 0 or kept.shape[0] == 0:
        return kept
    others = np.asarray(avoid, dtype=np.float64).reshape(-1, 3)
    if others.shape[0] == 0:
        return kept
    return np.asarray(kept[min_distances(kept, others) >= clearance], dtype=np.float64)


def nearest_point(boundary: npt.ArrayLike, point: npt.ArrayLike, *,
                  within: float = math.inf, avoid: npt.ArrayLike | None = None,
                  clearance: float = 0.0) -> FloatArray | None:
    """The boundary point nearest ``point`` (clear of ``avoid`` by ``clearance``), or ``None``
    when there is none or the nearest lies further than ``within``."""
    points = clear_of(boundary, avoid, clearance)
    if points.shape[0] == 0:
        return None
    distance = np.linalg.norm(points - np.asarray(point, dtype=np.float64), axis=1)
    k = int(np.argmin(distance))
    return np.asarray(points[k], dtype=np.float64) if distance[k] <= within else None


def first_target(boundary: npt.ArrayLike, *, min_run: float = MIN_START_RUN,
                 gap: float = FRAGMENT_GAP, avoid: npt.ArrayLike | None = None,
                 clearance: float = 0.0) -> FloatArray | None:
    """The first boundary point (perception orders them clockwise from the centre), skipping
    leading fragments shorter than ``min_run`` that a gap over ``gap`` separates from the rest;
    a boundary made only of such fragments starts at its first point.

    With ``avoid`` (points of another tool) and ``clearance``, boundary points within
    ``clearance`` of any of them are left out first: a round started there trips the energy
    interlock's 5 mm forceps clearance (DESIGN §8.7) at once, and the next round starts there
    again (twin seed 12: every round after the ninth). ``None`` when nothing is left.
    """
    points = clear_of(_points(boundary), avoid, clearance)
    if points.shape[0] == 0:
        return None
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    breaks = np.flatnonzero(steps > gap)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [points.shape[0] - 1]])
    for start, end in zip(starts, ends, strict=True):
        length = float(steps[start:end].sum()) if end > start else 0.0
        if length >= min_run:
            return np.asarray(points[start], dtype=np.float64)
    return np.asarray(points[0], dtype=np.float64)


def select_next_target(
    boundary: npt.ArrayLike,
    tip: npt.ArrayLike,
    direction: npt.ArrayLike,
    *,
    lookahead: float,
    min_distance: float,
    cone: float,
) -> TargetChoice | None:
    """The furthest point within ``lookahead`` of ``tip`` and ``cone`` of ``direction``.

    Only points more than ``min_distance`` from the tip count. Returns ``None`` when no point
    qualifies: the end of the round.
    """
    points = _points(boundary)
    ahead = _unit(direction)
    if points.shape[0] == 0 or ahead is None:
        return None
    offsets = points - np.asarray(tip, dtype=np.float64)
    distances = np.linalg.norm(offsets, axis=1)
    safe = np.where(distances > 0, distances, 1.0)
    cosines = np.clip((offsets @ ahead) / safe, -1.0, 1.0)
    angles = np.arccos(cosines)
    ok = (distances > min_distance) & (distances <= lookahead) & (angles <= cone)
    if not np.any(ok):
        return None
    candidates = np.flatnonzero(ok)
    best = int(candidates[np.argmax(distances[candidates])])
    return TargetChoice(best, np.asarray(points[best], dtype=np.float64),
                        float(distances[best]), float(angles[best]))


def boundary_direction(
    boundary: npt.ArrayLike,
    near: npt.ArrayLike,
    *,
    radius: float,
    reference: npt.ArrayLike | None = None,
) -> FloatArray | None:
    """Unit direction of the boundary near ``near`` (PCA of the points within ``radius`` of
    the nearest boundary point), signed to agree with ``reference``; with no reference, with
    the boundary's own order. ``None`` with fewer than two points."""
    points = _points(boundary)
    if points.shape[0] < 2:
        return None
    p = np.asarray(near, dtype=np.float64)
    nearest = int(np.argmin(np.linalg.norm(points - p, axis=1)))
    local_mask = np.linalg.norm(points - points[nearest], axis=1) <= radius
    local = points[local_mask]
    if local.shape[0] < 2:
        neighbour = nearest + 1 if nearest + 1 < points.shape[0] else nearest - 1
        local = points[[min(nearest, neighbour), max(nearest, neighbour)]]
    centred = local - local.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    axis = _unit(vt[0])
    if axis is None:
        return None
    if reference is not None and _unit(reference) is not None:
        sign = float(axis @ np.asarray(reference, dtype=np.float64))
    else:
        # The boundary's order: from its earlier points toward its later ones.
        indices = np.flatnonzero(local_mask)
        span = points[indices[-1]] - points[indices[0]] if indices.size >= 2 else (
            points[-1] - points[0]
        )
        sign = float(axis @ span)
    return axis if sign >= 0 else -axis


def target_problem(
    tip: npt.ArrayLike,
    target: npt.ArrayLike,
    boundary_dir: npt.ArrayLike | None,
    *,
    max_distance: float,
    max_angle: float,
    min_check_distance: float,
) -> str | None:
    """DESIGN §8.5: why ``target`` must not be approached from ``tip``, or ``None``.

    The direction test needs a displacement to measure: targets within
    ``min_check_distance`` of the tip (being reached, or the round's first point approached
    beforehand) pass it trivially.
    """
    offset = np.asarray(target, dtype=np.float64) - np.asarray(tip, dtype=np.float64)
    distance = float(np.linalg.norm(offset))
    if not math.isfinite(distance):
        return "target or tip is not finite"
    if distance > max_distance:
        return (f"next target {distance * 1e3:.1f} mm from the tip > "
                f"{max_distance * 1e3:.1f} mm")
    if distance <= min_check_distance:
        return None
    if boundary_dir is None:
        return "boundary direction unknown (fewer than 2 boundary points)"
    angle = angle_between(offset, boundary_dir)
    if angle > max_angle:
        return (f"next target {math.degrees(angle):.0f}° off the boundary direction > "
                f"±{math.degrees(max_angle):.0f}°")
    return None


def distance_to_boundary(
    boundary: npt.ArrayLike, point: npt.ArrayLike, *, max_gap: float = math.inf
) -> float:
    """Distance from ``point`` to the boundary polyline (``inf`` without a boundary).

    Consecutive points further apart than ``max_gap`` are not joined: a gap in the boundary
    is not boundary.
    """
    points = _points(boundary)
    p = np.asarray(point, dtype=np.float64)
    if points.shape[0] == 0 or not np.all(np.isfinite(p)):
        return math.inf
    best = float(np.min(np.linalg.norm(points - p, axis=1)))
    if points.shape[0] >= 2:
        a, b = points[:-1], points[1:]
        ab = b - a
        lengths2 = np.einsum("ij,ij->i", ab, ab)
        joined = (lengths2 > 0) & (lengths2 <= max_gap**2)
        if np.any(joined):
            a, ab, lengths2 = a[joined], ab[joined], lengths2[joined]
            t = np.clip(np.einsum("ij,ij->i", p - a, ab) / lengths2, 0.0, 1.0)
            closest = a + ab * t[:, None]
            best = min(best, float(np.min(np.linalg.norm(closest - p, axis=1))))
    return best


@dataclass(frozen=True)
class AwayGrasp:
    """A grasp target chosen away from what is left to cut, or why there is none."""

    point: FloatArray | None
    clearance: float  # metres from the point (or the skeleton's farthest one) to what is left
    reason: str | None = None


def grasp_away_from(skeleton: npt.ArrayLike, left: npt.ArrayLike, *, end_margin: float,
                    min_clearance: float) -> AwayGrasp:
    """The skeleton point to grasp so that the forceps stands far from ``left`` (the boundary
    that may still be attached): the farthest skeleton point from all of ``left``, stepped back
    by ``end_margin`` toward it (the skeleton's end lies near the organ's tip, where the jaws
    would close on its rim) — the skeleton point nearest that — and no nearer than
    ``min_clearance`` to any of it.

    The Scene's own grasp point lies across the boundary's middle (:mod:`perception.boundary`),
    and what the last rounds leave uncut lies there, beside the forceps: the hook's start must
    keep 8 mm from the forceps for the 5 mm energy interlock, so no round could start (the
    ``fossa`` twin, seeds 2003 and 2004: 39 passes without a start). Grasping the sac's far end
    and pulling it again moves the forceps off what is left. Order-free: the skeleton's points
    need not be ordered along its path.
    """
    points = _points(skeleton)
    avoid = _points(left)
    if points.shape[0] == 0:
        return AwayGrasp(None, math.nan, "no skeleton points")
    if avoid.shape[0] == 0:
        return AwayGrasp(None, math.nan, "nothing left to cut to grasp away from")
    distance = min_distances(points, avoid)
    farthest = float(distance.max())
    if farthest - end_margin < min_clearance:
        span = float(np.linalg.norm(avoid.max(axis=0) - avoid.min(axis=0)))
        return AwayGrasp(None, farthest, (
            f"the skeleton's farthest point lies {farthest * 1e3:.1f} mm from what is left "
            f"({avoid.shape[0]} points across {span * 1e3:.1f} mm); "
            f"a grasp needs {min_clearance * 1e3:.1f} mm after a {end_margin * 1e3:.1f} mm "
            "step back from the skeleton's end"))
    # The one nearest the step back: a skeleton thinned to a few millimetres between points
    # may have none within the step (the twin, fossa seed 2004: 16.3 mm at the far end, none
    # from 12 to 13.3 mm).
    candidates = np.flatnonzero(distance >= min_clearance)  # the farthest one at least
    want = farthest - end_margin
    best = int(candidates[np.argmin(np.abs(distance[candidates] - want))])
    return AwayGrasp(np.asarray(points[best], dtype=np.float64), float(distance[best]))
