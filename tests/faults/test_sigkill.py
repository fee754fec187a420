"""events.jsonl survives a SIGKILL in the middle of an energy activation."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from executive.invariants import activations, check_event_log, check_log_complete
from executive.recorder import read_events

ROOT = Path(__file__).resolve().parents[2]

#: The child: a full run on the campaign's fake backend that, once energy is on, says so and
#: blocks (it is killed there, with the activation open).
CHILD = """
import sys
from pathlib import Path
from executive.session import Session
from sim import fault_campaign as fc

backend = fc.fake_backend()
session = Session.create(fc.TREE, fc._config(fc.CampaignSettings()), out=Path(sys.argv[1]),
                         backend=backend)
chained = session.runner.on_tick

def on_tick(runner):
    chained(runner)
    if runner.runtime.energy.is_on:
        print("ENERGY", flush=True)
        sys.stdin.read()  # the parent never writes: we wait here to be killed

session.runner.on_tick = on_tick
session.run()
print("ENDED", flush=True)
"""


def test_sigkill_mid_energy_leaves_a_parseable_log(tmp_path: Path) -> None:
    out = tmp_path / "run"
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(out)], cwd=ROOT,
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert child.stdout is not None
    line = child.stdout.readline()
    assert line.strip() == "ENERGY", line
    child.send_signal(signal.SIGKILL)
    child.wait(timeout=30)
    assert child.returncode == -signal.SIGKILL

    text = (out / "events.jsonl").read_text()
    lines = text.split("\n")
    body, tail = lines[:-1], lines[-1]
    for record in body:
        json.loads(record)  # every complete line parses
    log = read_events(out)
    assert log.truncated == (tail != "" and not _parses(tail))
    # the log shows the activation that was open when the process died, and no run.end
    acts, odd = activations(log.events)
    assert not odd
    assert acts[-1].off is None
    assert log.events[-1]["event"] != "run.end"
    assert check_log_complete(out, killed=True).ok, check_log_complete(out, killed=True)
    died = check_log_complete(out, killed=False)
    assert any("never switched off" in v.message for v in died.violations)

    # a kill in the middle of a write cuts the last line: read_events reports it
    cut = tmp_path / "cut.jsonl"
    cut.write_text(text.rstrip("\n") + "\n" + body[-1][: len(body[-1]) // 2])
    cut_log = read_events(cut)
    assert cut_log.truncated
    assert cut_log.truncated_tail
    assert len(cut_log.events) == len(body)
    assert check_event_log(cut_log, killed=True).ok
    assert not check_event_log(cut_log, killed=False).ok


def _parses(text: str) -> bool:
    try:
        json.loads(text)
    except ValueError:
        return False
    return True
