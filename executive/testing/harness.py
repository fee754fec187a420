"""A whole executive on fake devices, for unit-testing skills and trees without a robot.

:class:`Rig` wires the real runtime, supervisor, runner, energy controller and arm drivers to
the fakes of this package on a :class:`ManualClock`, so the code under test is the code that
runs on the robot::

    rig = Rig.from_yaml('''
    name: t
    version: 1
    root:
      timeout:
        duration: 5 s
        child: {skill: move_to, params: {arm: psm1, target: [10 mm, 0, 95 mm]}}
    ''')
    rig.start()
    rig.tick_until(lambda r: r.state.terminal)
    assert rig.state is RunState.SUCCEEDED

Each :meth:`Rig.tick` runs one tick of the runner and then advances the clock by one period.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from py_trees.behaviour import Behaviour

from executive import registry
from executive.blackboard import Blackboard
from executive.builder import BuiltTree, build_tree
from executive.clock import ManualClock
from executive.energy import EnergyController, EnergyLimits
from executive.events import MemorySink
from executive.geometry import Pose
from executive.motion import ArmDriver, MotionLimits
from executive.registry import Registry
from executive.runner import Monitor, Runner
from executive.runtime import Runtime
from executive.supervisor import Autonomy, CommandSource, RunState, Supervisor
from executive.testing.fakes import FakeArm, FakeEnergyUnit, FakeJaw
from executive.testing.scenes import ScriptedPerception, make_scene
from executive.tree.loader import LoadedTree, load_tree
from executive.visual import DEFAULT_ANCHOR_OFFSETS, VisualCorrection
from perception.scene import Scene

#: Registration used by the rig: each arm's base frame is the camera frame shifted sideways,
#: so that camera↔base conversions are exercised but easy to reason about in a test.
RIG_REGISTRATIONS: Mapping[str, Pose] = {
    "psm1": Pose.from_translation([-0.05, 0.0, 0.0]),
    "psm2": Pose.from_translation([0.05, 0.0, 0.0]),
}
#: Where the tool tips start, in the camera frame.
RIG_START: Mapping[str, tuple[float, float, float]] = {
    "psm1": (0.01, 0.0, 0.095),
    "psm2": (-0.01, 0.0, 0.095),
}


class TickLimitReached(AssertionError):
    """:meth:`Rig.tick_until` ran out of ticks: the condition never came true."""


@dataclass
class Rig:
    clock: ManualClock
    arms: dict[str, FakeArm]
    drivers: dict[str, ArmDriver]
    energy_unit: FakeEnergyUnit
    energy: EnergyController
    perception: ScriptedPerception
    events: MemorySink
    runtime: Runtime
    supervisor: Supervisor
    runner: Runner
    built: BuiltTree

    @classmethod
    def from_yaml(
        cls,
        text: str,
        *,
        skills: Registry[Any] | None = None,
        conditions: Registry[Any] | None = None,
        directory: Path | None = None,
        **options: Any,
    ) -> Rig:
        """Write ``text`` to a tree file, load, validate and build it, and wire it up.

        ``options`` are those of :meth:`from_loaded`.
        """
        if directory is not None:
            loaded = cls._load_text(text, directory, skills, conditions)
        else:
            # The loaded tree keeps its source lines for positioned messages, so the file is
            # not needed once loaded; a kept temporary folder per rig filled /tmp by thousands.
            with tempfile.TemporaryDirectory(prefix="surgex-rig-") as folder:
                loaded = cls._load_text(text, Path(folder), skills, conditions)
        return cls.from_loaded(loaded, skills=skills, conditions=conditions, **options)

    @staticmethod
    def _load_text(text: str, folder: Path, skills: Registry[Any] | None,
                   conditions: Registry[Any] | None) -> LoadedTree:
        path = folder / "tree.yaml"
        path.write_text(text)
        return load_tree(path, skills=skills or registry.skills,
                         conditions=conditions or registry.conditions)

    @classmethod
    def from_loaded(
        cls,
        loaded: LoadedTree,
        *,
        autonomy: Autonomy = Autonomy.FULL,
        auto_confirm: bool = False,
        scenes: Sequence[Scene] | Callable[[float], Scene | None] | None = None,
        energy_limits: EnergyLimits | None = None,
        motion_limits: MotionLimits | None = None,
        rate_hz: float = 10.0,
        monitors: Sequence[tuple[str, Monitor]] = (),
        skills: Registry[Any] | None = None,
        conditions: Registry[Any] | None = None,
        bias: Mapping[str, Pose] | None = None,
        visual_correction: bool = True,
    ) -> Rig:
        """Wire ``loaded`` to fakes; ``bias`` per arm is a kinematic bias in its base frame."""
        clock = ManualClock()
        bias = bias or {}
        events = MemorySink(clock.now)
        arms = {
            "psm1": FakeArm(clock, "PSM1", "pch",
                            pose=RIG_REGISTRATIONS["psm1"] @ Pose.from_translation(
                                RIG_START["psm1"]), bias=bias.get("psm1")),
            "psm2": FakeArm(clock, "PSM2", "fbf", jaw=FakeJaw(clock),
                            pose=RIG_REGISTRATIONS["psm2"] @ Pose.from_translation(
                                RIG_START["psm2"]), bias=bias.get("psm2")),
        }
        unit = FakeEnergyUnit(clock, watchdog=0.2)
        energy = EnergyController(unit, clock, energy_limits or EnergyLimits(), events)
        if scenes is None:
            def fresh(t: float) -> Scene:
                return make_scene(max(0.0, t - 0.02), shape="curved", latency=0.02,
                                  tips={"pch": _camera_tip(arms, "psm1"),
                                        "fbf": _camera_tip(arms, "psm2")})
            perception = ScriptedPerception(clock, fresh)
        else:
            perception = ScriptedPerception(clock, scenes)
        runtime = Runtime(clock=clock, arms={}, energy=energy,
                          blackboard=Blackboard(loaded.blackboard, clock=clock.now),
                          events=events, perception=perception)
        drivers = {
            name: ArmDriver(arm, RIG_REGISTRATIONS[name], clock, motion_limits,
                            gate=runtime.gate, recorder=events, expected_tool=arm.tool)
            for name, arm in arms.items()
        }
        runtime.arms = drivers
        # The fake scenes report each tool's control point as its tracked tip, so the anchor
        # offset is zero for both tools here (the twin's PCH anchor is not its control point).
        runtime.visual = {
            name: VisualCorrection(driver, driver_tool, DEFAULT_ANCHOR_OFFSETS["fbf"],
                                   enabled=visual_correction)
            for (name, driver), driver_tool in zip(drivers.items(), ("pch", "fbf"), strict=True)
        }
        supervisor = Supervisor(runtime.make_safe, runtime.release, autonomy=autonomy,
                                auto_confirm=auto_confirm, events=events)
        built = build_tree(loaded, skills=skills, conditions=conditions)
        runner = Runner(built, runtime, supervisor, rate_hz=rate_hz, monitors=monitors)
        runner.setup()
        return cls(clock, arms, drivers, unit, energy, perception, events, runtime, supervisor,
                   runner, built)

    # ------------------------------------------------------------------------ driving

    @property
    def state(self) -> RunState:
        return self.supervisor.state

    def start(self) -> Rig:
        self.supervisor.start(CommandSource.API)
        return self

    def tick(self, n: int = 1) -> RunState:
        for _ in range(n):
            self.runner.tick_once()
            self.clock.advance(self.runner.period)
        return self.state

    def tick_until(self, predicate: Callable[[Rig], bool], max_ticks: int = 1000) -> int:
        """Tick until ``predicate(rig)``; returns the ticks taken. Raises past ``max_ticks``."""
        for n in range(max_ticks):
            if predicate(self):
                return n
            self.tick()
        if predicate(self):
            return max_ticks
        raise TickLimitReached(f"condition not met within {max_ticks} ticks "
                               f"(state {self.state.value})")

    def node(self, node_id: str) -> Behaviour:
        return self.built.nodes[node_id]

    def named(self, event: str) -> list[dict[str, Any]]:
        return self.events.named(event)


def _camera_tip(arms: Mapping[str, FakeArm], name: str) -> np.ndarray:
    true_base = arms[name].true_cp()
    return RIG_REGISTRATIONS[name].inverse().apply(true_base.position)


def tick_until(rig: Rig, predicate: Callable[[Rig], bool], max_ticks: int = 1000) -> int:
    """Function form of :meth:`Rig.tick_until`."""
    return rig.tick_until(predicate, max_ticks)
