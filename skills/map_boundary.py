"""``map_boundary``: remember where the boundary is attached, before any energy.

Pools the boundary points of ``frames`` new Scenes into the dissection map's ``attached`` set
(:mod:`skills.dissection_map`) and writes the map to the blackboard (:data:`DISSECTION_KEY`).
With ``extend`` (the default) it adds to a map already there, so a tree can map once before the
forceps covers part of the gallbladder and once more after the pull: each look sees stretches
the other's instruments hid. Commands nothing.

Put it where the gallbladder is still attached all along its boundary, before the first energy:
a stretch mapped after it was cut would count as attached, never as free. SUCCESS after
``frames`` new Scenes with at least ``min_points`` finite boundary points each (Scenes with
fewer are skipped, not counted); it never fails by itself: a tree's ``timeout`` bounds the
wait, and the end reason says what was last seen.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.skill import Skill
from executive.tree.units import Duration
from skills.dissection_map import DISSECTION_KEY, DissectionMap, advise_perception
from skills.scene_checks import (
    DEFAULT_MAX_SCENE_AGE,
    SceneCounter,
    boundary_ends_from_edge,
    finite_points,
    scene_problem,
)


class MapBoundaryParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    frames: int = Field(default=5, ge=1, le=100, description="new Scenes pooled")
    min_points: int = Field(default=5, ge=1, description="finite boundary points a Scene needs")
    extend: bool = Field(default=True, description="add to the map on the blackboard, if any")
    edge_margin: int = Field(
        default=10, ge=0,
        description="the interface counts as in view when both ends of every pooled Scene's "
                    "boundary lie at least this many pixels inside the image")
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


class MapBoundary(Skill[MapBoundaryParams]):
    """Pool ``frames`` Scenes' boundary points into the dissection map."""

    Params = MapBoundaryParams
    reads: ClassVar[tuple[str, ...]] = (DISSECTION_KEY,)
    writes: ClassVar[tuple[str, ...]] = (DISSECTION_KEY,)
    example_params: ClassVar[Mapping[str, Any] | None] = {"frames": 2}

    def on_start(self) -> None:
        self._scenes = SceneCounter()
        self._pooled: list[np.ndarray] = []
        # the pooled Scenes' boundary ends nearest the image's edge, px (None: cannot tell)
        self._ends_from_edge: float | None = float("inf")
        self._reason = "no Scene seen yet"

    def on_tick(self) -> Status:
        scene = self.scene
        problem = scene_problem(scene, self.now(), self.params.max_age)
        if problem is not None or scene is None:
            self._reason = f"waiting: {problem}"
            return Status.RUNNING
        if not self._scenes.is_new(scene):
            return Status.RUNNING
        points = finite_points(scene.boundary_points)
        if points.shape[0] < self.params.min_points:
            self._reason = (f"waiting: {points.shape[0]} boundary points < "
                            f"{self.params.min_points}")
            return Status.RUNNING
        self._pooled.append(points)
        ends = boundary_ends_from_edge(scene)
        self._ends_from_edge = (None if ends is None or self._ends_from_edge is None
                                else min(self._ends_from_edge, ends))
        if len(self._pooled) < self.params.frames:
            self._reason = f"{len(self._pooled)} of {self.params.frames} Scenes pooled"
            return Status.RUNNING
        previous = self.blackboard.read(DISSECTION_KEY) if self.params.extend else None
        base = previous if isinstance(previous, DissectionMap) else DissectionMap()
        # A Scene that cannot say (no mask or projection) does not show the interface whole.
        ends = self._ends_from_edge
        whole = ends is not None and ends >= self.params.edge_margin
        updated = base.with_attached(np.vstack(self._pooled), interface_in_view=whole)
        self.blackboard.write(DISSECTION_KEY, updated)
        advise_perception(self.runtime, updated)
        view = ("the interface's ends unknown" if ends is None
                else f"the interface's ends {ends:.0f} px inside the image")
        return self.succeed(f"mapped {updated.attached.shape[0]} attached boundary points "
                            f"({base.attached.shape[0]} before) from {len(self._pooled)} Scenes, "
                            f"{view}")
