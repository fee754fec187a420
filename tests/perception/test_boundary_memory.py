"""Boundary points an instrument hides are carried from earlier frames, briefly, in order."""

from __future__ import annotations

import numpy as np

from perception.boundary_memory import BoundaryMemory, BoundaryMemoryParams

H, W = 60, 80


def line(us: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A boundary along image row 30: pixels (u, 30) and points 0.1 mm apart per pixel."""
    pixels = np.column_stack([us, np.full(len(us), 30.0)])
    points = np.column_stack([us * 1e-4, np.zeros(len(us)), np.full(len(us), 0.1)])
    return points, pixels


def hook_over(u0: int, u1: int) -> np.ndarray:
    mask = np.zeros((H, W), dtype=bool)
    mask[20:40, u0:u1] = True
    return mask


def memory(**overrides: object) -> BoundaryMemory:
    # match_px below the pixel pitch: every hidden pixel counts, so the arithmetic is exact
    settings: dict[str, object] = {"occluder_dilate_px": 0, "match_px": 0.5, **overrides}
    return BoundaryMemory(BoundaryMemoryParams.model_validate(settings))


def test_points_hidden_by_an_instrument_are_carried_in_their_place() -> None:
    m = memory()
    m.merge(0.0, *line(np.arange(10.0, 50.0)), hook_over(0, 0))
    # The hook now hides u = 10..19, the start of the boundary.
    seen = np.arange(20.0, 50.0)
    merged = m.merge(0.1, *line(seen), hook_over(10, 20))
    assert merged.carried == 10
    assert np.allclose(merged.points[:, 0], np.arange(10.0, 50.0) * 1e-4)  # order kept


def test_a_gap_in_the_middle_is_filled_where_it_was() -> None:
    m = memory()
    m.merge(0.0, *line(np.arange(10.0, 50.0)), hook_over(0, 0))
    seen = np.concatenate([np.arange(10.0, 25.0), np.arange(32.0, 50.0)])
    merged = m.merge(0.1, *line(seen), hook_over(25, 32))
    assert merged.carried == 7
    assert np.all(np.diff(merged.points[:, 0]) > 0)


def test_a_visible_stretch_that_is_gone_is_not_carried() -> None:
    # Cut tissue: the stretch is in view and no longer boundary. Only what is hidden is kept.
    m = memory()
    m.merge(0.0, *line(np.arange(10.0, 50.0)), hook_over(0, 0))
    merged = m.merge(0.1, *line(np.arange(20.0, 50.0)), hook_over(60, 70))
    assert merged.carried == 0
    assert merged.points.shape[0] == 30


def test_a_hidden_point_expires_max_age_after_it_was_last_measured() -> None:
    m = memory(max_age=1.0)
    m.merge(0.0, *line(np.arange(10.0, 50.0)), hook_over(0, 0))
    for t in (0.5, 0.9):
        assert m.merge(t, *line(np.arange(20.0, 50.0)), hook_over(10, 20)).carried == 10
    assert m.merge(1.2, *line(np.arange(20.0, 50.0)), hook_over(10, 20)).carried == 0


def test_no_boundary_is_never_made_up_from_memory() -> None:
    m = memory()
    m.merge(0.0, *line(np.arange(10.0, 50.0)), hook_over(0, 0))
    merged = m.merge(0.1, np.zeros((0, 3)), np.zeros((0, 2)), hook_over(0, 80))
    assert merged.points.shape[0] == 0
    assert merged.carried == 0
    # ...and the memory is cleared: a boundary seen again later starts afresh.
    again = m.merge(0.2, *line(np.arange(30.0, 50.0)), hook_over(10, 20))
    assert again.carried == 0


def test_disabled_memory_passes_the_measurement_through() -> None:
    m = memory(enabled=False)
    m.merge(0.0, *line(np.arange(10.0, 50.0)), hook_over(0, 0))
    assert m.merge(0.1, *line(np.arange(20.0, 50.0)), hook_over(10, 20)).carried == 0


def test_a_hidden_point_a_measured_one_accounts_for_is_not_doubled() -> None:
    # Within match_px of a measured pixel the hidden point is the same stretch seen again.
    m = memory(match_px=3.0)
    m.merge(0.0, *line(np.arange(10.0, 50.0)), hook_over(0, 0))
    merged = m.merge(0.1, *line(np.arange(20.0, 50.0)), hook_over(10, 20))
    assert merged.carried == 7  # u = 10..16; 17-19 lie within 3 px of the measured u = 20
