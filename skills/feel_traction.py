"""``feel_traction``: tug the grasped gallbladder and feel, through the forceps' load, whether
it comes freely.

Separation is the end of the task, and the view cannot always show it: once the last
attachment is cut the sac can lie over where it was attached, and a strand with slack could
hold it there unseen (builtin twin seeds 133, 136, 143, 145 in the eleventh evaluation: every
attachment cut, never called separated; ``expose_map``'s tug could not tell a freed sac from a
held one by sight, docs/skills.md). A surgeon feels it: pulled, a free sac comes along and
pulls back with its drag alone. This skill makes that test with the arm's CRTK
``measured_cf`` (the wrench on the tool tip):

1. ``samples`` load readings (distinct measurements) where the forceps stands, then after each
   ``step`` of the tug along ``along`` (the pull direction, ``-z``), ``settle`` after arriving
   (the tissue follows with a lag), up to ``steps`` steps; the load is the force component
   that resists the tug;
2. **not free** (FAILURE) when the load still rises at the end of the whole tug: its slope
   (least squares) over the last ``tail`` stations reaches ``held_stiffness``; or at once where
   it has risen ``held_rise`` from the first step on or exceeds ``max_load`` (the tug stops
   there: a taut link under the forceps tears the twin's grasp at 1.2 N). **Free** (SUCCESS)
   when the load has levelled off by the end of the tug. The first step is left out: over it
   the sac's drag reverses and builds up, attached or not; and a freed sac whose far part rests
   on the liver stretches for a while before it slides, so its load rises and then stays or
   falls, where a hold's keeps rising (below);
3. it goes back to where it started, so the tension is left as found; then, where this
   direction felt free and ``then`` names more, it feels along the next one from there, and
   ends. Free only when every direction is.

With ``came_along`` (the main tree: 0.8), a tug that reads held by the slope alone (its rise
under ``held_rise``, its load under ``max_load``) is free where the seen gallbladder came along
whole: both its trailing and leading edges (the 3rd and 97th percentiles of its mask's 3D
points along the tug) moved that fraction of the forceps' travel (docs/skills.md, "Came
along"; the reasons in ``FeelTraction._slope_only_verdict``).

``lift`` first raises the forceps along ``lift_along`` (the aligned FBF's ``+x``, the surface
normal) and tugs from there, then lowers it again at the end. The forceps aligned parallel to
the surface lies on the sac it holds, and in the twin its wrist pinned the sac to the liver
(1.0-1.3 N of contact on builtin ``fossa`` 183, every attachment cut: the wrist's friction took
0.2 N of the grasp's 0.3 N), so a freed sac stretched between the jaws and the pinch and read
"not free" (3.8 mN/mm; 182: 3.3). Raised, the contact goes (oracle 2004's final retract:
1.0 N with the jaws 1.5 mm above the liver, 0.07 N at 4.5 mm, 0.01 N at 7 mm). A load past
``lift_max_load`` (0.8 N) during the lift stops it: not free, lowered at once. That cap is not
``max_load``: the lift carries part of the sac's weight (0.29 N in the twin), which the tugs
across the liver do not, and a freed sac read 0.41 N 3.6 mm into the lift (builtin ``fossa``
191). Every ending goes back to where the skill started, lowered, first.

Only *free* is evidence. Judged over the whole tug (the twelfth session's rule, 10 mm, its
rise and slope from the first step on), three of eight freed sacs read not free, rising
4-13 mN/mm (builtin 136, 149, 153); tugged 16 mm they level off: 136 rose 31 → 124 mN in 6 mm
and fell to 96 by 16 mm, 153 rose to 76 mN by 8 mm and stayed, while the holds rose to the
0.4 N stop (107: 171 → 414 mN in 12 mm; 154 in 10 mm; thirteenth session, docs/status.md).
Not free is still no proof of a hold. ``separated`` takes a free verdict as separation (while
nothing that may be attached shows) and a not-free one as nothing.

Probes (grasp at the grasp point, pull 10-15 mm, cut all but the given attachments, tug 2 mm
steps, 10 readings a station; docs/sim.md "Forces"): a freed sac flat at 20-30 mN after the
first step; one link beside the forceps, once taut, 0.1 N per mm and more; the firm neck alone,
40 mm and more away, 2-10 mN/mm along the pull. Tugged 10 mm, seed 6's neck rose 0.9 mN/mm and
felt free, and so did builtin seed 30 in its task run with the neck 41 mm off; tugged 16 mm,
their last 6 mm read 2.5 and 5.9 mN/mm (not free), but the margin over 2 mN/mm is thin (a
freed sac, builtin 148, read 1.85). A hold far along the sac pulls back harder when the tug
goes *away* from it, so the main tree also tugs both ways along the boundary (``then: [+y,
-y]``, the aligned forceps' y being the surface frame's primary axis). The view must agree.

On a dVRK without a force sensor ``measured_cf`` is estimated from joint efforts, an order of
magnitude coarser than these differences: there the test needs a sensor at the tool (the
twin's noise, ``force_noise``, is 5 mN per component).

A verdict stands until something more is cut: with the dissection map's cut trace unchanged
since the last one the skill ends at once with it, moving nothing ("felt not free at …",
FAILURE; "felt free at …", SUCCESS), so a tree that asks pass after pass does not tug the same
sac again and again. With ``feel_again: N`` (default 0) a not-free verdict stands only
``feel_again_after`` (10 s): then, nothing cut since, the sac is felt once more, up to N more
times per cut trace. Written for builtin seed 199 (eighteenth session: every attachment cut, it
read 3.4 mN/mm over the last 6 mm along +y against 2.0, the load risen 0.018 N over the whole
16 mm tug, and spent its last 25 passes with nothing left to cut); the main tree does not use
it: felt again, 199 read not free once more, and 202 was tugged again while held and lost
sight of its last attachment (docs/skills.md "Felt again").

The verdict is written to the blackboard key :data:`~skills.traction_check.TRACTION_KEY`
(``free``, ``by: load``, ``rise_n``, ``stiffness_n_per_m``, ``tug_mm``, ``loads_n``, ``cut``,
``t``, ``feel``: 1 for the first verdict on this cut trace, 2 for the next…), where
``separated(traction_key: traction)`` reads it. FAILURE also when the jaws do not squeeze
(open jaws feel nothing, and their zero load would read as free), when the grasp is lost, on
stale kinematics or load, or on a goal outside the workspace (``TargetRefused`` at the start:
nothing moved; later: a verdict from the stations reached, then back). Energy is never
involved.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import numpy.typing as npt
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.errors import TargetRefused
from executive.geometry import Pose
from executive.skill import ArmHandle, Skill
from executive.tree.units import Angle, Duration, Length, Speed
from perception.scene import Scene
from skills.dissection_map import dissection_of
from skills.frames import ToolAxis, tool_axis
from skills.jaw import grasp_lost, jaw_age_problem, read_jaw
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, scene_problem
from skills.traction_check import TRACTION_KEY

FloatArray = npt.NDArray[np.float64]

__all__ = ["FeelTraction", "FeelTractionParams", "edges_came_along", "load_verdict",
           "tail_stiffness"]


class FeelTractionParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    along: ToolAxis = Field(default="-z", description="tug direction, a tool axis")
    then: tuple[ToolAxis, ...] = Field(
        default=(), max_length=5,
        description="further tug directions, each from the start, felt while those before "
                    "felt free; free only when every one does")
    # DESIGN §8.6's pull caps: at most 5 mm a step and 40 mm in all (docs/safety.md)
    step: Length = Field(default=0.002, gt=0, le=0.005, description="tugged between stations")
    steps: int = Field(default=8, ge=3, le=8, description="stations after the start")
    speed: Speed = Field(default=0.002, gt=0, le=0.01)
    # The forceps aligned parallel to the surface lies on the sac it holds: in the twin its
    # wrist pinned the freed sac to the liver with 1.0-1.3 N (builtin ``fossa`` 183: 0.2 N of
    # friction against a 0.3 N grasp load), and the tug read that pinch stretching, not a hold.
    lift: Length = Field(default=0.0, ge=0, le=0.01,
                         description="raised along `lift_along` before the tugs, which start "
                                     "there; lowered again at the end")
    lift_along: ToolAxis = Field(default="+x", description="the lift's direction, a tool axis "
                                 "(the aligned forceps' +x is the surface normal)")
    # The lift carries part of the sac's weight (the twin's is 0.29 N) where the tugs, across
    # the liver, carry none: a freed sac read 0.41 N 3.6 mm into a lift (builtin fossa 191).
    lift_max_load: float = Field(
        default=0.8, gt=0, le=1.0,
        description="N against the lift: stop it there, not free (under the twin grasp's 1.2 N "
                    "tear)")
    settle: Duration = Field(default=0.3, ge=0, le=5.0,
                             description="wait after arriving before readings count")
    samples: int = Field(default=10, ge=1, le=100,
                         description="distinct load readings averaged at each station")
    held_rise: float = Field(
        default=0.1, gt=0, le=1.0,
        description="N: the resisting load rose this much from the first step on: held, and "
                    "the tug stops (the freed sacs' rose up to 31 mN before they slid)")
    held_stiffness: float = Field(
        default=2.0, gt=0, le=1000.0,
        description="N/m (= mN/mm): the load's slope over the last `tail` stations: held")
    tail: int = Field(default=4, ge=3, le=8,
                      description="the last stations, after the first step, whose slope counts")
    max_load: float = Field(
        default=0.4, gt=0, le=1.0,
        description="N: stop the tug at once, not free (under the twin grasp's 1.2 N tear)")
    tolerance: Length = Field(default=0.0003, gt=0, description="a station counts as reached")
    closed_below: Angle = Field(default=math.radians(5.0),
                                description="jaw at or below this with no effort: grasp lost")
    min_effort: float = Field(default=0.1, gt=0, description="N·m of squeeze that shows a hold")
    came_along: float | None = Field(
        default=None, gt=0, le=1.0,
        description="a tug that reads held by its slope alone (its rise under `held_rise`, its "
                    "load under `max_load`) is free when the seen gallbladder's trailing and "
                    "leading edges both moved at least this fraction of the forceps' travel "
                    "along it (None: the load alone decides)")
    feel_again: int = Field(
        default=0, ge=0, le=2,
        description="times a not-free verdict is felt again with nothing cut since")
    feel_again_after: Duration = Field(
        default=10.0, gt=0, le=300.0,
        description="how long a not-free verdict stands before it is felt again")

    @model_validator(mode="after")
    def _tail_within_the_tug(self) -> FeelTractionParams:
        if self.tail > self.steps:
            raise ValueError(f"tail ({self.tail} stations) is longer than the tug's {self.steps} "
                             "stations after the start")
        return self


def load_verdict(distances: list[float], loads: list[float], params: FeelTractionParams
                 ) -> tuple[bool | None, float, float | None]:
    """(held, rise, stiffness) from the resisting load at each station so far (metres, N).

    The first step goes into the drag (the sac's friction on the liver reverses and builds up
    over it, attached or not: a freed sac's load rose up to 0.15 N over it in a task run, 131),
    so rise and stiffness are measured after it. ``held``: True when the load shows a hold,
    None while the stations cannot tell yet (the tug goes on), False when the whole tug was
    felt and its load had levelled off. ``rise`` is the load's change from the first step to now;
    ``stiffness`` (N/m) the least-squares slope over the last ``tail`` stations, None while
    fewer than ``tail`` stations follow the first step.
    """
    if loads[-1] >= params.max_load:
        return True, loads[-1] - loads[0], None  # from the start: the tug stops here
    if len(loads) < 2:
        return None, 0.0, None
    rise = loads[-1] - loads[1]
    stiffness = tail_stiffness(distances, loads, params.tail)
    if rise >= params.held_rise:
        return True, rise, stiffness
    complete = len(loads) == params.steps + 1
    if not complete:
        return None, rise, stiffness
    return (stiffness is not None and stiffness >= params.held_stiffness), rise, stiffness


def tail_stiffness(distances: list[float], loads: list[float], tail: int) -> float | None:
    """The load's least-squares slope (N/m) over the last ``tail`` stations, leaving out the
    start (the first step's drag); None with fewer stations than that after it."""
    if len(loads) - 1 < tail:
        return None
    return float(np.polyfit(distances[-tail:], loads[-tail:], 1)[0])


#: the seen gallbladder's edges: these percentiles of its points along the tug
EDGE_PERCENTILES = (3.0, 97.0)
#: fewer seen gallbladder points than this and the sac's motion is not measured
MIN_SEEN_POINTS = 200


def seen_gallbladder(scene: Scene) -> FloatArray | None:
    """The 3D points of the Scene's gallbladder mask (camera frame), or None where the Scene
    has no mask or cloud, or shows fewer than :data:`MIN_SEEN_POINTS` of them."""
    mask = scene.masks.get("gallbladder")
    if mask is None or scene.cloud is None or mask.shape != scene.cloud.shape[:2]:
        return None
    points = np.asarray(scene.cloud, dtype=np.float64)[mask]
    points = points[np.all(np.isfinite(points), axis=1)]
    return points if points.shape[0] >= MIN_SEEN_POINTS else None


def edges_came_along(before: FloatArray, after: FloatArray, travel: FloatArray
                     ) -> tuple[float, float] | None:
    """How far the seen sac's trailing and leading edges moved along a tug, as fractions of
    the forceps' travel ``travel`` (camera frame, metres): the change of the 3rd and 97th
    percentiles of its points along the tug between ``before`` and ``after``. None for a tug
    under a millimetre."""
    length = float(np.linalg.norm(travel))
    if length < 1e-3:
        return None
    u = travel / length
    a, b = before @ u, after @ u
    low, high = EDGE_PERCENTILES
    trailing = float(np.percentile(b, low) - np.percentile(a, low)) / length
    leading = float(np.percentile(b, high) - np.percentile(a, high)) / length
    return trailing, leading


class FeelTraction(Skill[FeelTractionParams]):
    """Tug in steps, feeling the load; SUCCESS when nothing pulls back (free), then return."""

    Params = FeelTractionParams
    motion = True
    writes: ClassVar[tuple[str, ...]] = (TRACTION_KEY,)
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm2"}

    def on_start(self) -> None:
        p = self.params
        self._outcome: tuple[bool, str] | None = None
        self._phase = "settle"
        self._distances: list[float] = []
        self._loads: list[float] = []
        self._readings: list[float] = []
        self._last_stamp: float | None = None
        self._verdict: tuple[bool, str] | None = None
        self._feel = 1  # the verdict's number on this cut trace (_standing_verdict may raise it)
        #: per direction, how far the seen sac's edges came along (where came_along asked)
        self._came: dict[str, tuple[float, float]] = {}
        standing = self._standing_verdict()
        if standing is not None:
            self._outcome = standing
            return
        arm = self.arm(p.arm)
        self._home = arm.measured_cp()
        self._lift_direction = tool_axis(self._home.rotation, p.lift_along)
        # the tugs start from the lifted pose (the home pose without a lift)
        self._start = Pose(self._home.position + self._lift_direction * p.lift,
                           self._home.rotation)
        self._axes: list[str] = [p.along, *p.then]
        self._felt: list[str] = []  # what each direction felt free so far said
        if p.lift > 0:
            arm.check_target(self._start)
        self._begin(0)
        self._goal = self._start
        if p.lift > 0:
            self._phase = "lift"
            arm.servo_cp(self._goal, max_speed=p.speed)

    def _begin(self, index: int) -> None:
        """Start feeling along the ``index``-th direction, from the start pose."""
        self._axis = index
        self._direction = tool_axis(self._start.rotation, self._axes[index])
        self._distances, self._loads, self._readings = [], [], []
        self._last_stamp = None
        self._seen_start: tuple[FloatArray, FloatArray] | None = None  # tip, sac at station 0
        self._came_free = False  # this direction: held by the slope alone, but it came along
        self._phase = "settle"
        self._settled_at = self.now() + self.params.settle
        # The first station must be reachable, or nothing moves; later ones the workspace
        # refuses end the tug with the stations reached.
        self.arm(self.params.arm).check_target(self._station(1))

    def _standing_verdict(self) -> tuple[bool, str] | None:
        """The last felt verdict where nothing has been cut since (the same sac on the same
        map feels the same: not tugged again), as (free, why); else None."""
        if TRACTION_KEY not in self.runtime.blackboard.keys:
            return None  # declared when a writer is built; none in this tree yet
        last = self.blackboard.read(TRACTION_KEY)
        if (not isinstance(last, dict) or last.get("by") != "load"
                or last.get("free") is None or last.get("cut") != self._cut_count()):
            return None
        free = last.get("free") is True
        felt_at = float(last.get("t", 0.0))
        feels = int(last.get("feel", 1))
        again = ""
        if not free and feels <= self.params.feel_again:
            if self.now() - felt_at >= self.params.feel_again_after:
                self._feel = feels + 1
                return None  # a second opinion (feel_again)
            again = f"; felt again from {felt_at + self.params.feel_again_after:.1f} s"
        return free, (f"felt {'free' if free else 'not free'} at {felt_at:.1f} s "
                      f"(the load rose {float(last.get('rise_n', 0.0)):.3f} N) and nothing has "
                      f"been cut since: not tugged again{again}")

    def _cut_count(self) -> int:
        dissection = dissection_of(self.runtime)
        return 0 if dissection is None else int(dissection.cut.shape[0])

    def _station(self, k: int) -> Pose:
        return Pose(self._start.position + self._direction * (k * self.params.step),
                    self._start.rotation)

    def on_tick(self) -> Status:
        if self._outcome is not None:
            ok, said = self._outcome
            return self.succeed(said) if ok else self.fail(said)
        p = self.params
        arm = self.arm(p.arm)
        now = self.now()
        reading = read_jaw(arm)
        stale = jaw_age_problem(reading, now, arm.limits.max_kinematic_age)
        if stale is not None:
            return self.fail(f"cannot feel traction: {stale}")
        if grasp_lost(reading, p.closed_below, p.min_effort):
            return self.fail(f"grasp lost during the traction test: {reading.describe()}")
        if reading.effort < p.min_effort:
            # Open jaws are not a lost grasp, and they hold nothing either: their load is
            # zero, which would read as a free sac (builtin twin seed 143: the feel ran with
            # the jaws open after a failed re-grasp, refused only by the workspace).
            return self.fail(f"nothing squeezed between the jaws to feel: {reading.describe()} "
                             f"(at least {p.min_effort:.2f} N·m shows a hold)")
        if self._phase == "lift":
            lifting = -float(np.asarray(arm.measured_cf_camera().value.force)
                             @ self._lift_direction)
            if lifting >= p.lift_max_load:
                # as at a station: it pulls back this hard, held; lowered at once
                self._verdict = (False, f"not free: it pulls back {lifting:.3f} N against the "
                                        f"{p.lift * 1e3:.0f} mm lift (at {p.lift_max_load:.2f} N)")
                self._write(True, lifting, None, 0.0, along=[f"lift {p.lift_along}"])
                self._phase = "return"
                self._goal = self._home
                arm.servo_cp(self._goal, max_speed=p.speed)
                return Status.RUNNING
        if self._phase in ("lift", "move", "return"):
            if self._goal.distance_to(arm.measured_cp()) > p.tolerance:
                arm.servo_cp(self._goal, max_speed=p.speed)
                return Status.RUNNING
            if self._phase == "return":
                assert self._verdict is not None
                free, said = self._verdict
                if free and self._axis + 1 < len(self._axes):
                    self._felt.append(said)
                    following = self._axis + 1
                    try:
                        self._begin(following)
                    except TargetRefused as refused:
                        # (_begin has moved the index on: the message read past the list's
                        # end and faulted the run before this session's test)
                        return self._finish(arm, f"the tug along {self._axes[following]} "
                                                 f"was refused ({refused})")
                    return Status.RUNNING
                return self.succeed(said) if free else self.fail(said)
            self._phase = "settle"
            self._settled_at = now + p.settle
        if now < self._settled_at:
            return Status.RUNNING
        load = arm.measured_cf_camera()
        if self._last_stamp is not None and load.stamp <= self._last_stamp:
            return Status.RUNNING  # the same measurement again: it averages nothing
        age = now - load.stamp
        if age > arm.limits.max_kinematic_age:
            return self.fail(f"cannot feel traction: the load was measured {age * 1e3:.0f} ms "
                             f"ago (limit {arm.limits.max_kinematic_age * 1e3:.0f} ms)")
        self._last_stamp = load.stamp
        # the force the tissue puts on the jaws against the tug: positive when it pulls back
        self._readings.append(-float(np.asarray(load.value.force) @ self._direction))
        if len(self._readings) < p.samples:
            return Status.RUNNING
        self._distances.append(len(self._loads) * p.step)
        self._loads.append(float(np.mean(self._readings)))
        self._readings = []
        if p.came_along is not None and len(self._loads) == 1:
            self._seen_start = self._seen_now(arm)
        held, rise, stiffness = load_verdict(self._distances, self._loads, p)
        if held is not None:
            held, note = self._slope_only_verdict(arm, held, rise)
            return self._conclude(arm, held, rise, stiffness, note)
        try:
            arm.check_target(self._station(len(self._loads)))
        except TargetRefused as refused:
            if stiffness is None:
                return self._conclude(arm, None, rise, stiffness,
                                      f"the tug stopped at {self._distances[-1] * 1e3:.0f} mm "
                                      f"({refused})")
            # judged on the stations reached, as a whole tug would be
            stiff, note = self._slope_only_verdict(arm, stiffness >= p.held_stiffness, rise)
            return self._conclude(arm, stiff, rise, stiffness,
                                  f"{note}; the workspace ended the tug at "
                                  f"{self._distances[-1] * 1e3:.0f} mm")
        self._phase = "move"
        self._goal = self._station(len(self._loads))
        arm.servo_cp(self._goal, max_speed=p.speed)
        return Status.RUNNING

    def _seen_now(self, arm: ArmHandle) -> tuple[FloatArray, FloatArray] | None:
        """The forceps' tip and the seen sac's points now (camera frame), if a fresh Scene
        shows the sac."""
        scene = self.scene
        if scene is None or scene_problem(scene, self.now(), DEFAULT_MAX_SCENE_AGE) is not None:
            return None
        seen = seen_gallbladder(scene)
        if seen is None:
            return None
        return np.asarray(arm.true_pose().position, dtype=np.float64), seen

    def _slope_only_verdict(self, arm: ArmHandle, held: bool, rise: float
                            ) -> tuple[bool, str]:
        """With ``came_along``, a verdict held by the load's slope alone turns free where the
        seen sac came along with the forceps (both edges at least that fraction of its travel).

        A freed sac that slides can still load the forceps a little more with every step (the
        sac bunching ahead of the jaws, its drag rippling): builtin ``fossa`` 199, 212 and 215
        read 3.4, 4.4 and 2.2 mN/mm with every attachment cut and failed with nothing left to
        cut, against the 2 mN/mm of ``held_stiffness``; seed 6's firm neck reads 2.5, so the
        threshold cannot move. A held sac pivots about what holds it and leaves part of itself
        behind, a freed one comes along whole: on the twin probe the neck tugged toward it left
        the seen sac's leading edge at 0.08 of the tug, where 212's freed sac moved both edges
        0.85 (docs/skills.md, "Where the sac goes under the tug"). A rise past ``held_rise`` or
        a load at ``max_load`` is never overruled.
        """
        p = self.params
        if (p.came_along is None or not held or rise >= p.held_rise
                or self._loads[-1] >= p.max_load):
            return held, ""
        now = self._seen_now(arm)
        if now is None or self._seen_start is None:
            return held, "; the sac's motion not seen"
        (tip0, seen0), (tip1, seen1) = self._seen_start, now
        came = edges_came_along(seen0, seen1, tip1 - tip0)
        if came is None:
            return held, ""
        self._came[self._axes[self._axis]] = came
        moved = (f"the seen sac's trailing and leading edges moved {came[0]:.2f} and "
                 f"{came[1]:.2f} of the tug")
        if min(came) >= p.came_along:
            self._came_free = True
            return False, f"; {moved} (from {p.came_along:.2f}: free)"
        return held, f"; {moved}, not both {p.came_along:.2f}: it did not come along"

    def _conclude(self, arm: ArmHandle, held: bool | None, rise: float,
                  stiffness: float | None, note: str) -> Status:
        """Judge this direction, then go back to the start: there the next direction begins
        (this one felt free and another is left) or the skill ends with the verdict."""
        p = self.params
        tug = self._distances[-1]
        free = held is False
        felt = (f"the load rose {rise:.3f} N over a {tug * 1e3:.0f} mm tug"
                + ("" if stiffness is None  # N/m = mN/mm; + 0.0 writes a flat -0.0 as 0.0
                    else f", {round(stiffness, 1) + 0.0:.1f} mN/mm over its last "
                         f"{(p.tail - 1) * p.step * 1e3:.0f} mm"))
        along = f" along {self._axes[self._axis]}" if len(self._axes) > 1 else ""
        if held is None:
            said = f"traction not felt{along}: {note}; {felt}"
        elif held:
            said = (f"not free{along}: it pulls back more the farther it goes, held or "
                    f"stretching ({felt}; from {p.held_rise:.3f} N or {p.held_stiffness:.1f} "
                    f"mN/mm, or at {p.max_load:.2f} N){note}")
        elif self._came_free:
            said = (f"free{along}: it came along, though it pulled back more the farther it "
                    f"went ({felt}, under {p.held_rise:.3f} N but from "
                    f"{p.held_stiffness:.1f} mN/mm){note}")
        else:
            said = (f"free: nothing pulls back{along} ({felt}, under {p.held_rise:.3f} N and "
                    f"{p.held_stiffness:.1f} mN/mm){note}")
        last = not free or self._axis + 1 == len(self._axes)
        if last:
            self._write(held, rise, stiffness, tug)
            if free and self._felt:
                said = "; ".join([*self._felt, said])
        self._verdict = (free, said)
        self._phase = "return"
        # to the tugs' start while another direction follows; at the end, home (lowered)
        self._goal = self._home if last else self._start
        arm.servo_cp(self._goal, max_speed=p.speed)
        return Status.RUNNING

    def _write(self, held: bool | None, rise: float, stiffness: float | None,
               tug: float, along: list[str] | None = None) -> None:
        """The verdict on the blackboard: the deciding direction's figures."""
        self.blackboard.write(TRACTION_KEY, {
            "free": (held is False) if held is not None else None, "by": "load",
            "along": self._axes[: self._axis + 1] if along is None else along,
            "rise_n": round(rise, 4),
            "stiffness_n_per_m": None if stiffness is None else round(stiffness, 3),
            "tug_mm": round(tug * 1e3, 3), "loads_n": [round(x, 4) for x in self._loads],
            "came_along": {axis: [round(x, 3) for x in came] for axis, came in self._came.items()},
            "cut": self._cut_count(), "t": self.now(), "feel": self._feel})

    def _finish(self, arm: ArmHandle, note: str) -> Status:
        """A later direction could not be felt: no verdict, and back home (lowered) first."""
        said = f"traction not felt: {note}"
        self._loads = []
        self._write(None, 0.0, None, 0.0)
        self._verdict = (False, said)
        self._phase = "return"  # _begin had set "settle" before it refused
        self._goal = self._home
        if self._goal.distance_to(arm.measured_cp()) <= self.params.tolerance:
            return self.fail(said)
        arm.servo_cp(self._goal, max_speed=self.params.speed)
        return Status.RUNNING  # "return": at home the verdict (not free) ends it
