"""Pytest fixtures of the test kit, installed as a pytest plugin (entry point ``pytest11``).

Once ``surgical-executive`` is installed, every pytest session has them, with nothing to
import::

    def test_nudge(rig_factory):
        rig = rig_factory(TREE, skills={"nudge": Nudge}).start()
        rig.tick_until(lambda r: r.state.terminal)
        assert rig.state is RunState.SUCCEEDED

    def test_jaw(fake_arm, manual_clock):
        fake_arm.jaw.servo_jp(0.5)
        manual_clock.advance(0.1)
        assert fake_arm.jaw.measured_jp().value == 0.5

Fixtures:

``manual_clock``
    a :class:`~executive.clock.ManualClock` at t = 0; the other fixtures share it.
``fake_arm``
    a :class:`~executive.testing.FakeArm` (``PSM2`` with an FBF and its jaw) on that clock.
``fake_energy``
    a :class:`~executive.testing.FakeEnergyUnit` with the firmware's 200 ms watchdog.
``scripted_perception``
    a :class:`~executive.testing.ScriptedPerception` serving a fresh straight-boundary
    :func:`~executive.testing.make_scene` (20 ms old) at every clock time; ``push``,
    ``go_stale``, ``serve_empty`` … inject bad Scenes.
``rig_factory``
    ``rig_factory(tree_yaml, *, skills=None, conditions=None, **rig_options) -> Rig``: a
    whole executive on fakes (:class:`~executive.testing.Rig`). ``skills`` / ``conditions``
    map names to classes registered for that rig only (beside everything installed). Every rig
    made is halted and made safe at teardown, so a failing test never leaves energy on.

The module imports the kit lazily, inside the fixtures: a pytest session that uses none of
them does not pay for importing the executive.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from executive.clock import ManualClock
    from executive.testing.fakes import FakeArm, FakeEnergyUnit
    from executive.testing.harness import Rig
    from executive.testing.scenes import ScriptedPerception

RigFactory = Callable[..., "Rig"]


@pytest.fixture
def manual_clock() -> ManualClock:
    from executive.clock import ManualClock

    return ManualClock()


@pytest.fixture
def fake_arm(manual_clock: ManualClock) -> FakeArm:
    from executive.testing.fakes import FakeArm, FakeJaw

    return FakeArm(manual_clock, "PSM2", "fbf", jaw=FakeJaw(manual_clock))


@pytest.fixture
def fake_energy(manual_clock: ManualClock) -> FakeEnergyUnit:
    from executive.testing.fakes import FakeEnergyUnit

    return FakeEnergyUnit(manual_clock, watchdog=0.2)


@pytest.fixture
def scripted_perception(manual_clock: ManualClock) -> ScriptedPerception:
    from executive.testing.scenes import ScriptedPerception, make_scene

    return ScriptedPerception(
        manual_clock, lambda t: make_scene(max(0.0, t - 0.02), latency=0.02)
    )


def _registry_with(kind: str, group: str, extra: Mapping[str, Any] | None) -> Any:
    """The global registry, or a private one that adds ``extra`` to what is installed."""
    from executive import registry

    base = registry.skills if kind == "skill" else registry.conditions
    if not extra:
        return base
    private: Any = registry.Registry(kind, group)
    for name, target in extra.items():
        private.register(name, target, origin="test")
    return private


@pytest.fixture
def rig_factory() -> Iterator[RigFactory]:
    from executive.testing.harness import Rig

    made: list[Rig] = []

    def make(
        tree: str,
        *,
        skills: Mapping[str, Any] | None = None,
        conditions: Mapping[str, Any] | None = None,
        **options: Any,
    ) -> Rig:
        rig = Rig.from_yaml(
            tree,
            skills=_registry_with("skill", "surgex.skills", skills),
            conditions=_registry_with("condition", "surgex.conditions", conditions),
            **options,
        )
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.runner.halt("test teardown")
        rig.runtime.make_safe("test teardown")
