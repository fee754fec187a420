"""``approach``: move the tool point onto a Scene target along a tool axis, visually corrected.

Paper, Section III-C: once aligned, the FBF "moves along its negative x-axis, facing through
the gallbladder surface, to reach the grasping point". Targets:

* ``grasp_point`` — the Scene's grasp point (perception already offsets it along the grasping
  direction, DESIGN §9);
* ``boundary_start`` — the first boundary point (clockwise from the centre), where a
  dissection round begins.

The goal is the target moved by ``offset`` along the approach direction ``d`` (the tool's
``along`` axis, in the camera frame, taken at the start: the tool was aligned before): a
positive ``offset`` goes past the target (a deeper bite), a negative one stops short.

The path keeps to the approach line (the line through the goal along ``d``): while the tip is
more than ``line_tolerance`` off that line, it moves to the nearest point of the line on its own
side of the goal; then along the line to the goal. So the last stretch is always a motion along
``d``, whatever the start.

Positions are *true* positions: the tip from :meth:`~executive.skill.ArmHandle.true_pose`
(kinematics corrected by the bias that vision estimated) and commands through
:meth:`~executive.skill.ArmHandle.servo_to`, so the kinematic bias of an uncalibrated arm does
not land the jaws beside the grasp point. With ``--no-visual-correction`` the runtime's
correction is disabled and the same calls fall back to raw kinematics.

The target is re-read from every new Scene (the tissue moves while the tool approaches), but a
target that *jumps* by more than ``max_target_jump`` from the last accepted one is not followed:
tissue moves millimetres per second, while a gallbladder mask that the approaching instrument
splits in two (its shaft and jaws cross the organ in the camera view) moves the Scene's grasp
point by a centimetre from one frame to the next, back and forth. Chasing both left the tip
hovering between two approach lines (the twin, seed 3). Such a Scene keeps the last accepted
target; ``max_rejected`` consecutive Scenes without an acceptable one fail the skill (the
tree's retry lifts the tool off and looks again).
FAILURE: no Scene / stale Scene, no target in it, the instrument's tip track lost (vision no
longer sees the tool, so its correction cannot be trusted), or a goal outside the workspace
(the driver refuses it: ``TargetRefused``). SUCCESS when the true tip is within ``tolerance``
and (``require_converged``) the arm's bias estimate has converged: before that, ``true_pose`` is
raw kinematics and "arrived" could be off by the whole bias; the tree's timeout bounds the wait.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Duration, Length, Speed
from perception.scene import Scene
from skills.boundary_targets import first_target
from skills.frames import ToolAxis, tool_axis
from skills.scene_checks import (
    DEFAULT_MAX_SCENE_AGE,
    SceneCounter,
    instrument_of,
    scene_problem,
    track_problem,
)

FloatArray = npt.NDArray[np.float64]


class ApproachParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    target: Literal["grasp_point", "boundary_start"]
    along: ToolAxis = Field(default="-x", description="approach direction, a tool axis")
    offset: Length = Field(default=0.0, ge=-0.02, le=0.01,
                           description="goal beyond (+) or short of (-) the target along 'along'")
    speed: Speed = Field(default=0.005, gt=0, le=0.02)
    tolerance: Length = Field(default=0.0005, gt=0, le=0.005)
    line_tolerance: Length = Field(default=0.001, gt=0,
                                   description="how far off the approach line the tip may be")
    require_track: bool = Field(default=True,
                                description="fail when the instrument's tip track is lost")
    require_converged: bool = Field(
        default=True,
        description="arrive only once the visual bias estimate has converged (if enabled)",
    )
    max_scene_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)
    max_target_jump: Length = Field(
        default=0.003, gt=0,
        description="a target further than this from the last accepted one is not followed",
    )
    max_rejected: int = Field(
        default=10, ge=1,
        description="consecutive Scenes with a jumped target before the skill fails",
    )


def scene_target(scene: Scene, target: str) -> FloatArray | None:
    """The named target in ``scene`` (camera frame), or ``None`` when it has none."""
    if target == "grasp_point":
        point = scene.grasp_point
        if point is None or not np.all(np.isfinite(point)):
            return None
        return np.asarray(point, dtype=np.float64)
    return first_target(scene.boundary_points)


def waypoint_on_line(
    tip: npt.ArrayLike, goal: npt.ArrayLike, direction: npt.ArrayLike, line_tolerance: float
) -> FloatArray:
    """Where to go next so the last stretch runs along ``direction`` into ``goal``.

    Off the line: its nearest point, never beyond the goal. On it: the goal itself.
    """
    p = np.asarray(tip, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    behind = float((g - p) @ d)  # how far the tip still is before the goal, along d
    foot: FloatArray = g - d * max(behind, 0.0)
    if float(np.linalg.norm(p - foot)) <= line_tolerance:
        return g
    return foot


class Approach(Skill[ApproachParams]):
    """Servo the true tool point to the Scene's target along the tool's approach axis."""

    Params = ApproachParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {
        "arm": "psm1", "target": "boundary_start", "along": "+z",
    }

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        start = arm.measured_cp()
        self._rotation = start.rotation
        self._direction = tool_axis(start.rotation, self.params.along)
        self._instrument = instrument_of(arm)
        self._target: FloatArray | None = None
        self._rejected = 0
        self._scenes = SceneCounter()

    def on_tick(self) -> Status:
        scene = self.scene
        problem = scene_problem(scene, self.now(), self.params.max_scene_age)
        if problem is not None or scene is None:
            return self.fail(f"cannot approach: {problem}")
        if self.params.require_track:
            lost = track_problem(scene, self._instrument)
            if lost is not None:
                return self.fail(f"lost track: {lost}")
        target = scene_target(scene, self.params.target)
        if target is None:
            why = "; ".join(scene.errors) or "not in the Scene"
            return self.fail(f"no target: {self.params.target} ({why})")
        target = self._accepted(scene, target)
        if target is None:
            return self.fail(
                f"target unstable: {self.params.target} jumped more than "
                f"{self.params.max_target_jump * 1e3:.1f} mm in {self._rejected} consecutive "
                "Scenes (occluded or split mask?)")
        goal = target + self._direction * self.params.offset
        arm = self.arm(self.params.arm)
        arm.driver.check_target(Pose(goal, self._rotation))  # refuse at once, not on arrival
        tip = arm.true_pose().position
        error = float(np.linalg.norm(tip - goal))
        if error <= self.params.tolerance and self._correction_settled(arm):
            return self.succeed(f"at {self.params.target} within {error * 1e3:.2f} mm")
        waypoint = waypoint_on_line(tip, goal, self._direction, self.params.line_tolerance)
        arm.servo_to(Pose(waypoint, self._rotation), max_speed=self.params.speed)
        return Status.RUNNING

    def _accepted(self, scene: Scene, target: FloatArray) -> FloatArray | None:
        """The target to steer to: ``target`` unless it jumped away from the last accepted one;
        ``None`` after ``max_rejected`` consecutive new Scenes with a jumped target."""
        last = self._target
        if last is None or float(np.linalg.norm(target - last)) <= self.params.max_target_jump:
            self._target = target
            self._rejected = 0
            return target
        if self._scenes.is_new(scene):
            self._rejected += 1
        return None if self._rejected >= self.params.max_rejected else last

    def _correction_settled(self, arm: Any) -> bool:
        """Whether ``true_pose`` can be trusted for arrival: no correction in this run, a
        disabled one (``--no-visual-correction``), or a converged bias estimate."""
        correction = arm.correction
        if correction is None or not self.params.require_converged:
            return True
        state = correction.state
        return bool(not state.enabled or state.converged)
