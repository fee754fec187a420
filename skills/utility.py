"""Small utility skills: hold, wait, confirm, move_to.

They are deliberately tiny: bigger behaviour is composed in YAML from skills like these.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.geometry import Pose
from executive.skill import Skill
from executive.tree.units import Duration, Length, Speed


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class HoldParams(_Params):
    arm: str
    duration: Duration | None = Field(default=None, gt=0, description="None: hold until stopped")


class Hold(Skill[HoldParams]):
    """Hold an arm where it is, for ``duration`` or until the parent stops it."""

    Params = HoldParams
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm1", "duration": 0.5}

    def on_start(self) -> None:
        self.arm(self.params.arm).hold()
        self._until = (
            None if self.params.duration is None
            else self.runtime.active_time() + self.params.duration
        )

    def on_tick(self) -> Status:
        if self._until is not None and self.runtime.active_time() >= self._until:
            return self.succeed("held")
        return Status.RUNNING


class WaitParams(_Params):
    duration: Duration = Field(gt=0)


class Wait(Skill[WaitParams]):
    """Succeed after ``duration`` of active (unpaused) run time; commands nothing."""

    Params = WaitParams
    example_params: ClassVar[Mapping[str, Any] | None] = {"duration": 0.5}

    def on_start(self) -> None:
        self._until = self.runtime.active_time() + self.params.duration

    def on_tick(self) -> Status:
        return self.succeed() if self.runtime.active_time() >= self._until else Status.RUNNING


class ConfirmParams(_Params):
    message: str = Field(min_length=1)


class Confirm(Skill[ConfirmParams]):
    """A supervised checkpoint: waits for the operator's confirm unless autonomy is ``full``."""

    Params = ConfirmParams
    example_params: ClassVar[Mapping[str, Any] | None] = {"message": "Proceed?"}

    def __init__(self, name: str, params: ConfirmParams | None = None, **kwargs: Any) -> None:
        super().__init__(name, params, **kwargs)
        # The checkpoint is the node's whole purpose, so it is always marked for confirmation.
        self.confirm_message = self.confirm_message or self.params.message

    def on_tick(self) -> Status:
        return self.succeed("confirmed")


class MoveToParams(_Params):
    arm: str
    target: tuple[Length, Length, Length] = Field(
        description="tool-tip target in the camera frame (x right, y down, z forward)"
    )
    speed: Speed = Field(default=0.01, gt=0)
    tolerance: Length = Field(default=0.0005, gt=0)


class MoveTo(Skill[MoveToParams]):
    """Servo the tool tip to a camera-frame point at ``speed``, keeping its orientation.

    Raw kinematics only: the visual-correcting ``approach`` skill is the one for tissue work.
    """

    Params = MoveToParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {
        "arm": "psm1",
        "target": (0.012, 0.0, 0.095),
    }

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        current = arm.measured_cp()
        target = np.asarray(self.params.target, dtype=np.float64)
        if float(np.linalg.norm(current.position - target)) <= self.params.tolerance:
            return self.succeed("reached")
        arm.servo_cp(Pose(target, current.rotation), max_speed=self.params.speed)
        return Status.RUNNING

    def describe(self) -> Mapping[str, Any]:
        return {"target_mm": [round(v * 1e3, 2) for v in self.params.target]}
