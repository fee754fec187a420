"""The fault campaign in ``make test``: 50 fake-backend runs of the full tree and 5 twin runs.

Every run's invariants are checked by the campaign itself; a violation makes the command exit
1. Known findings still open would be listed in KNOWN below, by signature, each pinned by a
test in ``test_known_findings.py``; the three the campaign first found are fixed, so none is
allowed now.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from sim import fault_campaign as fc

#: Finding → how its violations read (run error or violation message fragments).
#: Known findings still open, by error signature (all three the campaign found are fixed; see
#: test_known_findings.py). A violation matching none of these fails the test.
KNOWN: dict[str, str] = {}


def unexplained(report: fc.CampaignReport) -> list[str]:
    """Violations that match no known finding."""
    left = []
    for run in report.runs:
        crash_known = any(sig in run.error for sig in KNOWN.values()) if run.error else True
        for result in run.results:
            for violation in result.violations:
                if result.name == "log_complete" and run.error and crash_known:
                    continue  # a crash of a known kind leaves no run.end
                if any(sig in violation.message for sig in KNOWN.values()):
                    continue
                left.append(f"run {run.index} [{result.name}] {violation.message}")
        if run.error and not crash_known:
            left.append(f"run {run.index} crashed: {run.error}")
    return left


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="surgex")
    fc.register_cli(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_the_cli_runs_a_short_campaign_and_exits_non_zero_exactly_on_violations(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = parse(["fault-campaign", "--runs", "50", "--seed", "11", "--backend", "fake",
                  "--jobs", "1", "--json", str(tmp_path / "totals.json")])
    report_holder: list[fc.CampaignReport] = []
    original = fc.run_campaign

    def keep(*a: object, **k: object) -> fc.CampaignReport:
        report = original(*a, **k)  # type: ignore[arg-type]
        report_holder.append(report)
        return report

    fc.run_campaign = keep  # type: ignore[assignment]
    try:
        rc = args.func(args)
    finally:
        fc.run_campaign = original  # type: ignore[assignment]
    report = report_holder[0]
    printed = capsys.readouterr().out
    totals = report.totals()
    assert rc == (1 if report.violations else 0)
    assert totals["runs"] == 50
    assert "invariant violations" in printed
    assert "outcomes" in printed
    assert unexplained(report) == []
    # the mix: every fault kind was injected, and the runs ended every which way
    assert all(totals["faults_by_kind"][kind] > 0 for kind in fc.FAULT_KINDS), totals
    assert {"succeeded", "aborted", "faulted", "failed"} <= set(totals["outcomes"]), totals
    assert totals["energy_on_s"] > 0
    assert (tmp_path / "totals.json").exists()


def test_jobs_other_than_one_are_refused() -> None:
    args = parse(["fault-campaign", "--runs", "1", "--jobs", "2"])
    assert args.func(args) == 2


@pytest.mark.slow
def test_five_twin_runs_under_faults() -> None:
    report = fc.run_campaign(5, 3, fc.CampaignSettings(backend="sim"))
    assert len(report.runs) == 5
    assert sum(report.totals()["faults_by_kind"].values()) >= 5
    assert unexplained(report) == []
