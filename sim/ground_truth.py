"""Ground truth of the twin, for tests and metrics (never for the executive's own decisions).

All positions are in the ``ecm_left`` camera frame (OpenCV optical), metres, unless a name says
``_world``.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from executive.geometry import Pose
from perception.scene import LABELS
from sim.anatomy import boundary_deviation
from sim.camera import SimStereoCamera
from sim.esu import EnergyInterval
from sim.world import CutEvent, GraspEvent, SimWorld

FloatArray = npt.NDArray[np.float64]


class GroundTruth:
    def __init__(self, world: SimWorld, camera: SimStereoCamera) -> None:
        self._world = world
        self._camera = camera

    # ------------------------------------------------------------------ tissue
    def boundary_world(self) -> FloatArray:
        """Remaining attachment curve (gallbladder side), ordered fundus → neck, world frame."""
        w = self._world
        ids = [v for v, a in zip(w.anatomy.boundary, w.attached, strict=True) if a]
        out: FloatArray = np.array(w.data.xpos[w.vertex_bodies[ids]], dtype=np.float64)
        return out

    def boundary(self) -> FloatArray:
        """Remaining attachment curve as ordered 3D points, camera frame."""
        return self._camera.to_camera(self.boundary_world()).reshape(-1, 3)

    def boundary_deviation(self) -> float:
        """Mean distance of the remaining boundary from its best-fit line, metres."""
        return boundary_deviation(self.boundary())

    @property
    def attached_fraction(self) -> float:
        return float(np.mean(self._world.attached))

    @property
    def attached(self) -> npt.NDArray[np.bool_]:
        out: npt.NDArray[np.bool_] = self._world.attached.copy()
        return out

    def attachment_locations(self) -> FloatArray:
        """Every attachment (cut or not), camera frame, fundus → neck."""
        return self._camera.to_camera(self._world.attachment_locations())

    @property
    def cut_events(self) -> tuple[CutEvent, ...]:
        return tuple(self._world.cut_events)

    @property
    def collateral_area_mm2(self) -> float:
        return self._world.collateral.area_mm2

    @property
    def collateral_energy(self) -> float:
        """Energy delivered on liver away from attachments, J."""
        return self._world.collateral.energy

    @property
    def dissection_energy(self) -> float:
        return self._world.dissection_energy

    @property
    def energy_intervals(self) -> tuple[EnergyInterval, ...]:
        return self._world.energy_unit.intervals

    # ------------------------------------------------------------------ grasp
    @property
    def grasped_vertices(self) -> tuple[int, ...]:
        return self._world.grasped

    @property
    def grasp_tension(self) -> float:
        return self._world.grasp_tension

    @property
    def grasp_events(self) -> tuple[GraspEvent, ...]:
        return tuple(self._world.grasp_events)

    # ------------------------------------------------------------------ instruments
    def instrument_pose(self, tool: str) -> Pose:
        """True tool pose in the camera frame (``tool`` is 'fbf' or 'pch')."""
        arm = self._world.fbf if tool == "fbf" else self._world.pch
        return self._camera.pose_world.inverse() @ arm.true_pose_world

    def keypoints_3d(self) -> Mapping[str, FloatArray]:
        return self._camera.keypoints_3d()

    def keypoints_2d(self) -> Mapping[str, FloatArray]:
        """Projections of the keypoints (no visibility test; see StereoFrame.keypoints)."""
        return {k: self._camera.project(v) for k, v in self.keypoints_3d().items()}

    def masks(self) -> dict[str, npt.NDArray[np.bool_]]:
        """True per-class masks of the left image now (renders a label pass)."""
        labels = self._camera.capture(depth=False, labels=True, keypoints=False).labels
        assert labels is not None
        return {name: labels == value for name, value in LABELS.items()}
