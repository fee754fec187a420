"""The operator's dead-man switch: DESIGN §8.7's "deadman held when required".

A surgeon who supervises an energised step keeps a switch held (a foot pedal, a key, the dVRK
console's head sensor); letting go must stop the energy whatever the tree does. The switch is
an energy interlock, so it goes through the same path as every other one: the
:class:`~executive.energy.EnergyController` refuses a request while it does not hold and
switches off at its next :meth:`~executive.energy.EnergyController.check` (before every tick)
once it stops holding. It does not stop motion: the hook without energy is what the dissection
round's other guards already handle, and a surgeon who wants the arms stopped pauses.

*Held* means pressed and refreshed within ``timeout``. The inputs that say "still pressed" do
so by repeating: a terminal sends a held key as auto-repeat (about 30 Hz after a first delay of
250-660 ms), a pedal bridge writes a line per reading. A refresh that stops coming (the bridge
died, the FIFO's writer hung, the terminal lost focus) is a release ``timeout`` later; an
explicit release is a release at once. The default timeout is 1 s, above X11's 660 ms
auto-repeat delay so that a held key does not flicker, and its worst case (a dead input path
seen one timeout plus one tick late) is the length of one activation's cap (§8.8, 1 s).

Ages are on the run's clock, as every other safety age (kinematics, Scenes, on-time caps), so
the audit log reads in one time base and twin runs stay deterministic; on hardware the run
clock is the wall clock. An operator holding the deadman over a twin run uses ``--realtime``.

``required`` (the run config's ``safety.deadman``; default false, the twin's unattended runs)
installs the interlock; without it the switch is still shown and logged but gates nothing.

Thread safety: presses arrive from the console's UI thread and the readers' threads while the
tick thread reads the state; one lock guards the three fields.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from executive.energy import CLOCK_EPSILON, EnergyRequest, InterlockResult
from executive.events import EventSink, NullSink
from executive.tree.units import Duration

#: Name of the energy interlock the deadman installs (audit lines and refusals name it).
DEADMAN_INTERLOCK = "deadman_held"
#: Default refresh timeout, s (module docstring: why 1 s).
DEFAULT_DEADMAN_TIMEOUT = 1.0


class DeadmanSettings(BaseModel):
    """The run config's ``safety.deadman``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    required: bool = Field(
        default=False,
        description="energy only while the operator holds the deadman (DESIGN §8.7)")
    timeout: Duration = Field(
        default=DEFAULT_DEADMAN_TIMEOUT, gt=0, le=2.0,
        description="a press not refreshed for this long counts as released (at most 2 s)")


@dataclass(frozen=True)
class DeadmanState:
    """What the switch says at one instant."""

    held: bool
    pressed: bool  # pressed and not explicitly released (it may still have timed out)
    age_s: float  # since the last press or refresh; inf before the first
    source: str  # who pressed or released last ("" before the first)


class Deadman:
    """The switch's state, fed by operator inputs, read by the energy interlock.

    Args:
        now: the run's clock.
        timeout: seconds a press holds without a refresh.
        events: the audit log: each press edge and each release (refreshes are not logged,
            they come many times a second).
    """

    def __init__(self, now: Callable[[], float], timeout: float = DEFAULT_DEADMAN_TIMEOUT,
                 events: EventSink | None = None) -> None:
        if not timeout > 0:
            raise ValueError(f"deadman timeout must be positive, got {timeout}")
        self._now = now
        self.timeout = float(timeout)
        self._events: EventSink = events or NullSink()
        self._lock = threading.Lock()
        self._pressed = False
        self._last = -math.inf
        self._source = ""

    def press(self, source: str) -> None:
        """Pressed, or still pressed (a refresh)."""
        with self._lock:
            t = self._now()
            edge = not self._holds(self._pressed, t - self._last)
            self._pressed, self._last, self._source = True, t, source
        if edge:
            self._events.event("deadman.press", source=source)

    def release(self, source: str) -> None:
        """Let go: not held from now on, until the next press."""
        with self._lock:
            was = self._pressed
            self._pressed, self._source = False, source
        self._events.event("deadman.release", source=source, was_pressed=was)

    def state(self) -> DeadmanState:
        with self._lock:
            age = self._now() - self._last
            pressed, source = self._pressed, self._source
        return DeadmanState(self._holds(pressed, age), pressed, age, source)

    def _holds(self, pressed: bool, age: float) -> bool:
        # CLOCK_EPSILON: a tick clock's float sums put 0.4 s after a press at 0.4000000000000001
        return pressed and age <= self.timeout + CLOCK_EPSILON

    def interlock(self, request: EnergyRequest) -> InterlockResult:
        """The energy interlock (:data:`DEADMAN_INTERLOCK`): holds while the switch is held."""
        s = self.state()
        values: dict[str, object] = {"pressed": s.pressed, "timeout_s": self.timeout}
        if math.isfinite(s.age_s):
            values["age_s"] = round(s.age_s, 4)
        if not s.pressed:
            values["why"] = "released" if s.source else "never pressed"
        elif not s.held:
            values["why"] = f"not refreshed for {s.age_s:.3f} s > {self.timeout:.3f} s"
        return InterlockResult(s.held, values)
