"""``energize``: requests energy while it runs; the controller switches, the skill never does."""

from __future__ import annotations

import json

from executive.supervisor import RunState
from tests.skills.kit import LiveScenes, end_of, rig_with, run, safe_stops, stale


def guarded(child: dict[str, object], *conditions: dict[str, object]) -> str:
    guard = {"guard": {"energy": True, "conditions": [
        {"condition": "arm_ready", "params": {"arm": "psm1"}}, *conditions], "child": child}}
    return json.dumps({"name": "t", "version": 1, "root": guard})


def beside_wait(duration: str, name: str = "under_test") -> dict[str, object]:
    return {"parallel": {"policy": "one", "children": [
        {"skill": "wait", "params": {"duration": duration}},
        {"skill": "energize", "name": name, "params": {"mode": "cut", "max_on": "0.5 s"}},
    ]}}


def test_energy_flows_in_capped_pulses_while_the_skill_runs_and_stops_with_it() -> None:
    rig = run(rig_with(guarded(beside_wait("2 s"))))
    assert rig.state is RunState.SUCCEEDED
    intervals = rig.energy_unit.on_intervals()
    assert len(intervals) >= 2  # 0.5 s pulses with off gaps
    assert all(end is not None and end - start <= 0.5 + 1e-9 for start, end, _ in intervals)
    assert not rig.energy_unit.is_on
    assert end_of(rig)["reason"] == "preempted"  # the wait ended the parallel


def test_a_second_activation_waits_out_the_off_gap_instead_of_failing() -> None:
    sequence = {"sequence": {"children": [beside_wait("0.5 s", "first"),
                                          beside_wait("1 s", "second")]}}
    rig = run(rig_with(guarded(sequence)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    owners = {e.get("requester") for e in rig.named("energy.on")}
    assert any("second" in str(o) for o in owners), owners


def test_a_refusal_before_any_grant_fails_with_the_controller_reason() -> None:
    rig = rig_with(guarded(beside_wait("2 s")))
    rig.energy_unit.pedal_pressed = True  # single energy source: the surgeon's pedal
    run(rig)
    # A refused energy request fails the cut: the motion beside it is stopped, not left to
    # run on without energy (parallel(one) fails at the first failure).
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("energy refused (pedal_pressed) after 0 pulses")
    assert rig.energy_unit.on_intervals() == []


def test_energize_times_out_with_energy_off() -> None:
    timed = {"timeout": {"duration": "0.6 s", "child": {"skill": "energize", "name": "under_test"}}}
    rig = run(rig_with(guarded(timed)))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert len(safe_stops(rig)) == 1
    assert not rig.energy_unit.is_on
    assert rig.energy.holder is None


def test_a_stale_scene_trips_the_energy_guard_and_energy_goes_off() -> None:
    fresh = {"condition": "scene_fresh", "params": {"max_age": "300 ms", "min_boundary_points": 0}}
    scenes = LiveScenes()
    rig = rig_with(guarded(beside_wait("5 s"), fresh), scenes)
    rig.start()
    rig.tick(5)
    assert rig.energy_unit.is_on
    scenes.build = stale(1.0)
    rig.tick_until(lambda r: r.state.terminal, max_ticks=10)
    assert rig.state is RunState.FAILED
    assert rig.named("guard.trip")[0]["condition"] == "SceneFresh"
    assert not rig.energy_unit.is_on
    assert end_of(rig)["reason"] == "preempted"
    assert len(safe_stops(rig)) == 1


def test_a_pulse_ends_at_max_on_not_one_tick_later() -> None:
    """0.8 s of 0.1 s ticks sums a hair under 0.8: an exact test ran the pulse for 0.9 s (twin)."""
    pulse = {"parallel": {"policy": "one", "children": [
        {"skill": "wait", "params": {"duration": "2.7 s"}},
        {"skill": "energize", "params": {"mode": "cut", "max_on": "0.8 s"}},
    ]}}
    rig = run(rig_with(guarded(pulse)))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    lengths = [end - start for start, end, _ in rig.energy_unit.on_intervals() if end is not None]
    assert len(lengths) >= 3
    # every pulse but the last, which the wait's end may cut short
    assert all(abs(length - 0.8) < 1e-6 for length in lengths[:-1]), lengths
