"""Trees and helpers shared by the operator-input and console tests (fake devices, manual clock)."""

from __future__ import annotations

import queue
import threading

import pytest

from executive.events import MemorySink
from executive.operator_input import CommandDispatcher
from executive.supervisor import Autonomy
from executive.testing import Rig

#: Energy flowing while the hook moves (an energy guard over a parallel), then a retract.
CUT_TREE = """
name: cut
version: 1
root:
  sequence:
    name: cut
    children:
      - guard:
          name: energy_zone
          energy: true
          conditions:
            - condition: arm_ready
              params: {arm: psm1}
          child:
            parallel:
              name: cut_line
              policy: one
              children:
                - timeout:
                    duration: 20 s
                    child:
                      skill: move_to
                      name: hook_along_line
                      params: {arm: psm1, target: [10 mm, 5 mm, 95 mm], speed: 1 mm/s}
                - skill: energize
                  params: {mode: cut, max_on: 5 s}
      - timeout:
          duration: 10 s
          child:
            skill: move_to
            name: retract_hook
            params: {arm: psm1, target: [20 mm, -10 mm, 90 mm], speed: 10 mm/s}
"""

#: A supervised checkpoint, then a short move.
CHECKPOINT_TREE = """
name: checkpoint
version: 1
root:
  sequence:
    name: checkpoint
    children:
      - skill: confirm
        name: go_ahead
        params: {message: "Proceed to the line?"}
      - timeout:
          duration: 5 s
          child:
            skill: move_to
            name: to_line
            params: {arm: psm1, target: [11 mm, 0 mm, 95 mm], speed: 10 mm/s}
"""


class Replies:
    """Collects a dispatcher's answers; ``next()`` waits for the next one (no sleeping)."""

    def __init__(self) -> None:
        self._queue: queue.Queue[tuple[str, str]] = queue.Queue()
        self.all: list[str] = []

    def __call__(self, message: str) -> None:
        self.all.append(message)
        self._queue.put((message, threading.current_thread().name))

    def next(self, timeout: float = 10.0) -> str:
        return self._queue.get(timeout=timeout)[0]

    def next_with_thread(self, timeout: float = 10.0) -> tuple[str, str]:
        return self._queue.get(timeout=timeout)


def energised_rig() -> Rig:
    """The cut tree running with energy on and the hook moving."""
    rig = Rig.from_yaml(CUT_TREE, autonomy=Autonomy.FULL).start()
    rig.tick_until(lambda r: r.energy_unit.is_on, max_ticks=20)
    rig.tick(3)
    assert rig.energy_unit.is_on
    return rig


def commands(events: MemorySink) -> list[tuple[str, str, bool]]:
    return [(e["command"], e["source"], e["accepted"]) for e in events.named("operator.command")]


@pytest.fixture
def replies() -> Replies:
    return Replies()


@pytest.fixture
def rig_and_dispatcher(replies: Replies) -> tuple[Rig, CommandDispatcher]:
    rig = energised_rig()
    return rig, CommandDispatcher(rig.supervisor, events=rig.events, reply=replies)
