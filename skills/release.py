"""``release``: open the jaws until they measure open and no squeeze effort remains.

The recovery after a failed grasp, and the way to let go. Reads only the jaw (a release must
work when perception does not), fails on stale jaw measurements; the tree's timeout bounds a
jaw that never opens.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.skill import Skill
from executive.tree.units import Angle
from skills.jaw import jaw_age_problem, read_jaw


class ReleaseParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    open_angle: Angle = Field(default=math.radians(60.0))
    angle_tolerance: Angle = Field(default=math.radians(3.0), gt=0)
    max_effort: float = Field(default=0.05, gt=0, description="N·m; above it, still squeezing")


class Release(Skill[ReleaseParams]):
    """Open the jaws to ``open_angle``; SUCCESS once they measure open and effort-free."""

    Params = ReleaseParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm2"}

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        reading = read_jaw(arm)
        stale = jaw_age_problem(reading, self.now(), arm.limits.max_kinematic_age)
        if stale is not None:
            return self.fail(f"cannot verify the release: {stale}")
        if (reading.angle >= self.params.open_angle - self.params.angle_tolerance
                and reading.effort <= self.params.max_effort):
            return self.succeed(f"released: {reading.describe()}")
        arm.jaw_servo(self.params.open_angle)
        return Status.RUNNING
