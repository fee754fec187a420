"""Tool axes and the surface-frame → tool-frame mapping shared by the skills.

Conventions (docs/sim.md, DESIGN §4):

* Everything is in the camera frame ``ecm_left`` (x right, y down, z forward).
* A tool frame's columns are its x, y, z axes; z is *distal* (from the wrist toward the tip).
  Skills name a tool axis with a sign: ``"-x"`` is the tool's negative x axis expressed in the
  camera frame.
* The gallbladder's local :class:`~perception.scene.SurfaceFrame` (PCA) has a ``primary`` axis
  along the boundary, a ``secondary`` axis from the skeleton toward the boundary and a
  ``normal`` toward the camera, right-handed.

The mapping from surface axes to tool axes is data, not code: :class:`AxisMapping` says which
signed surface axis each tool axis is aligned with, and refuses a mapping that is not a proper
(right-handed) rotation. The defaults follow the paper (Section III-C/D):

``GRASP_MAPPING`` (FBF parallel to the surface): x = +normal, y = +primary, z = +secondary.
    The FBF's −x then points *through* the surface (the approach direction) and its −z is
    tangential to the surface, away from the boundary (the pull direction); the jaws (z distal)
    lie along the surface pointing toward the boundary, as a left arm reaching right does.
``DISSECT_MAPPING`` (PCH orthogonal to the surface): x = +primary, y = −secondary,
    z = −normal. The hook's shaft (z distal) points into the surface, so the instrument stands
    off the liver instead of lying on it; the hook bends (tool +y) away from the liver side of
    the boundary; −z (back up the shaft) is the natural retraction.
"""

from __future__ import annotations

from typing import Literal, get_args

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, model_validator
from scipy.spatial.transform import Rotation

from perception.scene import SurfaceFrame

FloatArray = npt.NDArray[np.float64]

ToolAxis = Literal["+x", "-x", "+y", "-y", "+z", "-z"]
SurfaceAxis = Literal[
    "+primary", "-primary", "+secondary", "-secondary", "+normal", "-normal"
]

_TOOL_INDEX = {"x": 0, "y": 1, "z": 2}
_SURFACE_INDEX = {"primary": 0, "secondary": 1, "normal": 2}
TOOL_AXES: tuple[str, ...] = get_args(ToolAxis)


def _signed(name: str) -> tuple[float, str]:
    if name[:1] not in "+-" or len(name) < 2:
        raise ValueError(f"axis {name!r} needs a sign: '+{name}' or '-{name}'")
    return (1.0 if name[0] == "+" else -1.0), name[1:]


def tool_axis(rotation: npt.ArrayLike, axis: str) -> FloatArray:
    """The signed tool axis ``axis`` (``"-x"`` …) of a tool rotation, in the parent frame."""
    sign, letter = _signed(axis)
    if letter not in _TOOL_INDEX:
        raise ValueError(f"unknown tool axis {axis!r}; use one of {', '.join(TOOL_AXES)}")
    matrix = np.asarray(rotation, dtype=np.float64)
    return np.asarray(sign * matrix[:, _TOOL_INDEX[letter]], dtype=np.float64)


def surface_axis(frame: SurfaceFrame, axis: str) -> FloatArray:
    """The signed surface axis ``axis`` (``"+normal"`` …) of ``frame``, camera frame."""
    sign, name = _signed(axis)
    if name not in _SURFACE_INDEX:
        raise ValueError(f"unknown surface axis {axis!r}; use primary, secondary or normal")
    return np.asarray(sign * frame.axes[:, _SURFACE_INDEX[name]], dtype=np.float64)


class AxisMapping(BaseModel):
    """Which signed surface axis each tool axis is aligned with; a proper rotation."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    x: SurfaceAxis
    y: SurfaceAxis
    z: SurfaceAxis

    @model_validator(mode="after")
    def _proper_rotation(self) -> AxisMapping:
        matrix = self.signed_permutation()
        if sorted(_signed(a)[1] for a in (self.x, self.y, self.z)) != sorted(_SURFACE_INDEX):
            raise ValueError(
                f"tool axes must map to three different surface axes, got x={self.x}, "
                f"y={self.y}, z={self.z}"
            )
        if np.linalg.det(matrix) < 0:
            raise ValueError(
                f"mapping x={self.x}, y={self.y}, z={self.z} is left-handed (a reflection, "
                "not a rotation); flip the sign of one axis"
            )
        return self

    def signed_permutation(self) -> FloatArray:
        """Columns: the tool axes in surface-frame coordinates."""
        matrix = np.zeros((3, 3))
        for column, axis in enumerate((self.x, self.y, self.z)):
            sign, name = _signed(axis)
            matrix[_SURFACE_INDEX[name], column] = sign
        return matrix

    def tool_rotation(self, frame: SurfaceFrame) -> FloatArray:
        """The tool rotation (camera frame) whose axes lie along the mapped surface axes.

        PCA axes from a noisy cloud are only nearly orthonormal; the result is the nearest
        proper rotation (SVD), so the driver always receives a valid rotation matrix.
        """
        return nearest_rotation(frame.axes @ self.signed_permutation())

    def describe(self) -> str:
        return f"x={self.x}, y={self.y}, z={self.z}"


GRASP_MAPPING = AxisMapping(x="+normal", y="+primary", z="+secondary")
DISSECT_MAPPING = AxisMapping(x="+primary", y="-secondary", z="-normal")


def nearest_rotation(matrix: npt.ArrayLike) -> FloatArray:
    """The proper rotation nearest to ``matrix`` in the Frobenius norm."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt, dtype=np.float64)


def rotation_angle(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Angle of the rotation from ``a`` to ``b``, radians in [0, π]."""
    relative = np.asarray(a, dtype=np.float64).T @ np.asarray(b, dtype=np.float64)
    cos = (np.trace(relative) - 1.0) / 2.0
    return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotate_towards(current: npt.ArrayLike, goal: npt.ArrayLike, max_angle: float) -> FloatArray:
    """Turn ``current`` toward ``goal`` by at most ``max_angle`` radians (geodesic)."""
    if max_angle < 0:
        raise ValueError(f"max_angle must be >= 0, got {max_angle}")
    start = np.asarray(current, dtype=np.float64)
    rotvec = Rotation.from_matrix(start.T @ np.asarray(goal, dtype=np.float64)).as_rotvec()
    angle = float(np.linalg.norm(rotvec))
    if angle <= max_angle:
        return np.asarray(goal, dtype=np.float64)
    partial = Rotation.from_rotvec(rotvec * (max_angle / angle)).as_matrix()
    return np.asarray(start @ partial, dtype=np.float64)


def frame_is_finite(frame: SurfaceFrame) -> bool:
    return bool(np.all(np.isfinite(frame.axes)) and np.all(np.isfinite(frame.origin)))
