"""The supervisor's state machine, as the operator sees it (DESIGN §7)."""

from __future__ import annotations

import pytest

from executive.events import MemorySink
from executive.supervisor import Autonomy, CommandSource, RunState, Supervisor


class SafetyLog:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def make_safe(self, reason: str) -> None:
        self.calls.append(f"safe:{reason}")

    def release(self, reason: str) -> None:
        self.calls.append(f"release:{reason}")


@pytest.fixture
def safety() -> SafetyLog:
    return SafetyLog()


@pytest.fixture
def sink() -> MemorySink:
    return MemorySink()


@pytest.fixture
def supervisor(safety: SafetyLog, sink: MemorySink) -> Supervisor:
    return Supervisor(safety.make_safe, safety.release, events=sink)


def test_a_run_starts_idle_and_start_makes_it_running(supervisor: Supervisor) -> None:
    assert supervisor.state is RunState.IDLE
    assert supervisor.start().accepted
    assert supervisor.state is RunState.RUNNING
    assert supervisor.motion_allowed


def test_pause_makes_safe_before_returning_and_resume_releases(
    supervisor: Supervisor, safety: SafetyLog
) -> None:
    supervisor.start()
    supervisor.pause(CommandSource.CONSOLE)
    assert supervisor.state is RunState.PAUSED
    assert not supervisor.motion_allowed
    assert safety.calls == ["safe:pause"]
    supervisor.resume(CommandSource.CONSOLE)
    assert supervisor.state is RunState.RUNNING
    assert safety.calls[-1] == "release:resume"


def test_abort_makes_safe_even_when_the_state_does_not_allow_it(
    supervisor: Supervisor, safety: SafetyLog
) -> None:
    supervisor.start()
    supervisor.finish(True)
    safety.calls.clear()
    result = supervisor.abort(CommandSource.PEDAL)
    assert not result.accepted  # succeeded stays succeeded …
    assert supervisor.state is RunState.SUCCEEDED
    assert safety.calls
    assert safety.calls[0].startswith("safe:abort")


def test_abort_latches_until_reset(supervisor: Supervisor) -> None:
    supervisor.start()
    supervisor.abort(CommandSource.CONSOLE)
    assert supervisor.state is RunState.ABORTED
    assert not supervisor.resume().accepted
    assert not supervisor.start().accepted
    assert supervisor.state is RunState.ABORTED
    assert supervisor.reset(CommandSource.CONSOLE).accepted
    assert supervisor.state is RunState.IDLE


def test_fault_latches_and_is_not_left_by_resume(supervisor: Supervisor, safety: SafetyLog) -> None:
    supervisor.start()
    supervisor.fault("arm psm1 in FAULT")
    assert supervisor.state is RunState.FAULTED
    assert any(c.startswith("safe:fault") for c in safety.calls)
    assert not supervisor.resume().accepted
    assert supervisor.reason == "arm psm1 in FAULT"


def test_every_command_is_logged_with_its_source(supervisor: Supervisor, sink: MemorySink) -> None:
    supervisor.start(CommandSource.API)
    supervisor.pause(CommandSource.PEDAL)
    supervisor.resume(CommandSource.TOPIC)
    supervisor.abort(CommandSource.CONSOLE)
    commands = [(e["command"], e["source"], e["accepted"]) for e in sink.named("operator.command")]
    assert commands == [
        ("start", "api", True),
        ("pause", "pedal", True),
        ("resume", "topic", True),
        ("abort", "console", True),
    ]


def test_refused_commands_are_logged_as_refused(supervisor: Supervisor, sink: MemorySink) -> None:
    assert not supervisor.pause(CommandSource.CONSOLE).accepted
    (event,) = sink.named("operator.command")
    assert event["accepted"] is False
    assert "not allowed in idle" in event["detail"]


def test_interventions_count_human_commands_but_not_auto_confirmations(
    safety: SafetyLog,
) -> None:
    supervisor = Supervisor(safety.make_safe, safety.release, auto_confirm=True)
    supervisor.start(CommandSource.API)
    token = supervisor.request_confirmation("tree/energize", "energy?")
    assert token.granted
    assert token.source is CommandSource.AUTO
    assert supervisor.operator_interventions == 0
    supervisor.pause(CommandSource.CONSOLE)
    supervisor.resume(CommandSource.CONSOLE)
    assert supervisor.operator_interventions == 2


def test_confirm_grants_the_oldest_pending_request(supervisor: Supervisor) -> None:
    supervisor.start()
    first = supervisor.request_confirmation("a", "first?")
    second = supervisor.request_confirmation("b", "second?")
    supervisor.confirm(CommandSource.CONSOLE)
    assert first.granted
    assert not second.granted
    supervisor.confirm(CommandSource.CONSOLE, ident=second.ident)
    assert second.granted
    assert not supervisor.confirm(CommandSource.CONSOLE).accepted  # nothing left


def test_confirm_is_refused_while_paused(supervisor: Supervisor) -> None:
    supervisor.start()
    token = supervisor.request_confirmation("a", "go?")
    supervisor.pause()
    assert not supervisor.confirm().accepted
    assert not token.granted


@pytest.mark.parametrize(
    ("autonomy", "marked", "energy", "expected"),
    [
        (Autonomy.FULL, True, True, False),
        (Autonomy.SUPERVISED, False, False, False),
        (Autonomy.SUPERVISED, True, False, True),
        (Autonomy.SUPERVISED, False, True, True),
        (Autonomy.STEP, False, False, True),
    ],
)
def test_autonomy_levels_decide_which_skills_wait_for_confirmation(
    safety: SafetyLog, autonomy: Autonomy, marked: bool, energy: bool, expected: bool
) -> None:
    supervisor = Supervisor(safety.make_safe, autonomy=autonomy)
    assert supervisor.needs_confirmation(marked=marked, energy=energy) is expected


def test_the_tree_outcome_ends_the_run_and_makes_safe(
    supervisor: Supervisor, safety: SafetyLog
) -> None:
    supervisor.start()
    supervisor.finish(False, "grasp failed")
    assert supervisor.state is RunState.FAILED
    assert supervisor.state.terminal
    assert safety.calls[-1] == "safe:run failed"
