"""Shared pieces of the fault-campaign tests: one clean audit log of a full run, to doctor."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from executive.recorder import read_events
from executive.session import Session
from sim import fault_campaign as fc


def clean_run(out: Path) -> Session:
    """The full dissection tree on the campaign's fake backend, no faults, to separation."""
    backend = fc.fake_backend()
    session = Session.create(fc.TREE, fc._config(fc.CampaignSettings()), out=out,
                             backend=backend, monitors=[("arm_health", fc.arm_health)])
    session.run()
    return session


@pytest.fixture(scope="session")
def clean_log() -> Iterator[list[dict[str, Any]]]:
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "run"
        clean_run(out)
        yield read_events(out).events


def energy_guards(events: list[dict[str, Any]]) -> list[str]:
    """The energy guard's node id, from the first grant's requester (…/energy_interlocks/…)."""
    requester = next(e["requester"] for e in events if e["event"] == "energy.on")
    head, _, _ = requester.partition("/energy_interlocks/")
    return [head + "/energy_interlocks"]
