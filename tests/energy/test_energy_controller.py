"""EnergyController: the only path to energy (DESIGN §3, §8.7–8.10).

The tick protocol these tests drive, as the runner does: ``check()`` before the tree,
``request()`` from the energizing skill during it, ``end_tick()`` after it. Every clock step is
a binary fraction so on-times add up exactly.
"""

from __future__ import annotations

import threading
from typing import Any

import pytest
from pydantic import ValidationError

from executive.devices.interfaces import EnergyMode
from executive.energy import (
    SINGLE_ENERGY_SOURCE,
    EnergyController,
    EnergyLimits,
    EnergyRequest,
    EnergyUnitFault,
    InterlockResult,
    OffCause,
    Verdict,
)
from executive.errors import EnergyRefused
from executive.recorder import Recorder, RecorderClosedError
from executive.testing import FakeDeviceError, FakeEnergyUnit, ManualClock

HOOK = "follow_boundary"
CUT = EnergyMode.CUT
TICK = 0.125

LIMITS = EnergyLimits(
    max_continuous=1.0, min_off_gap=0.25, max_per_round=2.0, max_total=3.0,
    keepalive_period=0.125,
)


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock()


@pytest.fixture
def unit(clock: ManualClock) -> FakeEnergyUnit:
    return FakeEnergyUnit(clock)


@pytest.fixture
def recorder(clock: ManualClock) -> Recorder:
    return Recorder(None, clock, keep_in_memory=True)


@pytest.fixture
def energy(unit: FakeEnergyUnit, clock: ManualClock, recorder: Recorder) -> EnergyController:
    return EnergyController(unit, clock, LIMITS, recorder)


def events(recorder: Recorder, name: str) -> list[dict[str, Any]]:
    return [e for e in recorder.events if e["event"] == name]


def tick(energy: EnergyController, clock: ManualClock, *, want: bool = True,
         requester: str = HOOK) -> bool:
    """One runner tick; returns whether the request (if any) was granted."""
    energy.check()
    granted = bool(energy.request(requester, CUT)) if want else False
    energy.end_tick()
    clock.advance(TICK)
    return granted


def energize_for(energy: EnergyController, clock: ManualClock, seconds: float) -> None:
    """Keep requesting for ``seconds`` of ticks; energy is still on afterwards."""
    for _ in range(round(seconds / TICK)):
        assert tick(energy, clock)


def pulse(energy: EnergyController, clock: ManualClock, seconds: float) -> None:
    """One activation of exactly ``seconds``: energize, then the skill withdraws."""
    energize_for(energy, clock, seconds)
    energy.withdraw(HOOK, "pulse done")


# ----------------------------------------------------------------------------- start and edges


def test_energy_is_switched_off_at_construction(clock: ManualClock) -> None:
    unit = FakeEnergyUnit(clock)
    unit.on(CUT)  # a previous process left it on
    EnergyController(unit, clock, LIMITS)
    assert not unit.is_on
    assert unit.calls[-1][1] == "off"


def test_first_granted_request_switches_on_and_logs_the_edge(
    energy: EnergyController, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    grant = energy.request(HOOK, CUT)
    assert grant.granted
    assert grant.verdict is Verdict.GRANTED
    assert unit.is_on
    assert unit.mode is CUT
    assert energy.holder == HOOK
    (on,) = events(recorder, "energy.on")
    assert on["requester"] == HOOK
    assert on["mode"] == "cut"
    assert on["reason"]


def test_renewed_request_keeps_energy_on_without_new_edges(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    energize_for(energy, clock, 0.5)
    assert unit.is_on
    assert len(unit.edges) == 1


def test_request_not_renewed_in_a_tick_goes_off_at_end_tick(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    assert tick(energy, clock)
    tick(energy, clock, want=False)
    assert not unit.is_on
    assert events(recorder, "energy.off")[-1]["cause"] == "not_renewed"
    assert energy.stats.intervals[-1].cause is OffCause.NOT_RENEWED


def test_withdraw_switches_off_and_is_a_no_op_for_anyone_else(
    energy: EnergyController, unit: FakeEnergyUnit
) -> None:
    energy.request(HOOK, CUT)
    assert energy.withdraw("someone_else", "not mine") is False
    assert unit.is_on
    assert energy.withdraw(HOOK, "target reached") is True
    assert not unit.is_on
    assert energy.withdraw(HOOK, "again") is False  # idempotent: safe stops call it freely


# ----------------------------------------------------------------------------- on-time limits


def test_continuous_cap_ends_an_activation_after_max_continuous(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    energize_for(energy, clock, 1.0)  # granted at t = 0 … 0.875
    assert clock.now() == 1.0
    grant = energy.request(HOOK, CUT)
    assert not grant
    assert grant.verdict is Verdict.CONTINUOUS_CAP
    assert not unit.is_on
    interval = energy.stats.intervals[-1]
    assert (interval.start, interval.end, interval.cause) == (0.0, 1.0, OffCause.CONTINUOUS_CAP)


def test_continuous_cap_is_enforced_by_check_when_ticks_stall(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    energy.request(HOOK, CUT)
    energy.end_tick()
    clock.advance(1.5)  # the tree did not tick for 1.5 s
    assert energy.check() == ("continuous_cap",)
    assert not unit.is_on


def test_continuous_cap_is_enforced_by_end_tick(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    energy.request(HOOK, CUT)
    clock.advance(1.0)  # a slow tick
    energy.end_tick()
    assert not unit.is_on
    assert energy.stats.intervals[-1].cause is OffCause.CONTINUOUS_CAP


def test_off_gap_refuses_until_min_off_gap_has_passed(
    energy: EnergyController, clock: ManualClock
) -> None:
    energy.request(HOOK, CUT)
    clock.advance(0.5)
    energy.withdraw(HOOK, "pulse done")
    clock.advance(0.125)
    grant = energy.request(HOOK, CUT)
    assert grant.verdict is Verdict.OFF_GAP
    clock.advance(0.125)
    assert energy.request(HOOK, CUT).granted


def test_round_cap_refuses_once_the_round_has_had_max_per_round(
    energy: EnergyController, clock: ManualClock
) -> None:
    pulse(energy, clock, 1.0)
    clock.advance(0.25)
    pulse(energy, clock, 1.0)  # round total: 2.0 s
    clock.advance(0.25)
    grant = energy.request(HOOK, CUT)
    assert grant.verdict is Verdict.ROUND_CAP
    assert energy.stats.round_on == 2.0
    energy.start_round("round 2")
    assert energy.request(HOOK, CUT).granted
    assert energy.stats.round_label == "round 2"


def test_round_cap_cuts_an_activation_in_progress(clock: ManualClock, unit: FakeEnergyUnit) -> None:
    energy = EnergyController(unit, clock, LIMITS.model_copy(update={"max_per_round": 1.5}))
    pulse(energy, clock, 1.0)
    clock.advance(0.25)
    energize_for(energy, clock, 0.5)
    assert energy.check() == ("round_cap",)
    assert not unit.is_on
    assert energy.stats.round_on == 1.5


def test_total_cap_holds_across_rounds(energy: EnergyController, clock: ManualClock) -> None:
    for label in ("r1", "r2"):
        energy.start_round(label)
        pulse(energy, clock, 1.0)
        clock.advance(0.25)
        pulse(energy, clock, 0.5)
        clock.advance(0.25)
    assert energy.stats.total_on == 3.0
    energy.start_round("r3")
    assert energy.request(HOOK, CUT).verdict is Verdict.TOTAL_CAP


def test_off_deadline_is_the_earliest_cap(energy: EnergyController, clock: ManualClock) -> None:
    assert energy.off_deadline() is None
    energy.request(HOOK, CUT)
    assert energy.off_deadline() == 1.0  # continuous cap before the 2 s round cap


# ----------------------------------------------------------------------------- interlocks


def test_all_interlocks_must_hold_and_every_failure_is_named(
    energy: EnergyController, recorder: Recorder
) -> None:
    energy.add_interlock("tip_near_boundary", lambda r: InterlockResult(False, {"d_mm": 3.1}))
    energy.add_interlock("not_paused", lambda r: InterlockResult(True))
    energy.add_interlock("forceps_far", lambda r: InterlockResult(False, {"d_mm": 2.0}))
    grant = energy.request(HOOK, CUT)
    assert grant.verdict is Verdict.INTERLOCK
    assert grant.failed == ("tip_near_boundary", "forceps_far")
    assert grant.values["tip_near_boundary"]["d_mm"] == 3.1
    (refused,) = events(recorder, "energy.refused")
    assert refused["failed"] == ["tip_near_boundary", "forceps_far"]


def test_interlock_receives_the_request(energy: EnergyController, clock: ManualClock) -> None:
    seen: list[EnergyRequest] = []

    def spy(request: EnergyRequest) -> InterlockResult:
        seen.append(request)
        return InterlockResult(True)

    energy.add_interlock("spy", spy)
    clock.advance(0.5)
    energy.request(HOOK, CUT)
    assert seen == [EnergyRequest(HOOK, CUT, 0.5)]


def test_interlock_failing_mid_activation_switches_off_at_check(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    distance = {"mm": 1.0}
    energy.add_interlock(
        "tip_near_boundary",
        lambda r: InterlockResult(distance["mm"] <= 2.0, {"distance_mm": distance["mm"]}),
    )
    assert tick(energy, clock)
    distance["mm"] = 4.5  # the tip slid away from the boundary between ticks
    assert energy.check() == ("tip_near_boundary",)
    assert not unit.is_on
    off = events(recorder, "energy.off")[-1]
    assert off["cause"] == "interlock"
    assert off["values"]["tip_near_boundary"]["distance_mm"] == 4.5


def test_check_with_energy_off_changes_nothing(
    energy: EnergyController, unit: FakeEnergyUnit
) -> None:
    energy.add_interlock("fails", lambda r: InterlockResult(False))
    assert energy.check() == ()
    assert unit.edges == []


def test_an_interlock_that_raises_switches_off_then_propagates(
    energy: EnergyController, unit: FakeEnergyUnit
) -> None:
    healthy = {"ok": True}

    def fragile(request: EnergyRequest) -> InterlockResult:
        if not healthy["ok"]:
            raise ZeroDivisionError("bug in a guard")
        return InterlockResult(True)

    energy.add_interlock("fragile", fragile)
    energy.request(HOOK, CUT)
    healthy["ok"] = False
    with pytest.raises(ZeroDivisionError):
        energy.check()
    assert not unit.is_on
    assert energy.stats.intervals[-1].cause is OffCause.INTERLOCK_ERROR


def test_interlock_names_are_unique(energy: EnergyController) -> None:
    energy.add_interlock("deadman", lambda r: InterlockResult(True))
    with pytest.raises(ValueError, match="already exists"):
        energy.add_interlock("deadman", lambda r: InterlockResult(True))
    with pytest.raises(ValueError, match="already exists"):
        energy.add_interlock(SINGLE_ENERGY_SOURCE, lambda r: InterlockResult(True))
    energy.remove_interlock("deadman")
    assert "deadman" not in energy.interlock_names


# ----------------------------------------------------------------------------- single source


def test_request_while_the_pedal_is_pressed_is_refused_and_alarmed_once(
    unit: FakeEnergyUnit, clock: ManualClock, recorder: Recorder
) -> None:
    alarms: list[str] = []
    energy = EnergyController(unit, clock, LIMITS, recorder, on_alarm=lambda n, v: alarms.append(n))
    unit.pedal_pressed = True
    for _ in range(3):
        grant = energy.request(HOOK, CUT)
        assert grant.verdict is Verdict.PEDAL
        assert grant.failed == (SINGLE_ENERGY_SOURCE,)
        clock.advance(TICK)
    assert not unit.is_on
    assert unit.edges == []
    (alarm,) = events(recorder, "energy.alarm")
    assert alarm["alarm"] == "pedal_pressed"
    assert alarm["requester"] == HOOK
    assert alarms == ["pedal_pressed"]


def test_pedal_pressed_during_an_activation_switches_off_at_check(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    assert tick(energy, clock)
    unit.pedal_pressed = True
    assert energy.check() == (SINGLE_ENERGY_SOURCE,)
    assert not unit.is_on
    assert events(recorder, "energy.alarm")
    assert energy.stats.intervals[-1].cause is OffCause.PEDAL


def test_unit_reporting_a_fault_is_refused(energy: EnergyController, unit: FakeEnergyUnit) -> None:
    unit.fault = "return electrode"
    assert energy.request(HOOK, CUT).verdict is Verdict.UNIT_FAULT


# ----------------------------------------------------------------------------- one holder


def test_second_concurrent_requester_is_refused(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    assert energy.request(HOOK, CUT).granted
    grant = energy.request("other_skill", CUT)
    assert grant.verdict is Verdict.BUSY
    assert energy.holder == HOOK
    assert unit.is_on
    energy.withdraw(HOOK, "done")
    clock.advance(0.25)
    assert energy.request("other_skill", CUT).granted


def test_holder_changing_mode_ends_the_activation(
    energy: EnergyController, unit: FakeEnergyUnit
) -> None:
    energy.request(HOOK, CUT)
    grant = energy.request(HOOK, EnergyMode.COAG)
    assert grant.verdict is Verdict.MODE_CHANGE
    assert not unit.is_on


def test_refused_grant_raises_on_require(energy: EnergyController) -> None:
    energy.force_off("operator abort")
    with pytest.raises(EnergyRefused, match="inhibited"):
        energy.request(HOOK, CUT).require()


# ----------------------------------------------------------------------------- force off


def test_force_off_latches_an_inhibit_until_cleared(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    energy.request(HOOK, CUT)
    energy.force_off("operator abort")
    assert not unit.is_on
    assert energy.inhibited == "operator abort"
    clock.advance(5.0)
    assert energy.request(HOOK, CUT).verdict is Verdict.INHIBITED
    energy.clear_inhibit("operator reset")
    assert energy.inhibited is None
    assert energy.request(HOOK, CUT).granted
    assert events(recorder, "energy.off")[0]["cause"] == "forced"
    assert events(recorder, "energy.inhibit_cleared")[0]["reason"] == "operator reset"


def test_force_off_from_another_thread(energy: EnergyController, unit: FakeEnergyUnit) -> None:
    energy.request(HOOK, CUT)
    operator = threading.Thread(target=energy.force_off, args=("abort from console",))
    operator.start()
    operator.join()
    assert not unit.is_on
    assert energy.request(HOOK, CUT).verdict is Verdict.INHIBITED


class _SlowSwitch(FakeEnergyUnit):
    """A unit whose ``on`` blocks until released: an abort arrives while it is in flight."""

    def __init__(self, clock: ManualClock) -> None:
        super().__init__(clock)
        self.in_on = threading.Event()
        self.release = threading.Event()
        self.off_seen = threading.Event()
        self.block = False

    def on(self, mode: EnergyMode) -> None:
        if self.block:
            self.in_on.set()
            assert self.release.wait(10), "test deadlock guard"
        super().on(mode)

    def off(self) -> None:
        super().off()
        self.off_seen.set()


def test_abort_during_a_switch_on_reaches_the_unit_at_once_and_wins(clock: ManualClock) -> None:
    unit = _SlowSwitch(clock)
    energy = EnergyController(unit, clock, LIMITS)
    unit.off_seen.clear()
    unit.block = True
    tick_thread = threading.Thread(target=energy.request, args=(HOOK, CUT))
    tick_thread.start()
    assert unit.in_on.wait(10)
    operator = threading.Thread(target=energy.force_off, args=("abort",))
    operator.start()
    # The abort's first off() does not wait for the tick that holds the controller's lock.
    assert unit.off_seen.wait(10)
    assert not unit.release.is_set()
    unit.release.set()
    tick_thread.join()
    operator.join()
    assert not unit.is_on  # the on that was in flight was undone
    assert unit.edges[-1].on is False
    assert energy.inhibited == "abort"


def test_force_off_switches_the_unit_off_even_when_logging_fails(
    energy: EnergyController, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    energy.request(HOOK, CUT)
    recorder.close()
    with pytest.raises(RecorderClosedError):
        energy.force_off("abort")
    assert not unit.is_on
    assert energy.inhibited == "abort"


def test_unit_error_on_switch_on_latches_and_propagates(
    energy: EnergyController, unit: FakeEnergyUnit
) -> None:
    # state() is the first call of a request; on() the second.
    unit.raise_on_next_call(None)
    with pytest.raises(FakeDeviceError):
        energy.request(HOOK, CUT)
    assert energy.inhibited is None  # state() failed before anything was switched
    original_on = unit.on

    def failing_on(mode: EnergyMode) -> None:
        raise FakeDeviceError("serial write failed")

    unit.on = failing_on  # type: ignore[method-assign]
    with pytest.raises(FakeDeviceError):
        energy.request(HOOK, CUT)
    unit.on = original_on  # type: ignore[method-assign]
    assert energy.inhibited is not None
    assert "switch-on" in energy.inhibited
    assert unit.calls[-1][1] == "off"
    assert not energy.is_on


# ----------------------------------------------------------------------------- lifecycle


def test_context_manager_forces_off_on_exception(clock: ManualClock, unit: FakeEnergyUnit) -> None:
    energy = EnergyController(unit, clock, LIMITS)

    def run_crashing_skill() -> None:
        with energy:
            energy.request(HOOK, CUT)
            assert unit.is_on
            raise RuntimeError("skill crashed")

    with pytest.raises(RuntimeError, match="skill crashed"):
        run_crashing_skill()
    assert not unit.is_on
    assert energy.closed
    assert energy.request(HOOK, CUT).verdict is Verdict.CLOSED


def test_context_manager_forces_off_on_normal_exit(
    clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    with EnergyController(unit, clock, LIMITS) as energy:
        energy.request(HOOK, CUT)
    assert not unit.is_on
    energy.clear_inhibit("reset")
    assert energy.request(HOOK, CUT).verdict is Verdict.CLOSED


# ----------------------------------------------------------------------------- keep-alive


def test_keep_alive_is_sent_at_the_configured_period_while_on(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    for _ in range(8):  # 0.0625 s ticks, keep-alive period 0.125 s
        energy.request(HOOK, CUT)
        energy.end_tick()
        clock.advance(0.0625)
    assert unit.keep_alives == [0.0, 0.125, 0.25, 0.375]
    energy.withdraw(HOOK, "done")
    clock.advance(1.0)
    energy.end_tick()
    assert unit.keep_alives == [0.0, 0.125, 0.25, 0.375]  # none while off


def test_failed_keep_alive_switches_off_and_latches(
    energy: EnergyController, unit: FakeEnergyUnit
) -> None:
    energy.request(HOOK, CUT)
    unit.raise_on_next_call()
    with pytest.raises(FakeDeviceError):
        energy.end_tick()
    assert not unit.is_on
    assert energy.inhibited is not None


# ----------------------------------------------------------------------------- statistics


def test_statistics_agree_with_what_the_unit_saw(
    energy: EnergyController, clock: ManualClock, unit: FakeEnergyUnit
) -> None:
    energize_for(energy, clock, 0.5)
    tick(energy, clock, want=False)
    clock.advance(0.25)
    energize_for(energy, clock, 1.0)
    tick(energy, clock, want=False)
    stats = energy.stats
    assert [(i.start, i.end) for i in stats.intervals] == [
        (start, end) for start, end, _ in unit.on_intervals()
    ]
    assert stats.activations == 2
    assert stats.longest_continuous == 1.0
    assert stats.total_on == pytest.approx(unit.on_time())
    assert stats.longest_continuous <= LIMITS.max_continuous


# ----------------------------------------------------------------------------- limits model


def test_limits_defaults_match_the_design() -> None:
    limits = EnergyLimits()
    assert (limits.max_continuous, limits.min_off_gap, limits.max_per_round) == (1.0, 0.25, 15.0)
    assert (limits.max_total, limits.keepalive_period) == (120.0, 0.05)


def test_limits_accept_units_and_refuse_unknown_or_disordered_fields() -> None:
    assert EnergyLimits(min_off_gap="300 ms").min_off_gap == pytest.approx(0.3)
    with pytest.raises(ValidationError, match="extra"):
        EnergyLimits(max_continous=1.0)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="max_continuous <= max_per_round"):
        EnergyLimits(max_continuous=20.0)
    with pytest.raises(ValidationError):
        EnergyLimits(keepalive_period=0.0)


def test_cap_resolution_is_the_time_between_calls_and_the_overrun_is_recorded(
    energy: EnergyController, clock: ManualClock
) -> None:
    # The host enforces caps when it is called; a stalled runner overruns the cap until the next
    # call, and the statistics show it honestly. The ESU firmware's own cap covers this gap.
    energize_for(energy, clock, 1.0)
    clock.advance(0.25)  # the runner stalled right when the cap fell due
    assert energy.check() == ("continuous_cap",)
    assert energy.stats.intervals[-1].duration == 1.25


def test_a_unit_error_a_force_off_absorbed_is_raised_by_the_next_check(
    energy: EnergyController, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    # The fault campaign's run 499: a one-call link glitch meets a pause's off. force_off must
    # not raise before the energy is off, so it retries and succeeds; the failed call is still
    # a fault of the run, raised on the tick thread's next check.
    assert energy.request(HOOK, CUT)
    unit.raise_on_next_call()
    energy.force_off("pause")
    assert not unit.is_on
    (off,) = events(recorder, "energy.off")
    assert off["cause"] == "forced"
    assert "link lost" in off["early_off_error"]
    with pytest.raises(EnergyUnitFault, match=r"failed while being switched off \(pause\)"):
        energy.check()
    assert energy.check() == ()  # raised once


def test_a_failed_authoritative_off_is_raised_and_raised_again_by_the_next_check(
    energy: EnergyController, unit: FakeEnergyUnit
) -> None:
    assert energy.request(HOOK, CUT)
    original_off = unit.off
    calls = {"n": 0}

    def off_failing_twice() -> None:
        calls["n"] += 1
        if calls["n"] <= 2:
            raise FakeDeviceError("serial write failed")
        original_off()

    unit.off = off_failing_twice  # type: ignore[method-assign]
    with pytest.raises(FakeDeviceError):
        energy.force_off("abort")  # from an operator's thread: make_safe records it
    unit.off = original_off  # type: ignore[method-assign]
    with pytest.raises(EnergyUnitFault, match="abort"):
        energy.check()


def test_a_closed_audit_log_in_a_force_off_is_not_taken_for_a_unit_fault(
    energy: EnergyController, unit: FakeEnergyUnit, recorder: Recorder
) -> None:
    energy.request(HOOK, CUT)
    recorder.close()  # the session's end closed the log
    with pytest.raises(RecorderClosedError):
        energy.force_off("abort")
    assert not unit.is_on
    assert energy.check() == ()  # no EnergyUnitFault: the unit did not fail
