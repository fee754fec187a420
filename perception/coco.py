"""COCO datasets of tissue instances and instrument keypoints (the paper's formats, §III-A).

The paper's segmentation and keypoint datasets are in Microsoft COCO format; this module writes
and reads the same two kinds of file so that the twin's renders can train and evaluate models
from the same tools (Ultralytics, Detectron2, pycocotools) as the published data.

**Segmentation** (``annotations_seg.json``): categories ``liver`` (1), ``gallbladder`` (2) and
``liver_bed`` (3) — the ids are the :data:`~perception.scene.LABELS` values. By default there is
**one annotation per class present in an image** (:data:`InstanceMode` ``"class"``), whose mask
may have several parts: the paper's Table I has exactly as many liver as gallbladder annotations
(25988 train, 8690 test), which one-per-class-per-image gives and one-per-connected-component
would not; liver bed has fewer because it is absent before the first cut. ``"component"``
(one annotation per 8-connected component of at least ``min_area`` pixels) is there for models
that want it. Masks are compressed RLE (``pycocotools.mask``), ``bbox`` is ``[x, y, w, h]`` of
the mask in COCO's continuous pixel coordinates (pixel column ``c`` spans ``[c, c + 1)``),
``area`` is the pixel count, ``iscrowd`` 0.

**Keypoints** (``annotations_kpt.json``): categories ``fbf`` (4, 5 keypoints) and ``pch``
(5, 8 keypoints), keypoint names in :data:`~perception.scene.KEYPOINTS` order and a
``skeleton`` (1-based index pairs, as COCO). One annotation per instrument whose label mask is
not empty; ``bbox``, ``area`` and the RLE ``segmentation`` are those of the instrument's label
mask; ``keypoints`` is ``[x1, y1, v1, …]`` with COCO visibility flags — 0 not labelled (outside
the image; x = y = 0), 1 labelled but not visible (inside the image, hidden behind tissue or the
tool itself), 2 visible — and ``num_keypoints`` counts v > 0. Keypoint coordinates are COCO's
(origin at the image's top-left *corner*): ``x = u + 0.5`` for perception's pixel-centre
coordinate ``u`` (:mod:`perception.keypoints`); :func:`keypoints_from_coco` converts back.

**OKS sigmas** (:data:`OKS_SIGMAS`, the one place they are set): COCO's per-keypoint constants
for people range from 0.025 (eyes, nose: small, sharp features) to 0.107 (hips: a point inside
a large joint). Our keypoints are of two kinds: a distinct small feature — a screw head, a jaw
or hook tip — gets 0.025 (COCO's eyes); a point on an edge, a bend or between the jaws (FBF
``Head``, ``Edge``, ``Center``; PCH ``StartHook``, ``CentralHook``), whose position along a
contour annotators disagree on, gets 0.035 (COCO's ears). The OKS scale is the instrument's mask
area, which includes the visible shaft, as COCO's person area includes the whole body.
"""

from __future__ import annotations

import contextlib
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Literal

import cv2
import numpy as np
from pycocotools import mask as mask_utils  # type: ignore[import-untyped]
from pycocotools.coco import COCO  # type: ignore[import-untyped]

from perception.scene import (
    KEYPOINTS,
    LABELS,
    BoolArray,
    FloatArray,
    Instrument,
    TissueClass,
    UInt8Array,
)

__all__ = [
    "INSTRUMENT_CATEGORIES",
    "OKS_SIGMAS",
    "SKELETONS",
    "TISSUE_CATEGORIES",
    "CocoBuilder",
    "InstanceMode",
    "InstrumentKeypoints",
    "decode_mask",
    "encode_mask",
    "keypoint_annotation",
    "keypoint_categories",
    "keypoints_from_coco",
    "label_map_from_coco",
    "load_coco",
    "mask_instances",
    "segmentation_annotations",
    "segmentation_categories",
]

InstanceMode = Literal["class", "component"]

#: Tissue category names in id order; ids are their ``LABELS`` values.
TISSUE_CATEGORIES: tuple[str, ...] = tuple(c.value for c in TissueClass)
#: Instrument category names; ids are their ``LABELS`` values.
INSTRUMENT_CATEGORIES: tuple[str, ...] = tuple(i.value for i in Instrument)

_POINT = 0.025  # a small distinct feature (COCO: eyes, nose)
_EDGE = 0.035  # a point on an edge, a bend or between jaws (COCO: ears)

#: Per-keypoint OKS constants, in KEYPOINTS order (see the module docstring for the choice).
OKS_SIGMAS: Mapping[str, tuple[float, ...]] = MappingProxyType(
    {
        Instrument.FBF.value: (_EDGE, _EDGE, _EDGE, _POINT, _POINT),
        Instrument.PCH.value: (_POINT, _POINT, _POINT, _EDGE, _EDGE, _POINT, _POINT, _POINT),
    }
)


def _pairs(instrument: Instrument, names: Sequence[tuple[str, str]]) -> tuple[tuple[int, int], ...]:
    order = KEYPOINTS[instrument]
    return tuple((order.index(a) + 1, order.index(b) + 1) for a, b in names)


#: Skeleton edges per instrument: 1-based keypoint indices, as COCO's ``skeleton``.
SKELETONS: Mapping[str, tuple[tuple[int, int], ...]] = MappingProxyType(
    {
        Instrument.FBF.value: _pairs(
            Instrument.FBF,
            [("Head", "Edge"), ("Head", "Center"), ("Center", "TipLeft"),
             ("Center", "TipRight")],
        ),
        Instrument.PCH.value: _pairs(
            Instrument.PCH,
            [("LeftScrewBottom", "LeftScrewTop"), ("LeftScrewTop", "CentralScrew"),
             ("CentralScrew", "RightScrewTop"), ("RightScrewTop", "RightScrewBottom"),
             ("CentralScrew", "StartHook"), ("StartHook", "CentralHook"),
             ("CentralHook", "TipHook")],
        ),
    }
)

for _name, _sigmas in OKS_SIGMAS.items():
    assert len(_sigmas) == len(KEYPOINTS[Instrument(_name)]), _name


def segmentation_categories() -> list[dict[str, Any]]:
    """COCO ``categories`` of the tissue dataset."""
    return [
        {"id": LABELS[name], "name": name, "supercategory": "tissue"}
        for name in TISSUE_CATEGORIES
    ]


def keypoint_categories() -> list[dict[str, Any]]:
    """COCO ``categories`` of the instrument keypoint dataset (names and skeleton included)."""
    return [
        {
            "id": LABELS[name],
            "name": name,
            "supercategory": "instrument",
            "keypoints": list(KEYPOINTS[Instrument(name)]),
            "skeleton": [list(pair) for pair in SKELETONS[name]],
        }
        for name in INSTRUMENT_CATEGORIES
    ]


# --------------------------------------------------------------------------------------------
# Masks
# --------------------------------------------------------------------------------------------


def encode_mask(mask: BoolArray) -> dict[str, Any]:
    """Compressed RLE of an H×W mask, JSON-ready (``counts`` as str)."""
    rle = mask_utils.encode(np.asfortranarray(np.asarray(mask, dtype=np.uint8)))
    counts = rle["counts"]
    return {
        "size": [int(v) for v in rle["size"]],
        "counts": counts.decode("ascii") if isinstance(counts, bytes) else str(counts),
    }


def decode_mask(segmentation: Any, height: int, width: int) -> BoolArray:
    """H×W bool mask of a COCO ``segmentation``: compressed or plain RLE, or polygons."""
    if isinstance(segmentation, list):
        rles = mask_utils.frPyObjects(segmentation, height, width)
        rle = mask_utils.merge(rles)
    elif isinstance(segmentation.get("counts"), list):
        rle = mask_utils.frPyObjects(segmentation, height, width)
    else:
        rle = dict(segmentation)
        if isinstance(rle["counts"], str):
            rle["counts"] = rle["counts"].encode("ascii")
    out: BoolArray = np.asarray(mask_utils.decode(rle), dtype=bool)
    return out


def _box(mask: BoolArray) -> list[float]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return [0.0, 0.0, 0.0, 0.0]
    return [float(cols[0]), float(rows[0]), float(cols[-1] - cols[0] + 1),
            float(rows[-1] - rows[0] + 1)]


def mask_instances(
    mask: BoolArray, mode: InstanceMode = "class", min_area: int = 1
) -> list[BoolArray]:
    """The instances of one class's mask, largest first.

    ``"class"``: the whole mask as one instance (if it has ``min_area`` pixels);
    ``"component"``: each 8-connected component of at least ``min_area`` pixels.
    """
    mask = np.asarray(mask, dtype=bool)
    if mode == "class":
        return [mask] if int(np.count_nonzero(mask)) >= max(min_area, 1) else []
    if mode != "component":
        raise ValueError(f"unknown instance mode {mode!r} (known: class, component)")
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.view(np.uint8), connectivity=8)
    areas = stats[1:count, cv2.CC_STAT_AREA]
    order = np.argsort(-areas, kind="stable")
    return [labels == (i + 1) for i in order if areas[i] >= max(min_area, 1)]


def segmentation_annotations(
    labels: UInt8Array,
    image_id: int,
    mode: InstanceMode = "class",
    min_area: int = 1,
) -> list[dict[str, Any]]:
    """Tissue annotations (without ``id``: :class:`CocoBuilder` numbers them) of a label map."""
    labels = np.asarray(labels)
    out = []
    for name in TISSUE_CATEGORIES:
        for instance in mask_instances(labels == LABELS[name], mode, min_area):
            out.append(
                {
                    "image_id": image_id,
                    "category_id": LABELS[name],
                    "segmentation": encode_mask(instance),
                    "area": int(np.count_nonzero(instance)),
                    "bbox": _box(instance),
                    "iscrowd": 0,
                }
            )
    return out


# --------------------------------------------------------------------------------------------
# Keypoints
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InstrumentKeypoints:
    """Labelled keypoints of one instrument in perception's pixel convention.

    Attributes:
        points: (K, 2) pixel-centre coordinates (u right, v down), NaN where not labelled.
        visibility: (K,) COCO flags: 0 not labelled, 1 labelled but hidden, 2 visible.
        bbox: ``[x, y, w, h]`` of the instrument (COCO coordinates), or ``None``.
    """

    points: FloatArray
    visibility: np.ndarray
    bbox: tuple[float, float, float, float] | None = None


def keypoint_annotation(
    instrument: Instrument | str,
    image_id: int,
    instrument_mask: BoolArray,
    points: FloatArray,
    visibility: Sequence[int] | np.ndarray,
) -> dict[str, Any] | None:
    """The COCO keypoint annotation of one instrument, or ``None`` when its mask is empty.

    Args:
        instrument: which instrument.
        image_id: the image's id.
        instrument_mask: H×W mask of the instrument (its label in the label map).
        points: (K, 2) pixel-centre coordinates in ``KEYPOINTS`` order (ignored where v = 0).
        visibility: (K,) COCO flags 0/1/2.
    """
    name = Instrument(instrument).value
    k = len(KEYPOINTS[Instrument(name)])
    uv = np.asarray(points, dtype=np.float64)
    flags = np.asarray(visibility, dtype=np.int64)
    if uv.shape != (k, 2) or flags.shape != (k,):
        raise ValueError(f"{name}: need ({k}, 2) points and ({k},) flags, got {uv.shape}, "
                         f"{flags.shape}")
    if np.any((flags < 0) | (flags > 2)):
        raise ValueError(f"{name}: visibility flags must be 0, 1 or 2, got {flags.tolist()}")
    if np.any(~np.isfinite(uv[flags > 0])):
        raise ValueError(f"{name}: a labelled keypoint (v > 0) has no coordinates")
    mask = np.asarray(instrument_mask, dtype=bool)
    area = int(np.count_nonzero(mask))
    if area == 0:
        return None
    triples: list[float] = []
    for (u, v), flag in zip(uv.tolist(), flags.tolist(), strict=True):
        if flag > 0:
            triples += [round(u + 0.5, 3), round(v + 0.5, 3), int(flag)]
        else:
            triples += [0.0, 0.0, 0]
    return {
        "image_id": image_id,
        "category_id": LABELS[name],
        "segmentation": encode_mask(mask),
        "area": area,
        "bbox": _box(mask),
        "iscrowd": 0,
        "keypoints": triples,
        "num_keypoints": int(np.count_nonzero(flags > 0)),
    }


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


@dataclass
class CocoBuilder:
    """Accumulates images and annotations of one COCO file; numbers both from 1."""

    categories: list[dict[str, Any]]
    description: str = "surgex digital twin"
    images: list[dict[str, Any]] = field(default_factory=list)
    annotations: list[dict[str, Any]] = field(default_factory=list)

    def add_image(self, file_name: str, width: int, height: int, **extra: Any) -> int:
        """Register an image; returns its id. ``extra`` (e.g. ``seed``) is kept in the entry."""
        image_id = len(self.images) + 1
        self.images.append(
            {"id": image_id, "file_name": file_name, "width": int(width), "height": int(height),
             **extra}
        )
        return image_id

    def add_annotations(self, annotations: Sequence[Mapping[str, Any]]) -> None:
        known = {image["id"] for image in self.images}
        for annotation in annotations:
            if annotation["image_id"] not in known:
                raise ValueError(f"annotation for unknown image {annotation['image_id']}")
            self.annotations.append({"id": len(self.annotations) + 1, **annotation})

    def document(self) -> dict[str, Any]:
        return {
            "info": {"description": self.description},
            "licenses": [],
            "images": self.images,
            "annotations": self.annotations,
            "categories": self.categories,
        }

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.document()))
        return path


def load_coco(source: str | Path | Mapping[str, Any]) -> COCO:
    """A pycocotools ``COCO`` of a file or an in-memory document, without its prints."""
    coco = COCO()
    if isinstance(source, Mapping):
        coco.dataset = json.loads(json.dumps(source))  # a private copy, as COCO(path) has
    else:
        coco.dataset = json.loads(Path(source).read_text())
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def label_map_from_coco(coco: COCO, image_id: int) -> UInt8Array:
    """The H×W label map (``LABELS`` values) painted from an image's annotations.

    Categories are painted in id order; in files written here instances never overlap.
    """
    image = coco.imgs[image_id]
    height, width = int(image["height"]), int(image["width"])
    labels = np.zeros((height, width), dtype=np.uint8)
    names = {int(c["id"]): str(c["name"]) for c in coco.dataset["categories"]}
    annotations = sorted(coco.imgToAnns.get(image_id, []), key=lambda a: a["category_id"])
    for annotation in annotations:
        name = names[int(annotation["category_id"])]
        if name not in LABELS or "segmentation" not in annotation:
            continue
        labels[decode_mask(annotation["segmentation"], height, width)] = LABELS[name]
    return labels


def keypoints_from_coco(coco: COCO, image_id: int) -> dict[str, InstrumentKeypoints]:
    """Per instrument value, the labelled keypoints of an image (pixel-centre coordinates)."""
    names = {int(c["id"]): str(c["name"]) for c in coco.dataset["categories"]}
    out: dict[str, InstrumentKeypoints] = {}
    for annotation in coco.imgToAnns.get(image_id, []):
        name = names[int(annotation["category_id"])]
        if name not in INSTRUMENT_CATEGORIES or "keypoints" not in annotation:
            continue
        triples = np.asarray(annotation["keypoints"], dtype=np.float64).reshape(-1, 3)
        flags = triples[:, 2].astype(np.int64)
        points = triples[:, :2] - 0.5
        points[flags == 0] = np.nan
        x, y, w, h = (float(v) for v in annotation["bbox"])
        out[name] = InstrumentKeypoints(points, flags, (x, y, w, h))
    return out
