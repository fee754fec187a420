"""``align``: orient an instrument to the gallbladder's local surface frame, position held.

Paper, Section III-C/D: before grasping, the FBF is aligned *parallel* to the surface between
the skeleton and the boundary (its frame from the local PCA frame); before dissecting, the PCH
is aligned *orthogonal* to it, which keeps the hook off the liver. ``role`` picks the default
mapping of surface axes to tool axes (:data:`skills.frames.GRASP_MAPPING`,
:data:`skills.frames.DISSECT_MAPPING`); ``tool_x``/``tool_y``/``tool_z`` override it, all
three or none, and must form a right-handed frame.

Each tick the target orientation is recomputed from the tick's Scene (the tissue moves) and
the tool turns toward it by at most ``max_rate`` × the time since the last command (the
driver's own per-command cap applies as well); the tool-tip position stays where it was when
the skill started. SUCCESS once the measured orientation is within ``tolerance`` of the
target. FAILURE without a Scene, with a stale one, or without a (finite) surface frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Angle, AngularSpeed, Duration
from skills.frames import (
    DISSECT_MAPPING,
    GRASP_MAPPING,
    AxisMapping,
    SurfaceAxis,
    frame_is_finite,
    rotate_towards,
    rotation_angle,
)
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, scene_problem

ROLE_MAPPINGS: Mapping[str, AxisMapping] = {"grasp": GRASP_MAPPING, "dissect": DISSECT_MAPPING}


class AlignParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    role: Literal["grasp", "dissect"] = Field(
        description="grasp: FBF parallel to the surface; dissect: PCH orthogonal to it"
    )
    max_rate: AngularSpeed = Field(default=math.radians(15.0), gt=0,
                                   le=math.radians(90.0), description="rotation rate limit")
    tolerance: Angle = Field(default=math.radians(2.0), gt=0, le=math.radians(20.0))
    tool_x: SurfaceAxis | None = Field(default=None, description="surface axis for tool x")
    tool_y: SurfaceAxis | None = Field(default=None, description="surface axis for tool y")
    tool_z: SurfaceAxis | None = Field(default=None, description="surface axis for tool z")
    max_scene_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)

    @model_validator(mode="after")
    def _all_or_no_axes(self) -> AlignParams:
        given = [a is not None for a in (self.tool_x, self.tool_y, self.tool_z)]
        if any(given) and not all(given):
            raise ValueError("give all of tool_x, tool_y, tool_z or none (the role's default)")
        self.mapping()  # a left-handed or degenerate mapping is an error at load time
        return self

    def mapping(self) -> AxisMapping:
        if self.tool_x is None or self.tool_y is None or self.tool_z is None:
            return ROLE_MAPPINGS[self.role]
        return AxisMapping(x=self.tool_x, y=self.tool_y, z=self.tool_z)


class Align(Skill[AlignParams]):
    """Turn the tool to the surface frame's mapped orientation; the tip does not move."""

    Params = AlignParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm1", "role": "dissect"}

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        self._mapping = self.params.mapping()
        self._hold_position = arm.setpoint_cp_camera().value.position
        self._last_command: float | None = None

    def on_tick(self) -> Status:
        now = self.now()
        scene = self.scene
        problem = scene_problem(scene, now, self.params.max_scene_age)
        if problem is not None or scene is None:
            return self.fail(f"cannot align: {problem}")
        frame = scene.surface_frame
        if frame is None or not frame_is_finite(frame):
            why = "; ".join(scene.errors) or "not computed"
            return self.fail(f"cannot align: no surface frame in the Scene ({why})")
        target = self._mapping.tool_rotation(frame)
        arm = self.arm(self.params.arm)
        error = rotation_angle(arm.measured_cp().rotation, target)
        if error <= self.params.tolerance:
            return self.succeed(
                f"aligned ({self.params.role}: {self._mapping.describe()}) within "
                f"{math.degrees(error):.1f}°"
            )
        dt = (arm.limits.control_period if self._last_command is None
              else max(0.0, now - self._last_command))
        current = arm.setpoint_cp_camera().value.rotation
        step = rotate_towards(current, target, self.params.max_rate * dt)
        arm.servo_cp(Pose(self._hold_position, step))
        self._last_command = now
        return Status.RUNNING
