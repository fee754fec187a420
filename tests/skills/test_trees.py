"""The task trees of trees/ run end to end on the fake rig against a scripted tissue model.

The model is deliberately crude — it tests the trees' logic, not tissue physics (the twin in
``sim`` is for that): the boundary's bow shrinks as the forceps pulls along -y (the grasp
mapping's -z in this scene), and a boundary point is cut once the energised hook has dwelt
within 1.5 mm of it for 0.2 s (the twin's cut model); a boundary with fewer than 5 points left
is no boundary at all.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from executive import registry
from executive.devices.interfaces import Wrench
from executive.geometry import Pose
from executive.supervisor import RunState
from executive.testing import Rig, make_scene
from executive.tree.loader import load_tree
from perception.scene import Scene
from tests.skills.kit import LATENCY, LiveScenes, camera_tip
from tests.skills.test_dissection_skills import PROJECTION, SHAPE
from tests.skills.test_expose_map import band

TREES = Path(__file__).resolve().parents[2] / "trees"
PER_SAGITTA = float(make_scene(0.0, shape="curved", sagitta=0.001).boundary_deviation or 0) / 1e-3


class Tissue:
    """Boundary bow from the forceps' pull; cut where the energised hook dwells."""

    def __init__(self, bow: float = 0.0015, floor: float = 0.0002, *, n_points: int = 20,
                 length: float = 0.03, grasp_shift: float = 0.0) -> None:
        self.bow = bow  # the deviation before the pull, metres
        self.floor = floor  # the least the pull can bring it to
        self.n_points, self.length = n_points, length
        self.grasp_shift = grasp_shift  # the grasp point moved this far toward the boundary
        self.cut: set[int] = set()
        self.dwell = np.zeros(n_points)
        self.last_t = 0.0
        self.points = np.zeros((0, 3))  # the latest Scene's whole boundary, cut or not
        self.grasp_y = float(make_scene(0.0, shape="curved").grasp_point[1])  # type: ignore[index]
        self.grasp_y += grasp_shift

    def __call__(self, t: float, rig: Rig | None) -> Scene:
        pulled = 0.0
        if rig is not None and rig.arms["psm2"].jaw.holding_tissue:
            pulled = max(0.0, self.grasp_y - float(camera_tip(rig, "psm2")[1]))
        deviation = max(self.bow - 0.25 * pulled, self.floor)
        scene = make_scene(t, shape="curved", sagitta=deviation / PER_SAGITTA, latency=LATENCY,
                           n_points=self.n_points, length=self.length)
        if self.grasp_shift and scene.grasp_point is not None:
            scene = dataclasses.replace(
                scene, grasp_point=scene.grasp_point + [0.0, self.grasp_shift, 0.0])
        points = self.points = scene.boundary_points
        dt, self.last_t = max(0.0, t - self.last_t), t
        near = np.zeros(points.shape[0], dtype=bool)
        if rig is not None and rig.energy_unit.is_on:
            near = np.linalg.norm(points - camera_tip(rig, "psm1"), axis=1) < 0.0015
        self.dwell = np.where(near, self.dwell + dt, 0.0)
        self.cut.update(int(i) for i in np.flatnonzero(self.dwell >= 0.2))
        keep = [i for i in range(points.shape[0]) if i not in self.cut]
        if len(keep) < 5:
            keep = []
        return dataclasses.replace(scene, boundary_points=points[keep])


def rig_for(name: str, tissue: Tissue | None = None) -> tuple[Rig, Tissue]:
    tissue = tissue or Tissue()
    live = LiveScenes(tissue)
    loaded = load_tree(TREES / name, skills=registry.skills, conditions=registry.conditions)
    assert not loaded.warnings, loaded.warnings
    rig = Rig.from_loaded(loaded, scenes=live)
    live.rig = rig
    rig.arms["psm2"].jaw.holding_tissue = True  # the grasp point holds when the jaws close
    return rig, tissue


def test_grasp_and_pull_tree_grasps_and_straightens_the_boundary() -> None:
    rig, _ = rig_for("grasp_and_pull.yaml")
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=600)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    pulled = [e for e in rig.named("node.end") if e["node"].endswith("pull_straight")]
    assert pulled[-1]["detail"].startswith("boundary linear")
    assert rig.runtime.scene is not None
    assert (rig.runtime.scene.boundary_deviation or 1.0) < 0.0005


def outcomes(rig: Rig, node_suffix: str) -> list[str]:
    """The terminal statuses a node reached, in order (composites and conditions log no end)."""
    return [e["new"] for e in rig.named("node.status")
            if str(e["node"]).endswith(node_suffix) and e["new"] in ("SUCCESS", "FAILURE")]


def test_a_boundary_that_stays_bowed_under_the_pull_is_accepted_at_the_best_pull() -> None:
    """Builtin twin seed 127: capped at 20 mm while still straightening, 1.25 mm at its best;
    the rounds follow the boundary online, so a bowed boundary with the grasp holding goes on."""
    rig, _ = rig_for("grasp_and_pull.yaml", Tissue(bow=0.0015, floor=0.0014))
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=3000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    pulled = [e for e in rig.named("node.end") if e["node"].endswith("pull_straight")]
    assert pulled[-1]["reason"] == "failed"
    assert "back at the best pull" in pulled[-1]["detail"]
    assert outcomes(rig, "accept_bowed_boundary") == ["SUCCESS"]
    assert rig.runtime.scene is not None
    assert 0.0013 < (rig.runtime.scene.boundary_deviation or 0.0) < 0.0025


def test_a_boundary_bowed_beyond_what_the_rounds_follow_fails_the_pull() -> None:
    rig, _ = rig_for("grasp_and_pull.yaml", Tissue(bow=0.0035, floor=0.003))
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=3000)
    assert rig.state is RunState.FAILED
    # checked against the 2.5 mm bound, and refused, on every grasp attempt's pull
    assert outcomes(rig, "bowed_but_followable") == ["FAILURE"]
    assert "cap reached, back at the best pull" in rig.supervisor.reason


def test_a_torn_grasp_is_not_accepted_as_a_bowed_boundary() -> None:
    rig, _ = rig_for("grasp_and_pull.yaml", Tissue(bow=0.0015, floor=0.0014))
    rig.start()
    rig.tick_until(lambda r: any(e["node"].endswith("pull_straight")
                                 for e in r.named("node.start")), max_ticks=1500)
    rig.arms["psm2"].jaw.holding_tissue = False  # the grasp tears during the pull
    rig.tick_until(lambda r: r.state.terminal, max_ticks=3000)
    assert rig.state is RunState.FAILED
    assert outcomes(rig, "still_holding") == ["FAILURE"]
    assert outcomes(rig, "bowed_but_followable") == []  # never asked


def test_grasp_and_pull_retries_a_missed_grasp_through_its_recovery() -> None:
    rig, _ = rig_for("grasp_and_pull.yaml")
    rig.arms["psm2"].jaw.holding_tissue = False
    rig.start()
    rig.tick_until(lambda r: any(e["node"].endswith("fresh_view")
                                 for e in r.named("node.end")), max_ticks=600)
    rig.arms["psm2"].jaw.holding_tissue = True  # the second bite holds
    rig.tick_until(lambda r: r.state.terminal, max_ticks=600)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert [e["attempt"] for e in rig.named("retry.failed_attempt")] == [1]
    recovery = [e["node"].rsplit("/", 1)[-1] for e in rig.named("node.end")
                if "recover_grasp" in e["node"]]
    assert recovery == ["open_jaws", "lift_forceps", "fresh_view"]


def test_cholecystectomy_dissection_runs_to_separation_and_retracts() -> None:
    rig, tissue = rig_for("cholecystectomy_dissection.yaml")
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=2000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert len(tissue.cut) >= 16  # most of the 20 boundary points were cut with energy
    assert rig.energy_unit.on_intervals()
    assert not rig.energy_unit.is_on
    ends = {e["node"].rsplit("/", 1)[-1]: e for e in rig.named("node.end")}
    assert ends["checkpoint_before_energy"]["reason"] == "succeeded"
    first_energy = rig.energy_unit.on_intervals()[0][0]
    confirm_t = next(e["t"] for e in rig.named("node.end")
                     if e["node"].endswith("checkpoint_before_energy"))
    assert confirm_t <= first_energy
    assert ends["retract_hook"]["reason"] == "succeeded"
    assert ends["lift_gallbladder"]["reason"] == "succeeded"
    assert rig.named("round.start")
    # seen separated, and felt free before the run ends (the view alone was fooled twice)
    assert ends["feel_for_attachment"]["reason"] == "succeeded"
    assert ends["feel_for_attachment"]["detail"].startswith("free")
    assert ends["feel_for_attachment"]["t"] <= ends["retract_hook"]["t"]



def test_a_grasp_torn_in_the_first_pull_is_taken_again() -> None:
    rig, _ = rig_for("cholecystectomy_dissection.yaml")
    rig.start()
    rig.tick_until(lambda r: any(e["node"].endswith("pull_straight")
                                 for e in r.named("node.start")), max_ticks=2000)
    rig.arms["psm2"].jaw.holding_tissue = False  # the grasp tears mid-pull
    rig.tick_until(lambda r: any(e["node"].endswith("open_torn_jaws")
                                 for e in r.named("node.start")), max_ticks=2000)
    rig.arms["psm2"].jaw.holding_tissue = True  # the new bite holds
    rig.tick_until(lambda r: r.state.terminal, max_ticks=3000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    pulls = [e for e in rig.named("node.end") if e["node"].endswith("pull_straight")]
    assert pulls[0]["reason"] == "failed"
    assert "grasp lost" in pulls[0]["detail"]
    assert pulls[1]["reason"] == "succeeded"
    assert [e["attempt"] for e in rig.named("retry.failed_attempt")
            if e["node"].endswith("grasp_and_pull_attempts")] == [1]


def test_a_grasp_lost_before_a_round_is_grasped_again_first() -> None:
    rig, _ = rig_for("cholecystectomy_dissection.yaml")
    rig.start()
    rig.tick_until(lambda r: any(e["node"].endswith("align_hook")
                                 for e in r.named("node.start")), max_ticks=2000)
    rig.arms["psm2"].jaw.holding_tissue = False  # the grasp slips: closed on nothing
    rig.tick_until(lambda r: any(e["node"].endswith("open_empty_jaws")
                                 for e in r.named("node.start")), max_ticks=2000)
    rig.arms["psm2"].jaw.holding_tissue = True  # the new bite holds
    rig.tick_until(lambda r: r.state.terminal, max_ticks=3000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    ends = [e["node"].rsplit("/", 1)[-1] for e in rig.named("node.end")
            if e["reason"] == "succeeded"]
    regrasp = ["clear_hook", "open_empty_jaws", "lift_empty_forceps", "view_for_regrasp"]
    assert [n for n in ends if n in regrasp] == regrasp  # once, in order
    assert ends.count("grasp_gallbladder") == 2
    assert ends.count("pull_straight") == 2
    # no energy while the hook was cleared and the forceps grasped again
    cleared = next(e["t"] for e in rig.named("node.start") if e["node"].endswith("clear_hook"))
    regrasped = [e["t"] for e in rig.named("node.end") if e["node"].endswith("pull_straight")][-1]
    assert not [s for s, e, _ in rig.energy_unit.on_intervals()
                if s < regrasped and (e is None or e > cleared)]


def rig_seeing(name: str, view: Callable[[Scene, float], Scene]) -> Rig:
    """``rig_for``, with every Scene of the tissue model passed through ``view(scene, t)``."""
    tissue = Tissue()
    live = LiveScenes(lambda t, rig: view(tissue(t, rig), t))
    loaded = load_tree(TREES / name, skills=registry.skills, conditions=registry.conditions)
    rig = Rig.from_loaded(loaded, scenes=live)
    live.rig = rig
    rig.arms["psm2"].jaw.holding_tissue = True
    return rig


def test_preparation_rides_out_a_boundary_hidden_by_the_forceps() -> None:
    # Bug (twin, seed 3): the forceps' shaft and jaws covered the boundary during the approach,
    # and a `min_boundary_points` guard over the whole preparation failed the run. The boundary
    # is now a precondition (boundary_seen) and, during the approach, each skill checks its own
    # target in every Scene; the guards keep the data fresh.
    def occluded(scene: Scene, t: float) -> Scene:
        if 1.0 <= t < 1.5:
            return dataclasses.replace(scene, boundary_points=scene.boundary_points[:0])
        return scene

    rig = rig_seeing("cholecystectomy_dissection.yaml", occluded)
    rig.start()
    rig.tick_until(lambda r: r.state.terminal or any(
        e["node"].endswith("pull_straight") for e in r.named("node.end")), max_ticks=1200)
    assert not rig.named("guard.trip"), rig.named("guard.trip")
    pulled = [e for e in rig.named("node.end") if e["node"].endswith("pull_straight")]
    assert pulled, rig.supervisor.reason
    assert pulled[-1]["reason"] == "succeeded", rig.supervisor.reason


def test_cholecystectomy_dissection_does_not_move_without_a_boundary() -> None:
    rig = rig_seeing("cholecystectomy_dissection.yaml", lambda scene, t: dataclasses.replace(
        scene, boundary_points=scene.boundary_points[:0]))
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=50)
    assert rig.state is RunState.FAILED
    statuses = [e for e in rig.named("node.status") if e["node"].endswith("boundary_seen")]
    assert statuses
    assert statuses[-1]["new"] == "FAILURE", statuses
    assert not rig.arms["psm1"].servo_goals
    assert not rig.arms["psm2"].servo_goals


def test_passes_with_nothing_to_cut_stop_backing_the_hook_off_30_mm_from_the_boundary() -> None:
    # Twin (builtin seed 30): 23 passes found nothing left to cut and were not seen separated;
    # each backed the hook off 3 mm, until it stood far up towards the camera, its keypoints
    # were misread there and the vision/kinematics monitor faulted the run. From the first
    # energy on, the whole boundary here lies 4 mm off where it was mapped (free edge that
    # moved), so no pass has anything to cut and none sees separation (the Scenes carry no
    # masks for the map to look under).
    holder: dict[str, Rig] = {}

    def moved(scene: Scene, t: float) -> Scene:
        rig = holder.get("rig")
        if rig is None or not rig.energy_unit.on_intervals():
            return scene
        whole = make_scene(t, shape="curved", latency=LATENCY).boundary_points
        return dataclasses.replace(scene, boundary_points=whole + np.array([0.004, 0.0, 0.0]))

    rig = rig_seeing("cholecystectomy_dissection.yaml", moved)
    holder["rig"] = rig
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=6000)
    assert rig.state is RunState.FAILED, rig.supervisor.reason
    passes = [e for e in rig.named("round.end") if e["node"].endswith("dissection_rounds")]
    assert len(passes) >= 20
    back_offs = [e for e in rig.named("node.end") if "/back_off_for_next_round/" in e["node"]
                 and e["node"].endswith("back_off_hook")]
    # 3 mm each, from a few mm off the boundary to 30 mm off (13 here), and none after;
    # without the gate, one per pass (39 of 40)
    assert 1 <= len(back_offs) <= 15, f"{len(back_offs)} back-offs in {len(passes)} passes"


def sac_over_the_map(holder: dict[str, Rig]) -> Callable[[Scene, float], Scene]:
    """From the first energy on, every attachment is cut and the freed sac lies over where the
    boundary was attached: its edge 5 mm off the map (nothing that may be attached shows), its
    body over the map's uncut points (never seen bare). Builtin twin seeds 133, 136, 143, 145."""

    def view(scene: Scene, t: float) -> Scene:
        rig = holder.get("rig")
        if rig is None or not rig.energy_unit.on_intervals():
            return scene
        whole = make_scene(t, shape="curved", latency=LATENCY).boundary_points
        return dataclasses.replace(
            scene, boundary_points=whole + np.array([0.0, -0.005, 0.0]), projection=PROJECTION,
            masks={"gallbladder": band(whole, -0.008, 0.008)},
            instrument_mask=np.zeros(SHAPE, dtype=bool))

    return view


def test_a_sac_felt_free_over_the_map_ends_the_run_separated() -> None:
    holder: dict[str, Rig] = {}
    rig = rig_seeing("cholecystectomy_dissection.yaml", sac_over_the_map(holder))
    holder["rig"] = rig  # the fake forceps feels its drag alone: no load
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=6000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    feels = [e for e in rig.named("node.end") if e["node"].endswith("feel_for_attachment")]
    assert feels
    assert feels[-1]["detail"].startswith("free: nothing pulls back")
    # what the run's end rests on: the felt verdict, with the map showing nothing attached
    (until,) = rig.named("repeat.until")
    assert until["values"]["traction"]["free"] is True
    assert until["values"]["traction"]["by"] == "load"
    assert until["values"]["attached_points"] < 3


def test_a_sac_felt_held_is_tugged_once_and_not_called_separated_by_the_feel() -> None:
    holder: dict[str, Rig] = {}
    rig = rig_seeing("cholecystectomy_dissection.yaml", sac_over_the_map(holder))
    holder["rig"] = rig
    anchor: dict[str, np.ndarray] = {}

    def spring(pose: Pose) -> Wrench:
        """A link that holds the sac where the forceps first feels it: 20 mN/mm."""
        held_at = anchor.setdefault("at", pose.position.copy())
        return Wrench(-20.0 * (pose.position - held_at), np.zeros(3))

    rig.arms["psm2"].load = spring
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=8000)
    assert rig.state is RunState.FAILED
    feels = [e["detail"] for e in rig.named("node.end")
             if e["node"].endswith("feel_for_attachment")]
    assert len(feels) >= 10, feels  # pass after pass asks
    tugged = [f for f in feels if f.startswith("not free along -z: it pulls back more")]
    assert tugged == feels[:1]
    assert all(f.startswith("felt not free at ") for f in feels[1:])  # the verdict stands


def test_a_stump_of_three_attached_boundary_points_gets_a_round_of_its_own() -> None:
    # Twin (oracle seed 95, sixth session): every attachment but the firm neck was cut, and the
    # Scene showed 347 boundary points, 3 of them where the boundary was attached and not cut
    # over (the rest freed edge beside the liver). A round asked for 5: 40 passes looked and
    # backed off and the run failed at 0.91. With 3 the neck was cut in one round and the run
    # succeeded. Here, after the first pass, the boundary but its last 3 points has moved 4 mm off
    # where it was mapped; those 3 hold until the hook cuts them, then no boundary is left.
    holder: dict[str, Any] = {}

    def neck_left(scene: Scene, t: float) -> Scene:
        rig, tissue = holder.get("rig"), holder["tissue"]
        passes = [] if rig is None else [e for e in rig.named("round.start")
                                         if e["label"] == "dissection_rounds"]
        if len(passes) < 2:  # the first pass cuts most of the boundary, as in the twin
            return scene
        whole = tissue.points
        n = whole.shape[0]
        held = [i for i in range(n - 3, n) if i not in tissue.cut]
        if not held:
            return dataclasses.replace(scene, boundary_points=whole[:0])
        freed = whole[: n - 3] + np.array([0.0, -0.004, 0.0])
        return dataclasses.replace(scene, boundary_points=np.vstack([freed, whole[held]]))

    tissue = Tissue()
    holder["tissue"] = tissue
    live = LiveScenes(lambda t, rig: neck_left(tissue(t, rig), t))
    loaded = load_tree(TREES / "cholecystectomy_dissection.yaml", skills=registry.skills,
                       conditions=registry.conditions)
    rig = Rig.from_loaded(loaded, scenes=live)
    live.rig = rig
    holder["rig"] = rig
    rig.arms["psm2"].jaw.holding_tissue = True
    rig.start()
    rig.tick_until(lambda r: r.state.terminal, max_ticks=4000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    n = tissue.points.shape[0]
    neck = set(range(n - 3, n))
    assert neck <= tissue.cut, f"of the neck's points, cut: {sorted(neck & tissue.cut)}"


def test_what_is_left_beside_the_forceps_is_grasped_away_from_and_cut() -> None:
    # The fossa twin (oracle seeds 2003, 2004, fifteenth session): the last attachments lay
    # beside the forceps, which holds the sac across the boundary's middle; the round's start
    # keeps 8 mm from it, so 39 passes found no start. Here a 60 mm boundary bows 0.6 mm, and
    # its grasp point lies 3 mm nearer it than the middle of skeleton and boundary: a 2 mm pull
    # straightens it and leaves the forceps 3 mm from the boundary's middle.
    tissue = Tissue(bow=0.0006, n_points=40, length=0.06, grasp_shift=0.003)
    rig, _ = rig_for("cholecystectomy_dissection.yaml", tissue)
    rig.start()
    rig.tick_until(lambda r: any(e["node"].endswith("map_after_regrasp_away")
                                 for e in r.named("node.end")), max_ticks=8000)
    cut_before = set(tissue.cut)
    rig.tick_until(lambda r: r.state.terminal, max_ticks=8000)
    assert rig.state is RunState.SUCCEEDED, rig.supervisor.reason
    assert len(tissue.cut) >= 36  # fewer than 5 points left show no boundary (the model)
    ends = [(e["node"].rsplit("/", 1)[-1], e) for e in rig.named("node.end")]
    away = ["clear_hook_for_regrasp", "let_go_beside_what_is_left", "lift_forceps_off",
            "view_for_regrasp_away", "align_forceps_again", "approach_far_from_what_is_left",
            "grasp_far_end", "pull_from_far_end", "map_after_regrasp_away"]
    done = [name for name, e in ends if name in away and e["reason"] == "succeeded"]
    assert done == away  # once, in order
    # the middle, beside the first grasp, was cut after the regrasp, with energy
    regrasped = next(e["t"] for name, e in ends if name == "map_after_regrasp_away")
    middle = {i for i in range(40) if abs(tissue.points[i, 0]) < 0.002}
    assert not middle & cut_before
    assert middle <= tissue.cut
    assert [s for s, _, _ in rig.energy_unit.on_intervals() if s > regrasped]
    # no energy from the hook's clearing to the end of the new pull
    cleared = next(e["t"] for e in rig.named("node.start")
                   if e["node"].endswith("clear_hook_for_regrasp"))
    assert not [s for s, e, _ in rig.energy_unit.on_intervals()
                if s < regrasped and (e is None or e > cleared)]
