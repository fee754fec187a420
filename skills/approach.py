"""``approach``: move the tool point onto a Scene target along a tool axis, visually corrected.

Paper, Section III-C: once aligned, the FBF "moves along its negative x-axis, facing through
the gallbladder surface, to reach the grasping point". Targets:

* ``grasp_point`` — the Scene's grasp point (perception already offsets it along the grasping
  direction, DESIGN §9);
* ``boundary_start`` — the first boundary point (clockwise from the centre), where a
  dissection round begins;
* ``grasp_away`` — a point of the gallbladder's skeleton far from what is left to cut
  (:func:`~skills.dissection_map.away_grasp`): the Scene's boundary points that may still be
  attached (``dissected``), where a round's start would lie. For a regrasp when what is left
  lies beside the forceps, where no round can start: the Scene's grasp point lies across the
  boundary's middle, beside it again.

The goal is the target moved by ``offset`` along the approach direction ``d`` (the tool's
``along`` axis, in the camera frame, taken at the start: the tool was aligned before): a
positive ``offset`` goes past the target (a deeper bite), a negative one stops short. With
``deeper_per_miss``, a grasp point approached again after bites that closed on nothing goes
that much deeper per miss in a row (``grasp``'s ``grasp_misses``), up to ``max_deeper``: a
surgeon who closed on nothing bites deeper, where the same depth misses again (builtin twin seed
160: nine bites closed 2.6 mm above the sac, 0.1 mm outside the jaws' reach).

The path keeps to the approach line (the line through the goal along ``d``): while the tip is
more than ``line_tolerance`` off that line, it moves to the nearest point of the line on its own
side of the goal; then along the line to the goal. So the last stretch is always a motion along
``d``, whatever the start. With ``standoff`` the line is that long: a tip further back is
first brought to the point ``standoff`` before the goal, straight from where it is. A hook
turned by ``align``'s ``view_tilt`` has its axis up to 60° off the surface normal, and the
nearest point of an unbounded line through the boundary's start lay 30 mm aside, out of the
camera's view (twin seed 96, builtin: every PCH keypoint left the image on the way, the track
was lost, and each of 31 attempts ended there).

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
Targets that the approaching tool corrupts: the grasp point is computed from the gallbladder's
visible mask, and the forceps covers more of it the closer it comes, so the Scene's grasp point
drifts with the tool (the twin, seed 3: 9 mm in 5 s, in sub-3 mm steps that the jump test
lets through) while nothing moves the tissue before the grasp. ``target_mode: latch`` takes
the target once, as the median of the first ``latch_frames`` new Scenes, and steers to it
(the tool held meanwhile); ``follow`` (default) re-reads it from every Scene, as above (the
hook to the boundary start: the tissue is held and pulled, and moves).

Jaws and the tip track (the FBF, docs/perception.md): the FBF's tracked anchor ``Center`` lies
*between* the jaws, and instrument keypoints are lifted from the instrument's own pixels, so
with the jaws open (≥ ≈ 0.2 rad) the anchor is not measured: its track coasts, then is lost.
So a grasp is approached as a surgeon does it: jaws closed down the approach line (the anchor
is measured, the bias estimate converges), opened a few millimetres above the grasp point, and
the last millimetres descended with the jaws open. All off by default:

* ``jaw`` — the jaw angle commanded at the start and held during the approach; the tool does
  not move while the jaw measures more than ``jaw_tolerance`` from what is wanted;
* ``open_jaw`` / ``open_within`` — once the tip is on the approach line and within
  ``open_within`` of the goal, the jaw is brought to ``open_jaw`` (tool held until it is
  there) and held there for the rest of the approach;
* ``acquire_time`` — at the start, a lost track is waited for (the tool held) this long before
  it fails the skill: closing the jaws makes the anchor visible again, and a new track needs a
  few frames to be confirmed;
* ``blind_travel`` — a lost or coasting track does not fail the skill as long as (1) the arm's
  bias estimate has converged (it is kept while the track is lost: the correction stays what
  vision last measured), (2) the *goal* and (3) the tip are within ``blind_travel`` of where
  the track was last measured in this activation (of the start, if it never was). Beyond that
  the lost-track failure applies as before. The bias is constant over a few millimetres (as
  ``retract`` relies on), so a short blind stretch lands where a tracked one would.

FAILURE: no Scene / stale Scene, no target in it, the instrument's tip track lost (vision no
longer sees the tool, so its correction cannot be trusted; see above for the bounded
exception), or a goal outside the workspace (the driver refuses it: ``TargetRefused``).
SUCCESS when the true tip is within ``tolerance``
and (``require_converged``) the arm's bias estimate has converged: before that, ``true_pose`` is
raw kinematics and "arrived" could be off by the whole bias; the tree's timeout bounds the wait.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Angle, Duration, Length, Speed
from perception.scene import Scene
from skills.boundary_targets import AwayGrasp, first_target, nearest_point
from skills.conditions import tool_points
from skills.dissection_map import DissectedParams, away_grasp, dissection_of, remaining
from skills.frames import ToolAxis, tool_axis
from skills.grasp import grasp_misses
from skills.jaw import jaw_age_problem, read_jaw
from skills.scene_checks import (
    DEFAULT_MAX_SCENE_AGE,
    SceneCounter,
    blind_travel_problem,
    finite_points,
    instrument_of,
    measured_track,
    scene_problem,
    track_problem,
)

FloatArray = npt.NDArray[np.float64]


class ApproachParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    target: Literal["grasp_point", "boundary_start", "grasp_away"]
    clear_of: str | None = Field(
        default=None,
        description="boundary_start: the first boundary point at least `clearance` from this "
                    "arm's tool (the forceps; DESIGN §8.7 keeps the hook 5 mm from it)")
    clearance: Length = Field(default=0.008, gt=0, le=0.03)
    along: ToolAxis = Field(default="-x", description="approach direction, a tool axis")
    offset: Length = Field(default=0.0, ge=-0.02, le=0.01,
                           description="goal beyond (+) or short of (-) the target along 'along'")
    deeper_per_miss: Length = Field(
        default=0.0, ge=0, le=0.002,
        description="grasp_point, grasp_away: this much further along 'along' for each "
                    "'nothing held' the arm's grasps gave in a row (blackboard grasp_misses)")
    max_deeper: Length = Field(default=0.002, ge=0, le=0.005,
                               description="the most deeper_per_miss adds to the offset")
    speed: Speed = Field(default=0.005, gt=0, le=0.02)
    tolerance: Length = Field(default=0.0005, gt=0, le=0.005)
    line_tolerance: Length = Field(default=0.001, gt=0,
                                   description="how far off the approach line the tip may be")
    standoff: Length | None = Field(
        default=None, gt=0,
        description="the approach line's length before the goal (None: unbounded, from "
                    "wherever the tip projects onto it)")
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
    stay_on_piece: bool = Field(
        default=False,
        description="boundary_start: when the first point jumps, steer to the boundary point "
                    "nearest the last accepted target, if within max_target_jump; when none "
                    "shows, keep the last accepted one for up to max_rejected Scenes")
    dissected: DissectedParams | None = Field(
        default=None,
        description="boundary_start: the first point that may still be attached, by the "
                    "dissection map (skills.dissection_map); None: the Scene's first point. "
                    "grasp_away: how the map says what is left (None: its defaults)")
    end_margin: Length = Field(
        default=0.005, ge=0, le=0.03,
        description="grasp_away: how much nearer what is left than the skeleton's farthest "
                    "point the grasp lies (off the organ's rim at the skeleton's end)")
    min_away: Length = Field(
        default=0.015, gt=0, le=0.05,
        description="grasp_away: no target nearer than this to what is left to cut")
    jaw: Angle | None = Field(
        default=None,
        description="jaw angle held during the approach (None: the jaw is left alone)",
    )
    jaw_tolerance: Angle = Field(default=math.radians(3.0), gt=0)
    open_jaw: Angle | None = Field(
        default=None, description="jaw angle for the last open_within of the approach")
    open_within: Length = Field(
        default=0.005, gt=0, le=0.01,
        description="on the approach line this close to the goal, the jaw goes to open_jaw",
    )
    target_mode: Literal["follow", "latch"] = Field(
        default="follow",
        description="follow: re-read the target from every Scene; latch: take it once "
                    "(median of the first latch_frames Scenes)",
    )
    latch_frames: int = Field(default=3, ge=1, le=20)
    acquire_time: Duration = Field(
        default=0.0, ge=0, le=5.0,
        description="at the start, how long a lost tip track is waited for, tool held",
    )
    blind_travel: Length = Field(
        default=0.0, ge=0, le=0.01,
        description="with a converged bias, how far the tip may go from where its track was "
                    "last measured while the track is lost (0: a lost track fails at once)",
    )


def scene_target(scene: Scene, target: str, avoid: FloatArray | None = None,
                 clearance: float = 0.0, boundary: FloatArray | None = None) -> FloatArray | None:
    """The named target in ``scene`` (camera frame), or ``None`` when it has none; a
    ``boundary_start`` at least ``clearance`` from the ``avoid`` points, on ``boundary`` when
    given (what of the Scene's boundary may still be attached) instead of the Scene's."""
    if target == "grasp_point":
        point = scene.grasp_point
        if point is None or not np.all(np.isfinite(point)):
            return None
        return np.asarray(point, dtype=np.float64)
    points = scene.boundary_points if boundary is None else boundary
    return first_target(points, avoid=avoid, clearance=clearance)


def waypoint_on_line(
    tip: npt.ArrayLike, goal: npt.ArrayLike, direction: npt.ArrayLike, line_tolerance: float,
    standoff: float | None = None,
) -> FloatArray:
    """Where to go next so the last stretch runs along ``direction`` into ``goal``.

    Off the line: its nearest point, never beyond the goal, nor (with ``standoff``) further
    than ``standoff`` before it. On it: the goal itself.
    """
    p = np.asarray(tip, dtype=np.float64)
    g = np.asarray(goal, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    behind = max(float((g - p) @ d), 0.0)  # how far the tip still is before the goal, along d
    if standoff is not None:
        behind = min(behind, standoff)
    foot: FloatArray = g - d * behind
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
        self._began = self.runtime.active_time()
        self._last_tracked: FloatArray = arm.true_pose().position
        self._tracked_once = False
        #: Ticks this activation moved on the converged bias while the track was lost.
        self.blind_ticks = 0
        self._opened = False
        self._latching: list[FloatArray] = []
        self._latched: FloatArray | None = None
        self._latch_scenes = SceneCounter()
        self._offset = self.params.offset
        if self.params.target != "boundary_start" and self.params.deeper_per_miss > 0:
            misses = grasp_misses(self.runtime.blackboard, self.params.arm)
            self._offset += min(misses * self.params.deeper_per_miss, self.params.max_deeper)
        if self.params.jaw is not None:
            arm.jaw_servo(self.params.jaw)

    def on_tick(self) -> Status:
        scene = self.scene
        problem = scene_problem(scene, self.now(), self.params.max_scene_age)
        if problem is not None or scene is None:
            return self.fail(f"cannot approach: {problem}")
        arm = self.arm(self.params.arm)
        wanted = self.params.open_jaw if self._opened else self.params.jaw
        if wanted is not None:
            reading = read_jaw(arm)
            stale = jaw_age_problem(reading, self.now(), arm.limits.max_kinematic_age)
            if stale is not None:
                return self.fail(f"cannot check the jaw: {stale}")
            if abs(reading.angle - wanted) > self.params.jaw_tolerance:
                arm.jaw_servo(wanted)
                arm.hold()
                return Status.RUNNING
        correction = arm.correction
        lost = (track_problem(scene, self._instrument, correction)
                if self.params.require_track else None)
        if lost is None and measured_track(scene, self._instrument, correction):
            self._last_tracked = arm.true_pose().position
            self._tracked_once = True
        elif (lost is not None and not self._tracked_once
              and self.runtime.active_time() - self._began < self.params.acquire_time):
            arm.hold()  # waiting for the track to be (re)acquired
            return Status.RUNNING
        target: FloatArray | None = self._latched
        if target is None:
            avoid = None
            if self.params.clear_of is not None:
                other = self.arm(self.params.clear_of)
                avoid = tool_points(self.runtime, self.params.clear_of, instrument_of(other),
                                    self.params.max_scene_age)
            seen: FloatArray | None
            if self.params.target == "grasp_away":
                away = self._grasp_away(scene)
                if away.point is None:
                    return self.fail(f"no target: grasp_away ({away.reason})")
                seen = away.point
            else:
                seen = scene_target(scene, self.params.target, avoid, self.params.clearance,
                                    self._boundary(scene))
            hidden = seen is None and self._hidden_by_the_tool(scene)
            if hidden:
                seen = self._target  # as a jumped start: the last accepted one, for a while
            if seen is None:
                why = "; ".join(scene.errors) or "not in the Scene"
                if self.params.target == "boundary_start" and self.params.dissected is not None:
                    left = self._boundary(scene).shape[0]
                    clear = (f" and {self.params.clearance * 1e3:.0f} mm clear of "
                             f"{self.params.clear_of}" if self.params.clear_of else "")
                    why = (f"{left} of {finite_points(scene.boundary_points).shape[0]} boundary "
                           f"points may still be attached, none of them a start{clear}; {why}")
                return self.fail(f"no target: {self.params.target} ({why})")
            if self.params.target_mode == "latch":
                if self._latch_scenes.is_new(scene):
                    self._latching.append(seen)
                if len(self._latching) < self.params.latch_frames:
                    arm.hold()
                    return Status.RUNNING
                self._latched = np.asarray(np.median(np.stack(self._latching), axis=0))
                target = self._latched
            elif hidden:
                target = seen
            else:
                target = self._accepted(scene, seen, avoid)
        if target is None:
            return self.fail(
                f"target unstable: {self.params.target} jumped more than "
                f"{self.params.max_target_jump * 1e3:.1f} mm in {self._rejected} consecutive "
                "Scenes (occluded or split mask?)")
        goal = target + self._direction * self._offset
        # refuse at once, not on arrival: the kinematic goal servo_to will command (the true
        # goal less the estimated bias) and the true one, as the driver and the guard see them
        true_goal = Pose(goal, self._rotation)
        correction = arm.correction
        arm.check_target(true_goal if correction is None else correction.command_for(true_goal))
        tip = arm.true_pose().position
        if lost is not None:
            blind = self._blind_problem(arm, tip, goal)
            if blind is not None:
                return self.fail(f"lost track: {lost}{blind}")
            self.blind_ticks += 1
        error = float(np.linalg.norm(tip - goal))
        waypoint = waypoint_on_line(tip, goal, self._direction, self.params.line_tolerance,
                                    self.params.standoff)
        if (self.params.open_jaw is not None and not self._opened
                and bool(np.array_equal(waypoint, goal)) and error <= self.params.open_within):
            self._opened = True  # on the line, close enough: open the jaws, then go on
            arm.jaw_servo(self.params.open_jaw)
            arm.hold()
            return Status.RUNNING
        if error <= self.params.tolerance and self._correction_settled(arm):
            deeper = self._offset - self.params.offset
            return self.succeed(f"at {self.params.target} within {error * 1e3:.2f} mm"
                                + (f", {deeper * 1e3:.1f} mm deeper after bites that held "
                                   "nothing" if deeper > 0 else ""))
        arm.servo_to(Pose(waypoint, self._rotation), max_speed=self.params.speed)
        return Status.RUNNING

    def _accepted(self, scene: Scene, target: FloatArray,
                  avoid: FloatArray | None = None) -> FloatArray | None:
        """The target to steer to: ``target`` unless it jumped away from the last accepted one;
        ``None`` after ``max_rejected`` consecutive new Scenes with a jumped target.

        With ``stay_on_piece`` (``boundary_start``), a jumped start is replaced by the boundary
        point nearest the last accepted target when one lies within ``max_target_jump``: the
        approaching hook hides the start it steers to, and the Scene's first point jumps to
        another piece of the boundary and back (twin seed 43: the approach failed "target
        unstable" eleven times)."""
        last = self._target
        if last is None or float(np.linalg.norm(target - last)) <= self.params.max_target_jump:
            self._target = target
            self._rejected = 0
            return target
        if self.params.stay_on_piece and self.params.target == "boundary_start":
            here = nearest_point(self._boundary(scene), last, avoid=avoid,
                                 clearance=self.params.clearance)
            jump = self.params.max_target_jump
            if here is not None and float(np.linalg.norm(here - last)) <= jump:
                self._target = here
                self._rejected = 0
                return here
        if self._scenes.is_new(scene):
            self._rejected += 1
        return None if self._rejected >= self.params.max_rejected else last

    def _hidden_by_the_tool(self, scene: Scene) -> bool:
        """With ``stay_on_piece``, whether a start that no Scene shows any more is kept: one was
        accepted, and fewer than ``max_rejected`` new Scenes in a row have shown none. The hook
        hides the start it steers to, and where only a short stretch of what is left lies clear
        of the forceps it hides all of it (builtin twin seed 178, ``fossa``: a start accepted,
        then "none of them a start and 8 mm clear of psm2" 4 s into the approach, pass after
        pass)."""
        if not self.params.stay_on_piece or self._target is None:
            return False
        if self._scenes.is_new(scene):
            self._rejected += 1
        return self._rejected < self.params.max_rejected

    def _boundary(self, scene: Scene) -> FloatArray:
        """The boundary points a ``boundary_start`` may lie on: all, or with ``dissected``
        those that may still be attached."""
        if self.params.dissected is None or self.params.target != "boundary_start":
            return np.asarray(scene.boundary_points, dtype=np.float64)
        return remaining(scene.boundary_points, dissection_of(self.runtime),
                         self.params.dissected)

    def _grasp_away(self, scene: Scene) -> AwayGrasp:
        """The ``grasp_away`` target: the skeleton far from the Scene's boundary points that
        may still be attached (by the map), where a round's start would lie."""
        return away_grasp(scene, dissection_of(self.runtime), self.params.dissected,
                          end_margin=self.params.end_margin, min_away=self.params.min_away)

    def _blind_problem(self, arm: Any, tip: FloatArray, goal: FloatArray) -> str | None:
        return blind_travel_problem(arm.correction, {"goal": goal, "tip": tip},
                                    self._last_tracked, self.params.blind_travel)

    def _correction_settled(self, arm: Any) -> bool:
        """Whether ``true_pose`` can be trusted for arrival: no correction in this run, a
        disabled one (``--no-visual-correction``), or a converged bias estimate."""
        correction = arm.correction
        if correction is None or not self.params.require_converged:
            return True
        state = correction.state
        return bool(not state.enabled or state.converged)

