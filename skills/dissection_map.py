"""What the dissection has done so far: where the boundary was attached, and where energy went.

A Scene alone cannot tell an attached stretch of the boundary from a free one: once its
connective tissue is cut, the gallbladder's edge still lies beside the liver, and perception
still reports it as boundary. In the twin (seed 28, every attachment cut) the Scene kept
showing 120-270 boundary points for 100 s, and rounds went on following that free edge with
energy, on the liver (seed 43 with more rounds: 124 mm² of collateral). A surgeon knows two
things the Scene does not: where the gallbladder was attached before dissecting, and where they
have already cut. The map keeps both, in the camera frame:

* ``attached``: the boundary points seen while the gallbladder was still attached (pooled by
  the ``map_boundary`` skill before the first energy), thinned to :data:`SPACING`;
* ``cut``: the tool point of the energised hook wherever energy was granted (recorded by
  ``energize`` with ``trace``).

From them, for a Scene's boundary (:func:`remaining`): a point within ``near`` of where the
boundary was attached and further than ``cut_radius`` from everywhere energy went may still be
attached; a point further than ``near`` from the attached boundary is free edge that moved (the
liver anchors of the connective tissue do not move; a freed edge does: 3-34 mm in the twin once
cut, seed 28); a point within ``cut_radius`` of the trace has been cut over. The twin's hook
releases an attachment within 1.5 mm of its energised tip; ``cut_radius`` (1 mm) stays inside
that, so a stretch the hook passed too far from to cut is still counted.

And for separation (:class:`BareWatch`): every attached-map point not cut over must have been
seen *bare* — no gallbladder pixel within ``margin`` of where it projects — in the latest Scene
that showed it free of instruments, and seen so since the last energy. An attachment
perception does not report as boundary (seed 46: the boundary stopped 23.6 mm short of the
last attachment for 40 s, with no instrument near it) still shows as gallbladder tissue there;
one an instrument hides is unknown until the instrument moves.

Assumption: the liver and the endoscope do not move in the camera frame during the dissection
(ex vivo, a fixed endoscope, as in the paper's experiments). A moved endoscope invalidates the
map; re-map (``map_boundary`` with ``extend: false``) after moving it. In vivo, breathing would
need the map registered to the liver, which this module does not do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from executive.runtime import Runtime
from executive.tree.units import Length
from perception.scene import Scene
from skills.boundary_targets import AwayGrasp, grasp_away_from, min_distances

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

#: Blackboard key of the map (``map_boundary`` writes it, ``energize`` with ``trace`` adds to it).
DISSECTION_KEY = "dissection_map"
#: Thinning of both point sets: a 0.5 mm grid keeps the boundary's shape within a fraction of
#: ``cut_radius`` and bounds the distance computations (about 150 attached points for a 60 mm
#: interface; the trace grows by at most one point per 0.5 mm of hook travel).
SPACING = 0.0005


def _points(points: npt.ArrayLike) -> FloatArray:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.asarray(p[np.all(np.isfinite(p), axis=1)], dtype=np.float64)


def thin(points: npt.ArrayLike, spacing: float = SPACING) -> FloatArray:
    """One point (the first seen) per ``spacing`` cube: pooling many Scenes adds no weight."""
    p = _points(points)
    if p.shape[0] == 0:
        return p
    _, first = np.unique(np.floor(p / spacing).astype(np.int64), axis=0, return_index=True)
    return np.asarray(p[np.sort(first)], dtype=np.float64)


@dataclass(frozen=True)
class DissectionMap:
    """Where the boundary was attached and where energy went, camera frame, metres.

    ``interface_in_view``: in every Scene of at least one mapping both ends of the boundary lay
    inside the image, so the whole interface, and every attachment, was in view when it was
    mapped. Then a gallbladder that runs out of the image later has moved there (freed, or
    pulled) and holds nothing unmapped beyond it; otherwise what lies beyond may be attached
    (``False``, the default, keeps that caution).
    """

    attached: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    cut: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    interface_in_view: bool = False

    def __post_init__(self) -> None:
        for name in ("attached", "cut"):
            points = thin(getattr(self, name))
            points.flags.writeable = False
            object.__setattr__(self, name, points)

    @property
    def mapped(self) -> bool:
        """Whether the attached boundary was mapped: without it the map is no evidence."""
        return bool(self.attached.shape[0] > 0)

    def with_attached(self, points: npt.ArrayLike, *, interface_in_view: bool = False
                      ) -> DissectionMap:
        """Points added to the attached map; ``interface_in_view``: this mapping saw both ends
        of the interface in every Scene (a map keeps it once one mapping did)."""
        return DissectionMap(np.vstack([self.attached, _points(points)]), self.cut,
                             self.interface_in_view or interface_in_view)

    def with_cut(self, points: npt.ArrayLike) -> DissectionMap:
        return DissectionMap(self.attached, np.vstack([self.cut, _points(points)]),
                             self.interface_in_view)

    def __repr__(self) -> str:  # the audit log keeps 200 characters of a blackboard write
        return (f"DissectionMap(attached={self.attached.shape[0]} points, "
                f"cut={self.cut.shape[0]} points, interface_in_view={self.interface_in_view})")


class DissectedParams(BaseModel):
    """How a skill or condition reads the dissection map (:mod:`skills.dissection_map`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    near: Length = Field(
        default=0.003, gt=0, le=0.01,
        description="a boundary point further than this from where the boundary was attached "
                    "is free edge that moved")
    cut_radius: Length = Field(
        default=0.001, gt=0, le=0.0015,
        description="a point this near where energy went has been cut over (≤ the twin's "
                    "1.5 mm cut reach)")
    margin: Length = Field(
        default=0.003, ge=0, le=0.005,
        description="separation: no gallbladder or instrument pixel this near (at the point's "
                    "depth) where an uncut attached point projects")
    max_covered: int = Field(
        default=4, ge=0,
        description="separation: this many uncut attached points (of the 0.5 mm map: 2 mm) "
                    "may still show gallbladder within the margin — a freed edge that settled "
                    "beside them — where nothing else says attached")
    max_unseen: int = Field(
        default=2, ge=0,
        description="separation: this many uncut attached points (1 mm of the map) may stay "
                    "unseen since the last energy: an instrument's pixels within the margin "
                    "of so few points lie beside the map's end, not over an attachment")


def dissection_of(runtime: Runtime) -> DissectionMap | None:
    """The map on the blackboard; ``None`` when the tree has none (no ``map_boundary`` or
    traced ``energize`` in it) or none was written yet."""
    if DISSECTION_KEY not in runtime.blackboard.keys:
        return None
    value = runtime.blackboard.read(DISSECTION_KEY)
    return value if isinstance(value, DissectionMap) else None


def boundary_prior(dissection: DissectionMap, params: DissectedParams | None = None
                   ) -> FloatArray:
    """The attached map's points energy has not been over: where the boundary may still be
    attached, the advice perception's boundary extractor takes
    (:meth:`executive.runtime.Runtime.set_boundary_prior`).

    Once part of the interface is cut, the freed sac lies on the liver along its far edge too,
    and as the longest piece of contact that edge became the Scene's boundary while attachments
    held where the map's uncut points lie (twin seeds 97, 113 and 115 with
    builtin perception: 40 passes with nothing to cut, 0.73, 0.82 and 0.91 separated).
    """
    return np.asarray(dissection.attached[uncut_mask(dissection, params or DissectedParams())],
                      dtype=np.float64)


def advise_perception(runtime: Runtime, dissection: DissectionMap) -> None:
    """Hand :func:`boundary_prior` to the Scene source, if it takes advice."""
    runtime.set_boundary_prior(boundary_prior(dissection))


def remaining_mask(boundary: npt.ArrayLike, dissection: DissectionMap | None,
                   params: DissectedParams) -> BoolArray:
    """For each (finite) boundary point, whether it may still be attached.

    All of them without a mapped attached boundary: no map, no evidence.
    """
    points = _points(boundary)
    keep = np.ones(points.shape[0], dtype=bool)
    if dissection is None or not dissection.mapped or points.shape[0] == 0:
        return keep
    keep &= min_distances(points, dissection.attached) <= params.near
    if dissection.cut.shape[0]:
        keep &= min_distances(points, dissection.cut) > params.cut_radius
    return keep


def remaining(boundary: npt.ArrayLike, dissection: DissectionMap | None,
              params: DissectedParams) -> FloatArray:
    """The (finite) boundary points that may still be attached, in the boundary's order."""
    points = _points(boundary)
    return np.asarray(points[remaining_mask(points, dissection, params)], dtype=np.float64)


def away_grasp(scene: Scene, dissection: DissectionMap | None, params: DissectedParams | None,
               *, end_margin: float, min_away: float) -> AwayGrasp:
    """Where to grasp the sac away from what is left to cut: its skeleton far from the Scene's
    boundary points that may still be attached (:func:`remaining`), where a round would start.

    Not from the map's uncut points (:func:`boundary_prior`): a round starts only on the
    Scene's boundary, and a stretch the hook cut from a millimetre aside (the twin's cut reaches
    1.5 mm, ``cut_radius`` counts 1 mm) keeps uncut map points along it that no round would
    start on.
    """
    left = remaining(scene.boundary_points, dissection, params or DissectedParams())
    return grasp_away_from(scene.skeleton_points, left, end_margin=end_margin,
                           min_clearance=min_away)


def uncut_mask(dissection: DissectionMap, params: DissectedParams) -> BoolArray:
    """For each point of the attached map, whether energy has not been over it (further than
    ``cut_radius`` from every point of the trace)."""
    if not dissection.cut.shape[0]:
        return np.ones(dissection.attached.shape[0], dtype=bool)
    return np.asarray(min_distances(dissection.attached, dissection.cut) > params.cut_radius,
                      dtype=bool)


@dataclass(frozen=True)
class MapView:
    """What one Scene shows where each point of the attached map projects."""

    uncut: BoolArray  # further than cut_radius from everywhere energy went
    tissue: BoolArray  # gallbladder pixels within the margin: the sac is still there
    hidden: BoolArray  # instrument pixels within the margin, or outside the image: unknown
    remaining: int  # the Scene's boundary points that may still be attached
    in_place: int  # the Scene's boundary points within `near` of the map, cut over or not


def look_up(scene: Scene, dissection: DissectionMap, params: DissectedParams) -> MapView | None:
    """Look up the attached map's points in ``scene``'s masks; ``None`` when the Scene cannot
    say (no projection, no gallbladder mask, no instrument mask) or the map is empty."""
    gallbladder = scene.masks.get("gallbladder")
    instruments = scene.instrument_mask
    if (not dissection.mapped or scene.projection is None or gallbladder is None
            or instruments is None):
        return None
    points = dissection.attached
    n = points.shape[0]
    uncut = uncut_mask(dissection, params)
    remaining_points = int(remaining_mask(scene.boundary_points, dissection, params).sum())
    boundary = _points(scene.boundary_points)
    in_place = int((min_distances(boundary, points) <= params.near).sum())
    uv = scene.project(points)
    assert uv is not None  # projection checked above
    height, width = gallbladder.shape
    focal = float(scene.projection[0, 0])
    tissue = np.zeros(n, dtype=bool)
    hidden = np.zeros(n, dtype=bool)
    for k, ((u, v), depth) in enumerate(zip(uv, points[:, 2], strict=True)):
        if not (math.isfinite(u) and math.isfinite(v)) or not 0 <= u < width or not 0 <= v < height:
            hidden[k] = True
            continue
        r = max(1, math.ceil(focal * params.margin / max(float(depth), 1e-6)))
        rows = slice(max(0, int(v) - r), int(v) + r + 1)
        cols = slice(max(0, int(u) - r), int(u) + r + 1)
        tissue[k] = bool(gallbladder[rows, cols].any())
        hidden[k] = bool(instruments[rows, cols].any())
    return MapView(uncut, tissue, hidden, remaining_points, in_place)


@dataclass(frozen=True)
class AttachedEvidence:
    """Since the last energy, what the Scenes have shown of the uncut attached-map points."""

    uncut: int  # attached-map points energy has not been over
    unseen: int  # of those, not seen free of instruments since the last energy
    covered: int  # of those, under gallbladder when last seen
    remaining: int  # the latest Scene's boundary points that may still be attached
    in_place: int = 0  # the latest Scene's boundary points where the boundary was attached

    @property
    def bare(self) -> bool:
        """Every uncut point was seen since the last energy, and bare when last seen."""
        return self.bare_but(0)

    def bare_but(self, max_covered: int, max_unseen: int = 0) -> bool:
        """At most ``max_unseen`` uncut points were not seen since the last energy, and at
        most ``max_covered`` of them showed gallbladder when last seen."""
        return self.unseen <= max_unseen and self.covered <= max_covered


class BareWatch:
    """Per point of the attached map, what the latest Scene that saw it showed.

    An instrument hides what lies under it, and in the twin the shafts crossed 125 uncut
    points of the map, 25-40 mm from either tip, after every attachment was cut (seed 28): one
    Scene cannot show them all bare, but the instruments move, and each point needs to be seen
    free of them once. What counts is only what was seen after the last energy: a cut changes
    what lies where, so every new point of the trace starts the watch again.
    """

    def __init__(self) -> None:
        self._key: tuple[int, int] | None = None
        self._seen = np.zeros(0, dtype=bool)
        self._bare = np.zeros(0, dtype=bool)

    def update(self, dissection: DissectionMap, view: MapView) -> AttachedEvidence:
        key = (dissection.attached.shape[0], dissection.cut.shape[0])
        if key != self._key:
            self._key = key
            self._seen = np.zeros(key[0], dtype=bool)
            self._bare = np.zeros(key[0], dtype=bool)
        visible = ~view.hidden
        self._seen |= visible
        self._bare[visible] = ~view.tissue[visible]
        uncut = view.uncut
        return AttachedEvidence(
            uncut=int(uncut.sum()),
            unseen=int((uncut & ~self._seen).sum()),
            covered=int((uncut & self._seen & ~self._bare).sum()),
            remaining=view.remaining,
            in_place=view.in_place,
        )
