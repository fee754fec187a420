"""``surgex eval`` and ``surgex calibrate`` through register_cli and argparse."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import pytest

from perception.calibration import load_calibration
from perception.cli import register_cli
from tests.perception_tools import synthetic_boards as boards
from tests.perception_tools import synthetic_dataset as synthetic


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="surgex")
    register_cli(parser.add_subparsers(dest="command", required=True))
    return parser


def _run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    code: int = args.func(args)
    return code


def test_eval_commands_write_scores(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    seg, kpt, images = synthetic.write(tmp_path / "data", frames=2)
    out = tmp_path / "seg.json"
    assert _run(["eval", "seg", "--coco", str(seg), "--images", str(images),
                 "--backend", "oracle", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["segm"]["mAP50-95"] == 1.0
    assert _run(["eval", "kpt", "--coco", str(kpt), "--images", str(images)]) == 0
    printed = capsys.readouterr().out
    assert "keypoints pch" in printed
    assert "segm      liver_bed" in printed
    assert _run(["eval", "kpt", "--coco", str(kpt), "--images", str(images),
                 "--backend", "nonesuch"]) == 2
    assert "unknown keypoint backend 'nonesuch'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parser().parse_args(["eval", "seg", "--images", "x"])  # --coco is required


def test_calibrate_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for side in ("left", "right"):
        (tmp_path / side).mkdir()
    for i, (left, right) in enumerate(boards.stereo_pairs(boards.truth(), count=5)):
        cv2.imwrite(str(tmp_path / "left" / f"{i}.png"), left)
        cv2.imwrite(str(tmp_path / "right" / f"{i}.png"), right)
    out = tmp_path / "camera.yaml"
    argv = ["calibrate", "--left", str(tmp_path / "left"), "--right", str(tmp_path / "right"),
            "--board", "9x6", "--square", "4", "--out", str(out)]
    assert _run(argv) == 0
    printed = capsys.readouterr().out
    assert "reprojection RMS" in printed
    assert "baseline: 5.0" in printed
    assert load_calibration(out).baseline == pytest.approx(0.005, abs=0.2e-3)
    assert _run([*argv[:-4], "--board", "9", "--square", "4"]) == 2
    assert _run([*argv[:-4], "--board", "7x7", "--square", "4", "--out", str(out)]) == 1
    assert "found in both images of 0" in capsys.readouterr().err
