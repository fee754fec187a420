"""``align``: orient an instrument to the gallbladder's local surface frame, position held.

Paper, Section III-C/D: before grasping, the FBF is aligned *parallel* to the surface between
the skeleton and the boundary (its frame from the local PCA frame); before dissecting, the PCH
is aligned *orthogonal* to it, which keeps the hook off the liver. ``role`` picks the default
mapping of surface axes to tool axes (:data:`skills.frames.GRASP_MAPPING`,
:data:`skills.frames.DISSECT_MAPPING`); ``tool_x``/``tool_y``/``tool_z`` override it, all
three or none, and must form a right-handed frame.

Each tick the target orientation is recomputed from the tick's Scene (the tissue moves) and
the tool turns toward it by at most ``max_rate`` × the time since the last command (the
driver's own per-command cap applies as well); the tool-tip position stays where it was when
the skill started. SUCCESS once the measured orientation is within ``tolerance`` of the
target. FAILURE without a Scene, with a stale one, or without a (finite) surface frame.

``lean`` tilts the mapped orientation's shaft (tool z) away from the camera's line of sight,
in the plane of the shaft and that line, by the given angle. A PCH standing exactly on the
surface normal is seen by an endoscope looking 20-35 deg off that normal almost down its shaft:
the 8 mm shaft then hides the clevis, its screws and the hook's bend (the twin measured every
PCH keypoint but the hook's tip occluded, by 3-15 mm of shaft, at the boundary), so vision
loses the instrument exactly when it cuts. Leaning the shaft back by 30-40 deg keeps the hook
off the liver (the reason for the orthogonal alignment) and shows the instrument from the
side, as a PSM entering through its own port does. 0 (the default) is the paper's mapping.

``view_tilt`` chooses the orientation from the camera's view of the tool instead: once, on the
first Scene with a boundary, the skill scores orientations within ``view_tilt`` of the mapped
one — the tool axis tilted by 0, 10, 20 … degrees toward twelve directions, each rolled by 0 or
±``view_roll`` about it — by how many of the tool's keypoints the camera would see with the
tool point at five points along the boundary, where the hook will cut
(:func:`skills.tool_view.keypoints_in_view`: the shaft runs from the wrist to the arm's remote
centre of motion and hides what lies behind it). The most wins; of those, the smallest turn
from the mapped orientation. The chosen turn is kept, relative to the surface frame, for the
rest of the skill. A fixed lean cannot do it: the shaft's direction is set by the remote
centre, not by the wrist, and where it lies 12-27 deg off the line of sight (twin seeds 85-95)
the 35 deg lean left every keypoint but the hook's tip 20-30 mm behind the shaft on oracle
seed 90, whose every round then lost the track. It needs the arm's visual correction to know
the tool's keypoints (``keypoint_offsets``, as a run's config gives them); without it, and
without a projection in the Scene, ``lean`` applies and the detail says so.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np
import numpy.typing as npt
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation

from executive.geometry import Pose, rotation_between
from executive.skill import Skill
from executive.tree.units import Angle, AngularSpeed, Duration, Length
from perception.scene import Scene
from skills.frames import (
    DISSECT_MAPPING,
    GRASP_MAPPING,
    AxisMapping,
    SurfaceAxis,
    frame_is_finite,
    rotate_towards,
    rotation_angle,
)
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE, finite_points, scene_problem
from skills.tool_view import DEFAULT_SHAFT_RADIUS, DEFAULT_SHAFT_START, keypoints_in_view

FloatArray = npt.NDArray[np.float64]

ROLE_MAPPINGS: Mapping[str, AxisMapping] = {"grasp": GRASP_MAPPING, "dissect": DISSECT_MAPPING}


def lean_away_from_camera(rotation: FloatArray, point: FloatArray, angle: float) -> FloatArray:
    """``rotation`` turned so that its z axis leans ``angle`` further from the camera's line of
    sight through ``point`` (camera frame: the camera sits at the origin).

    The turn is about the axis normal to both z and the line of sight; when z lies along the
    line itself, the lean goes toward camera x (any direction is as good, this one is fixed).
    """
    z = rotation[:, 2]
    sight = point / np.linalg.norm(point)  # from the camera into the scene
    away = z - float(z @ sight) * sight  # z's component across the line of sight
    if np.linalg.norm(away) < 1e-6:
        away = np.array([1.0, 0.0, 0.0]) - sight[0] * sight
    away /= np.linalg.norm(away)
    # z = cos(a) sight' + sin(a) away, with a its angle from the line of sight: add ``angle``.
    current = math.atan2(float(z @ away), float(z @ sight))
    leaned = math.cos(current + angle) * sight + math.sin(current + angle) * away
    out: FloatArray = rotation_between(z, leaned) @ rotation
    return out


class AlignParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    arm: str
    role: Literal["grasp", "dissect"] = Field(
        description="grasp: FBF parallel to the surface; dissect: PCH orthogonal to it"
    )
    max_rate: AngularSpeed = Field(default=math.radians(15.0), gt=0,
                                   le=math.radians(90.0), description="rotation rate limit")
    tolerance: Angle = Field(default=math.radians(2.0), gt=0, le=math.radians(20.0))
    tool_x: SurfaceAxis | None = Field(default=None, description="surface axis for tool x")
    tool_y: SurfaceAxis | None = Field(default=None, description="surface axis for tool y")
    tool_z: SurfaceAxis | None = Field(default=None, description="surface axis for tool z")
    lean: Angle = Field(default=0.0, ge=0, le=math.radians(60.0),
                        description="shaft leaned away from the camera's line of sight by this")
    view_tilt: Angle = Field(
        default=0.0, ge=0, le=math.radians(60.0),
        description="choose, within this angle of the mapped orientation, the one that shows "
                    "the most keypoints along the boundary (0: off; needs the tool's keypoints)")
    view_roll: Angle = Field(default=math.radians(45.0), ge=0, le=math.radians(90.0),
                             description="the roll about the tool axis tried each side")
    shaft_start: Length = Field(default=DEFAULT_SHAFT_START, gt=0,
                                description="back along the tool's -z to where the shaft begins")
    shaft_radius: Length = Field(default=DEFAULT_SHAFT_RADIUS, gt=0)
    max_scene_age: Duration = Field(default=DEFAULT_MAX_SCENE_AGE, gt=0)

    @model_validator(mode="after")
    def _all_or_no_axes(self) -> AlignParams:
        given = [a is not None for a in (self.tool_x, self.tool_y, self.tool_z)]
        if any(given) and not all(given):
            raise ValueError("give all of tool_x, tool_y, tool_z or none (the role's default)")
        self.mapping()  # a left-handed or degenerate mapping is an error at load time
        return self

    def mapping(self) -> AxisMapping:
        if self.tool_x is None or self.tool_y is None or self.tool_z is None:
            return ROLE_MAPPINGS[self.role]
        return AxisMapping(x=self.tool_x, y=self.tool_y, z=self.tool_z)


class Align(Skill[AlignParams]):
    """Turn the tool to the surface frame's mapped orientation; the tip does not move."""

    Params = AlignParams
    motion = True
    example_params: ClassVar[Mapping[str, Any] | None] = {"arm": "psm1", "role": "dissect"}

    def on_start(self) -> None:
        arm = self.arm(self.params.arm)
        self._mapping = self.params.mapping()
        self._hold_position = arm.setpoint_cp_camera().value.position
        self._last_command: float | None = None
        #: the view's turn from the mapped orientation, in the tool frame (None: not chosen yet)
        self._view: FloatArray | None = None
        self._view_note = ""

    def on_tick(self) -> Status:
        now = self.now()
        scene = self.scene
        problem = scene_problem(scene, now, self.params.max_scene_age)
        if problem is not None or scene is None:
            return self.fail(f"cannot align: {problem}")
        frame = scene.surface_frame
        if frame is None or not frame_is_finite(frame):
            why = "; ".join(scene.errors) or "not computed"
            return self.fail(f"cannot align: no surface frame in the Scene ({why})")
        target = self._mapping.tool_rotation(frame)
        if self.params.view_tilt > 0.0 and self._view is None:
            self._view, self._view_note = self._choose_view(scene, target)
        if self._view is not None:
            target = target @ self._view
        elif self.params.lean > 0.0:
            target = lean_away_from_camera(target, frame.origin, self.params.lean)
        arm = self.arm(self.params.arm)
        error = rotation_angle(arm.measured_cp().rotation, target)
        if error <= self.params.tolerance:
            return self.succeed(
                f"aligned ({self.params.role}: {self._mapping.describe()}) within "
                f"{math.degrees(error):.1f}°{self._view_note}"
            )
        dt = (arm.limits.control_period if self._last_command is None
              else max(0.0, now - self._last_command))
        current = arm.setpoint_cp_camera().value.rotation
        step = rotate_towards(current, target, self.params.max_rate * dt)
        arm.servo_cp(Pose(self._hold_position, step))
        self._last_command = now
        return Status.RUNNING

    def _choose_view(self, scene: Scene, mapped: FloatArray) -> tuple[FloatArray | None, str]:
        """The turn from ``mapped`` (tool frame) that shows the most keypoints along the
        boundary, with the note for the detail; ``None`` when the model cannot say."""
        p = self.params
        arm = self.arm(p.arm)
        correction = arm.correction
        offsets = dict(getattr(correction, "keypoint_offsets", None) or {})
        mask = next(iter(scene.masks.values()), None)
        boundary = finite_points(np.asarray(scene.boundary_points, dtype=np.float64))
        why = ("the arm's correction knows no keypoints" if not offsets
               else "the Scene has no projection" if scene.projection is None or mask is None
               else "the Scene has no boundary" if boundary.shape[0] == 0 else None)
        if why is not None or mask is None or scene.projection is None:
            fallback = (f"leaned {math.degrees(p.lean):.0f}°" if p.lean > 0.0
                        else "the mapped orientation")
            return None, f"; view not chosen ({why}): {fallback}"
        rcm = arm.driver.to_camera(Pose.identity()).position
        at = boundary[np.linspace(0, boundary.shape[0] - 1, 5).round().astype(int)]
        projection, size = scene.projection, mask.shape

        def views(rotation: FloatArray) -> int:
            """Keypoint views the model gives with the tool point at each of ``at``."""
            return sum(
                sum(int(seen) for seen in keypoints_in_view(
                    projection, size, Pose(point, rotation), offsets, rcm,
                    shaft_start=p.shaft_start, shaft_radius=p.shaft_radius).values())
                for point in at)

        tilts = np.arange(0.0, p.view_tilt + 1e-9, math.radians(10.0))
        best: tuple[int, float, FloatArray] | None = None
        for tilt, azimuth, roll in itertools.product(
                tilts, np.radians(np.arange(0.0, 360.0, 30.0)), (0.0, p.view_roll, -p.view_roll)):
            if tilt == 0.0 and azimuth > 0.0:
                continue  # untilted, every azimuth is the same orientation
            turn = (Rotation.from_rotvec([math.cos(azimuth) * tilt, math.sin(azimuth) * tilt, 0.0])
                    * Rotation.from_rotvec([0.0, 0.0, roll])).as_matrix()
            rotation = mapped @ turn
            seen = views(rotation)
            angle = rotation_angle(mapped, rotation)
            if best is None or (-seen, angle) < (-best[0], best[1]):
                best = (seen, angle, turn)
        assert best is not None  # tilt 0, roll 0 is always a candidate
        plain = views(mapped)
        total = len(offsets) * at.shape[0]
        return best[2], (f"; view: turned {math.degrees(best[1]):.0f}° from the mapped "
                         f"orientation, {best[0]} of {total} keypoint views along the boundary "
                         f"({plain} unturned)")
