"""Users' own YOLO11-seg and YOLO11-pose models, exported to ONNX, behind our interfaces.

Two backends (DESIGN §9, docs/yolo-onnx.md):

* :class:`YoloOnnxSegmentation` — a :class:`~perception.segmentation.SegmentationBackend` for a
  YOLO11-seg export;
* :class:`YoloOnnxKeypoints` — a :class:`~perception.keypoints.KeypointBackend` for one
  YOLO11-pose export holding both instruments, or one export per instrument.

Ultralytics itself is never imported: it is AGPL, and nothing in the default path may depend on
it. A user exports on their own machine (``yolo export model=best.pt format=onnx``); here the
graph runs through ``cv2.dnn`` or, when it is installed, onnxruntime (imported lazily, only when
chosen), and everything before and after the graph is plain numpy/OpenCV written from the
output layouts:

* preprocessing as the export expects it: letterbox (aspect-preserving resize into the model's
  input, centred, grey 114 padding), RGB, ``/255``, NCHW float32 (:func:`letterbox`,
  :func:`blob_from_image`); the :class:`Letterbox` geometry maps results back;
* ``output0`` of shape (1, 4 + nc + E, N): per anchor a box (cx, cy, w, h in input pixels),
  nc class scores (sigmoid already applied by the export) and E extra values (32 mask
  coefficients for seg, K × 3 keypoint values for pose); seg adds ``output1``, the prototypes
  (1, 32, H/4, W/4);
* candidates above ``conf`` by their best class, class-aware greedy NMS (:func:`nms`),
  ``max_det`` kept — Ultralytics' own defaults (conf 0.25, IoU 0.7, 300);
* masks: ``sigmoid(coefficients @ prototypes)`` sampled bilinearly at the source image's pixel
  centres (the prototypes' letterbox padding cut away), cropped to the box in source pixels and
  thresholded at 0.5 — Ultralytics' ``retina_masks`` path, but evaluated only inside each box.

The models' own metadata (Ultralytics writes ``names``, ``imgsz``, ``stride``, ``kpt_shape``,
``task`` into the ONNX file) is read with a small protobuf reader here
(:func:`read_onnx_header`), so neither the ``onnx`` package nor onnxruntime is needed to know
the input size and class names.

Lifecycle as for the other backends: constructors store configuration and do no I/O;
:meth:`load` (called by the first frame) reads the model and raises for a set-up error (missing
file, wrong layout, a class map that names nothing); a bad *frame* is answered with an error
result, never an exception.

Coordinates: the export's boxes and keypoints are continuous image coordinates (Ultralytics'
labels are normalised coordinates times the image size). The letterbox maps them linearly,
``x_input = x_source · scale + pad``, per axis with the scale the resize really applied. Masks
are evaluated at pixel centres, ``x + 0.5``.
"""

from __future__ import annotations

import ast
import difflib
import importlib
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal, Protocol

import cv2
import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from perception.keypoints import INSTRUMENTS, KeypointDetections
from perception.scene import KEYPOINTS, BoolArray, FloatArray, Instrument, StereoFrame, UInt8Array
from perception.segmentation import TISSUE_CLASSES, SegmentationResult

__all__ = [
    "DEFAULT_CONF",
    "DEFAULT_IOU",
    "DEFAULT_MAX_DET",
    "PAD_VALUE",
    "Detections",
    "EngineName",
    "Letterbox",
    "OnnxModelHeader",
    "OnnxTensorInfo",
    "PoseLayout",
    "YoloOnnxKeypoints",
    "YoloOnnxKeypointsOptions",
    "YoloOnnxSegmentation",
    "YoloOnnxSegmentationOptions",
    "blob_from_image",
    "decode_detections",
    "letterbox",
    "nms",
    "read_onnx_header",
    "resolve_pose_layout",
]

Float32Array = npt.NDArray[np.float32]
IntArray = npt.NDArray[np.intp]
EngineName = Literal["auto", "opencv", "onnxruntime"]

#: Ultralytics' prediction defaults.
DEFAULT_CONF = 0.25
DEFAULT_IOU = 0.7
DEFAULT_MAX_DET = 300
#: Grey of the letterbox padding, as Ultralytics pads.
PAD_VALUE = 114
# Ultralytics' class offset for class-aware NMS and its cap on boxes entering NMS.
_MAX_WH = 7680.0
_MAX_NMS = 30000

# ONNX TensorProto element types the backends feed.
_ONNX_FLOAT = 1
_ONNX_FLOAT16 = 10


# --------------------------------------------------------------------------------------------
# ONNX header: inputs, outputs and metadata, without the onnx package
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OnnxTensorInfo:
    """A graph input or output: name, ONNX element type and shape (``str``/``None`` = dynamic)."""

    name: str
    elem_type: int
    shape: tuple[int | str | None, ...]

    @property
    def static(self) -> bool:
        return all(isinstance(d, int) and d > 0 for d in self.shape)


@dataclass(frozen=True)
class OnnxModelHeader:
    """What an ONNX file says about itself: real inputs (initializers excluded), outputs and
    ``metadata_props`` (Ultralytics: ``names``, ``imgsz``, ``stride``, ``kpt_shape``, ``task``)."""

    inputs: tuple[OnnxTensorInfo, ...]
    outputs: tuple[OnnxTensorInfo, ...]
    metadata: Mapping[str, str]

    @property
    def names(self) -> dict[int, str] | None:
        """Class names from Ultralytics' ``names`` metadata, or ``None`` when absent/unreadable."""
        value = _literal(self.metadata.get("names"))
        if isinstance(value, dict) and all(isinstance(k, int) for k in value):
            return {int(k): str(v) for k, v in value.items()}
        if isinstance(value, list | tuple):
            return {i: str(v) for i, v in enumerate(value)}
        return None

    @property
    def imgsz(self) -> tuple[int, int] | None:
        """``imgsz`` metadata as (width, height) — Ultralytics writes [height, width]."""
        value = _literal(self.metadata.get("imgsz"))
        if isinstance(value, int):
            return (value, value)
        if isinstance(value, list | tuple) and len(value) == 2:
            return (int(value[1]), int(value[0]))
        return None

    @property
    def kpt_shape(self) -> tuple[int, int] | None:
        value = _literal(self.metadata.get("kpt_shape"))
        if isinstance(value, list | tuple) and len(value) == 2:
            return (int(value[0]), int(value[1]))
        return None

    @property
    def stride(self) -> int | None:
        value = _literal(self.metadata.get("stride"))
        return int(value) if isinstance(value, int) else None


def _literal(text: str | None) -> Any:
    if text is None:
        return None
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        return None


def _varint(data: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(data):
            raise ValueError("truncated varint")
        byte = data[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7
        if shift > 70:
            raise ValueError("varint too long")


def _fields(data: memoryview) -> Iterator[tuple[int, int | memoryview]]:
    """(field number, value) of one protobuf message: ints for varints, views for the rest."""
    pos = 0
    while pos < len(data):
        key, pos = _varint(data, pos)
        number, wire = key >> 3, key & 7
        value: int | memoryview
        if wire == 0:
            value, pos = _varint(data, pos)
        elif wire == 1:
            value, pos = data[pos:pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(data, pos)
            value, pos = data[pos:pos + length], pos + length
        elif wire == 5:
            value, pos = data[pos:pos + 4], pos + 4
        else:
            raise ValueError(f"unsupported protobuf wire type {wire}")
        if pos > len(data):
            raise ValueError("truncated protobuf message")
        yield number, value


def _text(value: int | memoryview) -> str:
    return bytes(value).decode("utf-8") if isinstance(value, memoryview) else str(value)


def _signed64(value: int) -> int:
    return value - (1 << 64) if value >= 1 << 63 else value


def _value_info(data: memoryview) -> OnnxTensorInfo:
    # ValueInfoProto{1 name, 2 type: TypeProto{1 tensor_type{1 elem_type, 2 shape{1 dim{
    # 1 dim_value, 2 dim_param}}}}}
    name, elem_type, shape = "", 0, []
    for number, value in _fields(data):
        if number == 1:
            name = _text(value)
        elif number == 2 and isinstance(value, memoryview):
            for t_number, tensor in _fields(value):
                if t_number != 1 or not isinstance(tensor, memoryview):
                    continue
                for s_number, item in _fields(tensor):
                    if s_number == 1 and isinstance(item, int):
                        elem_type = item
                    elif s_number == 2 and isinstance(item, memoryview):
                        for d_number, dim in _fields(item):
                            if d_number != 1 or not isinstance(dim, memoryview):
                                continue
                            entry: int | str | None = None
                            for v_number, v in _fields(dim):
                                if v_number == 1 and isinstance(v, int):
                                    entry = _signed64(v)
                                elif v_number == 2:
                                    entry = _text(v)
                            shape.append(entry)
    return OnnxTensorInfo(name, elem_type, tuple(shape))


def read_onnx_header(path: str | Path) -> OnnxModelHeader:
    """Inputs, outputs and metadata of an ONNX file; :class:`ValueError` if it is not one.

    A minimal protobuf walk over ``ModelProto`` (fields 7 graph, 14 metadata_props) and
    ``GraphProto`` (5 initializer, 11 input, 12 output); tensor payloads are skipped by length.
    """
    path = Path(path)
    data = memoryview(path.read_bytes())
    metadata: dict[str, str] = {}
    inputs: list[OnnxTensorInfo] = []
    outputs: list[OnnxTensorInfo] = []
    initializers: set[str] = set()
    graph_seen = False
    try:
        for number, value in _fields(data):
            if number == 14 and isinstance(value, memoryview):
                entry = {n: _text(v) for n, v in _fields(value)}
                metadata[entry.get(1, "")] = entry.get(2, "")
            elif number == 7 and isinstance(value, memoryview):
                graph_seen = True
                for g_number, item in _fields(value):
                    if not isinstance(item, memoryview):
                        continue
                    if g_number == 11:
                        inputs.append(_value_info(item))
                    elif g_number == 12:
                        outputs.append(_value_info(item))
                    elif g_number == 5:
                        for t_number, t_value in _fields(item):
                            if t_number == 8:
                                initializers.add(_text(t_value))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a readable ONNX model ({exc})") from exc
    if not graph_seen or not outputs:
        raise ValueError(f"{path}: not an ONNX model (no graph outputs)")
    real_inputs = tuple(i for i in inputs if i.name not in initializers)
    return OnnxModelHeader(real_inputs, tuple(outputs), MappingProxyType(metadata))


# --------------------------------------------------------------------------------------------
# Letterbox
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Letterbox:
    """Where a source image sits inside the model input.

    Attributes:
        source_size: (width, height) of the source image.
        input_size: (width, height) of the model input.
        resized: (width, height) of the resized source inside the input.
        pad: (left, top) padding, pixels.
        scale: (x, y) scale the resize applied (``resized / source`` per axis; Ultralytics'
            single gain differs from it by the rounding of ``resized``).
    """

    source_size: tuple[int, int]
    input_size: tuple[int, int]
    resized: tuple[int, int]
    pad: tuple[int, int]
    scale: tuple[float, float]

    @classmethod
    def fit(cls, source_size: tuple[int, int], input_size: tuple[int, int]) -> Letterbox:
        """Ultralytics' ``LetterBox(auto=False, scaleup=True, center=True)`` geometry."""
        width, height = source_size
        in_w, in_h = input_size
        if min(width, height, in_w, in_h) <= 0:
            raise ValueError(f"sizes must be positive: source {source_size}, input {input_size}")
        gain = min(in_w / width, in_h / height)
        new_w = min(in_w, max(1, round(width * gain)))
        new_h = min(in_h, max(1, round(height * gain)))
        # Ultralytics' "- 0.1" puts the odd padding pixel at the bottom/right.
        left = round((in_w - new_w) / 2 - 0.1)
        top = round((in_h - new_h) / 2 - 0.1)
        return cls(source_size, input_size, (new_w, new_h), (left, top),
                   (new_w / width, new_h / height))

    def to_input(self, xy: npt.ArrayLike) -> FloatArray:
        """Source coordinates (..., 2) → model-input coordinates."""
        points = np.asarray(xy, dtype=np.float64)
        out: FloatArray = points * np.asarray(self.scale) + np.asarray(self.pad, np.float64)
        return out

    def to_source(self, xy: npt.ArrayLike) -> FloatArray:
        """Model-input coordinates (..., 2) → source coordinates (inverse of :meth:`to_input`)."""
        points = np.asarray(xy, dtype=np.float64)
        out: FloatArray = (points - np.asarray(self.pad, np.float64)) / np.asarray(self.scale)
        return out

    def boxes_to_source(self, xyxy: npt.ArrayLike) -> FloatArray:
        """(n, 4) x1, y1, x2, y2 boxes in input pixels → source pixels, clipped to the image."""
        boxes = np.asarray(xyxy, dtype=np.float64).reshape(-1, 2, 2)
        out = self.to_source(boxes).reshape(-1, 4)
        width, height = self.source_size
        out[:, 0::2] = np.clip(out[:, 0::2], 0.0, width)
        out[:, 1::2] = np.clip(out[:, 1::2], 0.0, height)
        return out


def letterbox(image: UInt8Array, input_size: tuple[int, int],
              pad_value: int = PAD_VALUE) -> tuple[UInt8Array, Letterbox]:
    """Resize ``image`` (H×W×C) into ``input_size`` (width, height) keeping its aspect ratio,
    centred, padded with ``pad_value`` — and the geometry to map results back."""
    height, width = image.shape[:2]
    geometry = Letterbox.fit((width, height), input_size)
    if geometry.resized != (width, height):
        resized = cv2.resize(image, geometry.resized, interpolation=cv2.INTER_LINEAR)
    else:
        resized = np.asarray(image)
    in_w, in_h = input_size
    left, top = geometry.pad
    new_w, new_h = geometry.resized
    padded = cv2.copyMakeBorder(
        np.ascontiguousarray(resized), top, in_h - new_h - top, left, in_w - new_w - left,
        cv2.BORDER_CONSTANT, value=(pad_value,) * 4,
    )
    return np.asarray(padded, dtype=np.uint8), geometry


def blob_from_image(image: UInt8Array, input_size: tuple[int, int]) -> tuple[Float32Array,
                                                                             Letterbox]:
    """The export's input tensor for an H×W×3 uint8 **RGB** image: letterboxed, ``/255``,
    (1, 3, H_in, W_in) float32 — and the letterbox geometry."""
    padded, geometry = letterbox(image, input_size)
    blob = np.ascontiguousarray(padded.transpose(2, 0, 1)[None], dtype=np.float32)
    blob *= np.float32(1.0 / 255.0)
    return blob, geometry


# --------------------------------------------------------------------------------------------
# Detection decoding
# --------------------------------------------------------------------------------------------


def _iou_one(box: FloatArray, others: FloatArray) -> FloatArray:
    x1 = np.maximum(box[0], others[:, 0])
    y1 = np.maximum(box[1], others[:, 1])
    x2 = np.minimum(box[2], others[:, 2])
    y2 = np.minimum(box[3], others[:, 3])
    inter = np.clip(x2 - x1, 0.0, None) * np.clip(y2 - y1, 0.0, None)
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (others[:, 2] - others[:, 0]) * (others[:, 3] - others[:, 1])
    union = area + areas - inter
    return np.asarray(np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0))


def nms(boxes: npt.ArrayLike, scores: npt.ArrayLike, iou: float,
        classes: npt.ArrayLike | None = None, max_det: int | None = None) -> IntArray:
    """Greedy non-maximum suppression; indices kept, best score first.

    Args:
        boxes: (n, 4) x1, y1, x2, y2.
        scores: (n,).
        iou: a box overlapping a kept one by more than this is suppressed.
        classes: (n,) class ids: boxes of different classes never suppress each other
            (``None``: class-agnostic).
        max_det: stop after this many.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if classes is not None:
        # Ultralytics' trick: shift each class into its own region of the plane.
        offset = np.asarray(classes, dtype=np.float64).reshape(-1, 1) * _MAX_WH * 4
        b = b + offset
    order = np.argsort(-s, kind="stable")
    keep: list[int] = []
    limit = len(order) if max_det is None else max_det
    while order.size and len(keep) < limit:
        best = int(order[0])
        keep.append(best)
        rest = order[1:]
        if not rest.size:
            break
        order = rest[_iou_one(b[best], b[rest]) <= iou]
    return np.asarray(keep, dtype=np.intp)


@dataclass(frozen=True)
class Detections:
    """Detections of one model run, in model-input pixels, best first.

    Attributes:
        boxes: (n, 4) x1, y1, x2, y2.
        scores: (n,) best class score.
        classes: (n,) model class index.
        extra: (n, E) the values after the class scores (mask coefficients, keypoints).
        candidates: how many anchors passed ``conf`` before NMS.
    """

    boxes: FloatArray
    scores: FloatArray
    classes: IntArray
    extra: Float32Array
    candidates: int

    def __len__(self) -> int:
        return int(self.scores.shape[0])


def decode_detections(output: npt.ArrayLike, num_classes: int, conf: float, iou: float,
                      max_det: int = DEFAULT_MAX_DET, agnostic: bool = False,
                      classes: Sequence[int] | None = None) -> Detections:
    """Decode a YOLO11 ``output0`` of shape (1, 4 + nc + E, N) (or (4 + nc + E, N)).

    Best class per anchor, kept if its score is above ``conf`` (and, with ``classes``, if it
    is one of them), then class-aware NMS (class-agnostic with ``agnostic``), ``max_det`` kept.
    """
    pred = np.asarray(output, dtype=np.float32)
    if pred.ndim == 3:
        if pred.shape[0] != 1:
            raise ValueError(f"batch of {pred.shape[0]}: one image at a time")
        pred = pred[0]
    if pred.ndim != 2 or pred.shape[0] < 4 + num_classes:
        raise ValueError(f"output of shape {pred.shape} has no room for 4 + {num_classes} rows")
    pred = pred.T  # (N, C)
    scores_all = pred[:, 4:4 + num_classes]
    best = np.argmax(scores_all, axis=1) if num_classes > 1 else np.zeros(len(pred), np.intp)
    score = scores_all[np.arange(len(pred)), best]
    ok = (score > conf) & np.isfinite(pred[:, :4]).all(axis=1)
    if classes is not None:
        ok &= np.isin(best, np.asarray(classes, dtype=np.intp))
    index = np.flatnonzero(ok)
    if index.size > _MAX_NMS:
        index = index[np.argsort(-score[index], kind="stable")[:_MAX_NMS]]
    cxcywh = pred[index, :4].astype(np.float64)
    boxes = np.empty_like(cxcywh)
    boxes[:, :2] = cxcywh[:, :2] - cxcywh[:, 2:] / 2
    boxes[:, 2:] = cxcywh[:, :2] + cxcywh[:, 2:] / 2
    cls = best[index].astype(np.intp)
    kept = nms(boxes, score[index], iou, None if agnostic else cls, max_det)
    rows = index[kept]
    return Detections(
        boxes=boxes[kept],
        scores=score[rows].astype(np.float64),
        classes=cls[kept],
        extra=np.ascontiguousarray(pred[rows, 4 + num_classes:]),
        candidates=int(index.size),
    )


def _sigmoid(x: npt.NDArray[np.floating[Any]]) -> Float32Array:
    out = np.asarray(x, dtype=np.float32)
    return np.asarray(0.5 * (1.0 + np.tanh(0.5 * out)), dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Inference engines
# --------------------------------------------------------------------------------------------


class _Engine(Protocol):
    name: str

    def run(self, blob: Float32Array) -> list[Float32Array]: ...


class _OpenCVEngine:
    name = "opencv"

    def __init__(self, path: Path) -> None:
        self._net = cv2.dnn.readNetFromONNX(str(path))
        self._outputs = list(self._net.getUnconnectedOutLayersNames())

    def run(self, blob: Float32Array) -> list[Float32Array]:
        self._net.setInput(blob)
        outs = self._net.forward(self._outputs)
        return [np.asarray(o, dtype=np.float32) for o in outs]


class _OnnxRuntimeEngine:
    name = "onnxruntime"

    def __init__(self, path: Path, providers: Sequence[str] | None, half: bool) -> None:
        # Imported here, and through importlib so that type checking needs no stubs: the
        # package is optional.
        ort: Any = importlib.import_module("onnxruntime")
        chosen = list(providers) if providers else list(ort.get_available_providers())
        self._session = ort.InferenceSession(str(path), providers=chosen)
        self._input = self._session.get_inputs()[0].name
        self._half = half

    def run(self, blob: Float32Array) -> list[Float32Array]:
        feed = blob.astype(np.float16) if self._half else blob
        outs = self._session.run(None, {self._input: feed})
        return [np.asarray(o, dtype=np.float32) for o in outs]


def _onnxruntime_available() -> bool:
    try:
        importlib.import_module("onnxruntime")
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class _LoadedModel:
    path: Path
    header: OnnxModelHeader
    input_size: tuple[int, int]
    engine: _Engine

    def run(self, image: UInt8Array) -> tuple[list[Float32Array], Letterbox]:
        blob, geometry = blob_from_image(image, self.input_size)
        return self.engine.run(blob), geometry


def _open_model(path: str | Path, engine: EngineName, input_size: tuple[int, int] | None,
                providers: Sequence[str] | None) -> _LoadedModel:
    """Read the header, settle the input size, open the engine; raises for set-up errors."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ONNX model not found: {path}")
    header = read_onnx_header(path)
    if len(header.inputs) != 1:
        raise ValueError(f"{path}: expected one input (images), found "
                         f"{[i.name for i in header.inputs]}")
    image_input = header.inputs[0]
    if len(image_input.shape) != 4:
        raise ValueError(f"{path}: input {image_input.name} has shape {image_input.shape}, "
                         "expected (1, 3, H, W)")
    if image_input.elem_type not in (_ONNX_FLOAT, _ONNX_FLOAT16):
        raise ValueError(f"{path}: input element type {image_input.elem_type} is neither "
                         "float32 nor float16")
    size = _input_size(path, header, input_size)
    if engine == "auto":
        engine = "onnxruntime" if _onnxruntime_available() else "opencv"
    runner: _Engine
    if engine == "onnxruntime":
        runner = _OnnxRuntimeEngine(path, providers, image_input.elem_type == _ONNX_FLOAT16)
    elif engine == "opencv":
        runner = _OpenCVEngine(path)
    else:
        raise ValueError(f"unknown engine {engine!r} (known: auto, opencv, onnxruntime)")
    return _LoadedModel(path, header, size, runner)


def _input_size(path: Path, header: OnnxModelHeader,
                requested: tuple[int, int] | None) -> tuple[int, int]:
    shape = header.inputs[0].shape
    batch, channels, height, width = shape
    if isinstance(channels, int) and channels != 3:
        raise ValueError(f"{path}: input has {channels} channels, expected 3 (RGB)")
    if isinstance(batch, int) and batch not in (1, -1, 0):
        raise ValueError(f"{path}: input batch is {batch}; export with batch=1")
    if isinstance(width, int) and isinstance(height, int) and width > 0 and height > 0:
        if requested is not None and tuple(requested) != (width, height):
            raise ValueError(f"{path}: input_size {requested} given, but the model's input is "
                             f"fixed at {width}x{height}")
        return (width, height)
    size = requested if requested is not None else header.imgsz
    if size is None:
        raise ValueError(f"{path}: the model's input size is dynamic and it has no imgsz "
                         "metadata; give input_size: [width, height]")
    stride = header.stride or 32
    if size[0] % stride or size[1] % stride or min(size) <= 0:
        raise ValueError(f"{path}: input_size {size} must be positive multiples of the "
                         f"stride {stride}")
    return (int(size[0]), int(size[1]))


# --------------------------------------------------------------------------------------------
# Options shared by both backends
# --------------------------------------------------------------------------------------------


ClassKey = int | str


class _CommonOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    conf: float = Field(DEFAULT_CONF, ge=0.0, le=1.0, description="minimum best-class score")
    iou: float = Field(DEFAULT_IOU, ge=0.0, le=1.0, description="NMS overlap threshold")
    max_det: int = Field(DEFAULT_MAX_DET, ge=1, description="detections kept after NMS")
    agnostic_nms: bool = Field(False, description="NMS across classes")
    engine: EngineName = Field(
        "auto", description="onnxruntime when importable (auto), else cv2.dnn; or force one"
    )
    input_size: tuple[int, int] | None = Field(
        None, description="(width, height); only for dynamic-shape exports without imgsz"
    )
    providers: tuple[str, ...] | None = Field(
        None, description="onnxruntime execution providers (default: all available)"
    )


def _class_lookup(path: Path, names: Mapping[int, str] | None, key: ClassKey) -> int:
    """A class_map key → the model's class index: an int, a digit string, or a class name."""
    if isinstance(key, int):
        return key
    text = key.strip()
    if text.lstrip("-").isdigit():
        return int(text)
    if names is None:
        raise ValueError(f"{path}: class name {key!r} used, but the model has no names "
                         "metadata; map class indices instead")
    matches = [i for i, n in names.items() if n == text]
    if not matches:
        close = difflib.get_close_matches(text, list(names.values()), n=3)
        hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise ValueError(f"{path}: the model has no class {key!r}{hint} "
                         f"(classes: {', '.join(names.values())})")
    return matches[0]


def _normalised(name: str) -> str:
    return name.strip().lower().replace(" ", "_").replace("-", "_")


def _resolve_class_map(path: Path, num_classes: int, names: Mapping[int, str] | None,
                       class_map: Mapping[ClassKey, str | None] | None,
                       targets: Sequence[str], what: str) -> dict[int, str]:
    """Model class index → our name (a TissueClass or Instrument value); raises if empty."""
    resolved: dict[int, str] = {}
    if class_map is None:
        if names is None:
            raise ValueError(f"{path}: no {what} map given and the model has no names "
                             f"metadata to match against {list(targets)}")
        for index, name in names.items():
            if _normalised(name) in targets:
                resolved[index] = _normalised(name)
        if not resolved:
            raise ValueError(f"{path}: no {what} map given and none of the model's classes "
                             f"({', '.join(names.values())}) is named one of {list(targets)}")
    else:
        for key, target in class_map.items():
            index = _class_lookup(path, names, key)
            if not 0 <= index < num_classes:
                raise ValueError(f"{path}: class index {index} outside the model's "
                                 f"{num_classes} classes")
            if target is None:
                continue
            if target not in targets:
                close = difflib.get_close_matches(str(target), list(targets), n=2)
                hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
                raise ValueError(f"{what} map: {target!r} is not one of {list(targets)}{hint}")
            resolved[index] = target
        if not resolved:
            raise ValueError(f"{path}: the {what} map maps no class to any of {list(targets)}")
    if names is not None and len(names) != num_classes:
        raise ValueError(f"{path}: names metadata lists {len(names)} classes, the output "
                         f"has room for {num_classes}")
    return resolved


# --------------------------------------------------------------------------------------------
# Segmentation
# --------------------------------------------------------------------------------------------


class YoloOnnxSegmentationOptions(_CommonOptions):
    """Options of ``segmentation: {type: yolo-onnx, options: …}`` (docs/yolo-onnx.md)."""

    model: str = Field(description="path of the YOLO11-seg ONNX export")
    class_map: dict[ClassKey, str | None] | None = Field(
        None, description="model class index or name → liver / gallbladder / liver_bed "
        "(null: ignore); default: the model's names that are tissue class names"
    )
    mask_threshold: float = Field(0.5, gt=0.0, lt=1.0)
    exclusive: bool = Field(
        True, description="a pixel claimed by several detections goes to the best-scoring one"
    )


class YoloOnnxSegmentation:
    """A YOLO11-seg ONNX export as a :class:`~perception.segmentation.SegmentationBackend`.

    Per frame: letterbox → graph → detections (conf, class-aware NMS) → one mask per detection
    whose class is mapped (``sigmoid(coefficients @ prototypes)`` bilinearly sampled at source
    pixel centres inside its box, > ``mask_threshold``) → per tissue class the union of its
    detections' masks. With ``exclusive`` (default) a pixel claimed by detections of different
    classes belongs to the best-scoring one, so the masks never overlap, as the builtin
    network's argmax masks do not. Confidence per class: the best score among its kept
    detections, 0.0 when none was detected. Classes the map leaves out are ignored (a note
    counts them).

    Args:
        model_path: the ONNX file.
        class_map: model class index (int or digit string) or class name → TissueClass value
            (``None`` ignores it). Default: the model's ``names`` metadata entries that are
            tissue class names (``liver``, ``gallbladder``, ``liver_bed``; case, spaces and
            hyphens aside).
        conf, iou, max_det, agnostic_nms: as Ultralytics' predict.
        mask_threshold: on the mask probability.
        exclusive: resolve overlaps between classes by score.
        engine: ``"auto"`` (onnxruntime when importable, else ``cv2.dnn``), ``"opencv"``,
            ``"onnxruntime"``.
        input_size: (width, height), only for a dynamic-shape export without ``imgsz``.
        providers: onnxruntime execution providers.
    """

    def __init__(
        self,
        model_path: str | Path,
        class_map: Mapping[ClassKey, str | None] | None = None,
        conf: float = DEFAULT_CONF,
        iou: float = DEFAULT_IOU,
        *,
        max_det: int = DEFAULT_MAX_DET,
        agnostic_nms: bool = False,
        mask_threshold: float = 0.5,
        exclusive: bool = True,
        engine: EngineName = "auto",
        input_size: tuple[int, int] | None = None,
        providers: Sequence[str] | None = None,
    ) -> None:
        self.options = YoloOnnxSegmentationOptions(
            model=str(model_path),
            class_map=None if class_map is None else dict(class_map),
            conf=conf, iou=iou, max_det=max_det, agnostic_nms=agnostic_nms,
            mask_threshold=mask_threshold, exclusive=exclusive, engine=engine,
            input_size=input_size, providers=None if providers is None else tuple(providers),
        )
        self._model: _LoadedModel | None = None
        self._class_map: dict[int, str] = {}
        self._num_classes = 0
        self._num_masks = 0

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> YoloOnnxSegmentation:
        """The perception config's entry: ``options`` are :class:`YoloOnnxSegmentationOptions`."""
        o = YoloOnnxSegmentationOptions.model_validate(dict(options))
        return cls(o.model, o.class_map, o.conf, o.iou, max_det=o.max_det,
                   agnostic_nms=o.agnostic_nms, mask_threshold=o.mask_threshold,
                   exclusive=o.exclusive, engine=o.engine, input_size=o.input_size,
                   providers=o.providers)

    @property
    def engine(self) -> str:
        """The engine that runs the graph (loads the model if needed)."""
        self.load()
        assert self._model is not None
        return self._model.engine.name

    @property
    def class_map(self) -> Mapping[int, str]:
        """Model class index → tissue class, as resolved at load."""
        self.load()
        return MappingProxyType(self._class_map)

    @property
    def input_size(self) -> tuple[int, int]:
        self.load()
        assert self._model is not None
        return self._model.input_size

    def load(self) -> None:
        """Read the model, check its layout, resolve the class map; once. Raises for set-up
        errors."""
        if self._model is not None:
            return
        o = self.options
        model = _open_model(o.model, o.engine, o.input_size, o.providers)
        outputs = model.header.outputs
        ranks = sorted(len(t.shape) for t in outputs)
        if len(outputs) != 2 or ranks != [3, 4]:
            raise ValueError(f"{model.path}: a YOLO11-seg export has two outputs, (1, 4+nc+32, "
                             f"N) and (1, 32, H/4, W/4); found "
                             f"{[(t.name, t.shape) for t in outputs]}")
        pred = next(t for t in outputs if len(t.shape) == 3)
        protos = next(t for t in outputs if len(t.shape) == 4)
        channels, num_masks = pred.shape[1], protos.shape[1]
        if not isinstance(channels, int) or not isinstance(num_masks, int):
            raise ValueError(f"{model.path}: output channel counts must be static, got "
                             f"{pred.shape} and {protos.shape}")
        num_classes = channels - 4 - num_masks
        if num_classes < 1:
            raise ValueError(f"{model.path}: output0 has {channels} rows, leaving no room for "
                             f"classes after 4 box rows and {num_masks} mask coefficients")
        self._class_map = _resolve_class_map(model.path, num_classes, model.header.names,
                                             o.class_map, TISSUE_CLASSES, "class")
        self._num_classes, self._num_masks = num_classes, num_masks
        self._model = model

    def segment(self, frame: StereoFrame) -> SegmentationResult:
        image = np.asarray(frame.left)
        problem = _image_problem(image)
        if problem is not None:
            return SegmentationResult.failed(frame, problem)
        self.load()
        assert self._model is not None
        outputs, geometry = self._model.run(image)
        return self.decode(outputs, geometry, frame)

    def decode(self, outputs: Sequence[npt.ArrayLike], geometry: Letterbox,
               frame: StereoFrame) -> SegmentationResult:
        """Masks from the graph's outputs (any order) for the source image of ``geometry``."""
        self.load()
        o = self.options
        arrays = [np.asarray(a, dtype=np.float32) for a in outputs]
        pred = next((a for a in arrays if a.ndim == 3), None)
        protos = next((a for a in arrays if a.ndim == 4), None)
        if pred is None or protos is None or protos.shape[1] != self._num_masks:
            raise ValueError(f"unexpected YOLO11-seg outputs {[a.shape for a in arrays]}")
        mapped = sorted(self._class_map)
        detections = decode_detections(pred, self._num_classes, o.conf, o.iou, o.max_det,
                                       o.agnostic_nms)
        notes: list[str] = []
        ignored = int(np.count_nonzero(~np.isin(detections.classes, mapped)))
        if ignored:
            notes.append(f"{ignored} detection(s) of unmapped classes ignored")
        width, height = geometry.source_size
        boxes = geometry.boxes_to_source(detections.boxes)
        order = np.argsort(detections.scores, kind="stable")  # ascending: the best paints last
        proto_h, proto_w = protos.shape[2:]
        # Source pixel centre → proto index coordinates (cv2's pixel-centre convention).
        in_w, in_h = geometry.input_size
        fx, fy = proto_w / in_w, proto_h / in_h
        tissue_index = {name: i for i, name in enumerate(TISSUE_CLASSES)}
        labels = np.full((height, width), -1, dtype=np.int8)
        unions = {name: np.zeros((height, width), dtype=bool) for name in TISSUE_CLASSES}
        confidence = dict.fromkeys(TISSUE_CLASSES, 0.0)
        for i in order.tolist():
            tissue = self._class_map.get(int(detections.classes[i]))
            if tissue is None:
                continue
            x1, y1, x2, y2 = boxes[i]
            cols = np.arange(max(0, math.ceil(x1 - 0.5)), min(width, math.ceil(x2 - 0.5)))
            rows = np.arange(max(0, math.ceil(y1 - 0.5)), min(height, math.ceil(y2 - 0.5)))
            if not cols.size or not rows.size:
                continue
            confidence[tissue] = max(confidence[tissue], float(detections.scores[i]))
            map_x = (((cols + 0.5) * geometry.scale[0] + geometry.pad[0]) * fx - 0.5)
            map_y = (((rows + 0.5) * geometry.scale[1] + geometry.pad[1]) * fy - 0.5)
            # Only the prototype cells bilinear sampling reads (and, at the grid's edge, the
            # edge cell it replicates), so a small box costs a small product.
            x0 = min(max(0, math.floor(float(map_x[0]))), proto_w - 1)
            x1 = min(proto_w, max(x0 + 1, math.floor(float(map_x[-1])) + 2))
            y0 = min(max(0, math.floor(float(map_y[0]))), proto_h - 1)
            y1 = min(proto_h, max(y0 + 1, math.floor(float(map_y[-1])) + 2))
            cells = protos[0, :, y0:y1, x0:x1]
            logits = np.tensordot(detections.extra[i, :self._num_masks], cells, axes=1)
            probability = _sigmoid(logits)
            map_x = map_x - x0
            map_y = map_y - y0
            grid_x = np.broadcast_to(map_x.astype(np.float32)[None, :], (rows.size, cols.size))
            grid_y = np.broadcast_to(map_y.astype(np.float32)[:, None], (rows.size, cols.size))
            sampled = cv2.remap(probability, np.ascontiguousarray(grid_x),
                                np.ascontiguousarray(grid_y), cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE)
            inside = np.asarray(sampled) > o.mask_threshold
            window = (slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]),
                                                                    int(cols[-1]) + 1))
            if o.exclusive:
                labels[window][inside] = tissue_index[tissue]
            else:
                unions[tissue][window] |= inside
        masks: dict[str, BoolArray]
        if o.exclusive:
            masks = {name: labels == tissue_index[name] for name in TISSUE_CLASSES}
        else:
            masks = unions
        return SegmentationResult(masks, confidence, frame.stamp, frame.sequence,
                                  notes=tuple(notes))


def _image_problem(image: np.ndarray) -> str | None:
    if image.ndim != 3 or image.shape[2] != 3:
        return f"left image has shape {image.shape}, expected H×W×3"
    if image.dtype != np.uint8:
        return f"left image is {image.dtype}, not uint8"
    if min(image.shape[:2]) < 8:
        return f"left image {image.shape[:2]} is too small"
    return None


# --------------------------------------------------------------------------------------------
# Keypoints
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PoseLayout:
    """How a YOLO11-pose ``output0`` (1, 4 + nc + K·dims, N) splits: nc classes, K keypoints of
    ``dims`` values each (x, y[, visibility])."""

    num_classes: int
    num_keypoints: int
    dims: int


def resolve_pose_layout(channels: int, num_classes: int | None = None,
                        kpt_shape: tuple[int, int] | None = None) -> PoseLayout:
    """Split ``channels`` rows into box, classes and keypoints; :class:`ValueError` when the
    hints do not fit or do not decide it.

    ``kpt_shape`` (K, dims) decides nc; else ``num_classes`` decides K with ``dims`` = 3
    (Ultralytics' default ``kpt_shape`` has visibility).
    """
    if kpt_shape is not None:
        k, dims = kpt_shape
        if dims not in (2, 3) or k < 1:
            raise ValueError(f"kpt_shape {kpt_shape}: need K ≥ 1 and 2 or 3 values per keypoint")
        nc = channels - 4 - k * dims
        if nc < 1:
            raise ValueError(f"output0 has {channels} rows: no room for classes after 4 box "
                             f"rows and {k}×{dims} keypoint rows")
        if num_classes is not None and nc != num_classes:
            raise ValueError(f"output0 has {channels} rows: {nc} classes with kpt_shape "
                             f"{kpt_shape}, but {num_classes} expected")
        return PoseLayout(nc, k, dims)
    if num_classes is None:
        raise ValueError(f"output0 has {channels} rows; give num_classes or kpt_shape to "
                         "split them (the model has no kpt_shape metadata)")
    rest = channels - 4 - num_classes
    if rest < 3 or rest % 3:
        raise ValueError(f"output0 has {channels} rows: {rest} after the box and "
                         f"{num_classes} classes is not K×3; give kpt_shape")
    return PoseLayout(num_classes, rest // 3, 3)


class YoloOnnxKeypointsOptions(_CommonOptions):
    """Options of ``keypoints: {type: yolo-onnx, options: …}`` (docs/yolo-onnx.md)."""

    model: str | dict[str, str] = Field(
        description="one YOLO11-pose export for both instruments, or instrument → export"
    )
    instrument_map: dict[ClassKey, str | None] | None = Field(
        None, description="single model: class index or name → fbf / pch (null: ignore); "
        "default: the model's names that are instrument names"
    )
    keypoint_indices: dict[str, tuple[int, ...]] | None = Field(
        None, description="instrument → the model's keypoint slot of each of our keypoints "
        "(KEYPOINTS order); default: the first K slots"
    )
    keypoint_conf: float = Field(
        0.5, ge=0.0, le=1.0, description="visibility below this: keypoint not detected"
    )
    visibility: Literal["auto", "probability", "logit"] = Field(
        "auto", description="how the export leaves the visibility channel (auto: logit if any "
        "value lies outside [0, 1])"
    )
    num_classes: int | None = Field(
        None, ge=1, description="only for exports without names/kpt_shape metadata"
    )
    kpt_shape: tuple[int, int] | None = Field(
        None, description="(K, 2 or 3); only for exports without kpt_shape metadata"
    )

    @field_validator("model")
    @classmethod
    def _instruments(cls, value: str | dict[str, str]) -> str | dict[str, str]:
        if isinstance(value, dict):
            unknown = sorted(set(value) - set(INSTRUMENTS))
            if unknown or not value:
                raise ValueError(f"model: per-instrument keys must be among {list(INSTRUMENTS)}"
                                 f", got {sorted(value)}")
        return value

    @model_validator(mode="after")
    def _one_layout(self) -> YoloOnnxKeypointsOptions:
        if isinstance(self.model, dict) and self.instrument_map is not None:
            raise ValueError("instrument_map is for a single model; with one model per "
                             "instrument every class of a model is its instrument")
        return self

    @field_validator("keypoint_indices")
    @classmethod
    def _slots(cls, value: dict[str, tuple[int, ...]] | None
               ) -> dict[str, tuple[int, ...]] | None:
        for name, slots in (value or {}).items():
            if name not in INSTRUMENTS:
                raise ValueError(f"keypoint_indices: {name!r} is not one of {list(INSTRUMENTS)}")
            k = len(KEYPOINTS[Instrument(name)])
            if len(slots) != k or len(set(slots)) != k or min(slots) < 0:
                raise ValueError(f"keypoint_indices[{name}]: need {k} distinct slots "
                                 f"(one per {', '.join(KEYPOINTS[Instrument(name)])})")
        return value


@dataclass(frozen=True)
class _PoseModel:
    model: _LoadedModel
    layout: PoseLayout
    class_map: Mapping[int, str]  # model class → instrument value
    slots: Mapping[str, tuple[int, ...]]  # instrument → model keypoint slots


class YoloOnnxKeypoints:
    """YOLO11-pose ONNX export(s) as a :class:`~perception.keypoints.KeypointBackend`.

    Two ways to lay the instruments out (our FBF has 5 keypoints, the PCH 8):

    * **one model for both**: ``model_path`` a path, ``instrument_map`` class → instrument; the
      export's K is at least each mapped instrument's count (typically 8, the largest), and an
      instrument's keypoints are the first ``len(KEYPOINTS[instrument])`` of the K slots (or
      the slots ``keypoint_indices`` names), the rest ignored;
    * **one model per instrument**: ``model_path`` a mapping instrument → path; every class of
      that model is that instrument (usually nc = 1), K ≥ the instrument's count.

    Per instrument the highest-scoring detection (after ``conf`` and NMS) gives the keypoints,
    mapped back to source pixels. Keypoint confidence is the visibility channel — a probability
    in Ultralytics' exports (their head applies the sigmoid before export); ``visibility:
    auto`` applies a sigmoid when the channel holds values outside [0, 1] (logits; a note says
    so). A keypoint whose confidence is below ``keypoint_conf``, or that falls outside the
    image's pixels (``-0.5 ≤ u < W − 0.5``, likewise v), is not detected (NaN, 0). An export
    with ``kpt_shape`` (K, 2) has no visibility: its keypoints take the detection's score. An
    instrument not detected has all keypoints NaN. When NMS leaves several detections of one
    instrument, a note gives their count.

    Args:
        model_path: one path, or ``{instrument value: path}``.
        instrument_map: single model only: class index/name → instrument value (``None``
            ignores it); default: names metadata entries equal to ``fbf`` / ``pch``.
        conf, iou, max_det, agnostic_nms, engine, input_size, providers: as
            :class:`YoloOnnxSegmentation`.
        keypoint_indices: instrument → model slot of each of our keypoints.
        keypoint_conf: visibility threshold for a keypoint to count as detected.
        visibility: ``"auto"``, ``"probability"`` or ``"logit"``.
        num_classes, kpt_shape: the layout, for exports without Ultralytics metadata.
    """

    def __init__(
        self,
        model_path: str | Path | Mapping[str, str | Path],
        instrument_map: Mapping[ClassKey, str | None] | None = None,
        conf: float = DEFAULT_CONF,
        iou: float = DEFAULT_IOU,
        *,
        max_det: int = DEFAULT_MAX_DET,
        agnostic_nms: bool = False,
        keypoint_indices: Mapping[str, Sequence[int]] | None = None,
        keypoint_conf: float = 0.5,
        visibility: Literal["auto", "probability", "logit"] = "auto",
        num_classes: int | None = None,
        kpt_shape: tuple[int, int] | None = None,
        engine: EngineName = "auto",
        input_size: tuple[int, int] | None = None,
        providers: Sequence[str] | None = None,
    ) -> None:
        model: str | dict[str, str]
        if isinstance(model_path, Mapping):
            model = {Instrument(k).value: str(v) for k, v in model_path.items()}
        else:
            model = str(model_path)
        self.options = YoloOnnxKeypointsOptions(
            model=model,
            instrument_map=None if instrument_map is None else dict(instrument_map),
            keypoint_indices=None if keypoint_indices is None else {
                Instrument(k).value: tuple(v) for k, v in keypoint_indices.items()},
            conf=conf, iou=iou, max_det=max_det, agnostic_nms=agnostic_nms,
            keypoint_conf=keypoint_conf, visibility=visibility, num_classes=num_classes,
            kpt_shape=kpt_shape, engine=engine, input_size=input_size,
            providers=None if providers is None else tuple(providers),
        )
        self._models: tuple[_PoseModel, ...] = ()

    @classmethod
    def from_options(cls, options: Mapping[str, Any]) -> YoloOnnxKeypoints:
        """The perception config's entry: ``options`` are :class:`YoloOnnxKeypointsOptions`."""
        o = YoloOnnxKeypointsOptions.model_validate(dict(options))
        return cls(o.model, o.instrument_map, o.conf, o.iou, max_det=o.max_det,
                   agnostic_nms=o.agnostic_nms, keypoint_indices=o.keypoint_indices,
                   keypoint_conf=o.keypoint_conf, visibility=o.visibility,
                   num_classes=o.num_classes, kpt_shape=o.kpt_shape, engine=o.engine,
                   input_size=o.input_size, providers=o.providers)

    @property
    def engines(self) -> tuple[str, ...]:
        """The engine of each model (loads the models if needed)."""
        self.load()
        return tuple(m.model.engine.name for m in self._models)

    @property
    def layouts(self) -> tuple[PoseLayout, ...]:
        self.load()
        return tuple(m.layout for m in self._models)

    @property
    def class_maps(self) -> tuple[Mapping[int, str], ...]:
        self.load()
        return tuple(m.class_map for m in self._models)

    def load(self) -> None:
        """Read the model(s), settle the layouts and maps; once. Raises for set-up errors."""
        if self._models:
            return
        o = self.options
        specs: list[tuple[str, str | None]]
        if isinstance(o.model, dict):
            specs = [(path, Instrument(name).value) for name, path in o.model.items()]
        else:
            specs = [(o.model, None)]
        models = []
        for path, instrument in specs:
            loaded = _open_model(path, o.engine, o.input_size, o.providers)
            models.append(self._settle(loaded, instrument))
        self._models = tuple(models)

    def _settle(self, loaded: _LoadedModel, instrument: str | None) -> _PoseModel:
        o = self.options
        header = loaded.header
        outputs = header.outputs
        if (len(outputs) != 1 or len(outputs[0].shape) != 3
                or not isinstance(outputs[0].shape[1], int)):
            raise ValueError(f"{loaded.path}: a YOLO11-pose export has one output (1, 4+nc+K*3,"
                             f" N); found {[(t.name, t.shape) for t in header.outputs]}")
        channels = outputs[0].shape[1]
        assert isinstance(channels, int)
        names = header.names
        num_classes = o.num_classes or (len(names) if names is not None else None)
        if num_classes is None and instrument is not None and header.kpt_shape is None:
            # "One model per instrument" means nc = 1 (docs/yolo-onnx.md); a combined model
            # without metadata must say how its rows split: guessing nc from the map's largest
            # index could split 4 + 5 + 7·3 rows as 4 + 2 + 8·3 without any error.
            num_classes = 1
        layout = resolve_pose_layout(channels, num_classes, o.kpt_shape or header.kpt_shape)
        if instrument is not None:
            class_map = dict.fromkeys(range(layout.num_classes), instrument)
        else:
            class_map = _resolve_class_map(loaded.path, layout.num_classes, names,
                                           o.instrument_map, INSTRUMENTS, "instrument")
        slots: dict[str, tuple[int, ...]] = {}
        for name in sorted(set(class_map.values())):
            k = len(KEYPOINTS[Instrument(name)])
            chosen = (o.keypoint_indices or {}).get(name, tuple(range(k)))
            if max(chosen) >= layout.num_keypoints:
                raise ValueError(f"{loaded.path}: {name} needs keypoint slots {list(chosen)}, "
                                 f"the model has {layout.num_keypoints} keypoints")
            slots[name] = tuple(chosen)
        return _PoseModel(loaded, layout, MappingProxyType(class_map), MappingProxyType(slots))

    def detect(self, frame: StereoFrame) -> KeypointDetections:
        image = np.asarray(frame.left)
        problem = _image_problem(image)
        if problem is not None:
            return KeypointDetections.failed(frame, problem)
        self.load()
        runs = []
        for model in self._models:
            outputs, geometry = model.model.run(image)
            runs.append((outputs, geometry))
        return self.decode(runs, frame)

    def decode(self, runs: Sequence[tuple[Sequence[npt.ArrayLike], Letterbox]],
               frame: StereoFrame) -> KeypointDetections:
        """Keypoints from each model's outputs and letterbox, in the order of the models."""
        self.load()
        o = self.options
        points = {name: np.full((len(KEYPOINTS[Instrument(name)]), 2), np.nan)
                  for name in INSTRUMENTS}
        confidence = {name: np.zeros(len(KEYPOINTS[Instrument(name)])) for name in INSTRUMENTS}
        best_score = dict.fromkeys(INSTRUMENTS, -1.0)
        counts = dict.fromkeys(INSTRUMENTS, 0)
        notes: list[str] = []
        for model, (outputs, geometry) in zip(self._models, runs, strict=True):
            pred = next((np.asarray(a, dtype=np.float32) for a in outputs
                         if np.ndim(a) == 3), None)
            layout = model.layout
            expected = 4 + layout.num_classes + layout.num_keypoints * layout.dims
            if pred is None or pred.shape[1] != expected:
                raise ValueError(f"{model.model.path}: unexpected pose output "
                                 f"{[np.shape(a) for a in outputs]}")
            logits = False
            if layout.dims == 3:
                vis = pred[0, 4 + layout.num_classes + 2::3]
                logits = o.visibility == "logit" or (
                    o.visibility == "auto" and bool(vis.size)
                    and (float(vis.min()) < 0.0 or float(vis.max()) > 1.0))
                if logits and o.visibility == "auto":
                    notes.append(f"{model.model.path.name}: visibility holds logits; "
                                 "sigmoid applied")
            detections = decode_detections(pred, layout.num_classes, o.conf, o.iou, o.max_det,
                                           o.agnostic_nms, classes=sorted(model.class_map))
            width, height = geometry.source_size
            for i in range(len(detections)):
                name = model.class_map[int(detections.classes[i])]
                counts[name] += 1
                score = float(detections.scores[i])
                if score <= best_score[name]:
                    continue
                best_score[name] = score
                raw = detections.extra[i].reshape(layout.num_keypoints, layout.dims)
                chosen = raw[list(model.slots[name])]
                uv = geometry.to_source(chosen[:, :2])
                if layout.dims == 3:
                    conf = _sigmoid(chosen[:, 2]) if logits else chosen[:, 2]
                    kp_conf = np.asarray(conf, dtype=np.float64)
                else:
                    kp_conf = np.full(len(chosen), score)
                kp_conf = np.clip(kp_conf, 0.0, 1.0)
                outside = ~np.isfinite(uv).all(axis=1)
                # Inside the image's pixels (centre convention): round(u) is a column.
                outside |= (uv[:, 0] < -0.5) | (uv[:, 0] >= width - 0.5)
                outside |= (uv[:, 1] < -0.5) | (uv[:, 1] >= height - 0.5)
                missed = outside | (kp_conf < o.keypoint_conf)
                uv[missed] = np.nan
                kp_conf[missed] = 0.0
                points[name], confidence[name] = uv, kp_conf
        for name in INSTRUMENTS:
            if counts[name] > 1:
                notes.append(f"{name}: {counts[name]} detections, kept the best "
                             f"({best_score[name]:.2f})")
        return KeypointDetections(points, confidence, frame.stamp, frame.sequence,
                                  notes=tuple(notes))
