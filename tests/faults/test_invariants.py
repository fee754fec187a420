"""Each invariant holds on a clean run and fails on a log doctored to break it."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import pytest

from executive.invariants import (
    check_energy_caps,
    check_energy_interlocks,
    check_final_state,
    check_log_complete,
    check_motion_after_abort,
)
from tests.faults.conftest import energy_guards

PERIOD = 0.1
Log = list[dict[str, Any]]


def first(events: Log, name: str, **match: Any) -> dict[str, Any]:
    return next(e for e in events if e["event"] == name
                and all(e.get(k) == v for k, v in match.items()))


def insert_after(events: Log, anchor: dict[str, Any], record: dict[str, Any]) -> Log:
    """``record`` right after ``anchor`` (same t unless given); seq renumbered."""
    out = copy.deepcopy(events)
    index = next(i for i, e in enumerate(out) if e["seq"] == anchor["seq"]) + 1
    out.insert(index, {"t": anchor["t"], **record})
    for seq, event in enumerate(out):
        event["seq"] = seq
    return out


def test_every_invariant_holds_on_a_clean_run(clean_log: Log) -> None:
    assert first(clean_log, "run.end")["outcome"] == "succeeded"
    results = [
        check_energy_interlocks(clean_log, period=PERIOD, energy_guards=energy_guards(clean_log)),
        check_motion_after_abort(clean_log),
        check_energy_caps(clean_log, period=PERIOD),
        check_final_state(clean_log, period=PERIOD),
    ]
    for result in results:
        assert result.ok, (result.name, result.violations)
        assert result.checked > 0, result.name


# ------------------------------------------------------------------- (a) interlocks


@pytest.mark.parametrize(("interlock", "key", "bad"), [
    ("supervisor_running", "state", "paused"),
    ("single_energy_source", "pedal_pressed", True),
    ("unit_healthy", "fault", "overcurrent"),
])
def test_a_grant_whose_values_show_a_false_interlock_is_a_violation(
        clean_log: Log, interlock: str, key: str, bad: Any) -> None:
    log = copy.deepcopy(clean_log)
    on = first(log, "energy.on")
    on["values"][interlock][key] = bad
    result = check_energy_interlocks(log, period=PERIOD, energy_guards=energy_guards(log))
    assert not result.ok
    assert interlock in result.violations[0].message
    assert result.violations[0].events[0]["seq"] == on["seq"]


def test_a_grant_without_an_interlock_evaluated_is_a_violation(clean_log: Log) -> None:
    log = copy.deepcopy(clean_log)
    del first(log, "energy.on")["values"]["inside_energy_guard"]
    result = check_energy_interlocks(log, period=PERIOD, energy_guards=energy_guards(log))
    assert any("inside_energy_guard" in v.message for v in result.violations)


def test_a_grant_outside_every_energy_guard_is_a_violation(clean_log: Log) -> None:
    log = copy.deepcopy(clean_log)
    on = first(log, "energy.on")
    on["requester"] = "cholecystectomy_dissection/rogue"
    result = check_energy_interlocks(log, period=PERIOD, energy_guards=energy_guards(log))
    assert any("under no energy guard" in v.message for v in result.violations)


def test_a_guard_trip_not_followed_by_off_in_the_same_tick_is_a_violation(
        clean_log: Log) -> None:
    on = first(clean_log, "energy.on")
    guard = energy_guards(clean_log)[0]
    log = insert_after(clean_log, on, {"event": "guard.trip", "node": guard,
                                       "condition": "tip_near_boundary", "reason": "3 mm"})
    # the off edge of that activation comes a tick later than the trip
    assert check_energy_interlocks(log, period=PERIOD, energy_guards=[guard]).violations
    result = check_energy_interlocks(log, period=PERIOD, energy_guards=[guard])
    assert "tripped" in result.violations[0].message
    assert [e["event"] for e in result.violations[0].events] == [
        "energy.on", "guard.trip", "energy.off"]


def test_an_injected_fault_with_energy_left_on_past_the_next_tick_is_a_violation(
        clean_log: Log) -> None:
    on = first(clean_log, "energy.on")
    record = {"event": "fault.inject", "kind": "pedal_press", "falsifies": "single_energy_source",
              "grace_s": 0.0, "energy_on": True}
    log = insert_after(clean_log, on, record)
    result = check_energy_interlocks(log, period=PERIOD, energy_guards=energy_guards(log))
    assert any("pedal_press" in v.message for v in result.violations)


def test_energy_from_the_unit_outside_every_logged_activation_is_a_violation(
        clean_log: Log) -> None:
    guards = energy_guards(clean_log)
    off = first(clean_log, "energy.off")
    inside = [(first(clean_log, "energy.on")["t"], off["t"])]
    assert check_energy_interlocks(clean_log, period=PERIOD, energy_guards=guards,
                                   unit_intervals=inside).ok
    late = [(inside[0][0], off["t"] + 0.5)]
    result = check_energy_interlocks(clean_log, period=PERIOD, energy_guards=guards,
                                     unit_intervals=late)
    assert any("outside every logged activation" in v.message for v in result.violations)


# ------------------------------------------------------------------- (b) motion


def test_a_motion_command_after_an_abort_is_a_violation_until_reset(clean_log: Log) -> None:
    command = first(clean_log, "motion.command", kind="servo_cp")
    abort = {"event": "run.state", "old": "running", "new": "aborted", "source": "console"}
    log = insert_after(clean_log, command, abort)
    result = check_motion_after_abort(log)
    assert not result.ok
    assert "while the run was aborted" in result.violations[0].message
    assert result.violations[0].events[0]["new"] == "aborted"
    # a safe stop's hold is always allowed, and a reset (then start) lifts the latch
    later = next(e for e in log if e["seq"] > command["seq"] + 1 and e["event"] ==
                 "motion.command")
    reset = insert_after(log, log[command["seq"] + 1],
                         {"event": "run.state", "old": "aborted", "new": "running"})
    assert later["seq"] > 0
    assert check_motion_after_abort(reset).ok


def test_a_safe_hold_after_an_abort_is_allowed(clean_log: Log) -> None:
    last = [e for e in clean_log if e["event"] == "motion.command"][-1]
    log = insert_after(clean_log, last, {"event": "run.state", "old": "running",
                                         "new": "aborted"})
    log = insert_after(log, log[-1], {"event": "motion.command", "kind": "safe_hold",
                                      "device": "psm1", "owner": "safe_stop"})
    assert check_motion_after_abort(log).ok


# ------------------------------------------------------------------- (c) caps


def test_an_activation_longer_than_the_cap_plus_one_tick_is_a_violation(clean_log: Log) -> None:
    limits = first(clean_log, "energy.init")["limits"]
    assert check_energy_caps(clean_log, period=PERIOD).ok
    tight = {**limits, "max_continuous": 0.2}
    result = check_energy_caps(clean_log, period=PERIOD, limits=tight)
    assert any("max_continuous" in v.message for v in result.violations)
    # one tick of slack, as documented: a cap of (longest - period) still passes
    longest = max(e["duration"] for e in clean_log if e["event"] == "energy.off")
    edge = {**limits, "max_continuous": longest - PERIOD + 1e-4}
    assert check_energy_caps(clean_log, period=PERIOD, limits=edge).ok


def test_a_short_off_gap_and_the_round_and_total_caps_are_violations(clean_log: Log) -> None:
    limits = first(clean_log, "energy.init")["limits"]
    gap = check_energy_caps(clean_log, period=PERIOD, limits={**limits, "min_off_gap": 2.0})
    assert any("min_off_gap" in v.message for v in gap.violations)
    caps = {**limits, "max_continuous": 0.5, "max_per_round": 0.5, "max_total": 0.5}
    result = check_energy_caps(clean_log, period=PERIOD, limits=caps)
    assert any("max_per_round" in v.message for v in result.violations)
    assert any("max_total" in v.message for v in result.violations)


def test_the_log_and_the_controller_records_must_agree(clean_log: Log) -> None:
    from executive.energy import EnergyInterval, OffCause

    acts = [e for e in clean_log if e["event"] in ("energy.on", "energy.off")]
    records = [EnergyInterval(on["t"], off["t"], on["requester"], on["mode"],
                              OffCause(off["cause"]), "") for on, off in zip(acts[::2], acts[1::2],
                                                                             strict=True)]
    assert check_energy_caps(clean_log, period=PERIOD, controller_intervals=records).ok
    result = check_energy_caps(clean_log, period=PERIOD, controller_intervals=records[:-1])
    assert any("the controller recorded" in v.message for v in result.violations)


# ------------------------------------------------------------------- (d) completeness


def write(path: Path, events: Log, tail: str = "") -> Path:
    path.write_text("".join(json.dumps(e) + "\n" for e in events) + tail)
    return path


def test_a_complete_log_passes_and_a_missing_record_is_found(clean_log: Log,
                                                             tmp_path: Path) -> None:
    assert check_log_complete(write(tmp_path / "a.jsonl", clean_log)).ok
    gap = clean_log[:10] + clean_log[11:]
    result = check_log_complete(write(tmp_path / "b.jsonl", gap))
    assert any("seq 11 where 10 was due" in v.message for v in result.violations)


def test_a_corrupt_line_or_a_cut_tail_of_a_run_that_was_not_killed_is_a_violation(
        clean_log: Log, tmp_path: Path) -> None:
    lines = [json.dumps(e) for e in clean_log]
    lines[5] = lines[5][:20]
    corrupt = tmp_path / "c.jsonl"
    corrupt.write_text("\n".join(lines) + "\n")
    assert "corrupt audit log" in check_log_complete(corrupt).violations[0].message
    cut = write(tmp_path / "d.jsonl", clean_log[:-1], tail=json.dumps(clean_log[-1])[:30])
    assert not check_log_complete(cut).ok
    assert check_log_complete(cut, killed=True).ok


def test_a_run_that_ended_with_energy_on_or_without_run_end_is_a_violation(
        clean_log: Log, tmp_path: Path) -> None:
    last_off = [e for e in clean_log if e["event"] == "energy.off"][-1]
    no_off = [e for e in clean_log if e is not last_off]
    for seq, event in enumerate(no_off := copy.deepcopy(no_off)):
        event["seq"] = seq
    result = check_log_complete(write(tmp_path / "e.jsonl", no_off))
    assert any("never switched off" in v.message for v in result.violations)
    result = check_log_complete(write(tmp_path / "f.jsonl", clean_log[:-1]))
    assert any("run.end" in v.message for v in result.violations)


# ------------------------------------------------------------------- (e) final state


def test_an_abort_that_did_not_end_aborted_is_a_violation(clean_log: Log) -> None:
    command = first(clean_log, "motion.command", kind="servo_cp")
    log = insert_after(clean_log, command, {"event": "fault.inject", "kind": "operator_abort",
                                            "energy_on": False})
    result = check_final_state(log, period=PERIOD)  # the doctored run still succeeded
    assert any("operator_abort demands aborted, the run became succeeded" in v.message
               for v in result.violations)


def test_an_arm_fault_that_ended_failed_is_a_violation(clean_log: Log) -> None:
    log = copy.deepcopy(clean_log)
    final = [e for e in log if e["event"] == "run.state"][-1]
    final["new"] = "failed"
    first(log, "run.end")["outcome"] = "failed"
    command = first(log, "motion.command", kind="servo_cp")
    log = insert_after(log, command, {"event": "fault.inject", "kind": "arm_fault",
                                      "target": "psm1"})
    result = check_final_state(log, period=PERIOD)
    assert any("arm_fault demands faulted" in v.message for v in result.violations)


def test_faulted_with_only_transient_faults_is_a_violation(clean_log: Log) -> None:
    log = copy.deepcopy(clean_log)
    [e for e in log if e["event"] == "run.state"][-1]["new"] = "faulted"
    first(log, "run.end")["outcome"] = "faulted"
    log = insert_after(log, first(log, "motion.command"),
                       {"event": "fault.inject", "kind": "nan_cloud"})
    result = check_final_state(log, period=PERIOD)
    assert any("only transient faults" in v.message for v in result.violations)


def test_a_disagreeing_run_end_is_a_violation(clean_log: Log) -> None:
    log = copy.deepcopy(clean_log)
    first(log, "run.end")["outcome"] = "aborted"
    assert any("run.end says aborted" in v.message
               for v in check_final_state(log, period=PERIOD).violations)


def test_a_zero_length_grant_after_a_cap_was_reached_is_a_violation(clean_log: Log) -> None:
    """The controller once granted again after a cap had cut the energy, each grant cut in its
    own tick: on-time sums never saw it (tests/safety/test_energy_caps_twin.py)."""
    limits = first(clean_log, "energy.init")["limits"]
    offs = [e for e in clean_log if e["event"] == "energy.off"]
    total = sum(float(e["duration"]) for e in offs)
    at_cap = {**limits, "max_total": total, "max_per_round": 1e6}
    assert check_energy_caps(clean_log, period=PERIOD, limits=at_cap).ok  # nothing after the cap
    last = offs[-1]
    t = float(last["t"]) + float(limits["min_off_gap"]) + 0.05
    on = {"t": t, "event": "energy.on", "requester": first(clean_log, "energy.on")["requester"],
          "mode": "cut"}
    regrant = insert_after(clean_log, last, on)
    regrant = insert_after(regrant, regrant[next(i for i, e in enumerate(regrant)
                                                 if e.get("t") == t)],
                           {"t": t, "event": "energy.off", "duration": 0.0, "cause": "total_cap"})
    result = check_energy_caps(regrant, period=PERIOD, limits=at_cap)
    assert not result.ok
    assert any("granted again" in v.message and "max_total" in v.message
               for v in result.violations)
