"""Letterbox preprocessing: Ultralytics' geometry, the blob, and round trips."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from perception.yolo_onnx import PAD_VALUE, Letterbox, blob_from_image, letterbox


@pytest.mark.parametrize(
    ("source", "model", "resized", "pad"),
    [
        ((640, 512), (640, 640), (640, 512), (0, 64)),  # the twin's camera
        ((1280, 1024), (640, 640), (640, 512), (0, 64)),
        ((800, 600), (640, 640), (640, 480), (0, 80)),
        ((512, 640), (320, 320), (256, 320), (32, 0)),  # portrait: pad left/right
        ((640, 480), (640, 384), (512, 384), (64, 0)),  # non-square input
        ((640, 511), (640, 640), (640, 511), (0, 64)),  # odd padding: the extra row at bottom
        ((100, 50), (640, 640), (640, 320), (0, 160)),  # upscaling, as Ultralytics does
    ],
)
def test_geometry_matches_ultralytics(source: tuple[int, int], model: tuple[int, int],
                                      resized: tuple[int, int], pad: tuple[int, int]) -> None:
    geometry = Letterbox.fit(source, model)
    assert geometry.resized == resized
    assert geometry.pad == pad
    assert geometry.scale == pytest.approx((resized[0] / source[0], resized[1] / source[1]))


def test_padding_is_grey_and_content_sits_in_the_middle() -> None:
    image = np.zeros((600, 800, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 200, 100, 30
    padded, geometry = letterbox(image, (640, 640))
    assert padded.shape == (640, 640, 3)
    assert geometry.pad == (0, 80)
    assert (padded[:80] == PAD_VALUE).all()
    assert (padded[560:] == PAD_VALUE).all()
    assert (padded[80:560] == (200, 100, 30)).all()


def test_blob_is_rgb_nchw_over_255() -> None:
    image = np.zeros((512, 640, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 255, 51, 0  # R, G, B
    blob, _ = blob_from_image(image, (640, 640))
    assert blob.dtype == np.float32
    assert blob.shape == (1, 3, 640, 640)
    assert blob.flags.c_contiguous
    np.testing.assert_allclose(blob[0, :, 64:576, :].mean(axis=(1, 2)), [1.0, 0.2, 0.0],
                               atol=1e-6)
    np.testing.assert_allclose(blob[0, :, :64, :], PAD_VALUE / 255.0, atol=1e-6)


def test_a_mark_lands_where_the_geometry_says() -> None:
    """A bright square in the source lands, after resizing, where ``to_input`` puts it."""
    image = np.zeros((600, 800, 3), np.uint8)
    image[200:250, 300:350] = 255  # continuous extent x 300..350, y 200..250
    padded, geometry = letterbox(image, (640, 640))
    ys, xs = np.nonzero(padded[..., 0] > 127)
    lo = geometry.to_input([300.0, 200.0])
    hi = geometry.to_input([350.0, 250.0])
    assert xs.min() == pytest.approx(lo[0], abs=1.0)
    assert xs.max() + 1 == pytest.approx(hi[0], abs=1.0)
    assert ys.min() == pytest.approx(lo[1], abs=1.0)
    assert ys.max() + 1 == pytest.approx(hi[1], abs=1.0)


sizes = st.tuples(st.integers(16, 4000), st.integers(16, 4000))
model_sizes = st.tuples(st.integers(1, 40), st.integers(1, 40)).map(
    lambda s: (32 * s[0], 32 * s[1]))


@settings(max_examples=300, deadline=None)
@given(source=sizes, model=model_sizes, u=st.floats(0.0, 1.0), v=st.floats(0.0, 1.0))
def test_round_trip_returns_the_point(source: tuple[int, int], model: tuple[int, int],
                                      u: float, v: float) -> None:
    geometry = Letterbox.fit(source, model)
    point = np.array([u * source[0], v * source[1]])
    there = geometry.to_input(point)
    # Inside the input, within the resized region …
    left, top = geometry.pad
    assert left - 1e-6 <= there[0] <= left + geometry.resized[0] + 1e-6
    assert top - 1e-6 <= there[1] <= top + geometry.resized[1] + 1e-6
    assert geometry.resized[0] + left <= model[0]
    assert geometry.resized[1] + top <= model[1]
    # … and back to itself.
    back = geometry.to_source(there)
    assert np.abs(back - point).max() <= 0.5


@settings(max_examples=200, deadline=None)
@given(source=sizes, model=model_sizes)
def test_resized_region_keeps_the_aspect_ratio(source: tuple[int, int],
                                               model: tuple[int, int]) -> None:
    geometry = Letterbox.fit(source, model)
    new_w, new_h = geometry.resized
    # One side fills the input, the other is the rounded aspect-preserving size.
    gain = min(model[0] / source[0], model[1] / source[1])
    assert abs(new_w - source[0] * gain) <= 0.5 + 1e-9 or new_w == 1
    assert abs(new_h - source[1] * gain) <= 0.5 + 1e-9 or new_h == 1
    assert new_w == model[0] or new_h == model[1]
    # Padding centred, the odd pixel after the content.
    left, top = geometry.pad
    assert 0 <= (model[0] - new_w) - 2 * left <= 1
    assert 0 <= (model[1] - new_h) - 2 * top <= 1
