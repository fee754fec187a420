"""The main job, end to end in the digital twin, on one seed, with oracle perception.

The full tree (trees/cholecystectomy_dissection.yaml) runs through the same Session the CLI
builds: align the forceps, approach, grasp, pull until the boundary is linear, align the hook,
the surgeon's checkpoint (auto-confirmed), then dissection rounds with energy. The run is cut
at 75 s of twin time to keep ``make test`` short: by then it has pulled, aligned and cut
through at least one round.

What it proves: the paper's procedure goes through in the twin; energy is delivered only
inside the interlocks and caps, judged from the audit log alone; the metrics come out.

What it does not: the whole dissection to separation, which takes 2-4 minutes of wall time
per seed; the success bar is measured by the held-out evaluation in docs/status.md, not here.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from executive.config import RunConfig, load_run_config
from executive.invariants import check_energy_caps, check_energy_interlocks, check_event_log
from executive.recorder import read_events
from executive.session import Session

ROOT = Path(__file__).resolve().parents[2]
SEED = 4  # not one of the evaluation seeds (10-19)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Session]:
    config = load_run_config(ROOT / "config/run.yaml")
    config = RunConfig.model_validate({**config.model_dump(), "autonomy": "full",
                                       "max_duration": 75.0})
    out = tmp_path_factory.mktemp("twin") / "run"
    session = Session.create(ROOT / "trees/cholecystectomy_dissection.yaml", config, seed=SEED,
                             out=out)
    session.run()
    return out, session


def ends(events: list[dict[str, object]], name: str) -> list[dict[str, object]]:
    return [e for e in events if e["event"] == "node.end" and str(e["node"]).endswith(name)]


def test_the_forceps_grasps_and_pulls_the_boundary_straight(run: tuple[Path, Session]) -> None:
    events = read_events(run[0]).events
    for name in ("align_forceps", "approach_grasp_point", "grasp_gallbladder", "align_hook"):
        done = ends(events, name)
        assert done, f"{name} never ended"
        assert done[0]["reason"] == "succeeded", done[0]
    pull = ends(events, "pull_straight")[0]
    assert pull["reason"] == "succeeded", pull
    assert "< 0.50 mm" in str(pull["detail"])


def test_dissection_rounds_cut_attachments_with_energy(run: tuple[Path, Session]) -> None:
    metrics = json.loads((run[0] / "metrics.json").read_text())
    assert metrics["rounds"] >= 1
    assert metrics["energy_on_s"] > 1.0
    assert metrics["separation_fraction"] >= 0.4  # twin ground truth: attachments released
    first = metrics["per_round"][0]
    # The paper's consistency figure is computed (it came out null for every round before the
    # spline was fitted to slice means). Its value is not asserted: the bar (mean <= 0.5 mm) is
    # met on some seeds and not on others (docs/status.md).
    assert first["rmse_mm"] is not None
    assert first["rmse_mm"] > 0.0
    assert first["distance_mm"] > 10.0
    assert metrics["tip_error_mm"] < 2.0  # the executive's belief of the hook vs the truth


def test_energy_was_only_ever_on_inside_the_interlocks_and_caps(
        run: tuple[Path, Session]) -> None:
    log = read_events(run[0])
    events = log.events
    period = 1.0 / run[1].config.rate_hz
    requester = next(str(e["requester"]) for e in events if e["event"] == "energy.on")
    guard = requester.partition("/energy_interlocks/")[0] + "/energy_interlocks"
    for result in (check_event_log(log),
                   check_energy_interlocks(events, period=period, energy_guards=[guard]),
                   check_energy_caps(events, period=period)):
        assert result.ok, result.summary() + "".join(f"\n  {v.message}" for v in
                                                       result.violations)


def test_the_run_ends_safe_and_says_why(run: tuple[Path, Session]) -> None:
    events = read_events(run[0]).events
    end = events[-1]
    assert end["event"] == "run.end"
    assert end["outcome"] in ("succeeded", "failed", "aborted")
    assert any(e["event"] == "safety.make_safe" for e in events[-10:])
    assert not run[1].backend.energy_unit.state().value.on
