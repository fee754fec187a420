"""Properties of supervised runs under random operator commands and random skill outcomes.

Whatever the operator does, whenever, and however the skills end:
- energy is never on unless the run is ``running``;
- after an abort, no motion command reaches an arm until a reset;
- every run ends in a terminal state.
"""

from __future__ import annotations

from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from executive.runner import Runner
from executive.supervisor import Autonomy, CommandSource, RunState
from executive.testing import Rig

OUTCOMES = st.sampled_from(["success", "failure", "running", "raise"])
COMMANDS = st.sampled_from(["pause", "resume", "abort", "reset", "confirm", "start"])


def tree(outcomes: list[tuple[str, int]]) -> str:
    cut, energy_gate, other = outcomes
    return f"""
name: prop
version: 1
root:
  sequence:
    children:
      - retry:
          attempts: 2
          child:
            skill: scripted
            name: approach
            params: {{arm: psm2, outcome: {other[0]}, after: {other[1]}}}
      - guard:
          energy: true
          conditions: [{{condition: arm_ready, params: {{arm: psm1}}}}]
          child:
            parallel:
              policy: one
              children:
                - skill: scripted
                  name: cut
                  params: {{arm: psm1, outcome: {cut[0]}, after: {cut[1]}}}
                - skill: energy_probe
                - skill: scripted
                  name: watchdog
                  params: {{outcome: {energy_gate[0]}, after: {energy_gate[1]}}}
"""


def servo_count(rig: Rig) -> int:
    return sum(
        1 for arm in rig.arms.values() for c in arm.commands if c.kind == "servo_cp" and c.accepted
    )


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    outcomes=st.lists(st.tuples(OUTCOMES, st.integers(1, 12)), min_size=3, max_size=3),
    commands=st.lists(st.tuples(st.integers(0, 60), COMMANDS), max_size=12),
    autonomy=st.sampled_from(list(Autonomy)),
)
def test_supervision_invariants_hold_for_any_command_sequence(
    outcomes: list[tuple[str, int]], commands: list[tuple[int, str]], autonomy: Autonomy
) -> None:
    rig = Rig.from_yaml(tree(outcomes), autonomy=autonomy)
    schedule: dict[int, list[str]] = {}
    for tick, command in commands:
        schedule.setdefault(tick, []).append(command)
    violations: list[str] = []
    frozen_at: dict[str, Any] = {}

    def check(where: str) -> None:
        state = rig.supervisor.state
        if rig.energy_unit.is_on and state is not RunState.RUNNING:
            violations.append(f"{where}: energy on while {state.value}")
        if state is RunState.ABORTED:
            frozen_at.setdefault("servo", servo_count(rig))
            if servo_count(rig) != frozen_at["servo"]:
                violations.append(f"{where}: motion command after abort")
        else:
            frozen_at.pop("servo", None)

    def on_tick(runner: Runner) -> None:
        check(f"tick {runner.stats.ticks}")
        for command in schedule.get(runner.stats.ticks, []):
            source = CommandSource.CONSOLE
            getattr(rig.supervisor, command)(source)
            check(f"after {command} at tick {runner.stats.ticks}")

    rig.runner.on_tick = on_tick
    final = rig.runner.run(max_duration=10.0)

    assert violations == []
    assert final.terminal
    assert not rig.energy_unit.is_on
