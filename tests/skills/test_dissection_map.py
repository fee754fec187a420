"""The dissection map: where the boundary was attached, where energy went, what is left."""

from __future__ import annotations

import numpy as np
import pytest

from perception.scene import Scene
from skills.dissection_map import (
    AttachedEvidence,
    BareWatch,
    DissectedParams,
    DissectionMap,
    look_up,
    remaining,
    remaining_mask,
    thin,
)

#: A pinhole camera 100 mm above a plane: 1 mm at the plane is 6 px.
F, CX, CY, DEPTH = 600.0, 320.0, 256.0, 0.1
P = np.array([[F, 0.0, CX, 0.0], [0.0, F, CY, 0.0], [0.0, 0.0, 1.0, 0.0]])
SHAPE = (512, 640)


def line(x0: float, x1: float, y: float = 0.0, n: int = 61) -> np.ndarray:
    """Points along camera x at height y, on the plane at DEPTH."""
    x = np.linspace(x0, x1, n)
    return np.column_stack([x, np.full_like(x, y), np.full_like(x, DEPTH)])


def pixels(points: np.ndarray) -> np.ndarray:
    return np.column_stack([F * points[:, 0] / points[:, 2] + CX,
                            F * points[:, 1] / points[:, 2] + CY])


def gallbladder_beside(points: np.ndarray, width_px: int = 30) -> np.ndarray:
    """A gallbladder mask on the -v side of ``points``: its edge runs along them."""
    mask = np.zeros(SHAPE, dtype=bool)
    for u, v in pixels(points).astype(int):
        mask[max(0, v - width_px):v + 1, u] = True
    return mask


def scene(boundary: np.ndarray, gallbladder: np.ndarray | None = None,
          instruments: np.ndarray | None = None, projection: np.ndarray | None = P) -> Scene:
    return Scene(stamp=0.0, completed=0.0, boundary_points=boundary,
                 masks={"gallbladder": (np.zeros(SHAPE, bool) if gallbladder is None
                                        else gallbladder)},
                 projection=projection,
                 instrument_mask=np.zeros(SHAPE, bool) if instruments is None else instruments)


ATTACHED = line(-0.02, 0.02)  # a 40 mm boundary, mapped while attached
PARAMS = DissectedParams()  # near 3 mm, cut radius 1 mm, margin 3 mm


def evidence_of(*scenes: Scene, dissection: DissectionMap,
                watch: BareWatch | None = None) -> AttachedEvidence:
    """What a watch concludes after seeing ``scenes`` in turn."""
    watch = watch or BareWatch()
    result = None
    for one in scenes:
        view = look_up(one, dissection, PARAMS)
        assert view is not None
        result = watch.update(dissection, view)
    assert result is not None
    return result


def test_thinning_keeps_one_point_per_half_millimetre() -> None:
    dense = line(-0.02, 0.02, n=401)  # every 0.1 mm
    pooled = np.vstack([dense, dense + 1e-5, [[np.nan, 0.0, 0.1]]])
    thinned = thin(pooled)
    assert 78 <= thinned.shape[0] <= 82  # 40 mm at 0.5 mm, not 803 points, and no NaN
    assert np.isfinite(thinned).all()


def test_without_a_mapped_boundary_every_point_may_be_attached() -> None:
    assert remaining_mask(ATTACHED, None, PARAMS).all()
    trace_only = DissectionMap(cut=line(-0.02, 0.0))
    assert not trace_only.mapped
    assert remaining_mask(ATTACHED, trace_only, PARAMS).all()


def test_a_stretch_the_hook_energised_over_is_not_left() -> None:
    cut = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0))
    left = remaining(ATTACHED, cut, PARAMS)
    assert left[:, 0].min() > 0.0005  # the cut half is gone, with its 1 mm radius
    assert left[:, 0].max() == pytest.approx(0.02)
    assert left.shape[0] == pytest.approx(ATTACHED.shape[0] / 2 - 1, abs=2)


def test_a_pass_too_far_to_cut_leaves_the_stretch() -> None:
    """The twin's hook cuts within 1.5 mm; a pass 1.3 mm off cut nothing and counts nothing."""
    off = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0, y=0.0013))
    assert remaining_mask(ATTACHED, off, PARAMS).all()


def test_free_edge_that_moved_off_the_attached_line_is_not_left() -> None:
    moved = line(-0.02, 0.02, y=-0.005)  # 5 mm off where it was attached (seed 28: 3-34 mm)
    assert not remaining_mask(moved, DissectionMap(ATTACHED), PARAMS).any()
    settled = line(-0.02, 0.02, y=-0.002)  # within 3 mm: may still be attached
    assert remaining_mask(settled, DissectionMap(ATTACHED), PARAMS).all()


def test_gallbladder_still_at_an_uncut_attachment_is_evidence_of_it() -> None:
    """Seed 46: the boundary stopped 23.6 mm short of the last attachment for 40 s; the
    gallbladder was still there."""
    dissection = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0))
    unreported = scene(line(-0.02, -0.01), gallbladder_beside(ATTACHED))
    evidence = evidence_of(unreported, dissection=dissection)
    assert evidence.remaining == 0  # nothing left shows as boundary ...
    assert evidence.uncut > 25
    assert evidence.covered == evidence.uncut  # ... but the sac is there
    assert not evidence.bare


def test_bare_liver_where_it_was_attached_is_separation_evidence() -> None:
    dissection = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0))
    drifted = line(-0.02, 0.02, y=-0.006)  # the freed edge, 6 mm off
    evidence = evidence_of(scene(drifted, gallbladder_beside(drifted)), dissection=dissection)
    assert evidence.remaining == 0
    assert evidence.bare


def _tool_over(point: np.ndarray) -> np.ndarray:
    tool = np.zeros(SHAPE, dtype=bool)
    u, v = pixels(point[None, :])[0].astype(int)
    tool[v - 5:v + 5, u - 5:u + 5] = True
    return tool


def test_an_uncut_stretch_under_an_instrument_is_unknown_until_it_is_seen() -> None:
    """Seed 28, every attachment cut: the shafts crossed 125 uncut points of the map."""
    dissection = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0))
    drifted = line(-0.02, 0.02, y=-0.006)
    hidden = scene(drifted, gallbladder_beside(drifted), _tool_over(ATTACHED[-1]))
    clear = scene(drifted, gallbladder_beside(drifted))
    watch = BareWatch()
    first = evidence_of(hidden, dissection=dissection, watch=watch)
    assert 0 < first.unseen < first.uncut
    assert not first.bare
    # The tool moves off: seen bare once is enough, even when the tool comes back.
    assert evidence_of(clear, hidden, dissection=dissection, watch=watch).bare


def test_a_new_cut_starts_the_watch_again() -> None:
    dissection = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0))
    drifted = line(-0.02, 0.02, y=-0.006)
    clear = scene(drifted, gallbladder_beside(drifted))
    hidden = scene(drifted, gallbladder_beside(drifted), _tool_over(ATTACHED[-1]))
    watch = BareWatch()
    assert evidence_of(clear, dissection=dissection, watch=watch).bare
    more = dissection.with_cut(line(0.0, 0.005))
    assert not evidence_of(hidden, dissection=more, watch=watch).bare


def test_a_scene_that_cannot_be_looked_up_is_no_evidence() -> None:
    dissection = DissectionMap(ATTACHED)
    assert look_up(scene(ATTACHED, projection=None), dissection, PARAMS) is None
    assert look_up(scene(ATTACHED), DissectionMap(), PARAMS) is None


def test_scene_projection_is_the_pinhole() -> None:
    s = scene(ATTACHED)
    uv = s.project(np.array([[0.01, -0.005, 0.1], [0.0, 0.0, -0.1]]))
    assert uv is not None
    assert uv[0] == pytest.approx([380.0, 226.0])
    assert np.isnan(uv[1]).all()  # behind the camera
    with pytest.raises(ValueError, match="3×4"):
        scene(ATTACHED, projection=np.eye(3))


def test_the_map_prints_its_size_not_its_points() -> None:
    n = thin(ATTACHED).shape[0]
    assert repr(DissectionMap(ATTACHED)) == (f"DissectionMap(attached={n} points, cut=0 points, "
                                             "interface_in_view=False)")


def _blob_at(x: float, width_px: int = 1) -> np.ndarray:
    mask = np.zeros(SHAPE, dtype=bool)
    u, v = pixels(np.array([[x, 0.0, DEPTH]]))[0].astype(int)
    mask[v - width_px:v + width_px + 1, u - width_px:u + width_px + 1] = True
    return mask


def test_a_freed_edge_settled_beside_a_few_uncut_points_still_counts_as_bare() -> None:
    """Seed 75 (--bias-mm 5): every attachment cut, the freed edge within the margin of 3 of
    the 15 uncut points; nothing showed as boundary there."""
    dissection = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0))
    drifted = line(-0.02, 0.02, y=-0.006)
    beside = gallbladder_beside(drifted) | _blob_at(0.0215)  # 3 points within 3 mm of it
    evidence = evidence_of(scene(drifted, beside), dissection=dissection)
    assert evidence.covered == 3
    assert not evidence.bare
    assert evidence.bare_but(PARAMS.max_covered)


def test_gallbladder_over_a_longer_uncut_stretch_is_still_evidence_of_attachment() -> None:
    dissection = DissectionMap(ATTACHED).with_cut(line(-0.02, 0.0))
    drifted = line(-0.02, 0.02, y=-0.006)
    over = gallbladder_beside(drifted) | gallbladder_beside(line(0.014, 0.02), width_px=3)
    evidence = evidence_of(scene(drifted, over), dissection=dissection)
    assert evidence.covered > PARAMS.max_covered
    assert not evidence.bare_but(PARAMS.max_covered)
