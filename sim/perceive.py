"""``surgex perceive --seed N --out DIR``: one twin frame through the perception pipeline.

Builds the twin for the seed, captures one frame, runs :class:`perception.service.
PerceptionPipeline` on it (oracle masks and keypoints by default; ``--backend builtin`` for the
learned segmentation; ``--cloud stereo|depth``) and writes:

* ``scene.json``: every Scene field that serialises (metres, ``ecm_left``; arrays as lists;
  masks and the organised cloud summarised — pixel counts, shape, valid fraction — because
  as lists they would be tens of megabytes), ``errors``, ``quality``, and the pipeline's
  per-frame report (stage timings, boundary side and notes, keypoint pixels and confidence);
* ``overlay.png``: the rectified left image with the masks tinted, the skeleton (yellow), the
  boundary (purple), the surface frame's axes at its origin (primary red, secondary green,
  normal blue, 10 mm), the grasp point (white cross), keypoints and tips (anchor ringed).

The entry point for the lead: ``perceive = "sim.perceive:register_cli"`` in the
``surgex.commands`` group.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from perception.scene import (
    CAMERA_FRAME,
    KEYPOINTS,
    TIP_ANCHOR,
    Instrument,
    InstrumentEstimate,
    Scene,
    StereoFrame,
)

if TYPE_CHECKING:  # the command is registered at every `surgex` start: import MuJoCo, skimage
    # and the rest only when it runs
    from perception.boundary import BoundaryResult
    from perception.service import FrameReport

FloatArray = npt.NDArray[np.float64]

#: Overlay colours, RGB.
SKELETON = (255, 230, 0)
BOUNDARY = (170, 60, 255)
AXES = ((255, 40, 40), (40, 220, 40), (60, 120, 255))
INSTRUMENT_COLOURS = {"fbf": (0, 200, 255), "pch": (255, 255, 255)}


def _list(array: Any) -> Any:
    if array is None:
        return None
    out = np.asarray(array, dtype=np.float64)
    return [None if not math.isfinite(v) else v for v in out.ravel().tolist()] if out.ndim <= 1 \
        else [_list(row) for row in out]


def _instrument_json(estimate: InstrumentEstimate) -> dict[str, Any]:
    return {
        "tip": _list(estimate.tip),
        "tip_state": estimate.tip_state.value,
        "anchor": TIP_ANCHOR[estimate.instrument],
        "tracks": {
            name: {
                "position": _list(track.position),
                "velocity": _list(track.velocity),
                "covariance": _list(track.covariance),
                "state": track.state.value,
                "missed_frames": track.missed_frames,
            }
            for name, track in estimate.tracks.items()
        },
    }


def scene_json(scene: Scene, report: FrameReport | None) -> dict[str, Any]:
    """The JSON-able content of ``scene`` (and of the pipeline's report of its frame)."""
    cloud = scene.cloud
    out: dict[str, Any] = {
        "frame": CAMERA_FRAME,
        "units": "m",
        "stamp": scene.stamp,
        "completed": scene.completed,
        "sequence": scene.sequence,
        "masks": {name: {"pixels": int(np.count_nonzero(mask)), "shape": list(mask.shape)}
                  for name, mask in scene.masks.items()},
        "cloud": None if cloud is None else {
            "shape": list(cloud.shape),
            "valid_fraction": float(np.isfinite(cloud[..., 2]).mean()),
        },
        "skeleton_points": _list(scene.skeleton_points),
        "boundary_points": _list(scene.boundary_points),
        "surface_frame": None if scene.surface_frame is None else {
            "origin": _list(scene.surface_frame.origin),
            "primary": _list(scene.surface_frame.primary),
            "secondary": _list(scene.surface_frame.secondary),
            "normal": _list(scene.surface_frame.normal),
        },
        "boundary_deviation": scene.boundary_deviation,
        "boundary_deviation_max": scene.boundary_deviation_max,
        "grasp_point": _list(scene.grasp_point),
        "instruments": {name: _instrument_json(e) for name, e in scene.instruments.items()},
        "quality": {
            "boundary_points": scene.quality.boundary_points,
            "skeleton_points": scene.quality.skeleton_points,
            "cloud_valid_fraction": scene.quality.cloud_valid_fraction,
            "mask_confidence": dict(scene.quality.mask_confidence),
        },
        "errors": list(scene.errors),
    }
    if report is not None:
        boundary = report.boundary
        detections = report.keypoints
        out["report"] = {
            "timings_s": dict(report.timings),
            "boundary": None if boundary is None else {
                "side": boundary.side,
                "quality": boundary.quality.value,
                "notes": list(boundary.notes),
                "contour_points": boundary.contour_points,
                "adjacent_points": boundary.adjacent_points,
            },
            "keypoints": None if detections is None else {
                name: {
                    "names": list(KEYPOINTS[Instrument(name)]),
                    "pixels": _list(report.keypoint_pixels.get(name)),
                    "confidence": _list(detections.confidence[name]),
                }
                for name in detections.points
            },
            "segmentation_notes": list(report.segmentation_notes),
        }
    return out


def _project(points: FloatArray, K: FloatArray) -> FloatArray:
    p = np.atleast_2d(points)
    with np.errstate(invalid="ignore", divide="ignore"):
        uv = (p @ K.T)[:, :2] / p[:, 2:3]
    return np.asarray(uv, dtype=np.float64)


def _point(uv: Sequence[float]) -> tuple[int, int]:
    return round(float(uv[0])), round(float(uv[1]))


def overlay(image: npt.NDArray[np.uint8], scene: Scene, boundary: BoundaryResult | None,
            keypoint_pixels: dict[str, FloatArray], K: FloatArray) -> npt.NDArray[np.uint8]:
    """Draw ``scene`` on the rectified left image (RGB in, RGB out)."""
    from sim.preview import LABEL_COLOURS

    canvas = np.asarray(image, dtype=np.float64).copy()
    for name, mask in scene.masks.items():
        tint = np.array(LABEL_COLOURS.get(name, (255, 255, 255)), dtype=np.float64)
        canvas[mask] = 0.6 * canvas[mask] + 0.4 * tint
    out = np.ascontiguousarray(canvas.astype(np.uint8))
    aa = cv2.LINE_AA
    if boundary is not None and boundary.skeleton_pixels.shape[0] > 1:
        cv2.polylines(out, [boundary.skeleton_pixels.astype(np.int32).reshape(-1, 1, 2)],
                      False, SKELETON, 2, aa)
    if boundary is not None and boundary.ok and boundary.boundary_pixels.shape[0] > 1:
        cv2.polylines(out, [boundary.boundary_pixels.astype(np.int32).reshape(-1, 1, 2)],
                      False, BOUNDARY, 2, aa)
    if scene.surface_frame is not None:
        origin = _project(scene.surface_frame.origin, K)[0]
        for axis, colour in zip(scene.surface_frame.axes.T, AXES, strict=True):
            end = _project(scene.surface_frame.origin + 0.01 * axis, K)[0]
            if np.all(np.isfinite([*origin, *end])):
                cv2.arrowedLine(out, _point(origin), _point(end), colour, 2, aa, tipLength=0.2)
    if scene.grasp_point is not None:
        g = _project(scene.grasp_point, K)[0]
        if np.all(np.isfinite(g)):
            cv2.drawMarker(out, _point(g), (255, 255, 255), cv2.MARKER_CROSS, 14, 2, aa)
    for name, uv in keypoint_pixels.items():
        colour = INSTRUMENT_COLOURS.get(name, (255, 255, 255))
        for p in uv[np.isfinite(uv).all(axis=1)]:
            cv2.circle(out, _point(p), 3, colour, -1, aa)
        estimate = scene.instruments.get(name)
        if estimate is not None and estimate.tip is not None:
            tip = _project(estimate.tip, K)[0]
            if np.all(np.isfinite(tip)):
                cv2.circle(out, _point(tip), 8, colour, 2, aa)
                cv2.putText(out, f"{name} tip ({estimate.tip_state.value})",
                            (_point(tip)[0] + 10, _point(tip)[1] - 8),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, aa)
    _legend(out, scene)
    return out


def _legend(out: npt.NDArray[np.uint8], scene: Scene) -> None:
    lines: list[tuple[str, tuple[int, int, int]]] = [
        ("skeleton", SKELETON),
        ("boundary", BOUNDARY),
        ("frame primary (10 mm)", AXES[0]),
        ("frame secondary", AXES[1]),
        ("frame normal", AXES[2]),
        ("grasp point: cross; tips: ringed", (255, 255, 255)),
    ]
    deviation = scene.boundary_deviation
    lines.append((f"deviation {deviation * 1e3:.2f} mm" if deviation is not None
                  else "deviation: not measured", (255, 255, 255)))
    lines += [(e[:70], (255, 120, 120)) for e in scene.errors]
    height = 18 * len(lines) + 8
    width = max(cv2.getTextSize(t, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] for t, _ in lines)
    cv2.rectangle(out, (0, 0), (width + 12, height), (0, 0, 0), -1)
    for i, (text, colour) in enumerate(lines):
        cv2.putText(out, text, (6, 18 * (i + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1,
                    cv2.LINE_AA)


def perceive(seed: int, out: Path, backend: str = "oracle", cloud: str = "depth") -> list[Path]:
    """Run the pipeline on one frame of the twin of ``seed``; returns the files written."""
    from perception.service import PerceptionPipeline
    from sim.backend import create
    from sim.executive_backend import SimBackendOptions, perception_config

    options = SimBackendOptions.model_validate({"perception": backend, "cloud": cloud})
    config = perception_config(options, seed)
    assert config is not None  # perception is never "none" here
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with create(seed=seed) as twin:
        pipeline = PerceptionPipeline.from_config(config, twin.camera.calibration)
        frame: StereoFrame = twin.camera.capture()
        scene = pipeline.process(frame, twin.clock)
    report = pipeline.last_report
    paths = [out / "scene.json", out / "overlay.png"]
    paths[0].write_text(json.dumps(scene_json(scene, report), indent=1) + "\n")
    left = np.asarray(frame.left)
    if not pipeline.rectifier.identity:
        left = np.asarray(cv2.remap(left, *pipeline.rectifier.maps.map_left,
                                    interpolation=cv2.INTER_LINEAR), dtype=np.uint8)
    image = overlay(left, scene, report.boundary if report else None,
                    dict(report.keypoint_pixels) if report else {},
                    pipeline.rectifier.maps.K_rectified)
    cv2.imwrite(str(paths[1]), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
    return paths


def _run(args: argparse.Namespace) -> int:
    for path in perceive(args.seed, Path(args.out), args.backend, args.cloud):
        print(path)
    return 0


def register_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``perceive`` to an argparse subparsers object."""
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "perceive", help="run perception on one frame of the twin: scene.json + overlay.png"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("perceive-out"))
    parser.add_argument("--backend", choices=["oracle", "builtin"], default="oracle",
                        help="segmentation backend (keypoints are oracle)")
    parser.add_argument("--cloud", choices=["depth", "stereo"], default="depth")
    parser.set_defaults(func=_run)
    return parser
