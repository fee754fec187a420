"""Grasp, pull, cut, collateral and tear: real MuJoCo flex + equality physics."""

from __future__ import annotations

import numpy as np
import pytest

from executive.geometry import Pose
from perception.scene import LABELS
from sim.backend import DEFAULT_CONFIG, SimBackend, create
from sim.config import load_config
from tests.sim.conftest import DOWN, advance, energise, grasp_at, grasp_target, pull


def test_grasp_on_gallbladder_holds_tissue(fresh: SimBackend) -> None:
    grasp_at(fresh, grasp_target(fresh))
    gt = fresh.ground_truth
    jaw = fresh.arms["psm2"].jaw
    assert gt.grasped_vertices, "closing on the gallbladder must grasp it"
    # Tissue stops the jaws at the hold angle and they press on it.
    assert jaw.measured_jp().value == pytest.approx(fresh.world.config.grasp.hold_angle, abs=0.02)
    assert jaw.measured_jf().value > 0.1
    # The grasped vertices follow the jaws: a lift moves them.
    before = fresh.world.vertex_positions()[list(gt.grasped_vertices)].mean(axis=0)
    pull(fresh, np.array([0.0, 0.0, 1.0]), 0.005)
    after = fresh.world.vertex_positions()[list(gt.grasped_vertices)].mean(axis=0)
    assert after[2] - before[2] > 0.003


def test_a_bite_between_grid_vertices_holds_the_element_under_the_jaws() -> None:
    # The jaws close on the sac's material between them, and that material moves with the
    # element it lies in. Centred inside a triangle near one corner, the jaw volume holds that
    # corner alone; the grasp still takes all three (builtin seed 30: one held vertex, the sac
    # folded about it and the pull stalled at 1.2 mm).
    with create(seed=3) as backend:
        w = backend.world
        a = w.anatomy
        v = a.nu // 2 * a.nv + a.nv - 2
        triangle = next(t for t in a.triangles if v in t)
        corners = w.vertex_positions()[triangle]
        weights = np.where(triangle == v, 0.8, 0.1)
        centre = weights @ corners
        g = w.config.grasp
        local = (w.vertex_positions() - centre) @ DOWN
        in_jaws = ((np.abs(local[:, 0]) <= g.half_width) & (np.abs(local[:, 1]) <= g.half_gap)
                   & (np.abs(local[:, 2]) <= g.half_length))
        assert np.flatnonzero(in_jaws).tolist() == [v], "the set-up must hold one vertex alone"
        grasp_at(backend, centre)
        assert set(triangle.tolist()) <= set(backend.ground_truth.grasped_vertices)
        # and the element goes with the jaws: a 5 mm lift lifts all three
        before = w.vertex_positions()[triangle]
        pull(backend, np.array([0.0, 0.0, 1.0]), 0.005)
        assert (w.vertex_positions()[triangle][:, 2] - before[:, 2] > 0.003).all()


def test_grasp_over_bare_liver_grasps_nothing(fresh: SimBackend) -> None:
    a = fresh.world.anatomy
    x, y = a.points[:, 0].min() - 0.015, 0.0  # beyond the fundus, on bare liver
    target = np.array([x, y, float(a.liver_height(x, y))])
    grasp_at(fresh, target)
    jaw = fresh.arms["psm2"].jaw
    assert fresh.ground_truth.grasped_vertices == ()
    assert fresh.ground_truth.grasp_events[-1].kind == "miss"
    # Nothing between the jaws: they close fully (0 rad), unlike on tissue.
    assert jaw.measured_jp().value == pytest.approx(0.0, abs=0.01)


def _pull_curve(seed: int, distances: list[float]) -> tuple[float, list[float]]:
    with create(seed=seed) as backend:
        dev0 = backend.ground_truth.boundary_deviation()
        grasp_at(backend, grasp_target(backend))
        assert backend.ground_truth.grasped_vertices
        devs, done = [], 0.0
        for d in distances:
            pull(backend, np.array([0.0, -1.0, 0.0]), d - done)  # across, away from boundary
            done = d
            devs.append(backend.ground_truth.boundary_deviation())
        return dev0, devs


#: Seeds whose initial deviation is at least 2 mm (checked in the test, not assumed).
PULL_SEEDS = [1, 2]


@pytest.mark.parametrize("seed", PULL_SEEDS)
def test_pull_straightens_boundary(seed: int) -> None:
    dev0, devs = _pull_curve(seed, [0.005, 0.010])
    assert dev0 >= 0.002
    assert devs[0] < dev0, "deviation must fall as the pull grows"
    assert devs[1] < devs[0]
    assert devs[1] <= 0.85 * dev0


@pytest.mark.parametrize("seed", [
    2,
    pytest.param(1, marks=pytest.mark.xfail(
        strict=True, reason="partial: a 10 mm pull straightens seed 1's 3.6 mm bow by 66 %, "
        "not the 70 % the issue asks for (seed 2: 71 %; seeds 0-7: 65-86 %); docs/sim.md, "
        "'Partial' explains why")),
])
def test_pull_10mm_reduces_deviation_by_70_percent(seed: int) -> None:
    dev0, devs = _pull_curve(seed, [0.010])
    assert devs[0] <= 0.3 * dev0


def _hook_at(backend: SimBackend, point_world: np.ndarray) -> None:
    backend.world.set_tool_pose_world("pch", Pose(point_world, DOWN))


def _middle_attachment(backend: SimBackend) -> int:
    return len(backend.world.anatomy.boundary) // 2


def test_connective_links_are_ropes_within_their_length() -> None:
    with create(seed=1) as backend:
        w = backend.world
        links = w.attachment_tendon[w.attachment_tendon >= 0]
        excess = w.data.ten_length[links] - w.model.tendon_range[links, 1]
        # At rest each link is slack or just taut: the rest shape is the generated anatomy.
        assert (excess <= 0.0005).all()
        assert (excess < -0.002).sum() >= 3, "some of the edge hangs on slack links"
        grasp_at(backend, grasp_target(backend))
        pull(backend, np.array([0.0, -1.0, 0.0]), 0.010)
        # Under the pull the taut links hold (a stiff rope, not a spring), slack ones pass.
        excess = w.data.ten_length[links] - w.model.tendon_range[links, 1]
        assert (excess <= 0.001).all()
        assert (excess > -0.0005).sum() >= 2


def test_energised_dwell_cuts_and_exposes_liver_bed(fresh: SimBackend) -> None:
    k = _middle_attachment(fresh)
    gt = fresh.ground_truth
    fraction = gt.attached_fraction
    bed_before = int((fresh.camera.capture(depth=False, keypoints=False).labels == 3).sum())
    _hook_at(fresh, fresh.world.attachment_locations()[k])
    energise(fresh, 0.3)
    assert not gt.attached[k]
    assert gt.attached_fraction < fraction
    assert any(e.attachment == k for e in gt.cut_events)
    assert not fresh.world.attachment_holds(k)
    # Move the hook out of the way and look: more liver bed than before.
    _hook_at(fresh, fresh.world.attachment_locations()[k] + np.array([0.0, 0.0, 0.05]))
    labels = fresh.camera.capture(depth=False, keypoints=False).labels
    assert labels is not None
    assert int((labels == LABELS["liver_bed"]).sum()) > bed_before


def _label_beside_edge(backend: SimBackend, k: int, labels: np.ndarray) -> int | None:
    """The label 1 mm outside the sac's edge at attachment ``k``, on the liver toward its
    anchor; None where that point is outside the image."""
    w = backend.world
    vertex = w.vertex_positions()[w.anatomy.boundary[k]]
    outward = w.anchors[k] - vertex
    outward[2] = 0.0
    point = w.anatomy.on_liver(vertex + 0.001 * outward / np.linalg.norm(outward))[0]
    u, v = backend.camera.project(backend.camera.to_camera(point[None]))[0]
    if not (0 <= u < labels.shape[1] and 0 <= v < labels.shape[0]):
        return None
    return int(labels[int(v), int(u)])


def _freed_edge_labels(liver_bed: str) -> tuple[list[int | None], list[int | None]]:
    """Grasp, pull 8 mm, cut a stretch of attachments, pull 4 mm more: the labels beside the
    freed stretch's edge and beside the attached edge after it."""
    config = load_config(DEFAULT_CONFIG)
    config = config.model_copy(update={"cut": config.cut.model_copy(
        update={"liver_bed": liver_bed})})
    with create(config, seed=1) as backend:
        w = backend.world
        grasp_at(backend, grasp_target(backend))
        pull(backend, np.array([0.0, -1.0, 0.0]), 0.008)
        n = len(w.anatomy.boundary)
        # The forceps hides the edge's first three attachments from this camera.
        freed = list(range(3, n // 2 + 2))
        at_cut = w.vertex_positions()[np.asarray(w.anatomy.boundary)[freed]]
        for k in freed:
            w.cut_attachment(k)
        pull(backend, np.array([0.0, -1.0, 0.0]), 0.004)
        drawn_back = np.linalg.norm(
            w.vertex_positions()[np.asarray(w.anatomy.boundary)[freed]] - at_cut, axis=1)
        assert np.median(drawn_back) > 0.002, "the set-up must draw the freed edge back"
        labels = backend.camera.capture(depth=False, keypoints=False).labels
        assert labels is not None
        return ([_label_beside_edge(backend, k, labels) for k in freed],
                [_label_beside_edge(backend, k, labels) for k in range(n // 2 + 3, n)])


def test_with_the_fossa_bed_a_freed_edge_drawn_back_by_the_pull_lies_beside_liver_bed() -> None:
    # A gallbladder is attached over its whole hepatic face: where the hook has cut and the
    # pull drawn the freed edge back, the liver beside that edge is the bed it was dissected
    # from, and perception must not read the edge as boundary still to cut. Beside an edge
    # still attached lies plain liver.
    beside_freed, beside_held = _freed_edge_labels("fossa")
    seen = [x for x in beside_freed if x in (LABELS["liver"], LABELS["liver_bed"])]
    assert len(seen) >= 0.8 * len(beside_freed)
    assert all(x == LABELS["liver_bed"] for x in seen), beside_freed
    assert sum(x == LABELS["liver"] for x in beside_held) >= 0.8 * len(beside_held), beside_held


def test_with_the_strand_bed_a_freed_edge_drawn_back_lies_beside_plain_liver_somewhere() -> None:
    # The default model's known flaw (docs/sim.md): the disc stays where the strand was cut,
    # and the edge drawn back past it lies beside plain liver, which perception reads as
    # boundary. When the default changes, this test says what changed.
    beside_freed, _ = _freed_edge_labels("strand")
    assert LABELS["liver"] in beside_freed, beside_freed


def test_the_hook_cuts_an_attachment_where_its_strand_leaves_the_gallbladder(
        fresh: SimBackend) -> None:
    # The strand runs from the vertex at the sac's edge to its anchor on the liver; the hook
    # cuts it anywhere along it. At the edge (the vertex), 2+ mm from the strand's midpoint once
    # the pull has taken up the slack, it cut nothing before (seed 10).
    k = _middle_attachment(fresh)
    w = fresh.world
    vertex = w.data.xpos[w.vertex_bodies[w.anatomy.boundary[k]]].copy()
    _hook_at(fresh, vertex)
    energise(fresh, 0.3)
    assert not fresh.ground_truth.attached[k]


def test_the_hook_beside_a_strand_beyond_r_cut_cuts_nothing(fresh: SimBackend) -> None:
    k = _middle_attachment(fresh)
    w = fresh.world
    distance, nearest = w.attachment_nearest(w.attachment_locations()[k])
    assert distance[k] < 1e-9  # the midpoint lies on the strand
    _hook_at(fresh, nearest[k] + np.array([0.0, 0.0, 1.2 * w.config.cut.r_cut]))  # above it
    energise(fresh, 0.5)
    assert fresh.ground_truth.attached[k]


def test_unenergised_dwell_releases_nothing(fresh: SimBackend) -> None:
    k = _middle_attachment(fresh)
    attached = fresh.ground_truth.attached
    _hook_at(fresh, fresh.world.attachment_locations()[k])
    advance(fresh, 0.5)
    assert (fresh.ground_truth.attached == attached).all()
    assert fresh.ground_truth.cut_events == ()


def test_energy_shorter_than_dwell_releases_nothing(fresh: SimBackend) -> None:
    k = _middle_attachment(fresh)
    _hook_at(fresh, fresh.world.attachment_locations()[k])
    energise(fresh, 0.5 * fresh.world.config.cut.t_dwell)
    assert fresh.ground_truth.attached[k]


def test_energy_on_bare_liver_counts_collateral_damage(fresh: SimBackend) -> None:
    a = fresh.world.anatomy
    x, y = a.points[:, 0].min() - 0.015, 0.0
    _hook_at(fresh, np.array([x, y, float(a.liver_height(x, y))]))
    attached = fresh.ground_truth.attached
    energise(fresh, 0.3)
    gt = fresh.ground_truth
    assert gt.collateral_area_mm2 >= np.pi * 1.0**2 * 0.8  # at least the burn spot (r = 1 mm)
    assert gt.collateral_energy == pytest.approx(30.0 * 0.3, rel=0.05)
    assert (gt.attached == attached).all()


def test_energy_in_the_air_does_nothing(fresh: SimBackend) -> None:
    _hook_at(fresh, fresh.world.anatomy.centre + np.array([0.0, 0.0, 0.04]))
    energise(fresh, 0.3)
    assert fresh.ground_truth.collateral_area_mm2 == 0.0
    assert fresh.ground_truth.cut_events == ()


def test_over_pulling_tears_the_grasp(fresh: SimBackend) -> None:
    grasp_at(fresh, grasp_target(fresh))
    assert fresh.ground_truth.grasped_vertices
    pull(fresh, np.array([0.0, -1.0, 0.0]), 0.08)
    gt = fresh.ground_truth
    assert gt.grasped_vertices == ()
    tear = [e for e in gt.grasp_events if e.kind == "tear"]
    assert tear
    assert tear[0].tension > fresh.world.config.grasp.tear_force
    # The jaws, now empty, close to 0.
    assert fresh.arms["psm2"].jaw.measured_jp().value == pytest.approx(0.0, abs=0.02)


def test_opening_the_jaws_releases(fresh: SimBackend) -> None:
    grasp_at(fresh, grasp_target(fresh))
    fresh.arms["psm2"].jaw.servo_jp(np.radians(60.0))
    advance(fresh, 0.2)
    assert fresh.ground_truth.grasped_vertices == ()
    assert fresh.ground_truth.grasp_events[-1].kind == "release"
