"""Composites and decorators of the tree language, run on the fake devices."""

from __future__ import annotations

import itertools

import pytest

from executive.energy import EnergyLimits
from executive.supervisor import Autonomy, CommandSource, RunState
from executive.testing import Rig, make_scene, stale_scene
from tests.executive.conftest import EnergyProbe, Scripted


def run(rig: Rig, max_ticks: int = 500) -> RunState:
    rig.start().tick_until(lambda r: r.state.terminal, max_ticks=max_ticks)
    return rig.state


def tree(root: str, blackboard: str = "") -> str:
    return f"name: t\nversion: 1\n{blackboard}\nroot:\n{root}"


# ---------------------------------------------------------------------------- guard


GUARDED = tree("""
  guard:
    name: fresh
    conditions:
      - condition: scene_fresh
        params: {max_age: 300 ms}
    child: {skill: scripted, params: {arm: psm1, outcome: running}}
""")


def test_a_guard_rechecks_its_conditions_every_tick_and_halts_the_child_safely() -> None:
    rig = Rig.from_yaml(GUARDED).start()
    rig.tick(5)
    assert rig.state is RunState.RUNNING
    rig.perception.go_stale()  # the camera stops delivering: the last Scene ages
    rig.tick_until(lambda r: r.state.terminal, max_ticks=10)

    assert rig.state is RunState.FAILED
    (trip,) = rig.named("guard.trip")
    assert trip["node"] == "fresh"
    assert trip["condition"] == "SceneFresh"
    assert trip["values"]["age_s"] > 0.3
    ends = [e["reason"] for e in rig.named("node.end")]
    assert ends == ["preempted"]
    assert ("safe_stop", "fresh/scripted") in Scripted.log


def test_a_guard_that_fails_at_once_never_starts_its_child() -> None:
    rig = Rig.from_yaml(GUARDED, scenes=[stale_scene(make_scene(0.0), age=5.0, now=0.0)])
    assert run(rig) is RunState.FAILED
    assert rig.named("node.start") == []


# -------------------------------------------------------------------------- timeout


def test_a_timeout_fails_and_safely_stops_a_child_that_runs_too_long() -> None:
    rig = Rig.from_yaml(tree("""
  timeout:
    duration: 1 s
    child: {skill: scripted, params: {arm: psm1, outcome: running}}
"""))
    assert run(rig) is RunState.FAILED
    (expired,) = rig.named("timeout.expired")
    assert expired["elapsed_s"] == pytest.approx(1.0, abs=0.11)
    assert [e["reason"] for e in rig.named("node.end")] == ["preempted"]
    assert "timeout" in rig.supervisor.reason


def test_a_timeout_passes_through_a_child_that_finishes_in_time() -> None:
    rig = Rig.from_yaml(tree("""
  timeout:
    duration: 1 s
    child: {skill: scripted, params: {outcome: success, after: 5}}
"""))
    assert run(rig) is RunState.SUCCEEDED


# ---------------------------------------------------------------------------- retry


RETRY = tree("""
  retry:
    attempts: 3
    backoff: 0.5 s
    recovery: {skill: scripted, name: recover, params: {outcome: success}}
    child: {skill: scripted, name: attempt, params: {outcome: failure}}
""")


def test_retry_runs_the_recovery_between_attempts_and_gives_up_after_the_last() -> None:
    rig = Rig.from_yaml(RETRY)
    assert run(rig) is RunState.FAILED
    starts = [e[1] for e in Scripted.log if e[0] == "start"]
    assert starts == ["retry/attempt", "retry/recovery/recover", "retry/attempt",
                      "retry/recovery/recover", "retry/attempt"]
    assert [e["attempt"] for e in rig.named("retry.failed_attempt")] == [1, 2]


def test_retry_backoff_waits_on_the_run_clock() -> None:
    rig = Rig.from_yaml(RETRY)
    run(rig)
    attempt_starts = [e["t"] for e in rig.named("node.start") if e["node"] == "retry/attempt"]
    gaps = [b - a for a, b in itertools.pairwise(attempt_starts)]
    assert all(gap >= 0.5 - 1e-9 for gap in gaps)


def test_a_failed_recovery_ends_the_retry() -> None:
    rig = Rig.from_yaml(RETRY.replace("name: recover, params: {outcome: success}",
                                      "name: recover, params: {outcome: failure}"))
    assert run(rig) is RunState.FAILED
    assert [e[1] for e in Scripted.log if e[0] == "start"] == [
        "retry/attempt", "retry/recovery/recover"]
    assert rig.named("retry.recovery_failed")


def test_retry_succeeds_as_soon_as_an_attempt_does() -> None:
    rig = Rig.from_yaml(tree("""
  retry:
    attempts: 3
    child: {skill: scripted, params: {outcome: success}}
"""))
    assert run(rig) is RunState.SUCCEEDED
    assert rig.named("retry.failed_attempt") == []


def test_a_fault_is_never_retried() -> None:
    rig = Rig.from_yaml(tree("""
  retry:
    attempts: 5
    child: {skill: scripted, params: {outcome: raise}}
"""))
    assert run(rig) is RunState.FAULTED
    assert [e for e in Scripted.log if e[0] == "start"] == [("start", "retry/scripted")]


# --------------------------------------------------------------------------- repeat


def test_repeat_count_runs_the_child_that_many_times_each_a_round() -> None:
    rig = Rig.from_yaml(tree("""
  repeat:
    name: rounds
    count: 3
    child: {skill: scripted, params: {outcome: success, after: 2}}
"""))
    assert run(rig) is RunState.SUCCEEDED
    assert [e["round"] for e in rig.named("round.start")] == [1, 2, 3]
    assert rig.runtime.round == 3


def test_repeat_until_stops_when_the_condition_holds() -> None:
    rig = Rig.from_yaml(tree("""
  repeat:
    until: {condition: blackboard_true, params: {key: separated}}
    child: {skill: scripted, params: {outcome: success, after: 3}}
""", "blackboard:\n  separated: false"))
    rig.start()
    rig.tick_until(lambda r: r.runtime.round == 2)
    rig.runtime.blackboard.write("separated", True, "test")
    rig.tick_until(lambda r: r.state.terminal)
    assert rig.state is RunState.SUCCEEDED
    assert rig.runtime.round == 2
    # What the end rests on is in the audit log: the condition's values when it held.
    (until,) = rig.named("repeat.until")
    assert until["passes"] == 2
    assert until["values"] == {"key": "separated", "value": "True"}  # as the condition says it


def test_a_condition_leaf_logs_what_it_decided_on_when_that_changes() -> None:
    # A leaf picks the branch (a regrasp, a round, a look): the audit log says why, once per
    # change, not on every tick a running selector polls it.
    rig = Rig.from_yaml(tree("""
  selector:
    children:
      - condition: blackboard_true
        name: done_yet
        params: {key: done}
      - {skill: scripted, params: {outcome: running}}
""", "blackboard:\n  done: false"))
    rig.start()
    for _ in range(5):
        rig.tick()
    rig.runtime.blackboard.write("done", True, "test")
    rig.tick_until(lambda r: r.state.terminal)
    results = rig.named("condition.result")
    assert [r["ok"] for r in results] == [False, True]
    assert all(r["node"].endswith("done_yet") for r in results)
    assert results[0]["reason"]
    assert results[1]["values"] == {"key": "done", "value": "True"}


def test_repeat_until_gives_up_after_max_repetitions() -> None:
    rig = Rig.from_yaml(tree("""
  repeat:
    until: {condition: blackboard_true, params: {key: separated}}
    max_repetitions: 4
    child: {skill: scripted, params: {outcome: success}}
""", "blackboard:\n  separated: false"))
    assert run(rig) is RunState.FAILED
    assert rig.named("repeat.exhausted")[0]["passes"] == 4


def test_repeat_fails_when_a_pass_fails() -> None:
    rig = Rig.from_yaml(tree("""
  repeat:
    count: 3
    child: {skill: scripted, params: {outcome: failure}}
"""))
    assert run(rig) is RunState.FAILED
    assert rig.runtime.round == 1


# ------------------------------------------------------------------------- parallel


@pytest.mark.parametrize(
    ("policy", "outcomes", "expected"),
    [
        ("policy: all", ["success", "success", "success"], RunState.SUCCEEDED),
        ("policy: all", ["success", "failure", "running"], RunState.FAILED),
        ("policy: one", ["running", "success", "running"], RunState.SUCCEEDED),
        # A failed part fails the whole: the others must not run on (energy beside a refused
        # motion stayed on until its cap when this was SUCCEEDED-by-the-next-success).
        ("policy: one", ["failure", "success", "running"], RunState.FAILED),
        ("policy: one", ["failure", "failure", "failure"], RunState.FAILED),
        ("policy: n\n    n: 2", ["success", "running", "success"], RunState.SUCCEEDED),
        ("policy: n\n    n: 2", ["failure", "failure", "success"], RunState.FAILED),
    ],
)
def test_parallel_policies(policy: str, outcomes: list[str], expected: RunState) -> None:
    children = "\n".join(
        f"      - {{skill: scripted, name: c{i}, params: {{outcome: {o}, after: {i + 1}}}}}"
        for i, o in enumerate(outcomes)
    )
    rig = Rig.from_yaml(tree(f"  parallel:\n    {policy}\n    children:\n{children}"))
    assert run(rig, max_ticks=50) is expected
    # whatever is still running when the parallel ends is stopped safely
    assert not any(n.status.value == "RUNNING" for n in rig.runner.root.iterate())


# ----------------------------------------------------------------------------- energy


ENERGY = tree("""
  guard:
    energy: true
    conditions: [{condition: arm_ready, params: {arm: psm1}}]
    child:
      parallel:
        policy: one
        children:
          - {skill: scripted, name: cut, params: {arm: psm1, outcome: success, after: 5}}
          - {skill: energy_probe}
""")


def test_energy_is_granted_only_inside_an_energy_guard() -> None:
    rig = Rig.from_yaml(tree("""
  parallel:
    policy: one
    children:
      - {skill: scripted, params: {outcome: success, after: 3}}
      - {skill: energy_probe}
"""))
    run(rig)
    assert EnergyProbe.grants
    assert not any(EnergyProbe.grants)
    assert rig.energy_unit.edges == [] or all(not e.on for e in rig.energy_unit.edges)


def test_energy_flows_while_the_parallel_runs_and_stops_when_it_ends() -> None:
    rig = Rig.from_yaml(ENERGY)
    assert run(rig) is RunState.SUCCEEDED
    assert EnergyProbe.grants[:4] == [True] * 4
    assert not rig.energy_unit.is_on
    (interval,) = rig.energy.stats.intervals
    assert interval.duration == pytest.approx(0.4, abs=0.11)


def test_the_continuous_on_time_cap_holds_whatever_the_skill_asks() -> None:
    rig = Rig.from_yaml(ENERGY.replace("after: 5", "after: 40"),
                        energy_limits=EnergyLimits(max_continuous=0.5, min_off_gap=0.2))
    run(rig)
    assert rig.energy.stats.intervals
    assert max(i.duration for i in rig.energy.stats.intervals) <= 0.5 + 1e-9


def test_supervised_autonomy_asks_before_every_energize_activation() -> None:
    rig = Rig.from_yaml(ENERGY.replace("after: 5", "after: 50"), autonomy=Autonomy.SUPERVISED)
    rig.start().tick(5)
    assert EnergyProbe.grants == []
    assert not rig.energy_unit.is_on
    (pending,) = rig.supervisor.pending_confirmations
    assert pending.node.endswith("energy_probe")
    rig.supervisor.confirm(CommandSource.CONSOLE)
    rig.tick()
    assert EnergyProbe.grants == [True]
    assert rig.supervisor.operator_interventions == 1


def test_a_node_marked_confirm_waits_and_commands_nothing_until_confirmed() -> None:
    rig = Rig.from_yaml(tree("""
  skill: scripted
  confirm: "Move the hook?"
  params: {arm: psm1, outcome: success}
"""), autonomy=Autonomy.SUPERVISED)
    rig.start().tick(10)
    assert rig.state is RunState.RUNNING
    assert not [c for c in rig.arms["psm1"].commands if c.kind == "servo_cp"]
    assert rig.named("confirm.request")[0]["message"] == "Move the hook?"
    rig.supervisor.confirm(CommandSource.CONSOLE)
    rig.tick_until(lambda r: r.state.terminal)
    assert rig.state is RunState.SUCCEEDED


def test_step_autonomy_asks_before_every_skill() -> None:
    rig = Rig.from_yaml(tree("""
  sequence:
    children:
      - {skill: scripted, name: a}
      - {skill: scripted, name: b}
"""), autonomy=Autonomy.STEP)
    rig.start()
    for expected in ("sequence/a", "sequence/b"):
        rig.tick_until(lambda r: bool(r.supervisor.pending_confirmations))
        assert rig.supervisor.pending_confirmations[0].node == expected
        rig.supervisor.confirm(CommandSource.API)
    rig.tick_until(lambda r: r.state.terminal)
    assert rig.state is RunState.SUCCEEDED
