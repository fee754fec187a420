"""What the audit log carries so that the interlock invariant is proven, not inferred.

These began as strict xfails, one per field the executive did not log yet; every field has
landed and the markers are gone. They now keep the fields there: a grant without its interlock
verdicts, or a record without its tick, fails here before ``executive.invariants`` has to fall
back on inference.
"""

from __future__ import annotations

from typing import Any

from executive.invariants import check_energy_interlocks
from tests.faults.conftest import energy_guards

Log = list[dict[str, Any]]


def test_every_grant_logs_each_interlock_verdict(clean_log: Log) -> None:
    grants = [e for e in clean_log if e["event"] == "energy.on"]
    assert grants
    for grant in grants:
        assert set(grant["interlocks"]) == set(grant["values"])
        assert all(held is True for held in grant["interlocks"].values())


def test_the_energy_guard_interlock_logs_its_verdict_and_guard(clean_log: Log) -> None:
    for grant in (e for e in clean_log if e["event"] == "energy.on"):
        zone = grant["values"]["inside_energy_guard"]
        assert zone["inside"] is True
        assert zone["guard"] in energy_guards(clean_log)


def test_every_record_carries_the_runner_tick(clean_log: Log) -> None:
    assert all("tick" in e for e in clean_log)


def test_the_interlock_check_finds_all_the_evidence_it_needs(clean_log: Log) -> None:
    result = check_energy_interlocks(clean_log, period=0.1, energy_guards=energy_guards(clean_log))
    assert result.ok
    assert not result.missing_evidence
