"""Time is injected (STYLE §11): the runner, guards and limits read a :class:`Clock`.

Two implementations live here: :class:`WallClock` for real hardware and :class:`ManualClock`,
which only moves when told to. The digital twin brings its own clock whose ``sleep_until``
steps the physics, so a run in the twin is deterministic and faster than real time.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Monotonic time source, seconds."""

    def now(self) -> float:
        """Current time, seconds, monotonic."""
        ...

    def sleep_until(self, t: float) -> None:
        """Return once ``now() >= t`` (immediately if already past)."""
        ...


class WallClock:
    """``time.monotonic`` with a real sleep; for hardware and ``--realtime`` runs."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t: float) -> None:
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class ManualClock:
    """A clock that moves only when advanced; ``sleep_until`` jumps straight to the deadline.

    Thread-safe, so an operator thread in a test can read it while the tick loop advances it.
    """

    def __init__(self, start: float = 0.0) -> None:
        self._now = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._now

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"cannot move a clock backwards (dt={dt})")
        with self._lock:
            self._now += dt
            return self._now

    def sleep_until(self, t: float) -> None:
        with self._lock:
            if t > self._now:
                self._now = float(t)
