"""Defects the campaign found, now fixed: each test reproduces one finding and guards the fix.

Each reproduces one finding deterministically (see docs/faults.md, "Findings").
"""

from __future__ import annotations

from pathlib import Path

from sim import fault_campaign as fc


def run(tmp_path: Path, plan: list[fc.Injection]) -> fc.RunResult:
    trees = fc.load_trees(fc.TREE, tmp_path)
    return fc.run_one(0, 0, fc.CampaignSettings(), trees, tmp_path, plan=plan)


def test_a_lost_esu_link_still_ends_the_audit_log(tmp_path: Path) -> None:
    result = run(tmp_path, [fc.Injection("esu_disconnect", 5.0, 1.0, "", False)])
    assert result.outcome == "faulted"
    assert result.error == ""
    assert result.violations == 0


def test_a_nan_scene_mid_energy_switches_energy_off_within_a_tick(tmp_path: Path) -> None:
    result = run(tmp_path, [fc.Injection("nan_cloud", 32.0, 2.0, "", True)])
    interlocks = next(r for r in result.results if r.name == "energy_interlocks")
    assert interlocks.ok, interlocks.violations


def test_metrics_never_take_the_run_end_record_down(tmp_path: Path) -> None:
    trees = fc.load_trees(fc.TREE, tmp_path)
    result = fc.run_one(13, 0, fc.CampaignSettings(), trees, tmp_path)
    assert result.error == ""


def test_a_link_glitch_met_by_a_pause_faults_the_run(tmp_path: Path) -> None:
    # Found by `surgex fault-campaign --runs 1000 --seed 2026` (run 499): the glitch's one
    # failed call was the pause's off; force_off retried it, the energy was off, and the run
    # resumed and succeeded on a link that had failed (final_state: "esu_glitch demands
    # faulted, the run became succeeded"). The absorbed error is now raised at the next tick.
    result = run(tmp_path, [fc.Injection("esu_glitch", 30.0, 0.8, "psm2", True),
                            fc.Injection("pause_resume", 30.0, 1.6, "psm1", True)])
    assert result.injected == {"esu_glitch": 1, "pause_resume": 1}
    assert result.energy_on_at_fault == {"esu_glitch": 1, "pause_resume": 1}
    assert result.outcome == "faulted", result.reason
    assert "failed while being switched off (pause)" in result.reason
    assert result.violations == 0
