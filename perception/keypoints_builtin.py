"""The project's keypoint network as a :class:`~perception.keypoints.KeypointBackend`.

:class:`BuiltinKeypoints` runs :class:`~perception.models.heatmap.KeypointHeatmapNet` (trained
on twin renders by ``surgex train kpt``, weights shipped in ``perception/weights``) on the left
image and reports each instrument's keypoints in :data:`~perception.scene.KEYPOINTS` order.
A keypoint is reported only where its heatmap's peak reaches the threshold (the metadata's,
0.3 for the shipped weights); elsewhere it is NaN with confidence 0, never a guess. The
confidence of a reported keypoint is its peak value.

As :class:`~perception.segmentation.BuiltinSegmentation`: nothing happens at construction (no
I/O, no torch); :meth:`BuiltinKeypoints.load` (called by the first :meth:`~BuiltinKeypoints.detect`)
imports torch, reads the JSON metadata and the weights and folds batch norm. A missing or
malformed weights file raises (a set-up error); a bad *frame* gives a result with ``error``.

The perception service's table entry:
``"builtin": "perception.keypoints_builtin:BuiltinKeypoints"``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import cv2
import numpy as np

from perception.keypoints import INSTRUMENTS, KeypointDetections
from perception.scene import KEYPOINTS, FloatArray, Instrument, StereoFrame, UInt8Array

__all__ = ["BUILTIN_KEYPOINT_WEIGHTS", "BuiltinKeypointInfo", "BuiltinKeypoints"]

#: The shipped weights of :class:`BuiltinKeypoints` (metadata beside them, ``.json``).
BUILTIN_KEYPOINT_WEIGHTS: Path = Path(__file__).resolve().parent / "weights" / "kpt_heatmap.pt"


@dataclass(frozen=True)
class BuiltinKeypointInfo:
    """The metadata shipped beside the weights (``kpt_heatmap.json``), as inference needs it.

    Attributes:
        keypoints: per instrument value, the keypoint names of the output channels, in order
            (instruments in :class:`~perception.scene.Instrument` order); must equal
            :data:`~perception.scene.KEYPOINTS`.
        input_size: (width, height) the network sees.
        heatmap_stride: input pixels per heatmap pixel.
        threshold: peak probability below which a keypoint is not reported.
        mean, std: per-channel normalisation of RGB in [0, 1].
        base_channels: width of the network.
        raw: the whole JSON document (training seeds, timings, validation figures, versions).
    """

    keypoints: Mapping[str, tuple[str, ...]]
    input_size: tuple[int, int]
    heatmap_stride: int
    threshold: float
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    base_channels: int
    raw: Mapping[str, Any]

    @property
    def channels(self) -> int:
        return sum(len(names) for names in self.keypoints.values())

    @classmethod
    def read(cls, path: str | Path) -> BuiltinKeypointInfo:
        """Parse and check a metadata file; :class:`ValueError` names what is wrong."""
        path = Path(path)
        raw = json.loads(path.read_text())
        try:
            keypoints = {str(k): tuple(str(n) for n in v) for k, v in raw["keypoints"].items()}
            width, height = (int(v) for v in raw["input_size"])
            stride = int(raw["heatmap_stride"])
            threshold = float(raw["threshold"])
            mean = tuple(float(v) for v in raw["normalisation"]["mean"])
            std = tuple(float(v) for v in raw["normalisation"]["std"])
            base = int(raw["base_channels"])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"{path}: malformed keypoint metadata ({exc!r})") from exc
        expected = {i.value: KEYPOINTS[i] for i in Instrument}
        if list(keypoints) != list(expected) or keypoints != expected:
            raise ValueError(f"{path}: the network's keypoints {keypoints} are not {expected}")
        if len(mean) != 3 or len(std) != 3 or min(std) <= 0:
            raise ValueError(f"{path}: normalisation needs 3 means and 3 positive stds")
        if width % 8 or height % 8 or width <= 0 or height <= 0:
            raise ValueError(f"{path}: input_size {width}x{height} must be multiples of 8")
        if stride not in (1, 2, 4, 8) or not 0.0 < threshold < 1.0:
            raise ValueError(f"{path}: heatmap_stride {stride} or threshold {threshold} invalid")
        return cls(
            keypoints=MappingProxyType(keypoints),
            input_size=(width, height),
            heatmap_stride=stride,
            threshold=threshold,
            mean=(mean[0], mean[1], mean[2]),
            std=(std[0], std[1], std[2]),
            base_channels=base,
            raw=MappingProxyType(raw),
        )


class BuiltinKeypoints:
    """The project's heatmap network (DESIGN §9, docs/perception-keypoints.md).

    The left image is resized (area averaging) to the working resolution (320×256), the
    network gives one heatmap per keypoint at half of that (160×128), and each map's peak,
    refined to a fraction of a heatmap pixel (:func:`~perception.models.heatmap.decode_heatmaps`),
    is scaled back to the image.

    Args:
        weights: state_dict file; the metadata is the same path with ``.json``. Default: the
            shipped :data:`BUILTIN_KEYPOINT_WEIGHTS`.
        device: ``"cpu"``, ``"cuda"``…; ``None`` picks CUDA when available.
        threads: if given, ``torch.set_num_threads(threads)`` at load (process-wide).
        threshold: peak probability to report a keypoint; default the metadata's.
    """

    def __init__(
        self,
        weights: str | Path | None = None,
        device: str | None = None,
        threads: int | None = None,
        threshold: float | None = None,
    ) -> None:
        if threshold is not None and not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}")
        self.weights = Path(weights) if weights is not None else BUILTIN_KEYPOINT_WEIGHTS
        self.requested_device = device
        self.threads = threads
        self.requested_threshold = threshold
        self._info: BuiltinKeypointInfo | None = None
        self._model: Any = None
        self._device: Any = None

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> BuiltinKeypoints:
        """The perception config's entry: ``options`` may name weights, device, threads,
        threshold."""
        unknown = sorted(set(options) - {"weights", "device", "threads", "threshold"})
        if unknown:
            raise ValueError(f"unknown builtin keypoint option(s): {', '.join(unknown)}")
        threshold = options.get("threshold")
        return cls(options.get("weights"), options.get("device"), options.get("threads"),
                   None if threshold is None else float(threshold))

    @property
    def info(self) -> BuiltinKeypointInfo:
        """The weights' metadata (loads the model if needed)."""
        self.load()
        assert self._info is not None
        return self._info

    @property
    def threshold(self) -> float:
        """The peak probability a keypoint needs to be reported (loads the model if needed)."""
        if self.requested_threshold is not None:
            return self.requested_threshold
        return self.info.threshold

    @property
    def device(self) -> str:
        self.load()
        return str(self._device)

    def load(self) -> None:
        """Import torch, read the metadata and the weights, fold batch norm; once."""
        if self._model is not None:
            return
        from perception.models.heatmap import KeypointHeatmapNet
        from perception.models.loading import (
            load_for_inference,
            metadata_path,
            normaliser,
            pick_device,
        )

        info = BuiltinKeypointInfo.read(metadata_path(self.weights, "keypoint"))
        device = pick_device(self.requested_device, self.threads)
        model = KeypointHeatmapNet(info.channels, info.base_channels)
        fused = load_for_inference(model, self.weights, device)
        self._mean, self._std = normaliser(info.mean, info.std, device)
        self._info, self._device, self._model = info, device, fused

    def heatmaps(self, image: UInt8Array) -> np.ndarray:
        """K×h×w peak probabilities for an H×W×3 uint8 RGB image (no input checks)."""
        import torch

        self.load()
        info = self._info
        assert info is not None
        height, width = image.shape[:2]
        if (width, height) != info.input_size:
            small = cv2.resize(image, info.input_size, interpolation=cv2.INTER_AREA)
        else:
            small = np.array(image)  # writable: torch does not take read-only arrays
        with torch.inference_mode():
            x = torch.from_numpy(small).to(self._device).permute(2, 0, 1)[None].float()
            x = ((x / 255.0 - self._mean) / self._std).contiguous(
                memory_format=torch.channels_last
            )
            out: np.ndarray = self._model(x)[0].sigmoid().float().cpu().numpy()
        return out

    def detect(self, frame: StereoFrame) -> KeypointDetections:
        from perception.models.heatmap import decode_heatmaps, heatmap_to_image

        image = np.asarray(frame.left)
        if image.ndim != 3 or image.shape[2] != 3:
            return KeypointDetections.failed(
                frame, f"left image has shape {image.shape}, expected H×W×3"
            )
        if image.dtype != np.uint8:
            return KeypointDetections.failed(frame, f"left image is {image.dtype}, not uint8")
        if min(image.shape[:2]) < 8:
            return KeypointDetections.failed(frame, f"left image {image.shape[:2]} is too small")
        maps = self.heatmaps(image)
        peaks = decode_heatmaps(maps, self.threshold)
        height, width = image.shape[:2]
        uv = heatmap_to_image(peaks.xy, (width, height), (maps.shape[2], maps.shape[1]))
        # The decoding keeps a peak inside its map; the scale-back keeps it inside the image
        # up to half a heatmap pixel at the border, which is still the image's edge pixel.
        uv[:, 0] = np.clip(uv[:, 0], 0.0, width - 1.0)
        uv[:, 1] = np.clip(uv[:, 1], 0.0, height - 1.0)
        points: dict[str, FloatArray] = {}
        confidence: dict[str, FloatArray] = {}
        start = 0
        for name in INSTRUMENTS:
            k = len(KEYPOINTS[Instrument(name)])
            points[name] = uv[start : start + k]
            found = np.isfinite(points[name]).all(axis=1)
            confidence[name] = np.where(found, peaks.peak[start : start + k], 0.0)
            start += k
        return KeypointDetections(points, confidence, frame.stamp, frame.sequence)
