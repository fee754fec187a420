"""The ``surgex`` command line, as a user meets it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from executive.cli import EXIT_INVALID, EXIT_OK, EXIT_RUN_FAILED, main
from executive.geometry import Pose
from executive.recorder import read_events
from executive.testing.backend import FakeBackend

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "trees" / "demo.yaml"
DEMO_CONFIG = ROOT / "config" / "demo.yaml"


def test_validate_accepts_the_shipped_trees(capsys: pytest.CaptureFixture[str]) -> None:
    trees = sorted(str(p) for p in (ROOT / "trees").glob("*.yaml"))
    assert trees, "trees/ must hold at least one tree"
    assert main(["validate", *trees]) == EXIT_OK
    assert capsys.readouterr().out.count(": ok") == len(trees)


def test_validate_prints_positioned_errors_and_exits_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: bad\nversion: 1\nroot:\n  parallel:\n    policy: al\n"
                   "    children:\n      - skill: wiat\n")
    assert main(["validate", str(bad)]) == EXIT_INVALID
    err = capsys.readouterr().err
    assert f"{bad}:5:13: error:" in err
    assert "did you mean 'all'" in err
    assert f"{bad}:7:16: error:" in err
    assert "did you mean 'wait'" in err
    assert "Traceback" not in err


def test_schema_lists_every_registered_skill(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["schema"]) == EXIT_OK
    text = capsys.readouterr().out
    schema = json.loads(text)
    assert schema["$schema"].startswith("https://json-schema.org/")
    for name in ("move_to", "energize", "wait", "hold", "confirm"):
        assert f'"{name}"' in text


def test_skills_lists_parameters_with_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["skills"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "energize [irreversible, requests_energy]" in out
    assert "max_on: default 1.0" in out


def test_show_renders_the_tree(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["show", str(DEMO)]) == EXIT_OK
    assert "guard energy_zone" in capsys.readouterr().out
    assert main(["show", "--dot", str(DEMO)]) == EXIT_OK
    assert capsys.readouterr().out.lstrip().startswith("digraph")


def test_run_the_demo_end_to_end_on_the_fake_backend(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code = main(["run", str(DEMO), "--config", str(DEMO_CONFIG), "--autonomy", "supervised",
                 "--auto-confirm", "--out", str(out)])
    assert code == EXIT_OK, capsys.readouterr()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "succeeded"
    assert summary["energy_on_s"] > 0
    assert summary["operator_interventions"] == 0  # auto-confirmations are not interventions
    log = read_events(out / "events.jsonl")
    assert not log.truncated
    names = [e["event"] for e in log.events]
    assert names[0] == "energy.init" or "run.start" in names[:3]
    assert names[-1] == "run.end"
    start = next(e for e in log.events if e["event"] == "run.start")
    assert len(start["tree_sha256"]) == 64
    assert len(start["config_sha256"]) == 64
    confirmations = [e for e in log.events if e["event"] == "operator.command"
                     and e["command"] == "confirm"]
    assert confirmations
    assert {e["source"] for e in confirmations} == {"auto"}


class _Truth:
    """A backend's ground truth with two of four attachments still holding."""

    attached_fraction = 0.5
    collateral_area_mm2 = 0.0
    attached = np.array([True, False, True, False])

    def instrument_pose(self, tool: str) -> Pose:
        return Pose.identity()


def test_a_run_the_ground_truth_calls_a_false_separation_exits_1(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The tree succeeds, but where a backend knows the truth (the twin) a separation with
    attachments holding must not pass for one."""
    monkeypatch.setattr(FakeBackend, "extras",
                        lambda self: {"backend": "fake", "ground_truth": _Truth()})
    out = tmp_path / "run"
    code = main(["run", str(DEMO), "--config", str(DEMO_CONFIG), "--autonomy", "full",
                 "--out", str(out)])
    assert code == EXIT_RUN_FAILED
    assert "false separation" in capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "succeeded"  # the tree's verdict, as it was
    assert summary["metrics"]["attachments_holding"] == 2
    assert summary["metrics"]["separation_fraction"] == 0.5


def test_run_refuses_to_overwrite_an_audit_log_unless_asked(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["run", str(DEMO), "--config", str(DEMO_CONFIG), "--autonomy", "full",
            "--out", str(out)]
    assert main(args) == EXIT_OK
    assert main(args) == EXIT_INVALID
    assert main([*args, "--overwrite"]) == EXIT_OK


def test_a_run_that_does_not_succeed_exits_1(tmp_path: Path) -> None:
    tree = tmp_path / "short.yaml"
    tree.write_text(DEMO.read_text().replace("duration: 10 s", "duration: 0.2 s"))
    code = main(["run", str(tree), "--config", str(DEMO_CONFIG), "--autonomy", "full",
                 "--out", str(tmp_path / "run")])
    assert code == EXIT_RUN_FAILED
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["outcome"] == "failed"
    assert "timeout" in summary["reason"]


def test_a_bad_run_config_is_a_positioned_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "run.yaml"
    config.write_text("backend:\n  type: fake\nrate_hz: 10 Hz\nenergy:\n  max_continous: 2 s\n")
    assert main(["run", str(DEMO), "--config", str(config)]) == EXIT_INVALID
    err = capsys.readouterr().err
    assert f"{config}:5:3: error: unknown key 'max_continous'; did you mean 'max_continuous'" in err
