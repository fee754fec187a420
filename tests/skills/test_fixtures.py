"""The test kit's pytest plugin: fixtures available with no import (entry point pytest11)."""

from __future__ import annotations

from typing import Any

import pytest
from py_trees.common import Status

from executive.clock import ManualClock
from executive.devices.interfaces import EnergyMode
from executive.skill import Skill
from executive.supervisor import RunState
from executive.testing import FakeArm, FakeEnergyUnit, ScriptedPerception
from skills.utility import WaitParams

TREE = """
name: t
version: 1
root: {skill: countdown, name: under_test, params: {duration: 0.3 s}}
"""


class Countdown(Skill[WaitParams]):
    Params = WaitParams

    def on_start(self) -> None:
        self.until = self.now() + self.params.duration

    def on_tick(self) -> Status:
        return self.succeed("done") if self.now() >= self.until else Status.RUNNING


def test_the_plugin_is_registered(pytestconfig: pytest.Config) -> None:
    assert pytestconfig.pluginmanager.has_plugin("surgex")


def test_rig_factory_registers_extra_skills_for_that_rig_only(rig_factory: Any) -> None:
    rig = rig_factory(TREE, skills={"countdown": Countdown}).start()
    rig.tick_until(lambda r: r.state.terminal)
    assert rig.state is RunState.SUCCEEDED
    from executive import registry

    assert "countdown" not in registry.skills.names()


def test_device_fixtures_share_the_manual_clock(
    manual_clock: ManualClock, fake_arm: FakeArm, fake_energy: FakeEnergyUnit,
    scripted_perception: ScriptedPerception,
) -> None:
    fake_arm.jaw.servo_jp(0.5)
    manual_clock.advance(0.25)
    assert fake_arm.jaw.measured_jp().stamp == pytest.approx(0.25)
    assert fake_arm.tool == "fbf"
    fake_energy.on(EnergyMode.CUT)
    manual_clock.advance(0.3)
    assert not fake_energy.is_on  # the 200 ms firmware watchdog
    scene = scripted_perception.latest()
    assert scene is not None
    assert scene.age(manual_clock.now()) == pytest.approx(0.02)
