"""``surgex eval`` and ``surgex calibrate``: perception's command-line tools.

:func:`register_cli` adds both commands to the executive's argparse sub-parsers (wired through
the ``surgex.commands`` entry-point group: ``eval = "perception.cli:register_cli"``). Nothing
heavy is imported until a command runs (pycocotools, torch).

::

    surgex eval seg --coco DIR/annotations_seg.json --images DIR/images --backend builtin
    surgex eval kpt --coco DIR/annotations_kpt.json --images DIR/images --backend oracle
    surgex calibrate --left L --right R --board 9x6 --square 2.5 --out config/camera.yaml
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

__all__ = ["register_calibrate_cli", "register_cli", "register_eval_cli"]


def _eval(args: argparse.Namespace) -> int:
    from perception.evaluate import evaluate_keypoints, evaluate_segmentation
    from perception.service import KeypointConfig, SegmentationConfig

    config = SegmentationConfig if args.task == "seg" else KeypointConfig
    try:
        config(type=args.backend)
    except ValueError as exc:  # an unknown backend: the message names the known ones
        print(f"surgex eval: {exc}", file=sys.stderr)
        return 2
    if args.task == "seg":
        report = evaluate_segmentation(args.coco, args.images, args.backend,
                                       mode=args.instances, min_area=args.min_area)
    else:
        report = evaluate_keypoints(args.coco, args.images, args.backend)
    print(report.table())
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report.to_dict(), indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from perception.calibrate import CalibrationFailed, calibrate_stereo_dirs, parse_board

    try:
        board = parse_board(args.board)
    except ValueError as exc:
        print(f"surgex calibrate: {exc}", file=sys.stderr)
        return 2
    try:
        report = calibrate_stereo_dirs(args.left, args.right, board, args.square, args.out,
                                       fix_k3=not args.free_k3)
    except (CalibrationFailed, FileNotFoundError, ValueError) as exc:
        print(f"surgex calibrate: {exc}", file=sys.stderr)
        return 1
    print(report.summary())
    print(f"wrote {args.out}")
    return 0


def register_eval_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``eval`` with ``seg`` and ``kpt`` to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "eval", help="COCO mAP of a perception backend on an exported dataset"
    )
    tasks = parser.add_subparsers(dest="eval_task", required=True)
    for task, what in (("seg", "tissue segmentation: box and mask mAP"),
                       ("kpt", "instrument keypoints: box and OKS mAP")):
        p = tasks.add_parser(task, help=what)
        p.add_argument("--coco", type=Path, required=True, help="COCO annotations (.json)")
        p.add_argument("--images", type=Path, required=True, help="folder of the images")
        p.add_argument("--backend", default="oracle" if task == "kpt" else "builtin",
                       help="backend type (oracle, builtin); oracle is a pipeline check")
        p.add_argument("--out", type=Path, default=None, help="write the scores as JSON")
        if task == "seg":
            p.add_argument("--instances", choices=("class", "component"), default="class",
                           help="how masks become instances (as the annotations were cut)")
            p.add_argument("--min-area", type=int, default=16,
                           help="smallest predicted component, px (--instances component)")
        p.set_defaults(func=_eval, task=task)
    return parser  # type: ignore[no-any-return]


def register_calibrate_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``calibrate`` to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "calibrate", help="stereo calibration from chessboard image pairs"
    )
    parser.add_argument("--left", type=Path, required=True, help="folder of left images")
    parser.add_argument("--right", type=Path, required=True,
                        help="folder of right images (same file names)")
    parser.add_argument("--board", required=True, help="inner corners COLSxROWS, e.g. 9x6")
    parser.add_argument("--square", type=float, required=True, help="square side, mm")
    parser.add_argument("--out", type=Path, default=Path("config/camera.yaml"))
    parser.add_argument("--free-k3", action="store_true",
                        help="estimate k3 too (fixed at 0 by default)")
    parser.set_defaults(func=_calibrate)
    return parser  # type: ignore[no-any-return]


def register_cli(subparsers: Any) -> None:
    """Add ``eval`` and ``calibrate`` (the ``surgex.commands`` entry point)."""
    register_eval_cli(subparsers)
    register_calibrate_cli(subparsers)
