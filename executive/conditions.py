"""Conditions: pure predicates over the runtime, re-checked by guards on every tick.

A condition has a typed ``Params`` model and one method, :meth:`Condition.check`, which returns
a :class:`ConditionResult` carrying the values it looked at, so that a guard trip in the audit
log says *why* ("scene age 0.41 s > 0.30 s"), not just *that* it tripped. Conditions never
command anything.

The built-in conditions here cover readiness and freshness (DESIGN §8.1–8.2); the full set of
safety guards is built on the same base.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from executive.runtime import Runtime
from executive.tree.units import Duration

P = TypeVar("P", bound=BaseModel)


@dataclass(frozen=True)
class ConditionResult:
    ok: bool
    reason: str = ""
    values: dict[str, Any] = field(default_factory=dict)


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NoParams(_Params):
    pass


class Condition(ABC, Generic[P]):
    """Base of every condition."""

    Params: ClassVar[type[BaseModel]] = NoParams

    def __init__(self, params: P | None = None) -> None:
        self.params: P = params if params is not None else self.Params()  # type: ignore[assignment]

    @property
    def name(self) -> str:
        return type(self).__name__

    @abstractmethod
    def check(self, runtime: Runtime) -> ConditionResult:
        """Evaluate now; never command anything, never block."""


class ArmReadyParams(_Params):
    arm: str
    max_kinematic_age: Duration = Field(default=0.1, gt=0)


class ArmReady(Condition[ArmReadyParams]):
    """Enabled, homed, no fault, the expected tool, kinematics fresh (DESIGN §8.1–8.2)."""

    Params = ArmReadyParams

    def check(self, runtime: Runtime) -> ConditionResult:
        driver = runtime.arms.get(self.params.arm)
        if driver is None:
            return ConditionResult(False, f"arm {self.params.arm!r} is not configured")
        ready, why = driver.readiness()
        if not ready:
            return ConditionResult(False, why, {"arm": self.params.arm})
        age = driver.kinematic_age(runtime.clock.now())
        if age > self.params.max_kinematic_age:
            return ConditionResult(
                False,
                f"{self.params.arm} kinematics {age:.3f} s old > {self.params.max_kinematic_age} s",
                {"arm": self.params.arm, "age_s": age},
            )
        return ConditionResult(True, values={"arm": self.params.arm, "age_s": age})


class SceneFreshParams(_Params):
    max_age: Duration = Field(default=0.3, gt=0)
    min_boundary_points: int = Field(default=5, ge=0)


class SceneFresh(Condition[SceneFreshParams]):
    """A Scene exists, is at most ``max_age`` old and has enough boundary points (§8.2)."""

    Params = SceneFreshParams

    def check(self, runtime: Runtime) -> ConditionResult:
        scene = runtime.scene
        if scene is None:
            return ConditionResult(False, "no scene yet")
        age = scene.age(runtime.clock.now())
        # Only measured points count: a NaN point is a point perception could not measure.
        points = int(np.isfinite(scene.boundary_points).all(axis=1).sum())
        values = {"age_s": age, "boundary_points": points}
        if not math.isfinite(age) or age > self.params.max_age:
            return ConditionResult(False, f"scene {age:.3f} s old > {self.params.max_age} s",
                                   values)
        if points < self.params.min_boundary_points:
            return ConditionResult(
                False,
                f"{points} measured boundary points < {self.params.min_boundary_points}",
                values,
            )
        return ConditionResult(True, values=values)


class BlackboardTrueParams(_Params):
    key: str


class BlackboardTrue(Condition[BlackboardTrueParams]):
    """The blackboard value at ``key`` is truthy."""

    Params = BlackboardTrueParams

    def check(self, runtime: Runtime) -> ConditionResult:
        value = runtime.blackboard.read(self.params.key)
        return ConditionResult(bool(value), f"{self.params.key} is {value!r}",
                               {"key": self.params.key, "value": repr(value)})


class KinematicsFreshParams(_Params):
    arm: str
    max_age: Duration = Field(default=0.1, gt=0)


class KinematicsFresh(Condition[KinematicsFreshParams]):
    """The arm's measured pose is at most ``max_age`` old (§8.2)."""

    Params = KinematicsFreshParams

    def check(self, runtime: Runtime) -> ConditionResult:
        driver = runtime.arms.get(self.params.arm)
        if driver is None:
            return ConditionResult(False, f"arm {self.params.arm!r} is not configured")
        age = driver.kinematic_age(runtime.clock.now())
        ok = age <= self.params.max_age
        return ConditionResult(ok, "" if ok else f"kinematics {age:.3f} s old",
                               {"arm": self.params.arm, "age_s": age})
