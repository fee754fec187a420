"""Test skills with scripted behaviour, registered for the executive's tests.

``scripted`` does what its parameters say — run for N ticks, then succeed, fail or raise —
commanding a small servo step on its arm every tick, so that tests can see exactly which node
commanded what and when. ``energy_probe`` requests energy every tick.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import ClassVar, Literal

import numpy as np
import pytest
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict

from executive import registry
from executive.devices.interfaces import EnergyMode
from executive.skill import EndReason, Skill


class ScriptedParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str | None = None
    outcome: Literal["success", "failure", "running", "raise"] = "success"
    after: int = 1  # ticks before the outcome
    raise_in: Literal["tick", "start", "end", "safe_stop"] = "tick"


class Scripted(Skill[ScriptedParams]):
    """Commands a 0.1 mm step per tick on ``arm``; ends as scripted."""

    Params = ScriptedParams
    motion = True
    log: ClassVar[list[tuple[str, str]]] = []

    def on_start(self) -> None:
        self.ticks = 0
        Scripted.log.append(("start", self.node_id))
        if self.params.outcome == "raise" and self.params.raise_in == "start":
            raise RuntimeError("boom in start")

    def on_tick(self) -> Status:
        self.ticks += 1
        if self.params.arm is not None:
            arm = self.arm(self.params.arm)
            here = arm.measured_cp()
            arm.servo_cp(here.with_position(here.position + np.array([1e-4, 0.0, 0.0])))
        if self.ticks < self.params.after:
            return Status.RUNNING
        if self.params.outcome == "success":
            return self.succeed("scripted success")
        if self.params.outcome == "failure":
            return self.fail("scripted failure")
        if self.params.outcome == "raise":
            if self.params.raise_in == "tick":
                raise RuntimeError("boom in tick")
            return self.succeed("ends normally; raises later, in its own hook")
        return Status.RUNNING

    def on_safe_stop(self) -> None:
        Scripted.log.append(("safe_stop", self.node_id))
        if self.params.outcome == "raise" and self.params.raise_in == "safe_stop":
            raise RuntimeError("boom in safe stop")

    def on_end(self, reason: EndReason) -> None:
        Scripted.log.append((f"end:{reason.value}", self.node_id))
        if self.params.outcome == "raise" and self.params.raise_in == "end":
            raise RuntimeError("boom in end")


class EnergyProbeParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: EnergyMode = EnergyMode.CUT


class EnergyProbe(Skill[EnergyProbeParams]):
    """Requests energy every tick and records the grants; runs until stopped."""

    Params = EnergyProbeParams
    requests_energy = True
    grants: ClassVar[list[bool]] = []

    def on_tick(self) -> Status:
        EnergyProbe.grants.append(bool(self.request_energy(self.params.mode)))
        return Status.RUNNING


@pytest.fixture(autouse=True)
def test_skills() -> Iterator[None]:
    Scripted.log.clear()
    EnergyProbe.grants.clear()
    with registry.skills.temporarily("scripted", Scripted), registry.skills.temporarily(
        "energy_probe", EnergyProbe
    ):
        yield

