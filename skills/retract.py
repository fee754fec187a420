"""``retract``: move the tool ``distance`` along one of its own axes, then stop.

A relative motion, commanded in kinematics alone: the kinematic bias is (nearly) constant over
a few millimetres, so a relative goal needs no visual correction — and a retraction must work
exactly when perception does not (it is the recovery after a failed grasp or a lost track).
The direction is the tool axis ``along`` at the start (default ``-z``, back up the shaft;
``+x`` lifts an FBF aligned by ``align(role: grasp)`` off the surface). Orientation is kept.
SUCCESS when the measured tip is within ``tolerance`` of the goal; a goal outside the
workspace fails at the start (``TargetRefused``) with nothing moved — unless ``min_distance`` is
set: then the goal is shortened to 0.5 mm short of the furthest point along the axis that the
workspace envelope admits, and the skill fails at the start only when that is under
``min_distance``. "Outside" is the arm handle's check (``ArmHandle.check_target``): the
kinematic goal, and the true tool point there (kinematics + estimated bias), which the
workspace guard reads.
The motion layer never clamps a goal into the envelope; this is the skill choosing a shorter
one, and saying so. Builtin twin seed 134 (tenth session): every attachment cut and seen
separated, the final 10 mm lift of the forceps toward the camera was refused 0.8 mm short of
the envelope's 40 mm near plane, and the run failed after its dissection had succeeded.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.errors import TargetRefused
from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Length, Speed
from skills.frames import ToolAxis, tool_axis

#: how far inside the envelope's face a shortened goal stops
EDGE_MARGIN = 0.0005


class RetractParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    distance: Length = Field(default=0.01, gt=0, le=0.05)
    along: ToolAxis = Field(default="-z", description="tool axis to move along")
    speed: Speed = Field(default=0.01, gt=0, le=0.02)
    tolerance: Length = Field(default=0.0005, gt=0)
    min_distance: Length | None = Field(
        default=None, gt=0,
        description="with it, a goal outside the workspace is shortened to the envelope's "
        "edge along the axis when at least this far (none: such a goal fails at the start)",
    )


class Retract(Skill[RetractParams]):
    """Back the tool off along a tool axis by ``distance``."""

    Params = RetractParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm1", "distance": 0.005}

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        start = arm.measured_cp()
        direction = tool_axis(start.rotation, self.params.along)
        self._distance = self.params.distance
        self._goal = Pose(start.position + direction * self._distance, start.rotation)
        if self.params.min_distance is not None and not self._admitted(self._goal):
            self._distance = self._admitted_distance(start, direction)
            self._goal = Pose(start.position + direction * self._distance, start.rotation)
            if self._distance < self.params.min_distance:
                raise TargetRefused(
                    f"{self.params.arm}: the workspace admits {self._distance * 1e3:.1f} mm "
                    f"along {self.params.along}, under min_distance "
                    f"{self.params.min_distance * 1e3:.1f} mm")
        arm.check_target(self._goal)

    def _admitted(self, goal: Pose) -> bool:
        try:
            self.arm(self.params.arm).check_target(goal)
        except TargetRefused:
            return False
        return True

    def _admitted_distance(self, start: Pose, direction: np.ndarray) -> float:
        """The longest move along ``direction`` up to ``distance`` whose goal the workspace
        admits, by bisection on the driver's own check (the envelope is convex: what it admits
        along a ray from a point inside is one interval); 0 when the start is outside."""
        low, high = 0.0, self.params.distance
        if not self._admitted(start):
            return 0.0
        for _ in range(40):  # 10 mm / 2^40: far below any tolerance
            middle = 0.5 * (low + high)
            if self._admitted(Pose(start.position + direction * middle, start.rotation)):
                low = middle
            else:
                high = middle
        # Stop short of the face: a goal on it leaves the tip's noise and the bias estimate's
        # drift to put the tip read by the workspace guard outside (margin 0).
        return max(0.0, low - EDGE_MARGIN)

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        here = arm.measured_cp()
        error = float(np.linalg.norm(here.position - self._goal.position))
        if error <= self.params.tolerance:
            shortened = ("" if self._distance == self.params.distance else
                         f" (of {self.params.distance * 1e3:.1f} mm: the workspace's edge)")
            return self.succeed(
                f"retracted {self._distance * 1e3:.1f} mm along {self.params.along}{shortened}"
            )
        arm.servo_cp(self._goal, max_speed=self.params.speed)
        return Status.RUNNING
