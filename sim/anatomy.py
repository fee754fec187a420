"""Procedural anatomy: everything the seed decides, as plain numbers (no MuJoCo here).

World frame of the twin: z up, the liver is a patch of a sphere of radius ``liver_radius``
whose top touches the origin; the gallbladder lies on it with its long axis along world x, the
neck (cystic pedicle) at +x and the fundus at -x, and its interface with the liver (the
boundary of interest, where the connective attachments are) along its +y side.

The seed varies: gallbladder length, width, dome height and shape; the interface's bow
(scaled so its mean deviation from the best-fit line is drawn from the configured range);
liver curvature; colours and the liver texture; the light; the endoscope pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from sim.config import CameraConfig, SimConfig

FloatArray = npt.NDArray[np.float64]


def boundary_deviation(points: npt.ArrayLike) -> float:
    """Mean distance of points from their PCA (best-fit) line, metres (as perception defines it)."""
    p = np.asarray(points, dtype=np.float64)
    if p.shape[0] < 2:
        return 0.0
    centred = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    direction = vt[0]
    along = centred @ direction
    residual = centred - np.outer(along, direction)
    return float(np.linalg.norm(residual, axis=1).mean())


@dataclass(frozen=True)
class Anatomy:
    """One seeded anatomy.

    Attributes:
        liver_radius: radius of the liver's sphere, centred at (0, 0, -radius).
        points: (nu*nv, 3) rest positions of the gallbladder flex vertices, world frame.
        triangles: (T, 3) vertex indices of the flex.
        texcoord: (nu*nv, 2) texture coordinates of the flex.
        boundary: vertex indices along the interface, neck last (ordered fundus → neck).
        firm: per boundary vertex, whether it is a firm (neck) attachment.
        liver_vertices, liver_faces, liver_texcoord: the visual liver mesh.
        liver_texture: (S, S, 3) uint8.
        colours: RGBA per surface kind.
        camera_position, camera_rotation: left camera in the world, OpenCV optical axes
            (columns: x right, y down, z forward).
        light_position, light_direction, light_diffuse: the endoscope's light.
        anchors: (nu, 3) per boundary vertex, where its connective link meets the liver
            (a firm attachment's anchor is the vertex's rest position).
        link_length: (nu,) rest length of each connective link (0 for firm attachments).
    """

    seed: int
    liver_radius: float
    length: float
    width: float
    height: float
    nu: int
    nv: int
    points: FloatArray
    triangles: npt.NDArray[np.int64]
    texcoord: FloatArray
    boundary: tuple[int, ...]
    firm: tuple[bool, ...]
    liver_vertices: FloatArray
    liver_faces: npt.NDArray[np.int64]
    liver_texcoord: FloatArray
    liver_texture: npt.NDArray[np.uint8]
    colours: dict[str, tuple[float, float, float, float]]
    camera_position: FloatArray
    camera_rotation: FloatArray
    light_position: FloatArray
    light_direction: FloatArray
    light_diffuse: float
    target_deviation: float
    anchors: FloatArray
    link_length: FloatArray

    def liver_height(self, x: npt.ArrayLike, y: npt.ArrayLike) -> FloatArray:
        """Height of the liver surface at world (x, y)."""
        r = self.liver_radius
        return np.asarray(np.sqrt(r * r - np.square(x) - np.square(y)) - r, dtype=np.float64)

    def liver_distance(self, p: npt.ArrayLike) -> float:
        """Signed distance of a world point from the liver surface (positive outside)."""
        centre = np.array([0.0, 0.0, -self.liver_radius])
        return float(np.linalg.norm(np.asarray(p, dtype=np.float64) - centre) - self.liver_radius)

    def on_liver(self, p: npt.ArrayLike, lift: float = 0.0) -> tuple[FloatArray, FloatArray]:
        """The liver surface point radially below (or above) world point ``p``, raised by
        ``lift``, and the surface's outward normal there."""
        centre = np.array([0.0, 0.0, -self.liver_radius])
        offset = np.asarray(p, dtype=np.float64) - centre
        normal = offset / np.linalg.norm(offset)
        return centre + normal * (self.liver_radius + lift), normal

    @property
    def centre(self) -> FloatArray:
        """Centre of the gallbladder's footprint on the liver."""
        c = self.points.mean(axis=0)
        return np.array([c[0], c[1], float(self.liver_height(c[0], c[1]))])


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def _look_rotation(forward: FloatArray, right_hint: FloatArray) -> FloatArray:
    """OpenCV optical rotation (columns x right, y down, z forward) from a view direction."""
    z = forward / np.linalg.norm(forward)
    x = right_hint - np.dot(right_hint, z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _framing_distance(points: FloatArray, target: FloatArray, rotation: FloatArray,
                      cam: CameraConfig) -> float:
    """The least distance from ``target`` along the optical axis (``rotation``'s z) at which
    every point projects inside the image less ``cam.frame_margin`` of each half-field.

    A point at (x, y, z) in a frame at ``target`` with the camera's axes is seen from distance
    d at |x| / (z + d) in tangent units, inside the margin when d ≥ |x| / t_x − z.
    """
    tan_y = math.tan(cam.fovy / 2.0) * (1.0 - cam.frame_margin)
    tan_x = tan_y * cam.width / cam.height
    local = (np.asarray(points, dtype=np.float64) - target) @ rotation
    needed = np.maximum(np.abs(local[:, 0]) / tan_x, np.abs(local[:, 1]) / tan_y) - local[:, 2]
    return float(needed.max())


def _texture(rng: np.random.Generator, size: int, base: FloatArray) -> npt.NDArray[np.uint8]:
    """A liver-like texture: low-frequency mottling, lobule speckle and a few fine vessels."""
    u, v = np.meshgrid(np.linspace(0, 1, size), np.linspace(0, 1, size))
    field = np.zeros((size, size))
    for _ in range(6):
        k = rng.uniform(2, 9, size=2)
        phase = rng.uniform(0, 2 * np.pi, size=2)
        field += np.sin(2 * np.pi * k[0] * u + phase[0]) * np.sin(2 * np.pi * k[1] * v + phase[1])
    field /= 6.0
    speckle = rng.normal(0.0, 1.0, size=(size, size))
    shade = 1.0 + 0.18 * field + 0.06 * speckle
    img = base[None, None, :] * shade[:, :, None]
    for _ in range(int(rng.integers(2, 5))):  # faint vessels: dark sinusoidal lines
        a, b, c = rng.uniform(-1, 1), rng.uniform(0.2, 0.8), rng.uniform(1, 3)
        line = np.abs(v - (b + 0.08 * np.sin(2 * np.pi * c * u + a)))
        img *= (1.0 - 0.25 * np.exp(-((line / 0.004) ** 2)))[:, :, None]
    return np.asarray(np.clip(img * 255.0, 0, 255), dtype=np.uint8)


def _connective_links(
    config: SimConfig, edge: FloatArray, firm: tuple[bool, ...], radius: float
) -> tuple[FloatArray, FloatArray]:
    """Anchors on the liver and rest lengths of the slack, tension-only connective links.

    In the liver's tangent plane, ``n`` is the outward normal of the edge's best-fit line
    (toward the liver side of the interface) and ``e_k`` each edge vertex's offset along it.
    The areolar tissue's slack is at most ``attachment_slack``: the links are laid out so that,
    pulled away from the liver (along -n), each vertex goes taut at offset
    ``min(e_k, e_max - slack)`` -- the straight attachment line of the liver bed, reached by
    every vertex that bulges beyond it; a vertex already inside it is taut at rest. Each link
    runs along ``n`` from that taut point over the rest length ``attachment_length`` (or
    longer where a bulging vertex would otherwise lie beyond its anchor), so at rest every
    link is slack or just taut and the rest shape is exactly the generated anatomy.
    """
    t = config.tissue
    xy = edge[:, :2]
    mean = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - mean, full_matrices=False)
    along = vt[0]
    normal = np.array([-along[1], along[0]])
    if normal[1] < 0:  # outward: the interface is on the gallbladder's +y side
        normal = -normal
    e = (xy - mean) @ normal
    # The liver bed's attachment line is the chord between the interface's ends: the first
    # vertex still attached (after any precut) and the neck, which the cystic pedicle holds.
    # A pull away from the liver straightens the edge onto it; the firm neck cannot move, so a
    # line anywhere else leaves the neck's side of the edge bowed.
    first = min(config.anatomy.precut_attachments, len(e) - 1)
    s_along = (xy - mean) @ along
    frac = (s_along - s_along[first]) / (s_along[-1] - s_along[first])
    chord = e[first] + frac * (e[-1] - e[first])
    taut = np.minimum(e, np.maximum(chord, e - t.attachment_slack))
    # A bulging vertex at e lies within the rest length of its anchor at taut + length.
    length = max(t.attachment_length, 0.5 * float((e - taut).max()) * 1.05)
    anchor_xy = xy + np.outer(taut + length - e, normal)
    anchor_z = np.sqrt(radius**2 - np.square(anchor_xy).sum(axis=1)) - radius
    anchors = np.column_stack([anchor_xy, anchor_z])
    # The vertex rests on the liver (its radius above it): the 3D rest length includes that.
    rise = edge[:, 2] - (np.sqrt(radius**2 - np.square(xy).sum(axis=1)) - radius)
    lengths = np.sqrt(length**2 + np.square(rise))
    firm_mask = np.asarray(firm, dtype=bool)
    anchors[firm_mask] = edge[firm_mask]
    lengths[firm_mask] = 0.0
    return np.asarray(anchors, dtype=np.float64), np.asarray(lengths, dtype=np.float64)


def generate(config: SimConfig, seed: int) -> Anatomy:
    """Build the anatomy for ``seed``; the same seed always gives the same numbers."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5EED]))
    a = config.anatomy
    length = _uniform(rng, a.gallbladder_length.low, a.gallbladder_length.high)
    width = _uniform(rng, a.gallbladder_width.low, a.gallbladder_width.high)
    height = _uniform(rng, a.gallbladder_height.low, a.gallbladder_height.high)
    radius = _uniform(rng, a.liver_radius.low, a.liver_radius.high)
    target_dev = _uniform(rng, a.boundary_deviation.low, a.boundary_deviation.high)
    nu, nv = a.grid_length, a.grid_width

    # Shape of the interface's bow: a bulge away from the gallbladder (it overhangs the liver
    # in the middle), skewed and with a small second harmonic so seeds differ in shape.
    skew = _uniform(rng, 0.8, 1.3)
    second = _uniform(rng, -0.25, 0.25)
    us = np.linspace(0.0, 1.0, nu)
    bow_shape = np.sin(np.pi * us**skew) + second * np.sin(2 * np.pi * us)
    xs = (us - 0.5) * length
    unit_dev = boundary_deviation(np.column_stack([xs, bow_shape * 1e-3]))
    bow = bow_shape * 1e-3 * target_dev / unit_dev
    # The PCA line is not exactly linear in the amplitude; one correction makes it exact enough.
    bow *= target_dev / boundary_deviation(np.column_stack([xs, bow]))

    pear = 1.1 - 0.2 * us  # the fundus is wider than the neck
    half = width * (0.45 + 0.55 * np.sin(np.pi * us) ** 0.7) * pear
    taper = 0.35 + 0.65 * np.sin(np.pi * us) ** 0.6
    vs = np.linspace(0.0, 1.0, nv)
    radius_v = config.tissue.vertex_radius
    points = np.zeros((nu, nv, 3))
    for i in range(nu):
        yb = 0.5 * width + bow[i] - bow.mean()
        for j, v in enumerate(vs):
            y = yb - half[i] * (1.0 - v)
            h = height * taper[i] * np.sin(np.pi * (1.0 - v)) if 0 < j < nv - 1 else 0.0
            z = float(np.sqrt(radius**2 - xs[i] ** 2 - y**2) - radius) + h + radius_v
            points[i, j] = (xs[i], y, z)
    flat = points.reshape(-1, 3)
    flat[:, 1] -= 0.5 * width * 0.0  # footprint centred on the origin in x; y kept as built
    idx = np.arange(nu * nv).reshape(nu, nv)
    tris = []
    for i in range(nu - 1):
        for j in range(nv - 1):
            a0, b0, c0, d0 = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            tris += [(a0, b0, c0), (a0, c0, d0)]
    texcoord = np.column_stack(
        [np.repeat(us, nv), np.tile(vs, nu)]
    )
    boundary = tuple(int(idx[i, nv - 1]) for i in range(nu))
    n_firm = config.tissue.firm_neck_attachments
    firm = tuple(i >= nu - n_firm for i in range(nu))

    anchors, link_length = _connective_links(config, flat[list(boundary)], firm, radius)

    # Liver: a rounded square patch of the sphere, textured.
    n = 25
    extent = a.liver_extent
    g = np.linspace(-0.5, 0.5, n)
    gx, gy = np.meshgrid(g, g, indexing="ij")
    outline = 1.0 + 0.06 * np.sin(3 * np.arctan2(gy, gx) + _uniform(rng, 0, 6.28))
    shrink = outline / (1.0 + 1.5 * (gx**4 + gy**4))
    lx = gx * extent * shrink + 0.1 * width
    ly = gy * extent * shrink + 0.5 * width
    lz = np.sqrt(radius**2 - lx**2 - ly**2) - radius
    liver_vertices = np.column_stack([lx.ravel(), ly.ravel(), lz.ravel()])
    lidx = np.arange(n * n).reshape(n, n)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a0, b0, c0, d0 = lidx[i, j], lidx[i + 1, j], lidx[i + 1, j + 1], lidx[i, j + 1]
            faces += [(a0, b0, c0), (a0, c0, d0)]
    liver_texcoord = np.column_stack([(gx.ravel() + 0.5) * 2.0, (gy.ravel() + 0.5) * 2.0])

    liver_rgb = np.array([0.50, 0.17, 0.13]) * rng.uniform(0.85, 1.15, size=3)
    gb_rgb = np.array([0.52, 0.58, 0.42]) * rng.uniform(0.85, 1.15, size=3)
    bed_rgb = np.array([0.30, 0.08, 0.07]) * rng.uniform(0.9, 1.1, size=3)
    colours = {
        "liver": (1.0, 1.0, 1.0, 1.0),  # the texture carries the colour
        "gallbladder": (*np.clip(gb_rgb, 0, 1), 1.0),
        "liver_bed": (*np.clip(bed_rgb, 0, 1), 1.0),
    }
    texture = _texture(rng, a.texture_size, np.clip(liver_rgb, 0, 1))

    cam = config.camera
    distance = _uniform(rng, cam.working_distance.low, cam.working_distance.high)
    tilt = _uniform(rng, cam.tilt.low, cam.tilt.high)
    azimuth = _uniform(rng, cam.azimuth.low, cam.azimuth.high)
    target = np.array([0.0, 0.0, 0.5 * height]) + rng.uniform(-0.004, 0.004, size=3)
    # Looking down, tilted toward -x (the camera sits over the neck side), turned by azimuth;
    # image right is world +y so the boundary lies on the right of the gallbladder (paper).
    forward = np.array(
        [-np.sin(tilt) * np.cos(azimuth), -np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)]
    )
    rotation = _look_rotation(forward, np.array([0.0, 1.0, 0.0]))
    # Twin seeds 103 and 2005 showed the sac running out of the image from the start, and
    # their runs ended "what lies beyond may still be attached": no view a surgeon would hand
    # to an autonomous task. Backing off keeps every other seed's draw unchanged.
    distance = max(distance, min(_framing_distance(flat, target, rotation, cam),
                                 cam.working_distance.high))
    position = target - distance * rotation[:, 2]
    light_position = position + rng.uniform(-0.01, 0.01, size=3)
    light_direction = target - light_position
    light_direction /= np.linalg.norm(light_direction)
    return Anatomy(
        seed=seed,
        liver_radius=radius,
        length=length,
        width=width,
        height=height,
        nu=nu,
        nv=nv,
        points=flat,
        triangles=np.asarray(tris, dtype=np.int64),
        texcoord=texcoord,
        boundary=boundary,
        firm=firm,
        liver_vertices=liver_vertices,
        liver_faces=np.asarray(faces, dtype=np.int64),
        liver_texcoord=liver_texcoord,
        liver_texture=texture,
        colours=colours,
        camera_position=position,
        camera_rotation=rotation,
        light_position=light_position,
        light_direction=light_direction,
        light_diffuse=_uniform(rng, 0.55, 0.85),
        target_deviation=target_dev,
        anchors=anchors,
        link_length=link_length,
    )
