"""``retract``: move the tool ``distance`` along one of its own axes, then stop.

A relative motion, commanded in kinematics alone: the kinematic bias is (nearly) constant over
a few millimetres, so a relative goal needs no visual correction — and a retraction must work
exactly when perception does not (it is the recovery after a failed grasp or a lost track).
The direction is the tool axis ``along`` at the start (default ``-z``, back up the shaft;
``+x`` lifts an FBF aligned by ``align(role: grasp)`` off the surface). Orientation is kept.
SUCCESS when the measured tip is within ``tolerance`` of the goal; a goal outside the
workspace fails at the start (``TargetRefused``) with nothing moved.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Length, Speed
from skills.frames import ToolAxis, tool_axis


class RetractParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    distance: Length = Field(default=0.01, gt=0, le=0.05)
    along: ToolAxis = Field(default="-z", description="tool axis to move along")
    speed: Speed = Field(default=0.01, gt=0, le=0.02)
    tolerance: Length = Field(default=0.0005, gt=0)


class Retract(Skill[RetractParams]):
    """Back the tool off along a tool axis by ``distance``."""

    Params = RetractParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm1", "distance": 0.005}

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        start = arm.measured_cp()
        direction = tool_axis(start.rotation, self.params.along)
        self._goal = Pose(start.position + direction * self.params.distance, start.rotation)
        arm.driver.check_target(self._goal)

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        here = arm.measured_cp()
        error = float(np.linalg.norm(here.position - self._goal.position))
        if error <= self.params.tolerance:
            return self.succeed(
                f"retracted {self.params.distance * 1e3:.1f} mm along {self.params.along}"
            )
        arm.servo_cp(self._goal, max_speed=self.params.speed)
        return Status.RUNNING
