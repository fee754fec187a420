"""The tick loop: rate, deadlines, SIGINT, and faults from outside any skill."""

from __future__ import annotations

import itertools
import os
import signal

import pytest

from executive.conditions import ConditionResult
from executive.runner import Runner
from executive.supervisor import RunState
from executive.testing import Rig

RUNNING = """
name: t
version: 1
root: {skill: scripted, params: {arm: psm1, outcome: running}}
"""


def test_ticks_come_at_the_configured_rate_on_the_run_clock() -> None:
    rig = Rig.from_yaml(RUNNING, rate_hz=20.0)
    stamps: list[float] = []
    rig.runner.on_tick = lambda runner: stamps.append(rig.clock.now())
    rig.runner.run(max_duration=1.0)
    # the last tick is the halt under the abort, at the same instant as the one before it
    gaps = {round(b - a, 9) for a, b in itertools.pairwise(stamps[:-1])}
    assert gaps == {0.05}
    assert rig.state is RunState.ABORTED  # max_duration takes the abort path
    assert "max duration" in rig.supervisor.reason


def test_a_tick_that_overruns_its_deadline_is_logged() -> None:
    rig = Rig.from_yaml(RUNNING, rate_hz=10.0)

    def slow_tick(runner: Runner) -> None:
        if runner.stats.ticks == 3:
            rig.clock.advance(0.35)  # this tick took 350 ms of the run clock

    rig.runner.on_tick = slow_tick
    rig.runner.run(max_duration=1.0)
    (overrun,) = rig.named("tick.overrun")
    assert overrun["late_s"] == pytest.approx(0.25, abs=1e-6)
    assert rig.runner.stats.overruns == 1


def test_sigint_takes_the_abort_path() -> None:
    rig = Rig.from_yaml(RUNNING)
    # What the process had before (SIG_IGN when launched in the background by a shell without
    # job control, the default handler otherwise): the runner puts back whatever it found.
    before = signal.getsignal(signal.SIGINT)

    def interrupt(runner: Runner) -> None:
        if runner.stats.ticks == 5:
            os.kill(os.getpid(), signal.SIGINT)

    rig.runner.on_tick = interrupt
    final = rig.runner.run(max_duration=30.0)
    assert final is RunState.ABORTED
    (abort,) = [e for e in rig.named("operator.command") if e["command"] == "abort"]
    assert abort["source"] == "signal"
    assert signal.getsignal(signal.SIGINT) is before


def test_a_monitor_trip_is_a_latched_fault_before_the_tree_ticks() -> None:
    calls: list[int] = []

    def tip_consistency(runtime: object) -> ConditionResult:
        calls.append(1)
        ok = len(calls) < 4
        return ConditionResult(ok, "" if ok else "tracked tip 9.1 mm from kinematic tip",
                               {"disagreement_mm": 9.1})

    rig = Rig.from_yaml(RUNNING, monitors=[("vision_kinematics", tip_consistency)])
    rig.start().tick(5)
    assert rig.state is RunState.FAULTED
    (trip,) = rig.named("monitor.trip")
    assert trip["monitor"] == "vision_kinematics"
    assert trip["values"]["disagreement_mm"] == 9.1
    servo_times = [c.t for c in rig.arms["psm1"].commands if c.kind == "servo_cp"]
    assert max(servo_times) < 0.3 + 1e-9  # the tree did not tick once the monitor tripped


def test_an_exception_outside_any_skill_is_a_fault_not_a_crash() -> None:
    rig = Rig.from_yaml(RUNNING)
    rig.start().tick(2)

    def broken() -> None:
        raise RuntimeError("perception service died")

    rig.perception.latest = broken  # type: ignore[method-assign,assignment]
    rig.tick()
    assert rig.state is RunState.FAULTED
    assert "perception service died" in rig.supervisor.reason
    assert not rig.energy_unit.is_on


def test_the_run_end_reason_names_the_node_that_failed_the_tree_not_a_recovered_failure() -> None:
    # A node keeps its last status after its parent moves on: the failure under force_success
    # is deeper than the one that failed the tree, and used to be named as the cause (make
    # run's seed 30 ended on an exhausted repeat; the record named a forgiven re-tension).
    rig = Rig.from_yaml("""
name: t
version: 1
root:
  sequence:
    name: task
    children:
      - force_success:
          child:
            sequence:
              name: deep
              children:
                - {skill: scripted, name: forgiven, params: {arm: psm1, outcome: failure}}
      - {skill: scripted, name: the_cause, params: {arm: psm1, outcome: failure}}
""")
    rig.start().tick_until(lambda r: r.state.terminal, max_ticks=50)
    assert rig.state is RunState.FAILED
    assert rig.supervisor.reason.startswith("task/the_cause: scripted failure")
    assert "forgiven" not in rig.supervisor.reason


def test_a_unit_error_met_by_a_pause_faults_the_run_at_the_next_tick() -> None:
    # Found by the fault campaign (seed 2026, run 499): a one-call ESU link glitch met the
    # pause's off, the off was retried and held, and the run resumed and succeeded on a link
    # that had failed. The pause still makes safe at once; the next tick makes it a FAULT.
    from tests.console.conftest import energised_rig

    rig = energised_rig()
    rig.energy_unit.raise_on_next_call()
    rig.supervisor.pause()
    assert rig.state is RunState.PAUSED
    assert not rig.energy_unit.is_on
    rig.tick()
    assert rig.state is RunState.FAULTED
    assert "failed while being switched off (pause)" in rig.supervisor.reason
    (fault,) = rig.named("safety.fault")
    assert "EnergyUnitFault" in fault["reason"]
