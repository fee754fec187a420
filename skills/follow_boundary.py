"""``follow_boundary``: move the hook along the boundary, choosing targets online.

Paper, Section III-D: "Initially, the target point is the first in the boundary sequence,
ordered clockwise from the center. As the PCH reaches each target, a new one is selected from
the updated boundary, choosing the point furthest away (up to 1 cm) in the direction of
motion ... The dissection round ends when no boundary point sufficiently distant (greater than
1 mm) from the current position can be found." The selection rule lives in pure functions
(:mod:`skills.boundary_targets`); this skill feeds them the latest Scene every tick.

* The first target is the boundary's first point; the tree brings the hook there first
  (``approach(target: boundary_start)``), so the safety check below holds from the first tick.
* With ``clear_of`` (the forceps' arm), the first target is the first boundary point at least
  ``clearance`` from that tool, as ``approach(boundary_start)`` with the same parameters picks
  it: a round started nearer trips the energy interlock's 5 mm clearance at once.
* With ``start_at_tip``, a tip already within that distance of a boundary point (clear of
  ``clear_of``) starts the round at the nearest such point, where ``approach`` brought it:
  once the hook stands on the start it hides it, and the Scene's first point can jump to
  another piece of the boundary (twin seed 24: 33 mm away, deeper by 19 mm; the round's first
  move failed the 10 mm target check, 17 rounds in a row).
* With ``end_dwell``, the hook stays at the last target that long, energy still on beside it,
  before the round ends: arriving at the end the hook is within the cut radius of the last
  attachment for less than the 0.2 s dwell a cut takes (twin: the firm neck attachment was
  never cut).
* On reaching a target (true tip within ``reach_tolerance``), the next one is chosen from the
  newest Scene's boundary: the furthest point within ``lookahead`` and within ``cone`` of the
  direction of motion (from the previous target to the reached one; for the first target, the
  boundary's local direction in its own order). None: SUCCESS, the round is over.
* Safety (DESIGN §8.5), on every tick before the hook moves: the current target must be within
  ``max_target_distance`` (10 mm) of the tip and within ``max_direction_angle`` (±60°) of the
  boundary's local direction (oriented along the direction of travel); otherwise FAILURE with
  the values. Targets within ``direction_check_from`` (2 mm) skip the direction test: a move
  that short cannot leave the energy interlock's 2 mm band round the boundary, and at that
  range the 3D angle is ill-conditioned (twin seed 12: a target 1.65 mm ahead, 0.9 mm of it in
  depth lag, read 69° and failed the round at the same place round after round).
* Speed ≤ 5 mm/s while cutting (§8.3): ``speed`` is validated against it and passed to the
  driver as the command's cap. Orientation: kept as aligned at the start.
* Positions are true positions (``true_pose`` / ``servo_to``, visually corrected).

FAILURE also on a missing or stale Scene, a boundary of fewer than two points ("boundary
lost"), and a lost tip track. Energy is not this skill's business: it runs in a ``parallel``
with ``energize`` under the energy guard.

With ``blind_travel`` and a converged bias estimate, a lost hook track does not end the round
until the tip is that far from where the track was last measured (the approach's rule): the
hook's tip goes under the edge it cuts, and the tip stays known from kinematics and the bias.

With ``dissected``, targets are chosen only among the boundary points that may still be
attached (:mod:`skills.dissection_map`): a stretch the hook has already cut over, or free edge
that moved off where the boundary was attached, is no target. Without it the rounds re-follow
cut stretches with energy (twin seed 46: one attachment left, 4.8 mm past the stretch every
round started on and re-cut, 15 passes). The direction check still measures against the whole
boundary the Scene shows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Angle, Duration, Length, Speed
from skills.boundary_targets import (
    boundary_direction,
    clear_of,
    first_target,
    nearest_point,
    select_next_target,
    target_problem,
)
from skills.conditions import tool_points
from skills.dissection_map import DissectedParams, dissection_of, remaining
from skills.scene_checks import (
    DEFAULT_MAX_SCENE_AGE,
    blind_travel_problem,
    finite_points,
    instrument_of,
    measured_track,
    scene_problem,
    track_problem,
)

FloatArray = npt.NDArray[np.float64]

#: DESIGN §8.3: the hook's speed cap while cutting.
MAX_CUT_SPEED = 0.005


class FollowBoundaryParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    lookahead: Length = Field(default=0.01, gt=0, le=0.01,
                              description="furthest next target (≤ the 10 mm target check)")
    min_distance: Length = Field(default=0.001, gt=0, description="round ends without a "
                                 "boundary point further than this")
    cone: Angle = Field(default=math.radians(60.0), gt=0, le=math.radians(90.0),
                        description="half-angle around the direction of motion")
    speed: Speed = Field(default=0.003, gt=0, le=MAX_CUT_SPEED)
    reach_tolerance: Length = Field(default=0.0005, gt=0)
    max_target_distance: Length = Field(default=0.01, gt=0, le=0.01)
    max_direction_angle: Angle = Field(default=math.radians(60.0), gt=0,
                                       le=math.radians(60.0))
    direction_check_from: Length = Field(
        default=0.002, gt=0, le=0.002,
        description="targets nearer than this skip the direction test (≤ the 2 mm tip "
                    "interlock, DESIGN §8.7)")
    require_track: bool = True
    blind_travel: Length = Field(
        default=0.0, ge=0, le=0.005,
        description="with a converged bias, how far the tip may go from where the track was "
                    "last measured while it is lost (0: a lost track fails at once)")
    max_scene_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)
    clear_of: str | None = Field(
        default=None,
        description="the first target at least `clearance` from this arm's tool, as approach's "
                    "boundary_start with the same parameters")
    clearance: Length = Field(default=0.008, gt=0, le=0.03)
    clearance_ahead: Length | None = Field(
        default=None, gt=0, le=0.03,
        description="after the first target, targets at least this far from the clear_of "
                    "arm's tool too: the round ends before the 5 mm forceps interlock trips "
                    "(None: only the first target keeps clear)")
    start_at_tip: Length | None = Field(
        default=None, gt=0, le=0.003,
        description="a boundary point this near the tip is the first target (None: the "
                    "Scene's first point)")
    end_dwell: Duration = Field(
        default=0.0, ge=0, le=2.0,
        description="stay at the last target this long before the round ends")
    dissected: DissectedParams | None = Field(
        default=None,
        description="targets only where the boundary may still be attached, by the dissection "
                    "map (skills.dissection_map); None: every boundary point")


class FollowBoundary(Skill[FollowBoundaryParams]):
    """Visit boundary targets chosen online until no point lies ahead."""

    Params = FollowBoundaryParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm1"}
    _followed: tuple[float, FloatArray] | None = None  # per activation, from on_start

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        self._rotation = arm.measured_cp().rotation
        self._instrument = instrument_of(arm)
        self._target: FloatArray | None = None
        self._previous: FloatArray | None = None
        self._travel: FloatArray | None = None
        self.targets_reached = 0
        self._ended_at: float | None = None
        self._last_tracked: FloatArray = arm.true_pose().position
        #: Ticks this activation moved on the converged bias while the track was lost.
        self.blind_ticks = 0
        self._followed = None

    def followed_boundary(self) -> tuple[float, FloatArray] | None:
        """The points this tick's targets were chosen among, and their Scene's stamp."""
        return self._followed

    def on_tick(self) -> Status:
        p = self.params
        scene = self.scene
        problem = scene_problem(scene, self.now(), p.max_scene_age)
        if problem is not None or scene is None:
            return self.fail(f"cannot follow the boundary: {problem}")
        lost = None
        if p.require_track:
            correction = self.arm(p.arm).correction
            lost = track_problem(scene, self._instrument, correction)
            if lost is None and measured_track(scene, self._instrument, correction):
                self._last_tracked = self.arm(p.arm).true_pose().position
        boundary = finite_points(scene.boundary_points)
        if boundary.shape[0] < 2:
            return self.fail(f"boundary lost ({boundary.shape[0]} points) after "
                             f"{self.targets_reached} targets")
        arm = self.arm(self.params.arm)
        tip = arm.true_pose().position
        # Targets come from what may still be attached; the safety checks below measure the
        # direction against the whole boundary the Scene shows.
        targets = boundary
        if p.dissected is not None:
            targets = remaining(boundary, dissection_of(self.runtime), p.dissected)
            if self._target is None and targets.shape[0] < 2:
                return self.fail(f"nothing left to cut: of {boundary.shape[0]} boundary points "
                                 f"{targets.shape[0]} may still be attached (the rest cut over "
                                 "or moved off where the boundary was attached)")
        self._followed = (scene.stamp, targets)
        avoid = None
        if p.clear_of is not None:
            avoid = tool_points(self.runtime, p.clear_of, instrument_of(self.arm(p.clear_of)),
                                p.max_scene_age)
        if self._target is None:
            self._target = first_target(targets, avoid=avoid, clearance=p.clearance)
            if self._target is not None and p.start_at_tip is not None:
                here = nearest_point(targets, tip, within=p.start_at_tip, avoid=avoid,
                                     clearance=p.clearance)
                if here is not None:
                    self._target = here
            if self._target is None:
                return self.fail(f"no boundary point {p.clearance * 1e3:.1f} mm clear of "
                                 f"{p.clear_of} to start from")
        if float(np.linalg.norm(self._target - tip)) <= p.reach_tolerance:
            if self._ended_at is None:  # counted once, not on every tick of the end dwell
                self.targets_reached += 1
            motion = self._motion_direction(targets, tip)
            ahead = targets
            if avoid is not None and p.clearance_ahead is not None:
                # Twin seeds 28 and 46: the first round ran on toward the forceps and the
                # interlock cut it at 4.96 mm, a failed round; this one ends where it may.
                ahead = clear_of(targets, avoid, p.clearance_ahead)
            choice = None if motion is None else select_next_target(
                ahead, tip, motion, lookahead=p.lookahead, min_distance=p.min_distance,
                cone=p.cone,
            )
            if choice is None and p.end_dwell > 0:
                if self._ended_at is None:
                    self._ended_at = self.now()
                if self.now() - self._ended_at < p.end_dwell - 1e-9:
                    arm.servo_to(Pose(self._target, self._rotation), max_speed=p.speed)
                    return Status.RUNNING
            if choice is None:
                return self.succeed(
                    f"round complete after {self.targets_reached} targets: no boundary point "
                    f"more than {p.min_distance * 1e3:.1f} mm away within "
                    f"{p.lookahead * 1e3:.1f} mm and ±{math.degrees(p.cone):.0f}° ahead"
                )
            self._ended_at = None  # the boundary goes on after all (re-read every Scene)
            self._previous, self._target = self._target, choice.point
            self._travel = choice.point - tip
        along = boundary_direction(boundary, tip, radius=p.lookahead, reference=self._travel)
        unsafe = target_problem(tip, self._target, along, max_distance=p.max_target_distance,
                                max_angle=p.max_direction_angle,
                                min_check_distance=max(p.min_distance,
                                                       p.direction_check_from))
        if unsafe is not None:
            return self.fail(f"unsafe target: {unsafe} (tip {_mm(tip)} mm, target "
                             f"{_mm(self._target)} mm)")
        if lost is not None:
            # The hook's tip goes under the edge it cuts and its other keypoints lie behind the
            # sac: on twin seed 40 only CentralHook was left, and it coasted out 14 rounds in a
            # row. With a converged bias the tip is still known from the kinematics, and the
            # interlocks (tip within 2 mm of the boundary) keep judging it.
            # Only the tip is bounded: targets lie up to the 10 mm lookahead ahead, and the
            # tip is re-checked on every tick of the way.
            blind = blind_travel_problem(arm.correction, {"tip": tip}, self._last_tracked,
                                         p.blind_travel)
            if blind is not None:
                return self.fail(f"lost track: {lost}{blind}")
            self.blind_ticks += 1
        arm.servo_to(Pose(self._target, self._rotation), max_speed=p.speed)
        return Status.RUNNING

    def _motion_direction(self, boundary: FloatArray, tip: FloatArray) -> FloatArray | None:
        if self._previous is not None:
            step = self._target - self._previous if self._target is not None else None
            if step is not None and float(np.linalg.norm(step)) > 1e-9:
                return np.asarray(step, dtype=np.float64)
        return boundary_direction(boundary, tip, radius=self.params.lookahead)


def _mm(point: npt.ArrayLike) -> str:
    return "(" + ", ".join(f"{v * 1e3:.1f}" for v in np.asarray(point, dtype=np.float64)) + ")"
