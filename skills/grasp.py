"""``grasp``: open the jaws, close them on the tissue, and verify the hold from the jaw.

Phases, one per tick or more, never blocking:

1. **open** — command ``open_angle``; wait until the jaw measures within ``angle_tolerance``
   of it (jaws must open wider than the tissue before closing can catch it: docs/sim.md);
2. **close** — command ``close_angle``; wait ``settle`` (of active time) for the jaw to stop;
3. **verify** — a hold shows in the jaw (:func:`skills.jaw.holds_tissue`): it stopped at
   least ``min_hold_gap`` short of the commanded close angle (the tissue's thickness) or it
   shows at least ``min_effort`` of squeeze effort. Otherwise FAILURE "nothing held", with the
   reading; the jaws stay closed (``release`` opens them; a ``retry`` around a grasp has
   ``release`` in its recovery).

Stale jaw measurements (older than the arm's kinematic freshness limit) fail the skill: a hold
cannot be verified from a frozen stream. The grasp reads no Scene: whether the tissue is held
is decided by the jaw alone, so a stale Scene does not stop it (the tree's guards decide
whether it may run at all).

``irreversible`` is False: a grasp is undone by opening the jaws.

Each verdict is counted on the blackboard key :data:`GRASP_MISSES_KEY` (``grasp_misses``): the
number of "nothing held" verdicts in a row, 0 after a hold. ``approach``'s ``deeper_per_miss``
reads it, so a retried bite goes deeper, as a surgeon's does after closing on nothing (builtin
twin seed 160: nine bites, every one closed 2.6 mm above the sac, 0.1 mm outside the jaws'
reach, each retry at the same depth; docs/skills.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.blackboard import Blackboard
from executive.skill import Skill
from executive.tree.units import Angle, Duration
from skills.jaw import holds_tissue, jaw_age_problem, read_jaw


class GraspParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    open_angle: Angle = Field(default=math.radians(60.0), description="jaw opening first")
    close_angle: Angle = Field(default=0.0, description="jaw command that closes on tissue")
    settle: Duration = Field(default=0.5, ge=0, le=5.0,
                             description="time for the jaws to stop after closing")
    angle_tolerance: Angle = Field(default=math.radians(3.0), gt=0)
    min_hold_gap: Angle = Field(default=math.radians(10.0), gt=0,
                                description="stopped this far short of close_angle: held")
    min_effort: float = Field(default=0.1, gt=0, description="N·m of squeeze that shows a hold")

    @model_validator(mode="after")
    def _opens_wider_than_it_closes(self) -> GraspParams:
        if self.open_angle <= self.close_angle + self.min_hold_gap:
            raise ValueError(
                f"open_angle ({math.degrees(self.open_angle):.0f}°) must exceed close_angle + "
                f"min_hold_gap ({math.degrees(self.close_angle + self.min_hold_gap):.0f}°)"
            )
        return self


#: Blackboard key: per arm, the "nothing held" verdicts in a row (0 after a hold), written by
#: every grasp.
GRASP_MISSES_KEY = "grasp_misses"


class Grasp(Skill[GraspParams]):
    """Open, close and verify the hold through the jaw's angle and effort."""

    Params = GraspParams
    motion = True
    reads: ClassVar[tuple[str, ...]] = (GRASP_MISSES_KEY,)
    writes: ClassVar[tuple[str, ...]] = (GRASP_MISSES_KEY,)
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm2"}

    def on_start(self) -> None:
        self._phase = "open"
        self._closed_at = 0.0
        self.arm(self.params.arm).jaw_servo(self.params.open_angle)

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        reading = read_jaw(arm)
        stale = jaw_age_problem(reading, self.now(), arm.limits.max_kinematic_age)
        if stale is not None:
            return self.fail(f"cannot verify the grasp: {stale}")
        if self._phase == "open":
            if reading.angle < self.params.open_angle - self.params.angle_tolerance:
                arm.jaw_servo(self.params.open_angle)
                return Status.RUNNING
            arm.jaw_servo(self.params.close_angle)
            self._phase = "close"
            self._closed_at = self.runtime.active_time()
            return Status.RUNNING
        if self.runtime.active_time() - self._closed_at < self.params.settle:
            arm.jaw_servo(self.params.close_angle)
            return Status.RUNNING
        if holds_tissue(reading, self.params.close_angle, self.params.min_hold_gap,
                        self.params.min_effort):
            self._count_miss(held=True)
            return self.succeed(f"holding tissue: {reading.describe()}")
        self._count_miss(held=False)
        return self.fail(
            f"nothing held: {reading.describe()} (a hold stops ≥ "
            f"{math.degrees(self.params.min_hold_gap):.0f}° short of the "
            f"{math.degrees(self.params.close_angle):.0f}° command or shows ≥ "
            f"{self.params.min_effort:.2f} N·m)"
        )

    def _count_miss(self, *, held: bool) -> None:
        record = dict(self.blackboard.read(GRASP_MISSES_KEY) or {})
        arm = self.params.arm
        record[arm] = 0 if held else int(record.get(arm, 0)) + 1
        self.blackboard.write(GRASP_MISSES_KEY, record)


def grasp_misses(blackboard: Blackboard, arm: str) -> int:
    """``arm``'s "nothing held" verdicts in a row so far (0 where no grasp has written one)."""
    if GRASP_MISSES_KEY not in blackboard.keys:
        return 0  # no grasp in this tree
    value = (blackboard.read(GRASP_MISSES_KEY) or {}).get(arm, 0)
    return value if isinstance(value, int) else 0
