"""``pull_until_linear``: stepwise pull until the boundary deviation settles below 0.5 mm."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable

import numpy as np

from executive.supervisor import RunState
from executive.testing import Rig, make_scene
from perception.scene import Scene
from tests.skills.kit import (
    LATENCY,
    LiveScenes,
    camera_tip,
    end_of,
    one_skill_tree,
    preempted_tree,
    rig_with,
    run,
    safe_stops,
    stale,
)

START_Z = 0.095
PULL = {"arm": "psm2", "along": "-z", "max_deviation": "0.5 mm", "step": "1 mm",
        "max_total": "10 mm", "settle_frames": 3, "outlier": "3 mm", "speed": "5 mm/s"}
#: make_scene's mean deviation per metre of sagitta (linear in the sagitta).
PER_SAGITTA = float(make_scene(0.0, shape="curved", sagitta=0.001).boundary_deviation or 0) / 1e-3


def tissue(deviation_at: Callable[[float], float]) -> Callable[[float, Rig | None], Scene]:
    """A boundary whose deviation is a function of how far the forceps has pulled."""

    def build(t: float, rig: Rig | None) -> Scene:
        pulled = 0.0 if rig is None else START_Z - float(camera_tip(rig, "psm2")[2])
        sagitta = max(deviation_at(pulled), 0.0) / PER_SAGITTA
        return make_scene(t, shape="curved", sagitta=sagitta, latency=LATENCY)

    return build


def straightening(pulled: float) -> float:
    return 0.0015 - 0.25 * pulled  # 1.5 mm, 0.25 mm less per mm pulled


def holding(tree: str, scenes: LiveScenes, **options: object) -> Rig:
    rig = rig_with(tree, scenes, **options)  # type: ignore[arg-type]
    rig.arms["psm2"].jaw.holding_tissue = True  # closed on tissue: effort shows
    return rig


def test_pulls_in_steps_until_linear_for_settle_frames() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", PULL), LiveScenes(tissue(straightening))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    tip = camera_tip(rig, "psm2")
    pulled = START_Z - tip[2]
    assert 0.004 - 1e-4 <= pulled <= 0.005 + 1e-4  # < 0.5 mm needs > 4 mm of pull
    assert np.allclose(tip[:2], [-0.01, 0.0], atol=1e-9)  # along -z only
    detail = end_of(rig)["detail"]
    assert detail.startswith("boundary linear: deviation")
    assert "for 3 Scenes" in detail


def test_fails_at_max_total_with_the_deviations_seen() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", {**PULL, "max_total": "3 mm"}),
                      LiveScenes(tissue(lambda pulled: 0.0015))))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("max_total 3.0 mm reached with deviation 1.50 mm")
    assert "pulling 3.0 mm along -z" in detail
    assert START_Z - camera_tip(rig, "psm2")[2] <= 0.003 + 1e-6


def test_an_outlier_deviation_takes_no_step() -> None:
    # Every Scene reads 4 mm (> 3 mm outlier): no step is ever taken; the timeout ends it.
    rig = run(holding(one_skill_tree("pull_until_linear", PULL, timeout="2 s"),
                      LiveScenes(tissue(lambda pulled: 0.004))))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert not rig.arms["psm2"].servo_goals


def test_outliers_among_good_frames_are_skipped_and_reset_the_run() -> None:
    def flicker(t: float, rig: Rig | None) -> Scene:
        frame = round(t * 10)
        dev = 0.004 if frame % 3 == 0 else 0.0002  # every third Scene an outlier
        return make_scene(t, shape="curved", sagitta=dev / PER_SAGITTA, latency=LATENCY)

    rig = holding(one_skill_tree("pull_until_linear", PULL), LiveScenes(flicker)).start()
    rig.tick(60)
    # two good frames between outliers never make three in a row; no step is taken either
    assert rig.state is RunState.RUNNING
    assert not rig.arms["psm2"].servo_goals
    two = run(holding(one_skill_tree("pull_until_linear", {**PULL, "settle_frames": 2}),
                      LiveScenes(flicker)))
    assert two.state is RunState.SUCCEEDED


def test_fails_when_the_grasp_is_lost_mid_pull() -> None:
    rig = holding(one_skill_tree("pull_until_linear", PULL), LiveScenes(tissue(straightening)))
    rig.start()
    rig.tick(8)
    rig.arms["psm2"].jaw.holding_tissue = False  # slipped or tore: closed, no effort
    rig.tick_until(lambda r: r.state.terminal, max_ticks=20)
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("grasp lost (slipped or torn) after pulling")


def test_fails_when_the_boundary_is_lost() -> None:
    scenes = LiveScenes(lambda t, rig: dataclasses.replace(
        make_scene(t, latency=LATENCY), boundary_points=np.zeros((0, 3)),
        boundary_deviation=None))
    rig = run(holding(one_skill_tree("pull_until_linear", PULL), scenes))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("boundary lost for 3 Scenes")


def test_fails_on_a_stale_scene() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", PULL), LiveScenes(stale(1.0))))
    assert rig.state is RunState.FAILED
    assert "stale" in end_of(rig)["detail"]


def test_times_out_safely() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", {**PULL, "speed": "0.5 mm/s"},
                                     timeout="1.5 s"), LiveScenes(tissue(straightening))))
    assert rig.state is RunState.FAILED
    assert rig.named("timeout.expired")
    assert len(safe_stops(rig)) == 1
    assert rig.arms["psm2"].commands[-1].kind == "hold"


def test_preempted_runs_its_safe_stop() -> None:
    rig = run(holding(preempted_tree("pull_until_linear", PULL, after="0.5 s"),
                      LiveScenes(tissue(straightening))))
    assert end_of(rig)["reason"] == "preempted"
    assert safe_stops(rig)[0]["arms"] == ["psm2"]
    assert rig.arms["psm2"].commands[-1].kind == "hold"


# Bug (twin, seed 3): the bow read 3.0-3.4 mm before the pull, above the absolute 3 mm outlier
# test, so every Scene was skipped as an outlier, no step was ever taken and the pull timed out.
JUMP = {**PULL, "outlier": "6 mm", "outlier_jump": "1.5 mm", "max_total": "15 mm"}


def test_a_bow_larger_than_the_authors_outlier_is_pulled_with_the_jump_test() -> None:
    def big_bow(pulled: float) -> float:
        return 0.0035 - 0.35 * pulled  # 3.5 mm, straight after 10 mm

    rig = run(holding(one_skill_tree("pull_until_linear", JUMP), LiveScenes(tissue(big_bow))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert START_Z - camera_tip(rig, "psm2")[2] > 0.008
    assert "0 outliers skipped" in end_of(rig)["detail"]


def test_the_jump_test_still_skips_a_spike() -> None:
    def spiky(t: float, rig: Rig | None) -> Scene:
        frame = round(t * 10)
        dev = 0.0045 if frame % 4 == 0 else 0.0002  # one spike in four Scenes
        return make_scene(t, shape="curved", sagitta=dev / PER_SAGITTA, latency=LATENCY)

    rig = holding(one_skill_tree("pull_until_linear", {**JUMP, "settle_frames": 5}),
                  LiveScenes(spiky)).start()
    rig.tick(60)
    assert rig.state is RunState.RUNNING  # spikes break every run of five good frames ...
    assert not rig.arms["psm2"].servo_goals  # ... and take no step
    two = run(holding(one_skill_tree("pull_until_linear", {**JUMP, "settle_frames": 2}),
                      LiveScenes(spiky)))
    assert two.state is RunState.SUCCEEDED


# Twin (seeds 10-19): the deviation bottoms out at 0.4-1 mm and rises again as the pull goes on,
# so a pull run to its cap ended worse than at its best, and failed.
def v_shaped(bottom: float, at: float) -> Callable[[float], float]:
    """Straightens 0.3 mm per mm down to ``bottom`` at ``at`` metres, then bends back."""
    return lambda pulled: bottom + 0.3 * abs(pulled - at)


ACCEPT = {**PULL, "accept_deviation": "1 mm", "overshoot": "0.3 mm", "overshoot_steps": 2}


def test_past_its_best_the_pull_returns_there_and_accepts_below_accept_deviation() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", ACCEPT),
                      LiveScenes(tissue(v_shaped(0.0008, 0.004)))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert abs(START_Z - camera_tip(rig, "psm2")[2] - 0.004) < 1e-4  # back at the bottom
    detail = end_of(rig)["detail"]
    assert detail.startswith("boundary accepted: past its best, back at the best pull 4.0 mm")
    assert "0.50 mm not reached" in detail
    # It went at least overshoot_steps steps past the bottom before it came back.
    deepest = START_Z - min(goal.position[2] for goal in rig.arms["psm2"].servo_goals)
    assert deepest >= 0.006 - 1e-6


def test_at_the_cap_the_pull_returns_to_its_best_too() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", {**ACCEPT, "max_total": "5 mm"}),
                      LiveScenes(tissue(v_shaped(0.0007, 0.0045)))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert end_of(rig)["detail"].startswith("boundary accepted: cap reached, back at the best pull")


def test_a_best_above_accept_deviation_fails_back_at_that_best() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", {**ACCEPT, "max_total": "5 mm"}),
                      LiveScenes(tissue(v_shaped(0.0012, 0.003)))))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert detail.startswith("cap reached, back at the best pull 3.0 mm (lowest 1.20 mm")
    assert "≥ 1.00 mm" in detail
    # not left 5 mm on: back where it was best
    assert abs(START_Z - camera_tip(rig, "psm2")[2] - 0.003) < 1e-4


def test_a_return_that_no_longer_reads_below_accept_deviation_fails() -> None:
    """Tissue with memory: after the overshoot the bottom is not there any more."""
    overshot = {"done": False}

    def hysteresis(pulled: float) -> float:
        if pulled >= 0.006 - 1e-6:
            overshot["done"] = True
        return 0.0015 if overshot["done"] else v_shaped(0.0008, 0.004)(pulled)

    rig = run(holding(one_skill_tree("pull_until_linear", ACCEPT), LiveScenes(tissue(hysteresis))))
    assert rig.state is RunState.FAILED
    detail = end_of(rig)["detail"]
    assert "back at the best pull 4.0 mm" in detail
    assert "median now 1.50 mm" in detail


def test_without_accept_deviation_the_papers_rule_pulls_to_the_cap() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", {**PULL, "max_total": "8 mm"}),
                      LiveScenes(tissue(v_shaped(0.0008, 0.004)))))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("max_total 8.0 mm reached")


# A plateau: tension that no longer straightens the boundary only brings the tear nearer (twin
# seed 20 read 0.57-0.60 mm for its last six steps and tore at 19 mm).
PLATEAU = {**ACCEPT, "plateau_steps": 3, "plateau_gain": "0.05 mm"}


def levels_off(at: float, pulled_to: float) -> Callable[[float], float]:
    """Straightens 0.3 mm per mm from 1.5 mm until it reads ``at``, then stays there."""
    return lambda pulled: max(at, 0.0015 - 0.3 * pulled) if pulled < pulled_to else at


def test_on_a_plateau_below_accept_deviation_the_pull_stops_and_returns_to_its_best() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", PLATEAU),
                      LiveScenes(tissue(levels_off(0.0006, 1.0)))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    detail = end_of(rig)["detail"]
    assert detail.startswith("boundary accepted: on a plateau, back at the best pull 3.0 mm")
    # three steps that gained nothing, then back; not on to the 10 mm cap
    deepest = START_Z - min(goal.position[2] for goal in rig.arms["psm2"].servo_goals)
    assert abs(deepest - 0.006) < 1e-6
    assert abs(START_Z - camera_tip(rig, "psm2")[2] - 0.003) < 1e-4


def test_a_plateau_above_accept_deviation_is_pulled_on() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", PLATEAU),
                      LiveScenes(tissue(levels_off(0.0012, 1.0)))))
    assert rig.state is RunState.FAILED
    deepest = START_Z - min(goal.position[2] for goal in rig.arms["psm2"].servo_goals)
    assert abs(deepest - 0.010) < 1e-6  # more tension might still have straightened it
    assert end_of(rig)["detail"].startswith("cap reached, back at the best pull")


def test_a_slow_steady_descent_is_no_plateau() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear", PLATEAU),
                      LiveScenes(tissue(lambda pulled: 0.0009 - 0.1 * pulled))))
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert end_of(rig)["detail"].startswith("boundary linear")


def test_plateau_steps_without_accept_deviation_keeps_the_papers_rule() -> None:
    rig = run(holding(one_skill_tree("pull_until_linear",
                                     {**PULL, "max_total": "8 mm", "plateau_steps": 3}),
                      LiveScenes(tissue(levels_off(0.0006, 1.0)))))
    assert rig.state is RunState.FAILED
    assert end_of(rig)["detail"].startswith("max_total 8.0 mm reached")


def retried_pull(params: dict[str, object]) -> Rig:
    """The pull in a retry of two (a 0.3 s wait between), on a boundary that reads 0.8 mm
    however far it is pulled, started and holding."""
    leaf = {"skill": "pull_until_linear", "name": "under_test", "params": params}
    tree = json.dumps({"name": "t", "version": 1, "root": {"retry": {
        "name": "attempts", "attempts": 2,
        "recovery": {"skill": "wait", "name": "regrasp", "params": {"duration": "0.3 s"}},
        "child": {"timeout": {"duration": "30 s", "child": leaf}}}}})
    return holding(tree, LiveScenes(tissue(lambda pulled: 0.0008))).start()


def test_after_a_tear_the_next_pull_stops_tear_margin_short_of_where_it_tore() -> None:
    # The same tissue tears at the same tension: the second grasp is pulled 2 mm less far than
    # the first one tore at, and the cap takes it back to its best (twin seed 83 tore twice at
    # 19-20 mm on a boundary that read 0.63-0.68 mm there).
    rig = retried_pull({**ACCEPT, "max_total": "10 mm", "tear_margin": "2 mm"})
    rig.tick_until(lambda r: START_Z - camera_tip(r, "psm2")[2] >= 0.006, max_ticks=600)
    rig.arms["psm2"].jaw.holding_tissue = False  # torn
    rig.tick_until(lambda r: bool(r.named("retry.failed_attempt")), max_ticks=20)
    torn = end_of(rig)["detail"]
    assert torn.startswith("grasp lost (slipped or torn)")
    assert "later pulls stop 2.0 mm short of it" in torn
    second_start = START_Z - camera_tip(rig, "psm2")[2]
    rig.arms["psm2"].jaw.holding_tissue = True  # grasped again
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    detail = end_of(rig)["detail"]
    assert detail.startswith("boundary accepted: cap reached (4.")
    assert "the grasp tore at 6." in detail
    deepest = START_Z - min(goal.position[2] for goal in rig.arms["psm2"].servo_goals)
    assert deepest - second_start <= 0.0045  # the second pull went about 4 mm, not 10 mm


def test_without_tear_margin_a_tear_is_not_remembered() -> None:
    rig = retried_pull({**ACCEPT, "max_total": "10 mm"})
    rig.tick_until(lambda r: START_Z - camera_tip(r, "psm2")[2] >= 0.006, max_ticks=600)
    rig.arms["psm2"].jaw.holding_tissue = False
    rig.tick_until(lambda r: bool(r.named("retry.failed_attempt")), max_ticks=20)
    second_start = START_Z - camera_tip(rig, "psm2")[2]
    rig.arms["psm2"].jaw.holding_tissue = True
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert end_of(rig)["detail"].startswith("boundary accepted: cap reached, back at")
    deepest = START_Z - min(goal.position[2] for goal in rig.arms["psm2"].servo_goals)
    assert deepest - second_start >= 0.0095  # the whole max_total again


def test_a_bite_that_slips_off_before_tear_min_pull_is_not_remembered() -> None:
    rig = retried_pull({**ACCEPT, "max_total": "10 mm", "tear_margin": "2 mm",
                        "tear_min_pull": "5 mm"})
    rig.tick_until(lambda r: START_Z - camera_tip(r, "psm2")[2] >= 0.002, max_ticks=600)
    rig.arms["psm2"].jaw.holding_tissue = False  # slips off after 2 mm: a poor bite
    rig.tick_until(lambda r: bool(r.named("retry.failed_attempt")), max_ticks=20)
    assert "later pulls stop" not in end_of(rig)["detail"]
    second_start = START_Z - camera_tip(rig, "psm2")[2]
    rig.arms["psm2"].jaw.holding_tissue = True
    run(rig)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    deepest = START_Z - min(goal.position[2] for goal in rig.arms["psm2"].servo_goals)
    assert deepest - second_start >= 0.0095  # its whole max_total
