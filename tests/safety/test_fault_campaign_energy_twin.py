"""The fault campaign's twin runs with energy on when the faults hit (issue 6, DESIGN §8.7).

The twin runs of the full dissection tree end (3 s of run time) before the energised rounds,
so the campaign has an ``energy`` scenario (``sim/fault_campaign.py``, ``docs/faults.md``):
the hook is placed at the boundary start in the task tree's alignment, the tree is the task
tree's own energised round (``arms_in_order`` over ``hook_to_boundary_start`` and the
``energy_interlocks`` guard over ``parallel(one)[follow_boundary, energize]``), and the faults
are timed from the first energy-on. The twin's default (``mixed``) alternates it with the full
tree.

What this proves, from each run's own audit log: the report counts the runs whose faults hit
while energy was on as the logs do; some did; and in every such run every invariant held, the
activation open at the fault ended no later than the tick in which the fault could first be
seen (its ``grace_s`` later, for a Scene that goes stale), every trip was followed by the off
edge in its own tick, and the arms were held (a ``safe_hold`` for each, nothing else) once the
run stopped running.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml

from executive.recorder import read_events
from sim import fault_campaign as fc

ROOT = Path(__file__).resolve().parents[2]
Event = dict[str, Any]
RUNS = 6
SEED = 3
#: Trip records after which the open activation must be off in the same tick.
TRIPS = ("guard.trip", "monitor.trip", "safety.fault")


def _open_activation_off(events: list[Event], at: Event) -> Event | None:
    """The ``energy.off`` that ended the activation open at ``at`` (None: still open)."""
    return next((e for e in events if e["seq"] > at["seq"] and e["event"] == "energy.off"), None)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> tuple[fc.CampaignReport, Path]:
    keep = tmp_path_factory.mktemp("campaign")
    settings = fc.CampaignSettings(backend="sim", scenario="energy", keep=keep)
    return fc.run_campaign(RUNS, SEED, settings), keep


def test_the_energy_scenario_is_the_task_trees_own_energised_round(tmp_path: Path) -> None:
    data = yaml.safe_load(fc.energy_round_tree(tmp_path).read_text())
    round_data = yaml.safe_load((ROOT / "trees" / "dissect_round.yaml").read_text())
    guard = fc._find_node(round_data["root"], "guard", "energy_interlocks")
    assert fc._find_node(data["root"], "guard", "energy_interlocks") == guard
    task = yaml.safe_load((ROOT / "trees" / "cholecystectomy_dissection.yaml").read_text())
    arms = fc._find_node(task["root"], "guard", "arms_in_order")["guard"]["conditions"]
    assert data["root"]["guard"]["conditions"] == arms
    # the mixed default of the twin alternates the two scenarios; the fake has only one
    mixed = fc.CampaignSettings(backend="sim")
    assert [fc.scenario_of(mixed, i) for i in range(4)] == ["dissection", "energy"] * 2
    assert fc.scenario_of(fc.CampaignSettings(), 1) == "dissection"
    with pytest.raises(ValueError, match="needs the twin"):
        fc.CampaignSettings(backend="fake", scenario="energy")


def test_twin_runs_take_faults_with_energy_on_and_every_invariant_holds(
        campaign: tuple[fc.CampaignReport, Path]) -> None:
    report, keep = campaign
    totals = report.totals()
    assert totals["runs"] == RUNS
    assert totals["runs_by_scenario"] == {"energy": RUNS}
    logs = {run.index: read_events(keep / f"run-{run.index:05d}").events for run in report.runs}
    # the report counts what the logs say: fault.inject records with energy_on
    energised = {i for i, events in logs.items()
                 if any(e["event"] == "fault.inject" and e["energy_on"] for e in events)}
    assert {r.index for r in report.runs if r.energised_fault} == energised
    assert totals["runs_energy_on_at_fault"] == len(energised)
    assert totals["faults_energy_on"] == sum(
        e["event"] == "fault.inject" and e["energy_on"] for ev in logs.values() for e in ev)
    assert len(energised) >= RUNS // 2, totals  # a meaningful fraction, not an accident
    assert totals["runs_energy_on_at_fault_violations"] == 0, report.render()
    falsifying = 0
    for run in report.runs:
        if run.index not in energised:
            continue
        assert run.error == "", run.error
        assert all(r.ok for r in run.results), [r.summary() for r in run.results]
        events = logs[run.index]
        # every fault was timed from the run's first energy-on
        (origin,) = [e for e in events if e["event"] == "fault.origin"]
        first_on = next(e for e in events if e["event"] == "energy.on")
        assert origin["cause"] == "first energy-on"
        assert origin["t"] == first_on["t"]
        period = 0.1  # config/run.yaml: 10 Hz
        for inject in [e for e in events if e["event"] == "fault.inject" and e["energy_on"]]:
            if not inject["falsifies"]:
                continue  # track loss, the rogue request: no interlock made false
            falsifying += 1
            off = _open_activation_off(events, inject)
            assert off is not None, inject
            seen_by = inject["tick"] + 1 + math.ceil(inject["grace_s"] / period - 1e-9)
            assert off["tick"] <= seen_by, (inject, off)
        # each trip while energy was on: off in the trip's own tick
        on = False
        for event in events:
            if event["event"] == "energy.on":
                on = True
            elif event["event"] == "energy.off":
                on = False
            elif on and (event["event"] in TRIPS or (event["event"] == "run.state"
                                                      and event["new"] != "running")):
                off = _open_activation_off(events, event)
                assert off is not None, event
                assert off["tick"] == event["tick"], (event, off)
        # arms held once the run ended: a safe hold for each, nothing else
        stop = [e for e in events if e["event"] == "run.state"][-1]
        assert stop["new"] in ("failed", "faulted", "aborted", "succeeded"), stop
        after = [e for e in events if e["seq"] > stop["seq"] and e["event"] == "motion.command"]
        assert {e["device"] for e in after if e["kind"] == "safe_hold"} >= {"PSM1", "PSM2"}
        assert [e for e in after if e["kind"] != "safe_hold"] == []
        assert events[-1]["event"] == "run.end"
    assert falsifying >= 1
