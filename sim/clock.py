"""``SimClock``: the executive's :class:`~executive.clock.Clock` over the twin's physics.

``now()`` is simulated time; ``sleep_until(t)`` steps the world until ``t``. So the executive's
tick loop, which sleeps until its next tick, is what drives the world: runs are deterministic
and as fast as the physics allows.
"""

from __future__ import annotations

from sim.world import SimWorld


class SimClock:
    def __init__(self, world: SimWorld) -> None:
        self._world = world

    def now(self) -> float:
        return self._world.time

    def sleep_until(self, t: float) -> None:
        self._world.step_until(t)
