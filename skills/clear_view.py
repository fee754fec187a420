"""``clear_view``: move the hook so that its shaft no longer hides what is left to cut.

The dissection map (:mod:`skills.dissection_map`) decides separation: every attached point not
cut over must be seen bare, free of instruments, after the last energy. The hook's shaft runs
from its tip back to the arm's remote centre of motion, and where that line crosses the
interface it hides the stretch still to cut: twin oracle seed 90 (2026-12-22) cut 6 of its 11
attachments, then the shaft lay along the other five, the Scene showed no boundary at all, no
round could start and 36 passes ran on one view in 10 s. Backing off along the tool axis does
not help there: the shaft stays on the same line of sight.

This skill, at its start:

1. takes the map's attached points not cut over (``dissected.cut_radius``) that project inside
   the image, and counts those the hook hides *now*: the hook is a capsule of ``shaft_radius``
   (plus ``model_margin`` for the pose's error) from the (visually corrected) tool point to
   where the shaft begins, ``shaft_start`` back along the tool's ``-z``, and on to the arm's
   remote centre of motion (the origin of the arm's base frame, the dVRK PSM convention); a
   point is hidden when the capsule's image comes within ``dissected.margin`` of it at the
   point's depth — the rule by which :func:`skills.dissection_map.look_up` calls a point
   hidden. Modelled from the tool point straight to the remote centre, without the margin,
   the shaft lay beside the one the image showed (the tool point is off the shaft's axis once
   the tool leans): on oracle seed 94 the firm neck attachment stayed under the shaft's edge
   while this skill found "none hidden" 36 times;
2. with none hidden, ends at once: SUCCESS, nothing moved;
3. otherwise scores candidate tip positions: the tip moved in the image plane by up to
   ``max_move`` on a ``step`` grid, as it is or backed ``lift`` up the shaft first (taken only
   where it hides fewer: lifts that add up carry the hook toward the camera). A candidate is
   refused when it is outside the workspace envelope (``TargetRefused``) or when the hook's
   shaft would come within ``forceps_clearance`` of the forceps' shaft along the straight
   move (the forceps from its kinematics, uncorrected: its few millimetres of bias lie well
   inside the 8 mm). The one that hides the fewest points wins; of those, the shortest move;
4. FAILURE, nothing moved, when no candidate hides fewer points than now; else it moves there
   in kinematics alone (a relative motion, like ``retract``: the bias cancels) and succeeds
   when the measured tip is within ``tolerance`` of the goal.

Orientation is kept. The candidates stay at the tip's depth, or the lifted one's (the camera's
image plane): over a liver that rises toward the camera beside the interface a lateral move could
touch it; energy is off (only ``energize`` requests it), and in the twin contact without energy
does nothing. The forceps is not moved: what *it* hides stays hidden.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.errors import TargetRefused
from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Duration, Length, Speed
from perception.scene import Scene
from skills.boundary_targets import min_distances
from skills.dissection_map import DissectedParams, dissection_of, uncut_mask
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, scene_problem
from skills.tool_view import (
    DEFAULT_SHAFT_RADIUS,
    DEFAULT_SHAFT_START,
    covered_by_shaft,
    shaft_samples,
)

__all__ = ["ClearView", "ClearViewParams", "hidden_by_shaft", "shaft_samples"]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


class ClearViewParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    forceps_arm: str | None = Field(default="psm2", description="whose shaft to keep clear of")
    shaft_radius: Length = Field(default=DEFAULT_SHAFT_RADIUS, gt=0, le=0.01,
                                 description="the instrument's shaft (dVRK: 8.4 mm across)")
    shaft_start: Length = Field(
        default=DEFAULT_SHAFT_START, ge=0, le=0.03,
        description="how far back along the tool's -z the shaft begins (the PCH's clevis); "
                    "the hook's tool point lies off the shaft's axis once the tool leans")
    model_margin: Length = Field(
        default=0.001, ge=0, le=0.005,
        description="added to the shaft's radius for the pose's error (about 2° and a "
                    "millimetre of the believed tip)")
    lift: Length = Field(default=0.005, ge=0, le=0.02,
                         description="backed up the shaft before the lateral move")
    max_move: Length = Field(default=0.03, gt=0, le=0.05)
    step: Length = Field(default=0.005, gt=0, le=0.01)
    forceps_clearance: Length = Field(default=0.008, ge=0)
    speed: Speed = Field(default=0.01, gt=0, le=0.02)
    tolerance: Length = Field(default=0.0005, gt=0)
    dissected: DissectedParams = Field(default_factory=DissectedParams)
    max_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)


def hidden_by_shaft(scene: Scene, points: FloatArray, shaft: FloatArray, radius: float,
                    margin: float) -> BoolArray:
    """Which of ``points`` (camera frame) the capsule through ``shaft`` (its samples) hides in
    ``scene``'s image (:func:`skills.tool_view.covered_by_shaft`; the map's points lie on the
    tissue, behind any shaft)."""
    if scene.projection is None:
        return np.zeros(points.shape[0], dtype=bool)
    return covered_by_shaft(scene.projection, points, shaft, radius, margin)


def _in_image(scene: Scene, points: FloatArray) -> BoolArray:
    uv = scene.project(points)
    mask = scene.masks.get("gallbladder")
    if uv is None or mask is None:
        return np.zeros(points.shape[0], dtype=bool)
    height, width = mask.shape
    with np.errstate(invalid="ignore"):
        return np.asarray((uv[:, 0] >= 0) & (uv[:, 0] < width)
                          & (uv[:, 1] >= 0) & (uv[:, 1] < height), dtype=bool)


class ClearView(Skill[ClearViewParams]):
    """Move the hook's shaft off the uncut attached map, if it hides any of it."""

    Params = ClearViewParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm1"}

    def on_start(self) -> None:
        self._goal: Pose | None = None
        self._outcome: tuple[bool, str] | None = None
        p = self.params
        scene = self.scene
        problem = scene_problem(scene, self.now(), p.max_age)
        if problem is not None or scene is None:
            self._outcome = (False, f"no fresh Scene: {problem}")
            return
        dissection = dissection_of(self.runtime)
        if dissection is None or not dissection.mapped:
            self._outcome = (True, "no attached map: nothing to keep in view")
            return
        points = dissection.attached
        points = points[uncut_mask(dissection, p.dissected) & _in_image(scene, points)]
        arm = self.arm(p.arm)
        rcm = arm.driver.to_camera(Pose.identity()).position
        believed = arm.true_pose()
        tip = believed.position
        # The tool point to the shaft's start, then the shaft to the remote centre: both move
        # with the tip (orientation is kept).
        wrist = believed.apply([0.0, 0.0, -p.shaft_start]) - tip
        spacing = p.shaft_radius / 2.0
        radius = p.shaft_radius + p.model_margin

        def hides(at: FloatArray) -> int:
            shaft = np.vstack([shaft_samples(at, at + wrist, spacing),
                               shaft_samples(at + wrist, rcm, spacing)])
            return int(hidden_by_shaft(scene, points, shaft, radius, p.dissected.margin).sum())

        hidden_now = hides(tip)
        if hidden_now == 0:
            self._outcome = (True, f"the hook hides none of the {points.shape[0]} uncut map "
                                   "points in the image")
            return
        forceps = None
        if p.forceps_arm is not None and p.forceps_arm in self.runtime.arms:
            driver = self.runtime.arms[p.forceps_arm]
            forceps = shaft_samples(driver.measured_cp_camera().value.position,
                                    driver.to_camera(Pose.identity()).position, spacing)
        start = arm.measured_cp()
        back = rcm - tip
        back = back / max(float(np.linalg.norm(back)), 1e-9)
        lifted = back * p.lift
        best: tuple[int, float, FloatArray] | None = None
        refused = 0
        steps = np.arange(-p.max_move, p.max_move + 1e-9, p.step)
        # Unlifted candidates first: of two that hide as few, the shorter move wins, so the
        # lift is taken only where it shows more (lifts that add up pass after pass carry the
        # hook toward the camera, out of its keypoints' view: oracle seed 90, four moves).
        for up, dx, dy in itertools.product((0.0, 1.0), steps, steps):
            offset = up * lifted + np.array([dx, dy, 0.0])
            distance = float(np.linalg.norm(offset))
            if math.hypot(dx, dy) > p.max_move + 1e-9:
                continue
            goal = Pose(start.position + offset, start.rotation)
            try:
                arm.check_target(goal)
            except TargetRefused:
                refused += 1
                continue
            if forceps is not None and not self._clear_of(forceps, tip, tip + offset, rcm):
                refused += 1
                continue
            hidden = hides(tip + offset)
            if best is None or (hidden, distance) < (best[0], best[1]):
                best = (hidden, distance, offset)
        if best is None or best[0] >= hidden_now:
            self._outcome = (False, f"the hook hides {hidden_now} of {points.shape[0]} uncut map "
                                    f"points and no pose within {p.max_move * 1e3:.0f} mm hides "
                                    f"fewer ({refused} refused)")
            return
        self._goal = Pose(start.position + best[2], start.rotation)
        self._plan = (f"the hook hid {hidden_now} of {points.shape[0]} uncut map points; moved "
                      f"{best[1] * 1e3:.1f} mm, it hides {best[0]}")

    def _clear_of(self, forceps: FloatArray, tip: FloatArray, goal: FloatArray,
                  rcm: FloatArray) -> bool:
        """The hook's shaft stays ``forceps_clearance`` off the forceps' along the move."""
        spacing = self.params.shaft_radius / 2.0
        for fraction in (0.5, 1.0):
            here = tip + fraction * (goal - tip)
            hook = shaft_samples(here, rcm, spacing)
            if hook.shape[0] == 0 or forceps.shape[0] == 0:
                continue
            gap = float(min_distances(hook, forceps).min()) - 2.0 * self.params.shaft_radius
            if gap < self.params.forceps_clearance:
                return False
        return True

    def on_tick(self) -> Status:
        if self._outcome is not None:
            ok, reason = self._outcome
            return self.succeed(reason) if ok else self.fail(reason)
        assert self._goal is not None
        arm = self.arm(self.params.arm)
        error = float(np.linalg.norm(arm.measured_cp().position - self._goal.position))
        if error <= self.params.tolerance:
            return self.succeed(self._plan)
        arm.servo_cp(self._goal, max_speed=self.params.speed)
        return Status.RUNNING
