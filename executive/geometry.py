"""Rigid transforms in SI units.

A deliberately small SE(3) type: a position (metres) and a rotation matrix, immutable, with the
handful of operations the executive needs. Conversions to and from quaternions go through
``scipy.spatial.transform.Rotation`` (quaternions in scalar-last order, as ROS uses them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation

FloatArray = npt.NDArray[np.float64]


def _readonly(array: npt.ArrayLike, shape: tuple[int, ...]) -> FloatArray:
    out = np.array(array, dtype=np.float64)
    if out.shape != shape:
        raise ValueError(f"expected shape {shape}, got {out.shape}")
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform ``T = (R, p)`` mapping points of a child frame into a parent frame.

    Poses compare by identity (``eq=False``): equality of floating-point transforms needs a
    tolerance, so use :meth:`isclose`.
    """

    position: FloatArray
    rotation: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _readonly(self.position, (3,)))
        rotation = _readonly(self.rotation, (3, 3))
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6) or np.linalg.det(
            rotation
        ) < 0:
            raise ValueError("rotation is not a proper rotation matrix")
        object.__setattr__(self, "rotation", rotation)

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.zeros(3), np.eye(3))

    @classmethod
    def from_translation(cls, xyz: npt.ArrayLike) -> Pose:
        return cls(np.asarray(xyz, dtype=np.float64), np.eye(3))

    @classmethod
    def from_quaternion(cls, xyz: npt.ArrayLike, quat_xyzw: npt.ArrayLike) -> Pose:
        return cls(np.asarray(xyz, dtype=np.float64), Rotation.from_quat(quat_xyzw).as_matrix())

    @classmethod
    def from_rotvec(cls, xyz: npt.ArrayLike, rotvec: npt.ArrayLike) -> Pose:
        return cls(np.asarray(xyz, dtype=np.float64), Rotation.from_rotvec(rotvec).as_matrix())

    @classmethod
    def from_matrix(cls, matrix: npt.ArrayLike) -> Pose:
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"expected a 4x4 matrix, got {m.shape}")
        return cls(m[:3, 3], m[:3, :3])

    def as_matrix(self) -> FloatArray:
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.position
        return m

    def quaternion(self) -> FloatArray:
        """Rotation as a unit quaternion (x, y, z, w)."""
        return np.asarray(Rotation.from_matrix(self.rotation).as_quat(), dtype=np.float64)

    def __matmul__(self, other: Pose) -> Pose:
        return Pose(self.rotation @ other.position + self.position, self.rotation @ other.rotation)

    def inverse(self) -> Pose:
        rt = self.rotation.T
        return Pose(-rt @ self.position, rt)

    def apply(self, points: npt.ArrayLike) -> FloatArray:
        """Transform a point (3,) or points (N, 3) from the child frame into the parent frame."""
        p = np.asarray(points, dtype=np.float64)
        return np.asarray(p @ self.rotation.T + self.position, dtype=np.float64)

    def with_position(self, position: npt.ArrayLike) -> Pose:
        return Pose(np.asarray(position, dtype=np.float64), self.rotation)

    def with_rotation(self, rotation: npt.ArrayLike) -> Pose:
        return Pose(self.position, np.asarray(rotation, dtype=np.float64))

    def isclose(self, other: Pose, atol: float = 1e-9) -> bool:
        return bool(
            np.allclose(self.position, other.position, atol=atol)
            and np.allclose(self.rotation, other.rotation, atol=atol)
        )

    def distance_to(self, other: Pose) -> float:
        """Euclidean distance between the two origins, metres."""
        return float(np.linalg.norm(self.position - other.position))

    def angle_to(self, other: Pose) -> float:
        """Angle of the relative rotation, radians in [0, π]."""
        relative = self.rotation.T @ other.rotation
        cos = (np.trace(relative) - 1.0) / 2.0
        return float(np.arccos(np.clip(cos, -1.0, 1.0)))


def rotation_between(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation matrix taking unit direction ``a`` onto unit direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    c = float(np.dot(a, b))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Antiparallel: rotate by π about any axis orthogonal to a.
        ortho = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(a, ortho)
        axis /= np.linalg.norm(axis)
        return np.asarray(Rotation.from_rotvec(np.pi * axis).as_matrix(), dtype=np.float64)
    return np.asarray(
        Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix(), dtype=np.float64
    )
