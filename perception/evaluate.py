"""COCO evaluation of segmentation and keypoint backends (the paper's Tables II and III).

A backend is run over the images of a COCO file (:mod:`perception.coco`) and scored with
pycocotools' ``COCOeval``: mAP50-95 (the mean of AP at IoU/OKS 0.50:0.05:0.95, area ``all``,
COCO's default detection limits) and AP50, per category and averaged over categories.

**Segmentation → instances.** A :class:`~perception.segmentation.SegmentationResult` is
semantic (one mask per class). It becomes scored instances the way the ground truth was cut
(:data:`~perception.coco.InstanceMode`): ``"class"`` (the default, as the paper's dataset) gives
one instance per non-empty class mask; ``"component"`` one per 8-connected component of at
least ``min_area`` pixels, largest first. Every instance's score is the class confidence
(``SegmentationResult.confidence``); components of one class share it, and COCOeval's stable
sort then ranks them by area. The box is the instance mask's box.

**Keypoints → instances.** One instance per instrument with at least one detected keypoint;
undetected keypoints are written as ``(0, 0, 0)`` (they count as misses in OKS, as in COCO);
the score is the mean confidence of the detected keypoints. OKS uses the per-keypoint sigmas of
:data:`~perception.coco.OKS_SIGMAS`; since COCOeval takes one sigma vector, each instrument is
evaluated on its own. A keypoint backend gives no box: the box scored is the extent of the
detected keypoints (a lower bound on a real detector's box AP), except for the oracle.

**Oracle.** Images on disk carry no ground truth, so ``oracle`` backends are fed the
annotations themselves: the label map painted from the segmentation annotations, the labelled
(v > 0) keypoints and, for the box, the annotation's box. Oracle evaluation is therefore a
sanity check of the pipeline (file formats, conversions, coordinates, the COCOeval set-up)
and must give AP ≈ 1.0; other backends never see the annotations.
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
from pycocotools.coco import COCO  # type: ignore[import-untyped]
from pycocotools.cocoeval import COCOeval  # type: ignore[import-untyped]

from perception.coco import (
    INSTRUMENT_CATEGORIES,
    OKS_SIGMAS,
    TISSUE_CATEGORIES,
    InstanceMode,
    encode_mask,
    keypoints_from_coco,
    label_map_from_coco,
    load_coco,
    mask_instances,
)
from perception.keypoints import KeypointBackend, KeypointDetections
from perception.scene import KEYPOINTS, LABELS, FloatArray, Instrument, StereoFrame
from perception.segmentation import SegmentationBackend, SegmentationResult

__all__ = [
    "CategoryScores",
    "EvaluationReport",
    "coco_scores",
    "evaluate_keypoints",
    "evaluate_segmentation",
    "instances_from_keypoints",
    "instances_from_segmentation",
    "load_frames",
]

Task = Literal["seg", "kpt"]


@dataclass(frozen=True)
class CategoryScores:
    """COCO scores of one category and one IoU type.

    Attributes:
        ap: mAP50-95 in [0, 1]; NaN when the category has no ground truth in the data.
        ap50: AP at IoU (or OKS) 0.5.
        ground_truth: annotations of the category (not ignored ones).
        detections: detections of the category.
    """

    ap: float
    ap50: float
    ground_truth: int
    detections: int


@dataclass(frozen=True)
class EvaluationReport:
    """What :func:`evaluate_segmentation` / :func:`evaluate_keypoints` measured.

    ``scores[iou_type][category]``; iou types are ``bbox`` and ``segm`` (seg) or ``bbox`` and
    ``keypoints`` (kpt). ``errors``: frames for which the backend returned an error.
    """

    task: Task
    backend: str
    images: int
    scores: Mapping[str, Mapping[str, CategoryScores]]
    errors: tuple[str, ...] = field(default=())

    def mean(self, iou_type: str) -> tuple[float, float]:
        """(mAP50-95, AP50) averaged over the categories that have ground truth."""
        rows = [s for s in self.scores[iou_type].values() if not math.isnan(s.ap)]
        if not rows:
            return math.nan, math.nan
        return (float(np.mean([s.ap for s in rows])), float(np.mean([s.ap50 for s in rows])))

    def to_dict(self) -> dict[str, Any]:
        def number(value: float) -> float | None:
            return None if math.isnan(value) else round(value, 4)

        out: dict[str, Any] = {"task": self.task, "backend": self.backend,
                               "images": self.images, "errors": list(self.errors)}
        for iou_type, per_category in self.scores.items():
            ap, ap50 = self.mean(iou_type)
            out[iou_type] = {
                "mAP50-95": number(ap),
                "AP50": number(ap50),
                "categories": {
                    name: {"mAP50-95": number(s.ap), "AP50": number(s.ap50),
                           "ground_truth": s.ground_truth, "detections": s.detections}
                    for name, s in per_category.items()
                },
            }
        return out

    def table(self) -> str:
        """A plain-text table, percentages as in the paper."""
        lines = [f"{self.task} backend={self.backend} images={self.images}",
                 f"{'type':<10}{'category':<13}{'mAP50-95':>9}{'AP50':>8}{'gt':>6}{'det':>6}"]

        def pct(value: float) -> str:
            return "   n/a" if math.isnan(value) else f"{100 * value:6.1f}"

        for iou_type, per_category in self.scores.items():
            for name, s in per_category.items():
                lines.append(f"{iou_type:<10}{name:<13}{pct(s.ap):>9}{pct(s.ap50):>8}"
                             f"{s.ground_truth:>6}{s.detections:>6}")
            ap, ap50 = self.mean(iou_type)
            lines.append(f"{iou_type:<10}{'(mean)':<13}{pct(ap):>9}{pct(ap50):>8}")
        if self.errors:
            lines.append(f"{len(self.errors)} frame(s) with backend errors, first: "
                         f"{self.errors[0]}")
        return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------


def _read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))


def load_frames(
    coco: COCO, images_dir: str | Path, ground_truth: bool = False
) -> Iterator[tuple[int, StereoFrame]]:
    """``(image_id, frame)`` for every image of ``coco``, in id order.

    The frame's right image is a copy of the left (datasets hold left images only). With
    ``ground_truth`` the frame carries the annotations as ``labels`` (from segmentation
    annotations) and ``keypoints`` (labelled ones, v > 0) for the oracle backends.
    """
    images_dir = Path(images_dir)
    for image_id in sorted(coco.imgs):
        entry = coco.imgs[image_id]
        left = _read_rgb(images_dir / str(entry["file_name"]))
        if left.shape[:2] != (int(entry["height"]), int(entry["width"])):
            raise ValueError(f"{entry['file_name']}: image {left.shape[:2]} does not match "
                             f"the annotation's {entry['height']}x{entry['width']}")
        labels = None
        keypoints = None
        if ground_truth:
            labels = label_map_from_coco(coco, image_id)
            labelled = keypoints_from_coco(coco, image_id)
            keypoints = {}
            for name in INSTRUMENT_CATEGORIES:
                k = len(KEYPOINTS[Instrument(name)])
                entry_kp = labelled.get(name)
                keypoints[name] = np.full((k, 2), np.nan) if entry_kp is None else entry_kp.points
        yield image_id, StereoFrame(left, left.copy(), stamp=0.0, sequence=int(image_id),
                                    labels=labels, keypoints=keypoints)


# --------------------------------------------------------------------------------------------
# Conversions
# --------------------------------------------------------------------------------------------


def instances_from_segmentation(
    result: SegmentationResult,
    image_id: int,
    mode: InstanceMode = "class",
    min_area: int = 16,
) -> list[dict[str, Any]]:
    """COCO detections (``segmentation`` RLE, ``bbox``, ``score``) of a semantic result.

    ``min_area`` applies to components (``"component"``); a class mask (``"class"``) counts
    from one pixel.
    """
    if not result.ok:
        return []
    out = []
    for name in TISSUE_CATEGORIES:
        mask = result.masks.get(name)
        if mask is None:
            continue
        score = float(np.clip(result.confidence.get(name, 0.0), 0.0, 1.0))
        for instance in mask_instances(mask, mode, min_area if mode == "component" else 1):
            rows = np.flatnonzero(instance.any(axis=1))
            cols = np.flatnonzero(instance.any(axis=0))
            out.append({
                "image_id": image_id,
                "category_id": LABELS[name],
                "segmentation": encode_mask(instance),
                "bbox": [float(cols[0]), float(rows[0]), float(cols[-1] - cols[0] + 1),
                         float(rows[-1] - rows[0] + 1)],
                "score": score,
            })
    return out


def instances_from_keypoints(
    detections: KeypointDetections,
    image_id: int,
    boxes: Mapping[str, Sequence[float]] | None = None,
) -> list[dict[str, Any]]:
    """COCO keypoint detections of one frame (COCO coordinates: pixel centre + 0.5).

    Args:
        detections: a keypoint backend's output (pixel-centre coordinates).
        image_id: the image's id.
        boxes: per instrument value a ``[x, y, w, h]`` box to report; where missing, the
            extent of the detected keypoints (at least 1 px each way).
    """
    if not detections.ok:
        return []
    out = []
    for name in INSTRUMENT_CATEGORIES:
        uv: FloatArray | None = detections.points.get(name)
        if uv is None:
            continue
        found: np.ndarray = np.asarray(np.isfinite(uv).all(axis=1), dtype=bool)
        if not found.any():
            continue
        confidence = np.asarray(detections.confidence[name], dtype=np.float64)
        triples: list[float] = []
        flags: list[bool] = found.tolist()
        for (u, v), ok, c in zip(uv.tolist(), flags, confidence.tolist(), strict=True):
            triples += [u + 0.5, v + 0.5, float(c)] if ok else [0.0, 0.0, 0.0]
        if boxes is not None and name in boxes:
            bbox = [float(b) for b in boxes[name]]
        else:
            x0, y0 = uv[found].min(axis=0) + 0.5
            x1, y1 = uv[found].max(axis=0) + 0.5
            bbox = [float(x0), float(y0), max(float(x1 - x0), 1.0), max(float(y1 - y0), 1.0)]
        out.append({
            "image_id": image_id,
            "category_id": LABELS[name],
            "keypoints": triples,
            "bbox": bbox,
            "score": float(np.clip(confidence[found].mean(), 0.0, 1.0)),
        })
    return out


# --------------------------------------------------------------------------------------------
# Scoring
# --------------------------------------------------------------------------------------------


def _category_ids(coco: COCO, names: Sequence[str]) -> dict[str, int]:
    by_name = {str(c["name"]): int(c["id"]) for c in coco.dataset["categories"]}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ValueError(f"the annotations have no categor(y/ies) {missing} "
                         f"(they have {sorted(by_name)})")
    return {n: by_name[n] for n in names}


def coco_scores(
    gt: COCO,
    detections: Sequence[Mapping[str, Any]],
    iou_type: Literal["bbox", "segm", "keypoints"],
    categories: Sequence[str],
    sigmas: Mapping[str, Sequence[float]] | None = None,
) -> dict[str, CategoryScores]:
    """Per-category mAP50-95 and AP50 through pycocotools' COCOeval.

    For ``keypoints`` each category is evaluated on its own with ``sigmas[name]`` (default
    :data:`~perception.coco.OKS_SIGMAS`); ``bbox``/``segm`` run once over all categories.
    """
    ids = _category_ids(gt, categories)
    if iou_type == "keypoints":
        sigmas = OKS_SIGMAS if sigmas is None else sigmas
        out: dict[str, CategoryScores] = {}
        for name, cid in ids.items():
            own = [d for d in detections if d["category_id"] == cid]
            out.update(_run(gt, own, iou_type, {name: cid}, np.asarray(sigmas[name])))
        return out
    return _run(gt, list(detections), iou_type, ids, None)


def _run(
    gt: COCO,
    detections: Sequence[Mapping[str, Any]],
    iou_type: str,
    ids: Mapping[str, int],
    sigmas: np.ndarray | None,
) -> dict[str, CategoryScores]:
    counts = {
        name: sum(1 for a in gt.dataset["annotations"]
                  if a["category_id"] == cid and not a.get("iscrowd", 0)
                  and (iou_type != "keypoints" or a.get("num_keypoints", 0) > 0))
        for name, cid in ids.items()
    }
    dets = {name: sum(1 for d in detections if d["category_id"] == cid)
            for name, cid in ids.items()}
    if not detections:  # loadRes needs at least one; nothing detected scores 0 where gt exists
        return {name: CategoryScores(0.0 if counts[name] else math.nan,
                                     0.0 if counts[name] else math.nan, counts[name], 0)
                for name in ids}
    with contextlib.redirect_stdout(io.StringIO()):
        # loadRes writes ids and areas into the dicts it is given: give it copies.
        result = gt.loadRes([dict(d) for d in detections])
        evaluator = COCOeval(gt, result, iou_type)
        evaluator.params.catIds = sorted(ids.values())
        if sigmas is not None:
            evaluator.params.kpt_oks_sigmas = sigmas
        evaluator.evaluate()
        evaluator.accumulate()
    precision = evaluator.eval["precision"]  # [T, R, K, A, M]
    out = {}
    for name, cid in ids.items():
        k = evaluator.params.catIds.index(cid)
        per_iou = precision[:, :, k, 0, -1]  # area "all", the largest detection limit
        valid = per_iou > -1
        if not valid.any():
            out[name] = CategoryScores(math.nan, math.nan, counts[name], dets[name])
            continue
        ap = float(np.mean(per_iou[valid]))
        first = per_iou[0][per_iou[0] > -1]
        ap50 = float(np.mean(first)) if first.size else math.nan
        out[name] = CategoryScores(ap, ap50, counts[name], dets[name])
    return out


# --------------------------------------------------------------------------------------------
# Whole evaluations
# --------------------------------------------------------------------------------------------


def _segmentation_backend(backend: str | SegmentationBackend) -> SegmentationBackend:
    if not isinstance(backend, str):
        return backend
    from perception.service import SegmentationConfig

    return SegmentationConfig(type=backend).build()


def _keypoint_backend(backend: str | KeypointBackend) -> KeypointBackend:
    if not isinstance(backend, str):
        return backend
    from perception.service import KeypointConfig

    return KeypointConfig(type=backend).build()


def _name(backend: str | object) -> str:
    return backend if isinstance(backend, str) else type(backend).__name__


def evaluate_segmentation(
    annotations: str | Path | COCO,
    images_dir: str | Path,
    backend: str | SegmentationBackend = "builtin",
    ground_truth: bool | None = None,
    mode: InstanceMode = "class",
    min_area: int = 16,
) -> EvaluationReport:
    """Box and mask mAP of a segmentation backend over a COCO tissue dataset.

    Args:
        annotations: ``annotations_seg.json`` (or a loaded COCO).
        images_dir: the folder its ``file_name`` entries are relative to.
        backend: a ``SEGMENTATION_BACKENDS`` type (``oracle``, ``builtin``) or an instance.
        ground_truth: feed the annotations to the backend as frame labels; default: only for
            the ``oracle`` type (see the module docstring).
        mode, min_area: how semantic masks become instances (must match the annotations).
    """
    gt = annotations if isinstance(annotations, COCO) else load_coco(annotations)
    model = _segmentation_backend(backend)
    feed = (backend == "oracle") if ground_truth is None else ground_truth
    detections: list[dict[str, Any]] = []
    errors: list[str] = []
    images = 0
    for image_id, frame in load_frames(gt, images_dir, ground_truth=feed):
        images += 1
        result = model.segment(frame)
        if not result.ok:
            errors.append(f"{gt.imgs[image_id]['file_name']}: {result.error}")
        detections += instances_from_segmentation(result, image_id, mode, min_area)
    scores = {iou: coco_scores(gt, detections, iou, TISSUE_CATEGORIES)
              for iou in ("bbox", "segm")}
    return EvaluationReport("seg", _name(backend), images, scores, tuple(errors))


def evaluate_keypoints(
    annotations: str | Path | COCO,
    images_dir: str | Path,
    backend: str | KeypointBackend = "oracle",
    ground_truth: bool | None = None,
    sigmas: Mapping[str, Sequence[float]] | None = None,
) -> EvaluationReport:
    """Box and keypoint (OKS) mAP of a keypoint backend over a COCO instrument dataset.

    Args:
        annotations: ``annotations_kpt.json`` (or a loaded COCO).
        images_dir: the folder its ``file_name`` entries are relative to.
        backend: a ``KEYPOINT_BACKENDS`` type (``oracle``) or an instance.
        ground_truth: feed the annotations to the backend (keypoints, and the annotation box
            as the reported box); default: only for the ``oracle`` type.
        sigmas: per instrument OKS sigmas (default :data:`~perception.coco.OKS_SIGMAS`).
    """
    gt = annotations if isinstance(annotations, COCO) else load_coco(annotations)
    model = _keypoint_backend(backend)
    feed = (backend == "oracle") if ground_truth is None else ground_truth
    detections: list[dict[str, Any]] = []
    errors: list[str] = []
    images = 0
    for image_id, frame in load_frames(gt, images_dir, ground_truth=feed):
        images += 1
        result = model.detect(frame)
        if not result.ok:
            errors.append(f"{gt.imgs[image_id]['file_name']}: {result.error}")
        boxes = None
        if feed:
            boxes = {name: kp.bbox for name, kp in keypoints_from_coco(gt, image_id).items()
                     if kp.bbox is not None}
        detections += instances_from_keypoints(result, image_id, boxes)
    scores = {
        "bbox": coco_scores(gt, detections, "bbox", INSTRUMENT_CATEGORIES),
        "keypoints": coco_scores(gt, detections, "keypoints", INSTRUMENT_CATEGORIES, sigmas),
    }
    return EvaluationReport("kpt", _name(backend), images, scores, tuple(errors))
