"""``expose_map``: tug the held gallbladder off where it was attached, to show what it hides.

The dissection map (:mod:`skills.dissection_map`) tells the rounds what may still be attached,
and ``separated`` waits for every attached point not cut over to be seen bare. Once part of the
interface is cut, the freed sac can lie over the rest of it: in the twin builtin seed 107 and
oracle seed 90 (tenth evaluation) ended after 40 passes at 0.91 with their last attachments
under the sac ("under gallbladder when last seen"), no boundary to cut in view, so no round
moved anything and nothing could show them. A surgeon lifts the gallbladder and looks.

This skill does that with the forceps that holds the sac. At its start it looks up the map in
the latest Scene and acts only when the sac lies over the map while nothing that may still be
attached shows as boundary (that is a round's to cut): more than ``dissected.max_covered``
uncut points under gallbladder, or at least ``min_points`` boundary points within
``dissected.near`` of where the boundary was attached. Otherwise it fails at once, nothing
moved. Then, in steps of ``step`` up to ``distance`` along the tool axis ``along`` (the pull's
``-z``: tangential to the surface, away from the boundary), in kinematics alone (a relative
motion, like ``retract``: the bias cancels), it waits ``settle`` and ``frames`` new Scenes after
each step and looks again:

* boundary that may still be attached came into view (at least ``min_points`` boundary points
  near the map, not cut over): SUCCESS, the forceps stays, and the next round cuts it with the
  tension the tug added. An edge that stays where it was attached while the rest of the sac
  moves is held there;
* the sac came off the map with nothing to cut in view: back to where it started, FAILURE. A
  freed sac does that, and so does one still held by a slack strand: the twin's connective
  links are invisible and have up to 20 mm of slack, and builtin seed 107, with this tug kept,
  was called separated with one attachment of 11 holding (the firm neck, 1.7 mm from the map's
  end, the sac drawn 4 mm off it);
* the sac stayed over the map after ``distance``: back, FAILURE.

**Partial: not in the default tree.** Going back puts the forceps back, not the sac: a sac the
tug drew off the map stays off it. In the main tree (eleventh session, one run each) oracle 90
and 92 separated (1.00) where they had failed, 107 and 136 failed as before, and builtin 133
was called separated at 0.91 — a link holding 1.3 mm from the map, the sac drawn off it by a
tug at 215 s that went back — where without the tug every attachment was cut and the run was
never confirmed. A false separation is worse than none, so ``trees/cholecystectomy_dissection.yaml``
does not tug; docs/skills.md ("Known limits") has the figures. It needs a separation test that
a slack-held sac cannot pass: the strands seen, or the forceps' load.

After a tug it did not keep, it does not tug again until energy has gone somewhere new (the
map's trace grew): the same sac on the same map shows the same. The tugs a run keeps add
tension, and an attachment left under the sac could tear the grasp: kept tugs are bounded by
``max_kept`` over the skill's life (one tree node: the run); FAILURE, nothing moved, once spent.
FAILURE also when the grasp is lost, on a stale Scene, without a map, or on a first step outside
the workspace (``TargetRefused``, nothing moved); a later step the workspace refuses ends the
tugging there. Orientation is kept. Energy is never involved: only ``energize`` requests it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.errors import TargetRefused
from executive.geometry import Pose
from executive.skill import ArmHandle, Skill
from executive.tree.units import Angle, Duration, Length, Speed
from skills.dissection_map import DissectedParams, MapView, dissection_of, look_up
from skills.frames import ToolAxis, tool_axis
from skills.jaw import grasp_lost, jaw_age_problem, read_jaw
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, SceneCounter, scene_problem

__all__ = ["ExposeMap", "ExposeMapParams", "MapState", "map_state"]


class ExposeMapParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    along: ToolAxis = Field(default="-z", description="tug direction, a tool axis")
    step: Length = Field(default=0.002, gt=0, le=0.005, description="tugged between looks")
    distance: Length = Field(default=0.008, gt=0, le=0.015, description="the most one tug goes")
    max_kept: Length = Field(
        default=0.016, gt=0, le=0.03,
        description="the most the tugs this node keeps may add up to over the run")
    speed: Speed = Field(default=0.003, gt=0, le=0.01)
    settle: Duration = Field(default=0.3, ge=0, le=5.0,
                             description="wait after each step before Scenes count")
    frames: int = Field(default=2, ge=1, le=10,
                        description="new Scenes after each step; the last one decides")
    min_points: int = Field(
        default=3, ge=1,
        description="boundary points that make a stretch (as attached_boundary and separated)")
    dissected: DissectedParams = Field(default_factory=DissectedParams)
    tolerance: Length = Field(default=0.0003, gt=0, description="a goal counts as reached")
    closed_below: Angle = Field(default=math.radians(5.0),
                                description="jaw at or below this with no effort: grasp lost")
    min_effort: float = Field(default=0.1, gt=0, description="N·m of squeeze that shows a hold")
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)

    @model_validator(mode="after")
    def _step_within_distance(self) -> ExposeMapParams:
        if self.step > self.distance:
            raise ValueError(f"step ({self.step * 1e3:.1f} mm) is longer than distance "
                             f"({self.distance * 1e3:.1f} mm)")
        return self


class MapState(BaseModel):
    """What one Scene shows of the map's uncut points, as this skill reads it."""

    model_config = ConfigDict(frozen=True)

    uncut: int  # attached-map points energy has not been over
    covered: int  # of those, in view and under gallbladder
    remaining: int  # the Scene's boundary points that may still be attached
    in_place: int  # the Scene's boundary points where the boundary was attached

    def describe(self) -> str:
        return (f"{self.covered} of {self.uncut} uncut map points under gallbladder, "
                f"{self.in_place} boundary points where the boundary was attached, "
                f"{self.remaining} that may still be attached")


def map_state(view: MapView) -> MapState:
    """:class:`MapState` of a :func:`skills.dissection_map.look_up` view. A point an instrument
    hides is not counted under gallbladder: this Scene cannot say."""
    covered = view.uncut & view.tissue & ~view.hidden
    return MapState(uncut=int(view.uncut.sum()), covered=int(covered.sum()),
                    remaining=view.remaining, in_place=view.in_place)


class ExposeMap(Skill[ExposeMapParams]):
    """Tug the held sac off the map's uncut points in steps; keep the tug where it shows them."""

    Params = ExposeMapParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm2"}

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        #: what the tugs this node kept add up to, over the run (not reset per activation)
        self.kept = 0.0
        #: the map's size (attached, cut) when a tug was last undone: nothing new to see until
        #: the trace grows
        self._undone_at: tuple[int, int] | None = None

    def on_start(self) -> None:
        p = self.params
        self._outcome: tuple[bool, str] | None = None
        self._phase = "tug"
        self._scenes = SceneCounter()
        self._seen = 0
        self._not_before = 0.0
        self._tugged = 0.0
        arm = self.arm(p.arm)
        problem = self._grasp_problem(arm, "nothing held to tug")
        if problem is not None:
            self._outcome = (False, problem)
            return
        state, why = self._look()
        if state is None:
            self._outcome = (False, why)
            return
        if state.remaining >= p.min_points:
            self._outcome = (False, f"nothing to expose: boundary that may still be attached "
                                    f"is in view ({state.describe()}); a round's to cut")
            return
        if not self._over_map(state):
            self._outcome = (False, f"nothing to expose: the sac is off the map "
                                    f"({state.describe()})")
            return
        dissection = dissection_of(self.runtime)
        assert dissection is not None  # _look found it
        self._key = (dissection.attached.shape[0], dissection.cut.shape[0])
        if self._key == self._undone_at:
            self._outcome = (False, "tugged and undone since the last energy went anywhere new: "
                                    "the same sac on the same map shows the same")
            return
        if self.kept + p.step > p.max_kept + 1e-9:
            self._outcome = (False, f"the tugs kept add up to {self.kept * 1e3:.1f} mm of "
                                    f"max_kept {p.max_kept * 1e3:.1f} mm: no more tension")
            return
        self._before = state
        self._start = arm.measured_cp()
        self._direction = tool_axis(self._start.rotation, p.along)
        self._goal = self._step_goal(self._next_step())
        arm.check_target(self._goal)  # the first step refused: nothing moved

    def _next_step(self) -> float:
        p = self.params
        budget = min(p.distance, p.max_kept - self.kept)
        return min(self._tugged + p.step, budget)

    def _step_goal(self, tugged: float) -> Pose:
        return Pose(self._start.position + self._direction * tugged, self._start.rotation)

    def _over_map(self, state: MapState) -> bool:
        return (state.covered > self.params.dissected.max_covered
                or state.in_place >= self.params.min_points)

    def _grasp_problem(self, arm: ArmHandle, lost: str) -> str | None:
        """Why the grasp cannot be relied on (``lost``, then the jaw, when it holds nothing)."""
        reading = read_jaw(arm)
        stale = jaw_age_problem(reading, self.now(), arm.limits.max_kinematic_age)
        if stale is not None:
            return f"cannot check the grasp: {stale}"
        if grasp_lost(reading, self.params.closed_below, self.params.min_effort):
            return f"{lost}: {reading.describe()}"
        return None

    def _look(self) -> tuple[MapState | None, str]:
        scene = self.scene
        problem = scene_problem(scene, self.now(), self.params.max_age)
        if problem is not None or scene is None:
            return None, f"no fresh Scene: {problem}"
        dissection = dissection_of(self.runtime)
        if dissection is None or not dissection.mapped:
            return None, "no attached map: nothing to expose"
        view = look_up(scene, dissection, self.params.dissected)
        if view is None:
            return None, "the Scene cannot show the map (no projection or masks)"
        return map_state(view), ""

    def on_tick(self) -> Status:
        if self._outcome is not None:
            ok, said = self._outcome
            return self.succeed(said) if ok else self.fail(said)
        p = self.params
        arm = self.arm(p.arm)
        problem = self._grasp_problem(arm, "grasp lost while exposing the map")
        if problem is not None:
            return self.fail(problem)
        if self._phase in ("tug", "return"):
            if self._goal.distance_to(arm.measured_cp()) > p.tolerance:
                arm.servo_cp(self._goal, max_speed=p.speed)
                return Status.RUNNING
            if self._phase == "return":
                if self._seen_all:
                    self._undone_at = self._key
                return self.fail(self._why_returned)
            self._tugged = float(np.linalg.norm(self._goal.position - self._start.position))
            self._phase = "look"
            self._not_before = self.now() + p.settle
            self._seen = 0
        scene = self.scene
        stale = scene_problem(scene, self.now(), p.max_age)
        if stale is not None or scene is None:
            return self._back(f"no fresh Scene after tugging {self._tugged * 1e3:.1f} mm: {stale}",
                              seen=False)
        if not self._scenes.is_new(scene, not_before=self._not_before):
            return Status.RUNNING
        self._seen += 1
        if self._seen < p.frames:
            return Status.RUNNING
        state, why = self._look()
        if state is None:
            return self._back(why, seen=False)
        tug = f"tugged {self._tugged * 1e3:.1f} mm along {p.along}"
        if state.remaining >= p.min_points:
            return self._keep(f"{tug}: boundary that may still be attached came into view "
                              f"({state.describe()}); before: {self._before.describe()}")
        if not self._over_map(state):
            # Not kept: a sac held by one slack strand comes off the map as a freed one does
            # (builtin twin seed 107: kept, the run was called separated with one attachment
            # of 11 holding). Going back moves the forceps, not necessarily the sac (133).
            return self._back(f"{tug}: the sac came off the map ({state.describe()}; before: "
                              f"{self._before.describe()}), as a freed sac or one held by a "
                              f"slack strand would: not kept")
        further = self._next_step()
        if further > self._tugged + 1e-9:
            goal = self._step_goal(further)
            try:
                arm.check_target(goal)
            except TargetRefused as refused:
                return self._back(f"{tug}, the next step refused ({refused}); the sac stayed "
                                  f"over the map ({state.describe()})")
            self._phase = "tug"
            self._goal = goal
            arm.servo_cp(goal, max_speed=p.speed)
            return Status.RUNNING
        return self._back(f"{tug}, the sac stayed over the map ({state.describe()}; before: "
                          f"{self._before.describe()}): held there, or not moved by the tug")

    def _keep(self, said: str) -> Status:
        self.kept += self._tugged
        return self.succeed(f"{said}; kept, {self.kept * 1e3:.1f} mm of tugs kept in this run")

    def _back(self, why: str, *, seen: bool = True) -> Status:
        """Go back to where the tug started, then fail with ``why``; ``seen``: the tug showed
        what this sac on this map shows (do not tug again before the trace grows)."""
        self._why_returned = f"{why}; went back to where it started"
        self._seen_all = seen
        self._phase = "return"
        self._goal = self._start
        self.arm(self.params.arm).servo_cp(self._start, max_speed=self.params.speed)
        return Status.RUNNING
