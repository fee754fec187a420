"""The operator's dead-man switch (DESIGN §8.7 "deadman held when required"; executive.deadman).

Held means pressed and refreshed within the timeout; an explicit release is a release at once.
As an energy interlock it refuses a request while not held and switches energy off at the
controller's next ``check`` once it stops holding. The twin test that breaks it is
``tests/safety/test_guards_twin_more.py::test_letting_go_of_the_required_deadman_switches_energy_off``.
"""

from __future__ import annotations

from typing import Any

import pytest
from pydantic import ValidationError

from executive.deadman import DEADMAN_INTERLOCK, Deadman, DeadmanSettings
from executive.devices.interfaces import EnergyMode
from executive.energy import EnergyController, EnergyLimits, EnergyRequest, Verdict
from executive.operator_input import (
    Command,
    CommandDispatcher,
    UnknownCommand,
    parse_command,
)
from executive.recorder import Recorder
from executive.supervisor import CommandSource, Supervisor
from executive.testing import FakeEnergyUnit, ManualClock

TICK = 0.125


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def recorder(clock: ManualClock) -> Recorder:
    return Recorder(None, clock, keep_in_memory=True)


@pytest.fixture
def deadman(clock: ManualClock, recorder: Recorder) -> Deadman:
    return Deadman(clock.now, timeout=0.5, events=recorder)


def named(recorder: Recorder, name: str) -> list[dict[str, Any]]:
    return [e for e in recorder.events if e["event"] == name]


# ------------------------------------------------------------------------------ the switch


def test_it_is_not_held_before_the_first_press(deadman: Deadman) -> None:
    state = deadman.state()
    assert not state.held
    assert not state.pressed
    result = deadman.interlock(_request(0.0))
    assert not result.ok
    assert result.values["why"] == "never pressed"


def test_a_press_holds_until_the_timeout_and_each_refresh_extends_it(
        deadman: Deadman, clock: ManualClock) -> None:
    deadman.press("console")
    clock.advance(0.5)
    assert deadman.state().held  # exactly the timeout: still held
    deadman.press("console")  # a key repeat
    clock.advance(0.375)
    assert deadman.state().held
    clock.advance(0.25)  # 0.625 s since the last refresh
    state = deadman.state()
    assert state.pressed
    assert not state.held
    result = deadman.interlock(_request(clock.now()))
    assert not result.ok
    assert result.values["why"] == "not refreshed for 0.625 s > 0.500 s"
    assert result.values["age_s"] == 0.625


def test_a_release_lets_go_at_once(deadman: Deadman, clock: ManualClock) -> None:
    deadman.press("pedal")
    clock.advance(0.125)
    deadman.release("pedal")
    state = deadman.state()
    assert not state.held
    assert not state.pressed
    assert state.source == "pedal"
    assert deadman.interlock(_request(clock.now())).values["why"] == "released"


def test_the_audit_log_gets_press_edges_and_releases_not_every_refresh(
        deadman: Deadman, clock: ManualClock, recorder: Recorder) -> None:
    for _ in range(4):  # a held key: one press, three repeats
        deadman.press("console")
        clock.advance(0.125)
    clock.advance(1.0)  # timed out: the next press is a new edge
    deadman.press("console")
    deadman.release("console")
    assert [e["source"] for e in named(recorder, "deadman.press")] == ["console", "console"]
    (release,) = named(recorder, "deadman.release")
    assert release["was_pressed"] is True


def test_the_timeout_is_positive_and_at_most_2_s() -> None:
    assert DeadmanSettings().timeout == 1.0
    assert DeadmanSettings().required is False
    assert DeadmanSettings.model_validate({"timeout": "300 ms"}).timeout == pytest.approx(0.3)
    for bad in ("0 s", "3 s"):
        with pytest.raises(ValidationError, match="timeout"):
            DeadmanSettings.model_validate({"timeout": bad})
    with pytest.raises(ValueError, match="positive"):
        Deadman(lambda: 0.0, timeout=0.0)


# ------------------------------------------------------------------ as an energy interlock


@pytest.fixture
def energy(clock: ManualClock, recorder: Recorder, deadman: Deadman) -> EnergyController:
    controller = EnergyController(FakeEnergyUnit(clock), clock, EnergyLimits(), recorder)
    controller.add_interlock(DEADMAN_INTERLOCK, deadman.interlock)
    return controller


def test_energy_is_refused_while_the_deadman_is_not_held(
        energy: EnergyController, recorder: Recorder) -> None:
    energy.check()
    grant = energy.request("zap", EnergyMode.CUT)
    assert not grant
    assert grant.verdict is Verdict.INTERLOCK
    assert grant.failed == (DEADMAN_INTERLOCK,)
    (refused,) = named(recorder, "energy.refused")
    assert refused["values"][DEADMAN_INTERLOCK]["why"] == "never pressed"
    assert not energy.is_on


def test_energy_goes_off_at_the_next_check_once_the_deadman_stops_holding(
        energy: EnergyController, deadman: Deadman, clock: ManualClock,
        recorder: Recorder) -> None:
    deadman.press("pedal")
    energy.check()
    assert energy.request("zap", EnergyMode.CUT)
    energy.end_tick()
    clock.advance(TICK)
    deadman.release("pedal")
    assert energy.check() == (DEADMAN_INTERLOCK,)
    assert not energy.is_on
    (off,) = named(recorder, "energy.off")
    assert off["cause"] == "interlock"
    assert off["values"][DEADMAN_INTERLOCK] == {"pressed": False, "timeout_s": 0.5,
                                                "age_s": 0.125, "why": "released"}


def test_a_press_that_is_no_longer_refreshed_switches_energy_off(
        energy: EnergyController, deadman: Deadman, clock: ManualClock) -> None:
    deadman.press("fifo")
    for _ in range(4):  # 0.5 s of energy on a single press: within the timeout
        energy.check()
        assert energy.request("zap", EnergyMode.CUT)
        energy.end_tick()
        clock.advance(TICK)
    assert energy.is_on
    clock.advance(TICK)  # 0.625 s since the press: the input path went quiet
    assert energy.check() == (DEADMAN_INTERLOCK,)
    assert not energy.is_on


# ------------------------------------------------------------------------ operator commands


def test_deadman_lines_and_the_d_key_parse() -> None:
    assert parse_command("deadman") == parse_command("d") == parse_command("deadman on")
    assert parse_command("d").command is Command.DEADMAN  # type: ignore[union-attr]
    off = parse_command("deadman OFF")
    assert off is not None
    assert off.command is Command.DEADMAN
    assert off.release
    with pytest.raises(UnknownCommand, match="deadman takes on or off, got 'down'"):
        parse_command("deadman down")


def test_the_dispatcher_presses_and_releases_and_says_only_what_changed(
        deadman: Deadman, recorder: Recorder) -> None:
    replies: list[str] = []
    supervisor = Supervisor(lambda reason: None, events=recorder)
    dispatcher = CommandDispatcher(supervisor, events=recorder, reply=replies.append,
                                   deadman=deadman)
    for line in ("deadman", "d", "d", "deadman off"):
        result = dispatcher.handle_line(line, CommandSource.PEDAL)
        assert result is not None
        assert result.accepted
    assert replies == ["deadman: held", "deadman: released"]
    assert supervisor.operator_interventions == 0  # holding it is supervision
    assert named(recorder, "operator.command") == []


def test_without_a_switch_the_command_is_refused() -> None:
    replies: list[str] = []
    dispatcher = CommandDispatcher(Supervisor(lambda reason: None), reply=replies.append)
    result = dispatcher.handle_line("d", CommandSource.CONSOLE)
    assert result is not None
    assert not result.accepted
    assert replies == ["deadman: refused, this run has no dead-man switch"]


def _request(t: float) -> EnergyRequest:
    return EnergyRequest("zap", EnergyMode.CUT, t)
