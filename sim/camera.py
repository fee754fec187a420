"""The twin's stereo endoscope, implementing perception's ``StereoCamera`` protocol.

Conventions. Frames are OpenCV optical (x right, y down, z forward); MuJoCo cameras look along
their -z with y up, so the model's camera axes are (x, -y) of the optical frame (see
:func:`sim.model._mj_camera_axes`). Pixel centres are at integer coordinates, so the principal
point of the exact pinhole MuJoCo renders is ((W-1)/2, (H-1)/2) and the focal length is
``(H/2) / tan(fovy/2)`` in both axes. ``calibration`` is that exact model: zero distortion,
``R = I`` and ``T = (-baseline, 0, 0)`` (left → right).

Speed (CPU, llvmpipe): one GL context and one ``MjvScene`` are made once and reused; the left
eye's colour and depth come from one render pass; the right eye reuses the scene and only
moves the camera; the label pass (segmentation colours) runs only when labels are asked for;
no shadows, no multisampling; output buffers are preallocated.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from executive.geometry import Pose
from perception.calibration import save_calibration
from perception.scene import KEYPOINTS, LABELS, Instrument, StereoCalibration, StereoFrame
from sim.model import VISIBLE_GROUP
from sim.world import SimWorld

FloatArray = npt.NDArray[np.float64]


def _geom_labels(model: mujoco.MjModel) -> npt.NDArray[np.uint8]:
    labels = np.zeros(model.ngeom, dtype=np.uint8)
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if name == "liver":
            labels[g] = LABELS["liver"]
        elif name.startswith("bed_"):
            labels[g] = LABELS["liver_bed"]
        elif name.startswith("fbf/"):
            labels[g] = LABELS["fbf"]
        elif name.startswith("pch/"):
            labels[g] = LABELS["pch"]
    return labels


class SimStereoCamera:
    """Stereo endoscope of one :class:`SimWorld`; renders headless on the CPU."""

    def __init__(self, world: SimWorld) -> None:
        self._world = world
        cfg = world.config.camera
        self.width, self.height = cfg.width, cfg.height
        self._cfg = cfg
        f = (self.height / 2.0) / math.tan(cfg.fovy / 2.0)
        cx, cy = (self.width - 1) / 2.0, (self.height - 1) / 2.0
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        self._calibration = StereoCalibration(
            image_size=(self.width, self.height),
            K_left=K,
            D_left=np.zeros(5),
            K_right=K.copy(),
            D_right=np.zeros(5),
            R=np.eye(3),
            T=np.array([-cfg.baseline, 0.0, 0.0]),
        )
        a = world.anatomy
        self.pose_world = Pose(a.camera_position, a.camera_rotation)  # ecm_left in the world
        self._sequence = 0
        self._gl: Any = None
        self._context: Any = None
        self._geom_label = _geom_labels(world.model)
        self._rgb_left = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self._rgb_right = np.empty_like(self._rgb_left)
        self._rgb_seg = np.empty_like(self._rgb_left)
        self._depth_raw = np.empty((self.height, self.width), dtype=np.float32)

    # ------------------------------------------------------------------ protocol
    @property
    def calibration(self) -> StereoCalibration:
        return self._calibration

    def capture(
        self,
        depth: bool | None = None,
        labels: bool | None = None,
        keypoints: bool | None = None,
    ) -> StereoFrame:
        """Render the current world. Depth, labels and keypoints default to the config."""
        depth = self._cfg.depth if depth is None else depth
        labels = self._cfg.labels if labels is None else labels
        keypoints = self._cfg.keypoints if keypoints is None else keypoints
        with self._world.lock:
            self._world.expose_bed()
            self._ensure_context()
            self._gl.make_current()
            self._update_scene(self._cam_left)
            self._render(self._rgb_left, self._depth_raw if depth else None)
            left = np.flipud(self._rgb_left).copy()
            depth_m = self._linear_depth(np.flipud(self._depth_raw)) if depth else None
            label_map = self._render_labels() if labels else None
            mujoco.mjv_updateCamera(
                self._world.model, self._world.data, self._cam_right, self._scene
            )
            self._render(self._rgb_right, None)
            right = np.flipud(self._rgb_right).copy()
            kps = self._keypoints(depth_m, label_map) if keypoints else None
            stamp = self._world.time
        self._sequence += 1
        return StereoFrame(
            left=left,
            right=right,
            stamp=stamp,
            sequence=self._sequence,
            depth=depth_m,
            labels=label_map,
            keypoints=kps,
        )

    def save_calibration(self, path: str | Path) -> None:
        save_calibration(self._calibration, path)

    # ------------------------------------------------------------------ geometry
    def to_camera(self, points_world: npt.ArrayLike) -> FloatArray:
        """World points into the ecm_left frame."""
        return self.pose_world.inverse().apply(points_world)

    def project(self, points_camera: npt.ArrayLike) -> FloatArray:
        """Pinhole projection of camera-frame points to pixels (N, 2); NaN behind the camera."""
        p = np.atleast_2d(np.asarray(points_camera, dtype=np.float64))
        K = self._calibration.K_left
        out = np.full((p.shape[0], 2), np.nan)
        front = p[:, 2] > 1e-6
        out[front, 0] = K[0, 0] * p[front, 0] / p[front, 2] + K[0, 2]
        out[front, 1] = K[1, 1] * p[front, 1] / p[front, 2] + K[1, 2]
        return out

    def keypoints_3d(self) -> dict[str, FloatArray]:
        """True keypoints in the camera frame, per instrument value, KEYPOINTS order."""
        m, d = self._world.model, self._world.data
        out = {}
        for inst in (Instrument.FBF, Instrument.PCH):
            ids = [
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{inst.value}/{k}")
                for k in KEYPOINTS[inst]
            ]
            out[inst.value] = self.to_camera(np.asarray(d.site_xpos[ids], dtype=np.float64))
        return out

    # ------------------------------------------------------------------ rendering
    def _ensure_context(self) -> None:
        if self._gl is not None:
            return
        from mujoco import gl_context

        model = self._world.model
        self._gl = gl_context.GLContext(self.width, self.height)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._scene = mujoco.MjvScene(model, maxgeom=500)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[:] = 0
        self._option.geomgroup[0] = self._option.geomgroup[VISIBLE_GROUP] = 1
        self._option.flexgroup[:] = 1
        self._option.sitegroup[:] = 0
        self._option.tendongroup[:] = 0  # connective links are physics, not visuals
        self._rect = mujoco.MjrRect(0, 0, self.width, self.height)
        self._cam_left = mujoco.MjvCamera()
        self._cam_left.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam_left.fixedcamid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, "ecm_left")
        self._cam_right = mujoco.MjvCamera()
        self._cam_right.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._cam_right.fixedcamid = mujoco.mj_name2id(
            model, mujoco.mjtObj.mjOBJ_CAMERA, "ecm_right"
        )
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0

    def _update_scene(self, camera: Any) -> None:
        w = self._world
        mujoco.mjv_updateScene(
            w.model, w.data, self._option, None, camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
        )

    def _render(self, rgb: npt.NDArray[np.uint8], depth: npt.NDArray[np.float32] | None) -> None:
        mujoco.mjr_render(self._rect, self._scene, self._context)
        mujoco.mjr_readPixels(rgb, depth, self._rect, self._context)

    def _linear_depth(self, raw: npt.NDArray[np.float32]) -> FloatArray:
        """Reversed-Z depth buffer → metric optical z, NaN at the far plane (background)."""
        extent = self._world.model.stat.extent
        near = self._world.model.vis.map.znear * extent
        far = self._world.model.vis.map.zfar * extent
        # As MuJoCo's own Renderer: undo the reverse-Z perspective map in float64.
        c = -(far + near) / (far - near)
        dcoef = -(2.0 * far * near) / (far - near)
        c = -0.5 * c - 0.5
        dcoef = -0.5 * dcoef
        z = raw.astype(np.float64)
        with np.errstate(divide="ignore"):
            metric = dcoef / (z + c)
        metric[(raw <= 0.0) | (metric >= far * 0.999)] = np.nan
        out: FloatArray = metric
        return out

    def _render_labels(self) -> npt.NDArray[np.uint8]:
        flags = self._scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 1
        flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 1
        try:
            self._render(self._rgb_seg, None)
        finally:
            flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = 0
            flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = 0
        seg = np.flipud(self._rgb_seg).astype(np.int32)
        segid = seg[:, :, 0] + (seg[:, :, 1] << 8) + (seg[:, :, 2] << 16)
        n = self._scene.ngeom
        lut = np.zeros(n + 2, dtype=np.uint8)
        for i in range(n):
            g = self._scene.geoms[i]
            if g.segid < 0:
                continue
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid + 1] = self._geom_label[g.objid]
            elif g.objtype == mujoco.mjtObj.mjOBJ_FLEX:
                lut[g.segid + 1] = LABELS["gallbladder"]
        segid = np.clip(segid, 0, n + 1)
        return np.asarray(lut[segid], dtype=np.uint8)

    def _keypoints(self, depth: FloatArray | None,
                   labels: npt.NDArray[np.uint8] | None = None) -> dict[str, FloatArray]:
        """Each instrument's keypoints projected, NaN where the image does not show them.

        A site lies inside its tool's geometry (a screw's centre, the shaft's axis), so the
        surface its pixel shows may be ``keypoint_depth_tolerance`` nearer and the site still
        in view — when that surface is the tool's own (``labels``). Anything else in front of
        the site by more than ``keypoint_cover_tolerance`` covers it: the hook's keypoints
        sink into the tissue it cuts, and a detector cannot see them there (twin oracle seed
        85, 2026-12-22: CentralHook 1.1 mm under the gallbladder's surface was reported, lifted
        onto the shaft beside it, 31 mm off, and the vision/kinematics monitor stopped the run).
        Without labels the own-tool tolerance applies to every surface (the old rule).
        """
        tol = self._cfg.keypoint_depth_tolerance
        cover = self._cfg.keypoint_cover_tolerance
        out = {}
        for name, pts in self.keypoints_3d().items():
            uv = self.project(pts)
            visible = np.isfinite(uv).all(axis=1)
            visible &= (uv[:, 0] >= 0) & (uv[:, 0] <= self.width - 1)
            visible &= (uv[:, 1] >= 0) & (uv[:, 1] <= self.height - 1)
            if depth is not None:
                own_label = LABELS[name]
                for i in np.flatnonzero(visible):
                    u, v = round(uv[i, 0]), round(uv[i, 1])
                    z = depth[v, u]
                    own = labels is None or labels[v, u] == own_label
                    # Occluded when something nearer covers the pixel (NaN depth: nothing).
                    if np.isfinite(z) and pts[i, 2] > z + (tol if own else cover):
                        visible[i] = False
            uv[~visible] = np.nan
            out[name] = uv
        return out

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._gl = None
            self._context = None
