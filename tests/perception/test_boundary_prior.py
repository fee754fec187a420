"""The boundary prior: where the executive knows the boundary is attached and not yet cut, the
extractor keeps the side and the piece of contact that lie there (``extract_boundary(prior=)``),
and without enough support it keeps the paper's rules."""

from __future__ import annotations

import numpy as np
import pytest
from perception_synthetic import FOCAL, SyntheticScene, coverage, make_scene

from perception.boundary import BoundaryParams, BoundaryResult, extract_boundary


def _extract(scene: SyntheticScene, prior: object = None, **params: object) -> BoundaryResult:
    return extract_boundary(scene.gallbladder, scene.liver, scene.liver_bed, scene.cloud,
                            BoundaryParams(**params),  # type: ignore[arg-type]
                            prior=prior)  # type: ignore[arg-type]


def _surrounded() -> SyntheticScene:
    """Liver all around at the organ's depth: contact on both sides of the skeleton, as a
    freed sac lying on the liver along its far edge shows."""
    return make_scene(angle_deg=90.0, attach=1, free_side="lifted_liver", lift=0.0)


def test_a_prior_on_the_side_with_less_contact_keeps_that_side() -> None:
    scene = _surrounded()
    plain = _extract(scene)
    assert plain.ok, plain.error
    other = "left" if plain.side == "right" else "right"
    # Where the map says the boundary is still attached: the other side's edge.
    prior = _extract(scene, side=other).boundary_points
    advised = _extract(scene, prior)
    assert advised.ok, advised.error
    assert advised.side == other
    assert advised.prior_points == prior.shape[0]
    assert advised.prior_support >= 0.9 * advised.boundary_count
    assert any("the prior lies" in note for note in advised.notes)
    if other == "left":
        assert coverage(advised.boundary_points, scene.interface) >= 0.9


def test_a_prior_on_the_side_the_paper_keeps_changes_nothing() -> None:
    scene = _surrounded()
    plain = _extract(scene)
    advised = _extract(scene, plain.boundary_points)
    assert advised.side == plain.side
    assert np.array_equal(advised.boundary_pixels, plain.boundary_pixels)
    assert not any("the prior lies" in note for note in advised.notes)


def test_a_prior_with_too_little_support_is_not_followed() -> None:
    scene = _surrounded()
    plain = _extract(scene)
    other = "left" if plain.side == "right" else "right"
    edge = _extract(scene, side=other).boundary_points
    followed = _extract(scene, edge)
    assert followed.side == other
    # The same prior where more support is asked for than it has.
    few = _extract(scene, edge, prior_min_points=edge.shape[0] + 100)
    assert few.side == plain.side
    assert few.prior_points == edge.shape[0]
    # Far from any contact (20 mm above the organ): no support at all.
    far = _extract(scene, edge + np.array([0.0, 0.0, -0.02]))
    assert far.side == plain.side
    assert far.prior_support == 0
    assert np.array_equal(far.boundary_pixels, plain.boundary_pixels)


def test_prior_radius_zero_ignores_the_prior() -> None:
    scene = _surrounded()
    plain = _extract(scene)
    other = "left" if plain.side == "right" else "right"
    ignored = _extract(scene, _extract(scene, side=other).boundary_points, prior_radius=0.0)
    assert ignored.side == plain.side
    assert ignored.prior_support == 0


def _stepped() -> tuple[SyntheticScene, np.ndarray, np.ndarray]:
    """A straight interface whose lower half steps 4 mm out onto the liver (as twin seed 30's
    edge did where the pull folded the sac): over 3 mm chords alone the step is a corner."""
    scene = make_scene(shape="d", angle_deg=90.0, semi_axes=(130.0, 50.0))
    cu, cv = (int(x) for x in np.round(scene.centre_px))
    step_px = round(FOCAL * 0.004 / 0.1)
    band = np.zeros_like(scene.gallbladder)
    band[cv:cv + 120, cu - step_px:cu] = True
    return scene, scene.gallbladder | band, scene.liver & ~band


def test_a_prior_keeps_the_piece_between_corners_where_it_lies() -> None:
    scene, gallbladder, liver = _stepped()
    cv = scene.centre_px[1]
    # The step cuts the interface in two, and neither piece is taken back in.
    params = BoundaryParams(end_corner_span=0.0, end_piece_along_deg=0.0)
    plain = extract_boundary(gallbladder, liver, None, scene.cloud, params)
    assert plain.ok, plain.error
    upper_kept = bool(plain.boundary_pixels[:, 1].max() < cv + 10)
    # The other piece: where the paper's rule (the longest piece) did not look.
    whole = extract_boundary(gallbladder, liver, None, scene.cloud)
    v = whole.boundary_pixels[:, 1]
    other = whole.boundary_points[v > cv + 10] if upper_kept else whole.boundary_points[v < cv - 10]
    advised = extract_boundary(gallbladder, liver, None, scene.cloud, params, prior=other)
    assert advised.ok, advised.error
    v_advised = advised.boundary_pixels[:, 1]
    if upper_kept:
        assert v_advised.min() > cv - 10, "the lower piece, where the prior lies"
    else:
        assert v_advised.max() < cv + 10, "the upper piece, where the prior lies"
    assert advised.prior_support >= 0.9 * advised.boundary_count


@pytest.mark.parametrize("prior", [np.zeros((4, 2)), np.zeros(3), [["a", "b", "c"]]])
def test_a_malformed_prior_is_an_explicit_no_result(prior: object) -> None:
    result = _extract(_surrounded(), prior)
    assert not result.ok
    assert result.error is not None
    assert "boundary prior" in result.error
    assert result.boundary_count == 0


def test_non_finite_prior_points_are_dropped() -> None:
    scene = _surrounded()
    plain = _extract(scene)
    prior = np.full((5, 3), np.nan)
    result = _extract(scene, prior)
    assert result.ok, result.error
    assert result.prior_points == 0
    assert np.array_equal(result.boundary_pixels, plain.boundary_pixels)
