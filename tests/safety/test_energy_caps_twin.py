"""DESIGN §8.8's per-round and total energy caps, broken in the twin.

``tests/energy/test_energy_controller.py`` proves the caps on a manual clock; here a real
:class:`~executive.session.Session` runs on the MuJoCo twin (the harness of
``test_guards_twin.py``) under ``config/run.yaml`` with its energy caps made small (1 s
continuous, 2 s per round, 3 s in total), and short trees of ``repeat`` rounds of ``energize``
inside an energy guard drive the controller into each cap. Each cap has two tests over one
twin run:

* the cut: the activation in progress ends mid-pulse in the tick the cap falls due (the twin
  ESU's own output ends at the off edge, exactly the cap delivered), the off edge names the
  cap, and the twin ESU never delivers more than the cap;
* the reaction, as in the other twin guard tests: the energize skill fails on the cap's
  refusal (naming the on-time and the cap), the run ends ``failed``, nothing is switched on
  after the cut and the arms are held.

Found by these tests and fixed (2026-12-17, ``docs/safety.md`` row 8): after a per-round or
total cap had cut an activation, the controller granted the next request again, because the
cut's on-time sums to a hair under the cap (0.8000000000000005 + 0.8999999999999562 +
0.29999999999996696 s = 1.99999999999988 s for a 2 s cap) and ``_limit_refusal_locked`` in
``executive/energy.py`` compares it with the cap without the ``CLOCK_EPSILON`` that
``_cap_reached_locked`` allows (it now does). Each such grant switched the unit on in the
tick's request and off again at the tick's ``end_tick`` (zero twin time, a few milliseconds of
real time on a unit), every ``min_off_gap`` + one tick, and the skill never saw the cap: the
round ran on until the run's ``max_duration``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from executive.config import RunConfig, load_run_config
from tests.safety import test_guards_twin as guards_twin
from tests.safety.test_guards_twin import TwinRun, assert_safe_reaction, node_failure, run_twin
from tests.safety.test_guards_twin_more import (
    energize,
    energy_guard,
    host_intervals,
    tree,
    with_timeout,
)

#: The caps of these tests (config/run.yaml: 1 s, 30 s, 300 s).
CONTINUOUS, PER_ROUND, TOTAL = 1.0, 2.0, 3.0
EPS = 1e-6



def _small_caps(monkeypatch: pytest.MonkeyPatch) -> None:
    """``run_twin`` loads config/run.yaml with the energy caps above."""
    def with_small_caps(path: Path) -> RunConfig:
        data = load_run_config(path).model_dump()
        data["energy"].update(max_continuous=CONTINUOUS, max_per_round=PER_ROUND,
                              max_total=TOTAL)
        return RunConfig.model_validate(data)

    monkeypatch.setattr(guards_twin, "load_run_config", with_small_caps)


def _twin_run(factory: pytest.TempPathFactory, name: str, root: dict[str, Any],
              max_duration: float) -> Iterator[TwinRun]:
    with pytest.MonkeyPatch.context() as monkeypatch:
        _small_caps(monkeypatch)
        yield run_twin(factory.mktemp(name), monkeypatch, tree(root, name),
                       max_duration=max_duration)


def rounds(body: dict[str, Any], count: int) -> dict[str, Any]:
    """``count`` rounds of ``body``: each pass of a ``repeat`` starts an energy round."""
    return {"repeat": {"name": "rounds", "count": count, "child": body}}


@pytest.fixture(scope="module")
def round_cap_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TwinRun]:
    # 0.8 s pulses (0.9 s when the tick clock's drift makes 0.8 read 0.7999…) with 250 ms gaps:
    # the round's third pulse reaches 2 s mid-pulse, where neither the continuous cap nor the
    # skill's max_on ends it: only the round cap can. The cap falls due at 2.6 s; a skill that
    # fails on the cap's refusal ends the run by 3 s.
    body = energy_guard([], with_timeout(energize("0.8 s"), "6 s"))
    yield from _twin_run(tmp_path_factory, "round_cap", rounds(body, 2), max_duration=3.5)


@pytest.fixture(scope="module")
def total_cap_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TwinRun]:
    # Rounds of 1.5 s (a wait ends each, stopping energize): 1-1.2 s of energy each, under the
    # 2 s round cap, so the rounds go on until the run's total reaches 3 s, mid-pulse in the
    # third round (at 4.4 s).
    body = energy_guard([], {"parallel": {"name": "cut", "policy": "one", "children": [
        energize("0.8 s"),
        {"skill": "wait", "name": "round_time", "params": {"duration": "1.5 s"}}]}})
    yield from _twin_run(tmp_path_factory, "total_cap", rounds(body, 5), max_duration=5.5)


# ------------------------------------------------------------------------------ helpers


def per_round_on_time(run: TwinRun) -> dict[str, float]:
    """The twin ESU's own on-time per round (s), the rounds from the ``energy.round`` edges."""
    starts = [(float(e["t"]), str(e["label"])) for e in run.named("energy.round")]
    out: dict[str, float] = {}
    for interval in host_intervals(run):
        assert interval.end is not None, interval
        label = next(lbl for t, lbl in reversed(starts) if t <= interval.start + EPS)
        out[label] = out.get(label, 0.0) + float(interval.end - interval.start)
    return out


def first_cut(run: TwinRun, cause: str) -> dict[str, Any]:
    cuts = [e for e in run.named("energy.off") if e["cause"] == cause]
    assert cuts, run.named("energy.off")
    return cuts[0]


def delivered_until(run: TwinRun, t: float) -> float:
    """The twin ESU's on-time (s) in the intervals that started before ``t``."""
    return sum(float(iv.end - iv.start) for iv in host_intervals(run)
               if iv.end is not None and iv.start < t - EPS)


def assert_cut_in_the_tick_the_cap_fell_due(run: TwinRun, cut: dict[str, Any],
                                            cap: float) -> None:
    """The twin ESU stopped at the cut's instant with exactly ``cap`` delivered, mid-pulse:
    the cap fell due on that tick (pulses start and end on ticks), not a tick later."""
    assert not run.delivering
    assert run.open_activations == 0
    ended = [iv for iv in host_intervals(run) if iv.end is not None
             and abs(iv.end - cut["t"]) < EPS and iv.end - iv.start > EPS]
    assert len(ended) == 1, host_intervals(run)
    assert ended[0].end - ended[0].start == pytest.approx(cut["duration"], abs=EPS)
    assert EPS < cut["duration"] < CONTINUOUS - 0.1  # mid-pulse
    assert delivered_until(run, cut["t"]) == pytest.approx(cap, abs=EPS)


# ---------------------------------------------------------------------- the per-round cap


def test_the_per_round_cap_cuts_the_twin_esu_in_the_tick_it_falls_due(
        round_cap_run: TwinRun) -> None:
    run = round_cap_run
    (init,) = run.named("energy.init")
    assert init["limits"]["max_per_round"] == PER_ROUND
    assert [e["label"] for e in run.named("energy.round")] == ["rounds#1"]
    cut = first_cut(run, "round_cap")
    assert cut["reason"] == f"round cap {PER_ROUND} s reached"
    assert_cut_in_the_tick_the_cap_fell_due(run, cut, PER_ROUND)
    # whatever follows, the twin ESU never delivers more than the cap in the round
    assert per_round_on_time(run)["rounds#1"] <= PER_ROUND + EPS


def test_after_the_per_round_cap_energy_stays_off_and_the_round_fails(
        round_cap_run: TwinRun) -> None:
    run = round_cap_run
    cut = first_cut(run, "round_cap")
    assert not [e for e in run.named("energy.on") if e["seq"] > cut["seq"]], \
        "energy switched on again in the round after its cap"
    refused = [e for e in run.named("energy.refused") if e["verdict"] == "round_cap"]
    assert refused, run.named("energy.refused")
    match = re.fullmatch(r"round on-time ([\d.]+) s reached 2\.0 s", refused[0]["detail"])
    assert match is not None, refused[0]["detail"]
    assert float(match.group(1)) == pytest.approx(PER_ROUND, abs=1e-3)
    end = node_failure(run, "zap")
    assert re.match(r"energy refused \(round_cap\) after 3 pulses, [\d.]+ s on: round on-time "
                    r"2\.000 s reached 2\.0 s", end["detail"]), end["detail"]
    assert_safe_reaction(run, end, "failed")


# -------------------------------------------------------------------------- the total cap


def test_the_total_cap_cuts_the_twin_esu_across_rounds_in_the_tick_it_falls_due(
        total_cap_run: TwinRun) -> None:
    run = total_cap_run
    (init,) = run.named("energy.init")
    assert init["limits"]["max_total"] == TOTAL
    cut = first_cut(run, "total_cap")
    assert cut["reason"] == f"total cap {TOTAL} s reached"
    assert_cut_in_the_tick_the_cap_fell_due(run, cut, TOTAL)
    # the total spans three rounds, none of which reached its own cap: the per-round count
    # started again each round (2 s would have cut the second round otherwise)
    on_time = per_round_on_time(run)
    assert [label for label in on_time][:3] == ["rounds#1", "rounds#2", "rounds#3"], on_time
    assert all(t < PER_ROUND - 0.5 for t in on_time.values()), on_time
    assert on_time["rounds#1"] + on_time["rounds#2"] > PER_ROUND
    assert not [e for e in run.named("energy.off") if e["cause"] == "round_cap"]
    # whatever follows, the twin ESU never delivers more than the cap in the run
    assert sum(on_time.values()) <= TOTAL + EPS


def test_after_the_total_cap_energy_stays_off_and_the_run_fails(
        total_cap_run: TwinRun) -> None:
    run = total_cap_run
    cut = first_cut(run, "total_cap")
    assert not [e for e in run.named("energy.on") if e["seq"] > cut["seq"]], \
        "energy switched on again after the run's total cap"
    refused = [e for e in run.named("energy.refused") if e["verdict"] == "total_cap"]
    assert refused, run.named("energy.refused")
    match = re.fullmatch(r"total on-time ([\d.]+) s reached 3\.0 s", refused[0]["detail"])
    assert match is not None, refused[0]["detail"]
    assert float(match.group(1)) == pytest.approx(TOTAL, abs=1e-3)
    end = node_failure(run, "zap")
    assert "energy refused (total_cap)" in end["detail"], end["detail"]
    assert "total on-time 3.000 s reached 3.0 s" in end["detail"], end["detail"]
    assert_safe_reaction(run, end, "failed")
