"""The lifecycle contract (DESIGN §6): each py_trees pitfall, and the guarantee that answers it.

py_trees 2.6 facts these tests pin down:
- an exception in ``update()`` leaves ``tree.tick()`` with no ``terminate()``;
- ``terminate()`` can run more than once, and on nodes that never started;
- a selector ticks a higher-priority branch *before* it stops the running lower one;
- there is no tree-level abort.
"""

from __future__ import annotations

from py_trees.common import Status

from executive.supervisor import CommandSource, RunState
from executive.testing import Rig
from tests.executive.conftest import Scripted


def motion_commands(rig: Rig, owner_part: str = "") -> list[dict[str, object]]:
    return [
        e for e in rig.named("motion.command")
        if e.get("kind") == "servo_cp" and owner_part in str(e.get("owner"))
    ]


def holds(arm: object) -> bool:
    return any(c.kind == "hold" for c in arm.commands)  # type: ignore[attr-defined]


def seq_of(rig: Rig, predicate: object) -> list[int]:
    return [i for i, e in enumerate(rig.events.events) if predicate(e)]  # type: ignore[operator]


PARALLEL_RAISE = """
name: t
version: 1
root:
  guard:
    energy: true
    conditions: [{condition: arm_ready, params: {arm: psm1}}]
    child:
      parallel:
        policy: all
        children:
          - skill: scripted
            name: crasher
            params: {arm: psm1, outcome: raise, after: 3}
          - skill: scripted
            name: bystander
            params: {arm: psm2, outcome: running}
          - skill: energy_probe
"""


def test_an_exception_in_a_skill_is_a_latched_fault_that_makes_everything_safe() -> None:
    rig = Rig.from_yaml(PARALLEL_RAISE).start()
    rig.tick(2)
    assert rig.energy.is_on, "precondition: energy flows before the fault"
    rig.tick(1)  # the crasher raises on its third tick

    assert rig.state is RunState.FAULTED
    assert "boom in tick" in rig.supervisor.reason
    assert not rig.energy.is_on
    assert not rig.energy_unit.is_on
    # every skill of the tree was stopped: the crasher as faulted, the others as halted
    ends = {e["node"]: e["reason"] for e in rig.named("node.end")}
    assert ends["energy_guard/parallel/crasher"] == "faulted"
    assert ends["energy_guard/parallel/bystander"] == "halted"
    assert ends["energy_guard/parallel/energy_probe"] == "halted"
    assert all(node.status is not Status.RUNNING for node in rig.runner.root.iterate())
    # both arms received a hold from the safety path
    assert all(holds(arm) for arm in rig.arms.values())


def test_a_fault_is_latched_nothing_moves_on_later_ticks() -> None:
    rig = Rig.from_yaml(PARALLEL_RAISE).start()
    rig.tick(3)
    commands_at_fault = len(motion_commands(rig))
    rig.tick(10)
    assert rig.state is RunState.FAULTED
    assert len(motion_commands(rig)) == commands_at_fault
    assert not rig.energy_unit.is_on


def test_an_exception_in_on_start_is_a_fault_too() -> None:
    rig = Rig.from_yaml("""
name: t
version: 1
root: {skill: scripted, params: {arm: psm1, outcome: raise, raise_in: start}}
""").start()
    rig.tick()
    assert rig.state is RunState.FAULTED
    assert "boom in start" in rig.supervisor.reason


def test_a_failing_safe_stop_escalates_to_a_fault_and_the_devices_are_still_made_safe() -> None:
    rig = Rig.from_yaml("""
name: t
version: 1
root: {skill: scripted, params: {arm: psm1, outcome: raise, raise_in: safe_stop, after: 2}}
""").start()
    rig.tick(3)  # succeeds on tick 2 … then its safe stop raises
    assert rig.state is RunState.FAULTED
    assert "safe stop failed" in rig.supervisor.reason
    assert rig.named("safety.make_safe")
    assert holds(rig.arms["psm1"])


def test_terminate_twice_gives_one_safe_stop_and_one_end() -> None:
    rig = Rig.from_yaml("""
name: t
version: 1
root: {skill: scripted, params: {arm: psm1, outcome: running}}
""").start()
    rig.tick(2)
    node = rig.runner.root
    node.stop(Status.INVALID)
    node.stop(Status.INVALID)
    node.terminate(Status.FAILURE)
    assert len(rig.named("node.safe_stop")) == 1
    assert len(rig.named("node.end")) == 1
    assert [e for e in Scripted.log if e[0] == "safe_stop"] == [("safe_stop", "scripted")]


def test_terminate_on_a_skill_that_never_started_is_harmless() -> None:
    rig = Rig.from_yaml("""
name: t
version: 1
root:
  sequence:
    children:
      - {skill: scripted, name: first, params: {outcome: failure}}
      - {skill: scripted, name: never, params: {arm: psm2}}
""").start()
    rig.tick()
    never = rig.node("sequence/never")
    never.stop(Status.INVALID)
    never.terminate(Status.INVALID)
    assert [e for e in rig.named("node.end") if e["node"] == "sequence/never"] == []
    assert not [c for c in rig.arms["psm2"].commands if c.kind == "servo_cp"]


def test_each_activation_has_one_start_and_one_end_with_a_reason() -> None:
    rig = Rig.from_yaml("""
name: t
version: 1
root:
  repeat:
    count: 3
    child: {skill: scripted, params: {outcome: success, after: 2}}
""").start()
    rig.tick_until(lambda r: r.state.terminal)
    starts = [e["activation"] for e in rig.named("node.start")]
    ends = [(e["activation"], e["reason"]) for e in rig.named("node.end")]
    assert starts == [1, 2, 3]
    assert ends == [(1, "succeeded"), (2, "succeeded"), (3, "succeeded")]


PREEMPTION = """
name: t
version: 1
root:
  selector:
    children:
      - sequence:
          name: urgent
          children:
            - condition: blackboard_true
              params: {key: emergency}
            - skill: scripted
              name: take_over
              params: {arm: psm1, outcome: running}
      - skill: scripted
        name: routine
        params: {arm: psm1, outcome: running}
blackboard:
  emergency: false
"""


def test_preemption_stops_the_old_branch_before_the_new_one_commands() -> None:
    rig = Rig.from_yaml(PREEMPTION).start()
    rig.tick(3)
    assert motion_commands(rig, "routine"), "precondition: the routine branch is moving psm1"
    rig.runtime.blackboard.write("emergency", True, "test")
    rig.tick()

    old_stopped = seq_of(rig, lambda e: e["event"] == "node.safe_stop"
                         and e["node"].endswith("routine"))
    new_commands = seq_of(rig, lambda e: e["event"] == "motion.command"
                          and "take_over" in str(e.get("owner")))
    assert old_stopped
    assert new_commands
    assert old_stopped[0] < new_commands[0]
    assert rig.named("node.preempt")[0]["branch"] == "routine"
    ends = {e["node"]: e["reason"] for e in rig.named("node.end")}
    assert ends["selector/routine"] == "preempted"


def test_a_running_branch_commanding_itself_is_not_preempted() -> None:
    rig = Rig.from_yaml(PREEMPTION).start()
    rig.tick(5)
    assert rig.named("node.preempt") == []
    assert rig.named("node.end") == []


def test_abort_reaches_the_devices_at_once_and_halts_every_running_skill() -> None:
    rig = Rig.from_yaml(PARALLEL_RAISE.replace("outcome: raise, after: 3", "outcome: running"))
    rig.start().tick(3)
    assert rig.energy_unit.is_on

    rig.supervisor.abort(CommandSource.CONSOLE)
    # before any further tick: energy off, arms held
    assert not rig.energy_unit.is_on
    assert all(holds(arm) for arm in rig.arms.values())

    commands = len(motion_commands(rig))
    rig.tick(5)
    assert rig.state is RunState.ABORTED
    assert len(motion_commands(rig)) == commands
    assert {e["reason"] for e in rig.named("node.end")} == {"halted"}
    assert len(rig.named("node.end")) == 3


def test_pause_holds_and_withdraws_energy_and_does_not_count_towards_timeouts() -> None:
    rig = Rig.from_yaml("""
name: t
version: 1
root:
  guard:
    energy: true
    conditions: [{condition: arm_ready, params: {arm: psm1}}]
    child:
      timeout:
        duration: 2 s
        child:
          parallel:
            policy: all
            children:
              - {skill: scripted, params: {arm: psm1, outcome: running}}
              - {skill: energy_probe}
""").start()
    rig.tick(5)
    assert rig.energy_unit.is_on
    rig.supervisor.pause(CommandSource.PEDAL)
    assert not rig.energy_unit.is_on
    commands = len(motion_commands(rig))
    rig.tick(50)  # 5 s paused: longer than the timeout
    assert rig.state is RunState.PAUSED
    assert len(motion_commands(rig)) == commands
    assert not rig.energy_unit.is_on
    rig.supervisor.resume(CommandSource.PEDAL)
    rig.tick(5)
    assert rig.state is RunState.RUNNING, "the pause did not count towards the 2 s timeout"
    assert rig.energy_unit.is_on
    rig.tick_until(lambda r: r.state.terminal, max_ticks=20)
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")


def test_an_abort_arriving_in_the_middle_of_a_tick_stops_the_commands_still_to_come() -> None:
    """The operator's thread can abort while a tick runs: the command gate refuses the rest."""
    rig = Rig.from_yaml("""
name: t
version: 1
root: {skill: scripted, params: {arm: psm1, outcome: running}}
""").start()
    rig.tick(2)
    skill = rig.runner.root
    original = skill.on_tick

    def abort_then_tick() -> Status:
        rig.supervisor.abort(CommandSource.CONSOLE)  # as if from the console thread, now
        return original()

    skill.on_tick = abort_then_tick  # type: ignore[method-assign]
    before = len(motion_commands(rig))
    rig.tick()
    assert rig.state is RunState.ABORTED
    assert len(motion_commands(rig)) == before
    assert [c for c in rig.arms["psm1"].commands if c.kind == "servo_cp"][-1].t < rig.clock.now()
    assert rig.named("node.end")[-1]["reason"] == "halted", "the operator's abort, not a failure"


def test_a_pause_arriving_in_the_middle_of_a_tick_does_not_fail_the_skill() -> None:
    """The console thread pauses between the skill's start of tick and its command: the gate
    refuses the command, and the skill stays active and goes on after resume (CI saw the
    stdin-scripted run fail 'command … refused: run is paused' before this)."""
    rig = Rig.from_yaml("""
name: t
version: 1
root: {skill: scripted, params: {arm: psm1, outcome: success, after: 6}}
""").start()
    rig.tick(2)
    skill = rig.runner.root
    original = skill.on_tick
    paused_once = []

    def pause_then_tick() -> Status:
        if not paused_once:
            paused_once.append(True)
            rig.supervisor.pause(CommandSource.CONSOLE)  # as if from the console thread, now
        return original()

    skill.on_tick = pause_then_tick  # type: ignore[method-assign]
    before = len(motion_commands(rig))
    rig.tick()
    assert rig.state is RunState.PAUSED
    assert len(motion_commands(rig)) == before, "the refused command was not sent"
    assert not rig.named("node.end"), "the skill is still active, not failed"
    assert rig.named("skill.command_inhibited")
    rig.supervisor.resume(CommandSource.CONSOLE)
    rig.tick_until(lambda r: r.state.terminal, max_ticks=20)
    assert rig.state is RunState.SUCCEEDED
    assert [e["reason"] for e in rig.named("node.end")] == ["succeeded"]
    assert len(rig.named("node.start")) == 1
