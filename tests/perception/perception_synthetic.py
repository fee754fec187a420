"""Synthetic gallbladder/liver scenes with known geometry, for the perception tests.

A pinhole camera (640×512, f = 600 px) looks at a liver surface about 100 mm away: a plane,
optionally tilted, optionally curved (``z = d + a·x + b·y + c·(x² + y²)``). The gallbladder is
an ellipse in the image (or half of one, a "D", whose flat edge is a straight interface) that
bulges towards the camera and meets the liver surface at its rim. The liver fills the image on
the *attached* side of the ellipse's major axis; on the free side there is either background
(nothing) or liver lying centimetres below a lifted free edge, which only the 3D test tells apart.

The true attached interface is the attached half of the rim, lifted onto the liver surface, and
is returned densely sampled so that tests can measure coverage and error against it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

WIDTH, HEIGHT = 640, 512
FOCAL = 600.0
K = np.array([[FOCAL, 0.0, WIDTH / 2.0], [0.0, FOCAL, HEIGHT / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SyntheticScene:
    """Arrays are left out of the repr so that a failing example prints its parameters only."""

    gallbladder: BoolArray = field(repr=False)
    liver: BoolArray = field(repr=False)
    liver_bed: BoolArray = field(repr=False)
    cloud: FloatArray = field(repr=False)
    interface: FloatArray = field(repr=False)  # (P, 3) true interface, ≤ 0.1 mm apart
    # (Q, 3) the part of it still attached: without the stretch beside the liver-bed band
    attached_interface: FloatArray = field(repr=False)
    attach_dir: FloatArray = field(repr=False)  # (2,) image direction from the axis to the liver
    centre_px: FloatArray = field(repr=False)  # (2,) ellipse centre in the image
    parameters: str = ""

    def _repr_pretty_(self, printer: Any, cycle: bool) -> None:
        """Hypothesis prints falsifying examples with this: the parameters, not the arrays."""
        printer.text(f"make_scene({self.parameters})")


def surface_depth(
    x_n: FloatArray, y_n: FloatArray, depth: float, tilt: tuple[float, float], curvature: float
) -> FloatArray:
    """z of the liver surface along the rays (x_n, y_n, 1)."""
    a, b = tilt
    linear = 1.0 - a * x_n - b * y_n
    if curvature == 0.0:
        return depth / linear
    quad = curvature * (x_n**2 + y_n**2)
    safe = np.where(quad > 1e-15, quad, 1.0)
    with np.errstate(invalid="ignore"):  # a ray that misses the surface gives NaN, as it should
        root = (linear - np.sqrt(linear**2 - 4.0 * quad * depth)) / (2.0 * safe)
    return np.where(quad > 1e-15, root, depth / linear)


def _rays(u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    return (u - K[0, 2]) / FOCAL, (v - K[1, 2]) / FOCAL


def make_scene(
    *,
    centre: tuple[float, float] = (320.0, 256.0),
    semi_axes: tuple[float, float] = (120.0, 60.0),
    angle_deg: float = 90.0,
    attach: Literal[1, -1] = 1,
    shape: Literal["ellipse", "d"] = "ellipse",
    depth: float = 0.1,
    tilt: tuple[float, float] = (0.0, 0.0),
    curvature: float = 0.0,
    bulge: float = 0.004,
    free_side: Literal["background", "lifted_liver"] = "background",
    lift: float = 0.012,
    bed_band_px: int = 0,
) -> SyntheticScene:
    """One scene; ``angle_deg`` is the major axis' angle from the image u axis.

    ``attach`` picks which side of the major axis the liver is on: +1 is the side of the normal
    ``(-sin θ, cos θ)`` of the major axis direction ``(cos θ, sin θ)``.
    """
    theta = np.deg2rad(angle_deg)
    # Rounded so that axis-aligned scenes are exactly axis-aligned (cos 90° is 6e-17, not 0).
    major = np.round(np.array([np.cos(theta), np.sin(theta)]), 12)
    attach_dir = attach * np.array([-major[1], major[0]])
    c = np.asarray(centre, dtype=np.float64)
    a_px, b_px = semi_axes

    v_grid, u_grid = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float64)
    du, dv = u_grid - c[0], v_grid - c[1]
    xi = du * major[0] + dv * major[1]
    eta = du * attach_dir[0] + dv * attach_dir[1]  # > 0 towards the liver
    r2 = (xi / a_px) ** 2 + (eta / b_px) ** 2
    gallbladder = r2 <= 1.0
    if shape == "d":
        gallbladder &= eta <= 0.0
    liver_side = eta > 0.0
    liver = ~gallbladder & (liver_side if free_side == "background" else np.ones_like(liver_side))
    liver_bed = np.zeros_like(liver)
    if bed_band_px > 0:
        # A band of exposed liver bed along the upper half of the attached rim.
        near_rim = (r2 > 1.0) & (np.sqrt(r2) < 1.0 + bed_band_px / b_px) & liver_side & (xi < 0)
        liver_bed = near_rim & liver
        liver = liver & ~liver_bed

    x_n, y_n = _rays(u_grid, v_grid)
    z_surface = surface_depth(x_n, y_n, depth, tilt, curvature)
    # The organ bulges towards the camera and meets the surface at its rim; on the free side its
    # edge is lifted off the liver, ramping up over a quarter of the minor axis past a 2 px dead
    # zone (the pixel staircase of the flat edge of a "d" lies in the dead zone).
    rise = bulge * np.clip(1.0 - r2, 0.0, None)
    if shape == "d":  # the flat edge is the rim there
        rise = rise * np.clip(-eta / (0.5 * b_px), 0.0, 1.0)
    free_lift = lift * np.clip((-eta - 2.0) / (0.25 * b_px), 0.0, 1.0)
    z = np.where(gallbladder, z_surface - rise - free_lift, z_surface)
    cloud = np.stack((x_n * z, y_n * z, z), axis=-1)

    interface_px = _interface_pixels(c, major, attach_dir, a_px, b_px, shape)
    iu, iv = interface_px[:, 0], interface_px[:, 1]
    ix, iy = _rays(iu, iv)
    iz = surface_depth(ix, iy, depth, tilt, curvature)
    interface = np.stack((ix * iz, iy * iz, iz), axis=1)
    # The bed band marks the upper half as dissected: the gallbladder's edge there is free.
    still_attached = (interface_px - c) @ major >= 0.0 if bed_band_px > 0 else np.ones(
        interface.shape[0], dtype=bool)
    parameters = (
        f"centre={centre}, semi_axes={semi_axes}, angle_deg={angle_deg}, attach={attach}, "
        f"shape={shape!r}, depth={depth}, tilt={tilt}, curvature={curvature}, bulge={bulge}, "
        f"free_side={free_side!r}, lift={lift}, bed_band_px={bed_band_px}"
    )
    return SyntheticScene(
        gallbladder, liver, liver_bed, cloud, interface, interface[still_attached], attach_dir, c,
        parameters,
    )


def _interface_pixels(
    c: FloatArray,
    major: FloatArray,
    attach_dir: FloatArray,
    a_px: float,
    b_px: float,
    shape: str,
) -> FloatArray:
    if shape == "d":
        s = np.linspace(-a_px, a_px, 4000)
        return c + s[:, None] * major
    t = np.linspace(-np.pi / 2, np.pi / 2, 8000)
    return c + (a_px * np.sin(t))[:, None] * major + (b_px * np.cos(t))[:, None] * attach_dir


def nearest_distances(points: FloatArray, targets: FloatArray) -> FloatArray:
    """For each of ``points``, the distance to the nearest of ``targets`` (brute force, chunked)."""
    out = np.empty(points.shape[0])
    for start in range(0, points.shape[0], 512):
        chunk = points[start : start + 512]
        d = np.linalg.norm(chunk[:, None, :] - targets[None, :, :], axis=2)
        out[start : start + 512] = d.min(axis=1)
    return out


def coverage(extracted: FloatArray, interface: FloatArray, tolerance: float = 0.003) -> float:
    """Fraction of the true interface with an extracted point within ``tolerance``."""
    if extracted.shape[0] == 0:
        return 0.0
    return float(np.mean(nearest_distances(interface, extracted) <= tolerance))


def mean_error(extracted: FloatArray, interface: FloatArray) -> float:
    return float(np.mean(nearest_distances(extracted, interface)))


def rigid_motion(cloud: FloatArray, rotation: FloatArray, translation: FloatArray) -> FloatArray:
    """Apply ``p -> R p + t`` to every point of an organised cloud."""
    return np.asarray(cloud @ rotation.T + translation, dtype=np.float64)
