"""``traction_check``: tug the grasped gallbladder a little and see whether its edge follows.

Separation is the end of the task, and the boundary alone cannot show it: after the last
attachment is cut the gallbladder still rests on the liver, and its free edge lies beside liver
as the attached one did (twin seed 28: every attachment cut, 236 boundary points still seen).
A surgeon tells a free gallbladder by traction: pulled, an attached edge stays where the
connective tissue holds it, a free one comes along. This skill does that test with the forceps
that already holds the gallbladder:

1. the boundary of the first new Scene after the start (at least ``min_points``) is the
   reference; only Scenes that measured their whole boundary count, here and after the tug:
   none of it carried from earlier frames (``SceneQuality.carried_boundary_points``) and at
   most ``max_occluded`` of the contour hidden by instruments (15 %: the forceps that holds the
   sac hides 7 % of it in the twin, seed 28). A carried point stays where it was seen, and in
   the twin a tug measured on them read 0.01 mm while the sac moved 1-4 mm;
2. the forceps moves ``distance`` along its tool axis ``along`` (the pull direction, ``-z``,
   tangential to the surface and away from the boundary), in kinematics alone (a relative
   motion: the bias cancels);
3. for each of ``settle_frames`` new Scenes captured ``settle`` after it got there (the tissue
   follows with a lag), the shift is the ``quantile`` (default the 10th percentile) of the
   distances from each boundary point to the nearest reference point: *every* part of the edge
   must have followed, not most of it;
4. it goes back to where it started, so the test leaves the tension as it found it, and ends:
   SUCCESS when the median of those shifts is at least ``free_fraction`` of ``distance`` (the
   edge followed: free), FAILURE otherwise (held), or when no whole boundary was measured
   within ``measure_within`` of the tug.

Twin (docs/skills.md), the 10th percentile of the shift for a 6 mm tug, as a fraction of it:
seed 28 — free 72 %, one attachment left beside the forceps 9 %, two 7 %; seed 31 — free
55 %, one or two left 27 %, four 18 %, none cut 3 %. The default threshold is 50 %: at 40 % a
task run on seed 31 was called free with 7 of 11 attachments holding (41 %; in truth the held
vertices moved 1.3-5.2 mm, the strands have slack, the free ones 0.4-4.9 mm). The median
does not tell them apart: with two attachments left beside the forceps the rest of the sac
moves almost as a free one would (seed 31, 3 mm tug: median 1.92 mm left, 2.29 mm free), and
a 3 mm tug called two runs free with 27 % and 73 % cut. A shorter tug does not either: the
connective strands have slack, and the held edge moves until they are taut.

**Partial: not in the default tree.** In the task runs the cases overlapped (a 3 mm tug read
44 % with every attachment cut on seed 28 and 36 % with 7 of 11 holding on seed 31; a 6 mm tug
tore the grasp on seed 31), so ``trees/cholecystectomy_dissection.yaml`` does not tug;
docs/skills.md ("Known limits") has the figures and why.

The verdict is written to the blackboard key :data:`TRACTION_KEY` (``free``, ``moved_mm``,
``tug_mm``, ``fraction``, ``t``), where ``separated(traction_key: traction)`` reads it as
evidence of separation. FAILURE also when the grasp is lost (the jaw closes with no effort),
on a stale Scene, or on a goal outside the workspace (``TargetRefused``, nothing moved).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from executive.geometry import Pose
from executive.skill import ArmHandle, Skill
from executive.tree.units import Angle, Duration, Length, Speed
from perception.scene import Scene
from skills.frames import ToolAxis, tool_axis
from skills.jaw import grasp_lost, jaw_age_problem, read_jaw
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, SceneCounter, finite_points, scene_problem

__all__ = ["TRACTION_KEY", "TractionCheck", "TractionCheckParams", "boundary_shift"]

#: The blackboard key the verdict is written to.
TRACTION_KEY = "traction"


def boundary_shift(before: np.ndarray, after: np.ndarray, quantile: float = 0.5) -> float:
    """The ``quantile`` of the distances from each point of ``after`` to the nearest point of
    ``before``, metres (0.5: the median)."""
    distances, _ = cKDTree(before).query(after)
    return float(np.quantile(distances, quantile))


class TractionCheckParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    along: ToolAxis = Field(default="-z", description="tug direction, a tool axis")
    distance: Length = Field(default=0.006, gt=0, le=0.01, description="how far to tug")
    speed: Speed = Field(default=0.002, gt=0, le=0.01)
    free_fraction: float = Field(
        default=0.5, gt=0.0, le=1.0,
        description="the boundary moved at least this fraction of the tug: free")
    quantile: float = Field(
        default=0.1, gt=0.0, le=0.5,
        description="the quantile of the boundary points' shifts that must reach it")
    settle: Duration = Field(default=0.3, ge=0, le=5.0,
                             description="wait after the tug before Scenes count")
    settle_frames: int = Field(default=2, ge=1, le=10,
                               description="new Scenes measured after the tug")
    min_points: int = Field(default=5, ge=3, description="fewest boundary points to compare")
    max_occluded: float = Field(
        default=0.15, ge=0.0, le=1.0,
        description="Scenes with more of the contour hidden by instruments do not count")
    measure_within: Duration = Field(
        default=2.0, gt=0, le=10.0,
        description="no whole boundary measured this long after the tug: no verdict")
    tolerance: Length = Field(default=0.0003, gt=0, description="a goal counts as reached")
    closed_below: Angle = Field(default=math.radians(5.0),
                                description="jaw at or below this with no effort: grasp lost")
    min_effort: float = Field(default=0.1, gt=0, description="N·m of squeeze that shows a hold")
    max_scene_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


class TractionCheck(Skill[TractionCheckParams]):
    """Tug ``distance`` along ``along``; SUCCESS when the boundary follows (free), then return."""

    Params = TractionCheckParams
    motion = True
    writes: ClassVar[tuple[str, ...]] = (TRACTION_KEY,)
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm2"}

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        start = arm.measured_cp()
        self._start = start
        direction = tool_axis(start.rotation, self.params.along)
        self._tugged = Pose(start.position + direction * self.params.distance, start.rotation)
        arm.check_target(self._tugged)
        self._phase = "look"
        self._goal = start
        self._scenes = SceneCounter()
        self._reached_at = self.now()
        self._reference: np.ndarray | None = None
        self._shifts: list[float] = []
        self._verdict: tuple[bool, str] | None = None
        self._why_not = "no new Scene"

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        now = self.now()
        reading = read_jaw(arm)
        stale = jaw_age_problem(reading, now, arm.limits.max_kinematic_age)
        if stale is not None:
            return self.fail(f"cannot check the grasp: {stale}")
        if grasp_lost(reading, self.params.closed_below, self.params.min_effort):
            return self.fail(f"grasp lost during the traction check: {reading.describe()}")
        if self._phase in ("tug", "return"):
            if self._goal.distance_to(arm.measured_cp()) > self.params.tolerance:
                arm.servo_cp(self._goal, max_speed=self.params.speed)
                return Status.RUNNING
            if self._phase == "return":
                assert self._verdict is not None
                free, said = self._verdict
                return self.succeed(said) if free else self.fail(said)
            self._phase = "measure"
            self._reached_at = now + self.params.settle
        scene = self.scene
        problem = scene_problem(scene, now, self.params.max_scene_age)
        if problem is not None or scene is None:
            return self.fail(f"cannot check traction: {problem}")
        if self._phase == "measure" and now - self._reached_at > self.params.measure_within:
            within = self.params.measure_within
            return self._conclude(arm, None, f"no whole boundary measured within {within:.1f} s "
                                  f"of the tug ({self._why_not})")
        if not self._scenes.is_new(scene, not_before=self._reached_at):
            return Status.RUNNING
        points = finite_points(scene.boundary_points)
        partial = self._partial(scene, points.shape[0])
        if partial is not None:
            self._why_not = partial
            return Status.RUNNING  # look: the tree's timeout bounds the wait; measure: above
        if self._phase == "look":
            self._reference = points
            return self._move(arm, "tug", self._tugged)
        assert self._reference is not None
        self._shifts.append(boundary_shift(self._reference, points, self.params.quantile))
        if len(self._shifts) < self.params.settle_frames:
            return Status.RUNNING
        return self._conclude(arm, float(np.median(self._shifts)), "")

    def _partial(self, scene: Scene, points: int) -> str | None:
        """Why ``scene`` does not measure the whole boundary, or None when it does."""
        quality = scene.quality
        if points < self.params.min_points:
            return f"{points} boundary points"
        if quality.carried_boundary_points > 0:
            return f"{quality.carried_boundary_points} boundary points carried, not measured"
        if quality.occluded_contour_fraction > self.params.max_occluded:
            return (f"{100 * quality.occluded_contour_fraction:.0f} % of the contour hidden "
                    f"by instruments")
        return None

    def _move(self, arm: ArmHandle, phase: str, goal: Pose) -> Status:
        self._phase = phase
        self._goal = goal
        arm.servo_cp(goal, max_speed=self.params.speed)
        return Status.RUNNING

    def _conclude(self, arm: ArmHandle, moved: float | None, why_not: str) -> Status:
        """Record the verdict, then go back to the start; the skill ends there."""
        tug = self.params.distance
        fraction = None if moved is None else moved / tug
        free = fraction is not None and fraction >= self.params.free_fraction
        self.blackboard.write(TRACTION_KEY, {
            "free": free, "moved_mm": None if moved is None else round(moved * 1e3, 3),
            "tug_mm": round(tug * 1e3, 3),
            "fraction": None if fraction is None else round(fraction, 3), "t": self.now()})
        if moved is None:
            said = f"traction not measured: {why_not}"
        else:
            verdict = "free: the edge followed" if free else "held: the edge stayed"
            said = (f"{verdict} (the boundary's {100 * self.params.quantile:.0f}th-percentile "
                    f"shift {moved * 1e3:.2f} mm for a {tug * 1e3:.1f} mm tug, "
                    f"{100 * (fraction or 0.0):.0f} % {'≥' if free else '<'} "
                    f"{100 * self.params.free_fraction:.0f} %)")
        self._verdict = (free, said)
        return self._move(arm, "return", self._start)
