"""``surgex run … --commands``: a run scripted through stdin, as an operator's terminal would."""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import pytest

from executive.cli import EXIT_INVALID, EXIT_RUN_FAILED, main
from executive.recorder import read_events

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "trees" / "demo.yaml"
DEMO_CONFIG = ROOT / "config" / "demo.yaml"


class Lines:
    """A child's stdout, line by line, read in a thread so that waits can time out."""

    def __init__(self, stream: object) -> None:
        self._queue: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._pump, args=(stream,), daemon=True).start()

    def _pump(self, stream: object) -> None:
        for line in stream:  # type: ignore[attr-defined]
            self._queue.put(line)
        self._queue.put(None)

    def wait_for(self, predicate: Callable[[str], bool], timeout: float = 60.0) -> str:
        while True:
            line = self._queue.get(timeout=timeout)
            if line is None:
                raise AssertionError("the run's output ended first:\n" + "".join(self.seen))
            self.seen.append(line)
            if predicate(line):
                return line


def state_line(new: str) -> Callable[[str], bool]:
    return lambda line: "run.state" in line and f"new={new}" in line


def test_a_run_scripted_through_stdin_pauses_resumes_and_aborts(tmp_path: Path) -> None:
    out = tmp_path / "run"
    child = subprocess.Popen(
        [sys.executable, "-m", "executive", "run", str(DEMO), "--config", str(DEMO_CONFIG),
         "--commands", "-", "--realtime", "--max-duration", "600", "--out", str(out)],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert child.stdin is not None
    assert child.stdout is not None
    try:
        lines = Lines(child.stdout)
        lines.wait_for(state_line("running"))
        child.stdin.write("pause\n")
        child.stdin.flush()
        lines.wait_for(state_line("paused"))
        child.stdin.write("nonsense\nresume\n")
        child.stdin.flush()
        lines.wait_for(state_line("running"))
        child.stdin.write("abort\n")
        child.stdin.close()
        code = child.wait(timeout=60)
        stderr = child.stderr.read() if child.stderr is not None else ""
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert code == EXIT_RUN_FAILED, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outcome"] == "aborted", summary
    assert summary["reason"] == "operator abort"
    assert "surgex: pause: accepted, run is paused" in stderr
    assert "unknown command 'nonsense'" in stderr
    events = read_events(out).events
    console = [(e["command"], e["accepted"]) for e in events
               if e["event"] == "operator.command" and e["source"] == "console"]
    assert console == [("pause", True), ("resume", True), ("abort", True)]
    abort = next(e for e in events if e["event"] == "run.state" and e["new"] == "aborted")
    assert abort["source"] == "console"
    (rejected,) = [e for e in events if e["event"] == "operator.input_rejected"]
    assert rejected["line"] == "nonsense"
    assert rejected["source"] == "console"
    assert events[-1]["event"] == "run.end"
    assert events[-1]["outcome"] == "aborted"


def test_a_piped_script_acts_on_the_running_tree(tmp_path: Path) -> None:
    """``printf 'pause\\nresume\\nabort\\n' | surgex run … --commands -``: the reader starts
    with the run, so no line is refused for arriving while the run is still idle."""
    out = tmp_path / "run"
    done = subprocess.run(
        [sys.executable, "-m", "executive", "run", str(DEMO), "--config", str(DEMO_CONFIG),
         "--commands", "-", "--out", str(out)],
        cwd=ROOT, input="pause\nresume\nabort\n", capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == EXIT_RUN_FAILED, done.stderr
    events = read_events(out).events
    console = [(e["command"], e["accepted"]) for e in events
               if e["event"] == "operator.command" and e["source"] == "console"]
    assert console == [("pause", True), ("resume", True), ("abort", True)]


def test_commands_from_a_fifo_are_logged_with_the_pedal_source(tmp_path: Path) -> None:
    fifo = tmp_path / "pedal.fifo"
    os.mkfifo(fifo)
    out = tmp_path / "run"
    child = subprocess.Popen(
        [sys.executable, "-m", "executive", "run", str(DEMO), "--config", str(DEMO_CONFIG),
         "--commands", str(fifo), "--commands-source", "pedal", "--realtime",
         "--max-duration", "600", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        lines = Lines(child.stdout)
        lines.wait_for(state_line("running"))
        with open(fifo, "w") as pedal:  # opens once the reader has (it starts with the run)
            pedal.write("abort\n")
        code = child.wait(timeout=60)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    assert code == EXIT_RUN_FAILED
    abort = next(e for e in read_events(out).events
                 if e["event"] == "run.state" and e["new"] == "aborted")
    assert abort["source"] == "pedal"


def test_console_and_commands_on_stdin_cannot_share_it(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["run", str(DEMO), "--config", str(DEMO_CONFIG), "--console", "--commands", "-"])
    assert code == EXIT_INVALID
    assert "give --commands a FIFO" in capsys.readouterr().err


def test_a_missing_commands_path_is_invalid_input_before_any_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    code = main(["run", str(DEMO), "--config", str(DEMO_CONFIG), "--commands",
                 str(tmp_path / "missing.fifo"), "--out", str(out)])
    assert code == EXIT_INVALID
    assert "mkfifo" in capsys.readouterr().err
    assert not out.exists()  # refused before the run (and its audit log) was created
