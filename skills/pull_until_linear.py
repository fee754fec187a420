"""``pull_until_linear``: pull the grasped gallbladder in steps until the boundary is straight.

Paper, Section III-C: after grasping, the FBF pulls along its negative z axis, tangential to
the surface and away from the boundary, "until the boundary becomes nearly linear, where the
deviation of the boundary is below 0.5 mm". Here:

* the pull direction is the tool axis ``along`` (default ``-z``) at the start, in the camera
  frame; the goal after *k* steps is ``start + k·step`` along it (a relative motion, so raw
  kinematics: the bias cancels);
* after each step is reached, only Scenes captured *after* it count (a frame from before the
  step shows the tissue before it); the skill succeeds when the Scene's
  ``boundary_deviation`` is below ``max_deviation`` for ``settle_frames`` consecutive new
  Scenes; a new Scene at or above it takes the next step;
* a deviation above ``outlier`` (3 mm, as in the authors' code) is a perception outlier: no
  step is taken for it, and it breaks the run of good frames; with ``outlier_jump`` set, a
  deviation further than that from the median of the last ``outlier_window`` deviations seen
  (the current one included; nothing is decided before three are seen) is an outlier too.
  The absolute test alone stalls the pull for good on a bow larger than ``outlier`` (the
  twin draws bows up to 5 mm; seed 3 reads 3.0–3.4 mm before the pull: every Scene was an
  "outlier" and not one step was taken), so a tree for such anatomy sets ``outlier`` above
  any real bow and catches spikes by the jump;
* with ``accept_deviation`` set, a pull that passes its best without reaching
  ``max_deviation`` goes back to it: when ``overshoot_steps`` consecutive steps read more than
  ``overshoot`` above the lowest deviation seen (further pulling bends the boundary again), or
  when the next step would exceed ``max_total``, the forceps returns to the pull distance of that
  lowest reading and the skill succeeds if the median of ``settle_frames`` new Scenes there is
  below ``accept_deviation`` (and fails, saying so, if not; at the cap it goes back even when
  the lowest reading was above ``accept_deviation``, so a failed pull does not leave the
  forceps its whole ``max_total`` further on); with ``plateau_steps`` set too, it goes back
  as well when the last ``plateau_steps`` steps lowered the best reading by less than
  ``plateau_gain`` and that best is below ``accept_deviation``: tension that no longer
  straightens the boundary only brings the tear nearer (twin seed 20 read 0.57-0.60 mm for
  its last six steps and tore at 19 mm). Tissue does not always straighten
  to the paper's 0.5 mm: in the twin the deviation bottoms out at 0.4-1 mm on many seeds and
  rises past the bottom as the tension bows the boundary the other way; a pull that goes on to
  its cap leaves it worse than at its best. ``None`` (the default) keeps the paper's rule;
* FAILURE when the next step would exceed ``max_total`` (DESIGN §8.6: the pull is capped),
  when the grasp is lost or the tissue tears (the same observable: the jaw closes fully with no
  effort, :func:`skills.jaw.grasp_lost`), when the boundary is missing from
  ``boundary_lost_frames`` consecutive new Scenes, on a stale Scene, and on a step outside the
  workspace (``TargetRefused``).

With ``tear_margin`` set, a grasp lost during the pull is remembered per arm on the blackboard
(:data:`TEAR_KEY`: how far the pull had gone, if at least ``tear_min_pull``: a bite that slips
off sooner was a poor one, under little tension), and a later pull with ``tear_margin`` on that arm
caps itself ``tear_margin`` short of it: the same tissue tears at the same tension, and a
retry that pulls as far again tears again (twin seed 83: twice at 19-20 mm, where the bow read
0.63-0.68 mm). At that cap the pull goes back to its best as above.

Each failure says how far it pulled and the deviations it saw.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.geometry import Pose
from executive.skill import ArmHandle, Skill
from executive.tree.units import Angle, Duration, Length, Speed
from skills.frames import ToolAxis, tool_axis
from skills.jaw import grasp_lost, jaw_age_problem, read_jaw
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, SceneCounter, scene_problem


class PullUntilLinearParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    along: ToolAxis = Field(default="-z", description="pull direction, a tool axis")
    max_deviation: Length = Field(default=0.0005, gt=0, description="'linear' below this")
    step: Length = Field(default=0.001, gt=0, le=0.003, description="pull per step")
    max_total: Length = Field(default=0.015, gt=0, le=0.04, description="cap on the pull")
    settle_frames: int = Field(default=3, ge=1, le=30)
    outlier: Length = Field(default=0.003, gt=0, description="deviations above: skipped")
    outlier_jump: Length | None = Field(
        default=None, gt=0,
        description="deviations this far from the recent median: skipped (None: off)")
    outlier_window: int = Field(default=5, ge=3, le=30)
    accept_deviation: Length | None = Field(
        default=None, gt=0,
        description="past its best without reaching max_deviation: return there and accept "
                    "below this (None: off, the paper's rule)")
    overshoot: Length = Field(default=0.0003, gt=0,
                              description="a step this far above the best seen is past it")
    overshoot_steps: int = Field(default=2, ge=1, le=10,
                                 description="consecutive steps past the best: go back")
    plateau_steps: int | None = Field(
        default=None, ge=1, le=20,
        description="steps that lowered the best by under plateau_gain: go back and accept "
                    "(with accept_deviation; None: off)")
    plateau_gain: Length = Field(default=0.00005, gt=0,
                                 description="what plateau_steps steps must gain to go on")
    speed: Speed = Field(default=0.002, gt=0, le=0.01)
    tolerance: Length = Field(default=0.0003, gt=0, description="a step counts as reached")
    boundary_lost_frames: int = Field(default=3, ge=1)
    closed_below: Angle = Field(default=math.radians(5.0),
                                description="jaw at or below this with no effort: grasp lost")
    min_effort: float = Field(default=0.1, gt=0, description="N·m of squeeze that shows a hold")
    max_scene_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)
    tear_margin: Length | None = Field(
        default=None, gt=0,
        description="where this arm's grasp tore or slipped in a pull that sets tear_margin, "
                    "later such pulls stop this much short of it (None: nothing remembered)")
    tear_min_pull: Length = Field(
        default=0.005, ge=0,
        description="with tear_margin: a grasp lost before the pull has gone this far slipped "
                    "off a poor bite, under little tension, and is not remembered")


#: Blackboard key: per arm, how far (metres) a pull with ``tear_margin`` had gone when its
#: grasp tore or slipped.
TEAR_KEY = "pull_torn_at"


class PullUntilLinear(Skill[PullUntilLinearParams]):
    """Step the grasping tool along ``along`` until the boundary deviation settles below."""

    Params = PullUntilLinearParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm2"}
    reads: ClassVar[tuple[str, ...]] = (TEAR_KEY,)
    writes: ClassVar[tuple[str, ...]] = (TEAR_KEY,)

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        start = arm.measured_cp()
        self._start = start
        # The same tissue tears at the same tension: a grasp that tore at D mm is pulled to
        # D - tear_margin next time, where the cap takes it back to its best pull (twin seed 83:
        # the bow bottomed out at 0.63-0.68 mm at 19-20 mm, and both attempts tore there).
        self._cap = self.params.max_total
        self._torn_at: float | None = None
        if self.params.tear_margin is not None:
            torn = (self.blackboard.read(TEAR_KEY) or {}).get(self.params.arm)
            if torn is not None:
                self._torn_at = float(torn)
                self._cap = max(min(self._cap, self._torn_at - self.params.tear_margin),
                                self.params.step)
        self._direction = tool_axis(start.rotation, self.params.along)
        self._pulled = 0.0
        self._goal = start
        self._moving = False
        self._reached_at = self.now()
        self._scenes = SceneCounter()
        self._good = 0
        self._missing = 0
        self._outliers = 0
        self._deviations: list[float] = []
        self._recent: deque[float] = deque(maxlen=self.params.outlier_window)
        self._best: tuple[float, float] | None = None  # (deviation, pulled) of the lowest step
        self._past_best = 0
        self._best_after_step: list[float] = []  # the best reading after each judged step
        self._returning = False
        self._at_best: list[float] = []
        self._return_why = ""

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        now = self.now()
        reading = read_jaw(arm)
        stale = jaw_age_problem(reading, now, arm.limits.max_kinematic_age)
        if stale is not None:
            return self.fail(f"cannot check the grasp: {stale}")
        if grasp_lost(reading, self.params.closed_below, self.params.min_effort):
            remembered = ""
            torn = max(float((arm.measured_cp().position - self._start.position)
                             @ self._direction), 0.0)
            if self.params.tear_margin is not None and torn >= self.params.tear_min_pull:
                self.blackboard.write(TEAR_KEY, {**(self.blackboard.read(TEAR_KEY) or {}),
                                                 self.params.arm: torn})
                remembered = (f"; torn at {torn * 1e3:.1f} mm, later pulls stop "
                              f"{self.params.tear_margin * 1e3:.1f} mm short of it")
            return self.fail(f"grasp lost (slipped or torn) after {self._summary()}: "
                             f"{reading.describe()}{remembered}")
        scene = self.scene
        problem = scene_problem(scene, now, self.params.max_scene_age)
        if problem is not None or scene is None:
            return self.fail(f"cannot pull: {problem}")
        if self._moving:
            if self._goal.distance_to(arm.measured_cp()) > self.params.tolerance:
                arm.servo_cp(self._goal, max_speed=self.params.speed)
                return Status.RUNNING
            self._moving = False
            self._reached_at = now
        if not self._scenes.is_new(scene, not_before=self._reached_at):
            return Status.RUNNING
        deviation = scene.boundary_deviation
        if deviation is None or not math.isfinite(deviation) or scene.boundary_points.shape[0] < 2:
            self._missing += 1
            self._good = 0
            if self._missing >= self.params.boundary_lost_frames:
                return self.fail(f"boundary lost for {self._missing} Scenes after "
                                 f"{self._summary()}")
            return Status.RUNNING
        self._missing = 0
        self._recent.append(deviation)
        jump = self.params.outlier_jump
        if jump is not None and len(self._recent) < 3:
            return Status.RUNNING  # no median of one or two: a first Scene may be the spike
        if deviation > self.params.outlier or (
            jump is not None and abs(deviation - float(np.median(self._recent))) > jump
        ):
            self._outliers += 1
            self._good = 0
            return Status.RUNNING  # a perception outlier: no step for it
        self._deviations.append(deviation)
        if self._returning:
            return self._judge_return(deviation)
        if deviation < self.params.max_deviation:
            self._good += 1
            if self._good >= self.params.settle_frames:
                return self.succeed(
                    f"boundary linear: deviation {deviation * 1e3:.2f} mm < "
                    f"{self.params.max_deviation * 1e3:.2f} mm for {self._good} Scenes after "
                    f"{self._summary()}"
                )
            return Status.RUNNING
        self._good = 0
        if self._best is None or deviation < self._best[0]:
            self._best = (deviation, self._pulled)
            self._past_best = 0
        elif deviation > self._best[0] + self.params.overshoot:
            self._past_best += 1
        else:
            self._past_best = 0
        self._best_after_step.append(self._best[0])
        at_cap = self._pulled + self.params.step > self._cap + 1e-9
        # At the cap it goes back to its best whatever that was, and fails there if it is not
        # good enough: a failed re-tension left the forceps its whole max_total further on, round
        # after round (twin seed 12: nine re-tensions, 45 mm). Past its best only when that best
        # would be accepted; otherwise the pull goes on and may still improve.
        past = (self._past_best >= self.params.overshoot_steps
                and self._best[0] < (self.params.accept_deviation or 0.0))
        plateau = self._on_plateau()
        if self.params.accept_deviation is not None and (at_cap or past or plateau):
            why = "cap reached" if at_cap else "past its best" if past else "on a plateau"
            if at_cap and self._cap < self.params.max_total:
                why += (f" ({self._cap * 1e3:.1f} mm: the grasp tore at "
                        f"{(self._torn_at or 0.0) * 1e3:.1f} mm before)")
            return self._return_to_best(arm, why)
        if at_cap:
            capped = ("" if self._cap >= self.params.max_total else
                      f" (capped at {self._cap * 1e3:.1f} mm: the grasp tore at "
                      f"{(self._torn_at or 0.0) * 1e3:.1f} mm before)")
            return self.fail(
                f"max_total {self.params.max_total * 1e3:.1f} mm{capped} reached with deviation "
                f"{deviation * 1e3:.2f} mm ≥ {self.params.max_deviation * 1e3:.2f} mm "
                f"after {self._summary()}"
            )
        return self._move_to(arm, self._pulled + self.params.step)

    def _on_plateau(self) -> bool:
        """The last ``plateau_steps`` steps gained under ``plateau_gain``, at an acceptable best."""
        n = self.params.plateau_steps
        history = self._best_after_step
        if n is None or self.params.accept_deviation is None or len(history) <= n:
            return False
        if history[-1] >= self.params.accept_deviation:
            return False  # not good enough to stop at: more tension may still straighten it
        return history[-1 - n] - history[-1] < self.params.plateau_gain

    def _move_to(self, arm: ArmHandle, pulled: float) -> Status:
        """Servo to ``pulled`` metres along the pull direction from the start (checked first)."""
        goal = Pose(self._start.position + self._direction * pulled, self._start.rotation)
        arm.check_target(goal)
        self._pulled = pulled
        self._goal = goal
        self._moving = True
        arm.servo_cp(goal, max_speed=self.params.speed)
        return Status.RUNNING

    def _return_to_best(self, arm: ArmHandle, why: str) -> Status:
        assert self._best is not None
        self._returning = True
        self._return_why = why
        return self._move_to(arm, self._best[1])

    def _judge_return(self, deviation: float) -> Status:
        """At the best pull distance again: accept on the median of ``settle_frames`` Scenes."""
        assert self._best is not None
        assert self.params.accept_deviation is not None
        self._at_best.append(deviation)
        if len(self._at_best) < self.params.settle_frames:
            return Status.RUNNING
        median = float(np.median(self._at_best))
        said = (f"{self._return_why}, back at the best pull {self._best[1] * 1e3:.1f} mm "
                f"(lowest {self._best[0] * 1e3:.2f} mm there; median now {median * 1e3:.2f} mm "
                f"over {len(self._at_best)} Scenes)")
        if median < self.params.accept_deviation:
            return self.succeed(
                f"boundary accepted: {said} < {self.params.accept_deviation * 1e3:.2f} mm; "
                f"{self.params.max_deviation * 1e3:.2f} mm not reached after {self._summary()}")
        return self.fail(f"{said} ≥ {self.params.accept_deviation * 1e3:.2f} mm after "
                         f"{self._summary()}")

    def _summary(self) -> str:
        seen = (f"min {min(self._deviations) * 1e3:.2f} mm, last "
                f"{self._deviations[-1] * 1e3:.2f} mm" if self._deviations else "none")
        return (f"pulling {self._pulled * 1e3:.1f} mm along {self.params.along} (deviation "
                f"{seen}; {self._outliers} outliers skipped)")

    @property
    def pulled(self) -> float:
        """How far this activation has pulled, metres (for tests and reports)."""
        return float(np.round(getattr(self, "_pulled", 0.0), 12))
