"""``energize``: hold an energy request for as long as the skill runs.

The skill never switches the electrosurgical unit. Each tick it asks the EnergyController,
which grants only while every interlock holds (DESIGN §8.7) and no on-time limit is reached
(§8.8). It composes in a ``parallel`` with the motion that cuts::

    parallel:
      policy: one                  # the motion finishing ends the cut
      children:
        - skill: follow_boundary …
        - skill: energize
          params: {mode: cut, max_on: 0.8 s}

Semantics: a refusal while energy was never granted in this activation fails the skill with
the controller's reason (the interlock names and values) — except the minimum off gap, which
only means that the previous activation (another round's, or a retried attempt's) ended less
than ``min_off_gap`` ago: the skill waits the gap out and asks again. Once energy has flowed, a
refusal caused by the continuous on-time cap ends the pulse; the skill then keeps RUNNING and
asks again after the controller's off gap, so a long cut is a train of capped pulses. Any other
refusal (an interlock opening, the pedal, a round cap) fails the skill: the tree decides what
next. ``max_on`` caps this activation's own pulse below the controller's cap.

The skill's failure reason and its ``pulses`` / ``on_time`` attributes say what it delivered.
"""

from __future__ import annotations

from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.devices.interfaces import EnergyMode
from executive.energy import CLOCK_EPSILON, Verdict
from executive.skill import Skill
from executive.tree.units import Duration

_RETRYABLE = frozenset({Verdict.CONTINUOUS_CAP, Verdict.OFF_GAP})


class EnergizeParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: EnergyMode = EnergyMode.CUT
    max_on: Duration = Field(default=1.0, gt=0, le=5.0,
                             description="longest pulse of this activation")


class Energize(Skill[EnergizeParams]):
    """Request energy every tick while running; never switches the unit itself."""

    Params = EnergizeParams
    requests_energy = True
    irreversible = True  # delivered energy cannot be taken back

    def on_start(self) -> None:
        self._pulse_started: float | None = None
        self._resume_at = 0.0
        self._ever_granted = False
        #: Pulses started and seconds of granted energy in this activation (tick resolution).
        self.pulses = 0
        self.on_time = 0.0
        self._last_grant: float | None = None

    def on_tick(self) -> Status:
        now = self.now()
        if self._last_grant is not None:
            self.on_time += now - self._last_grant
            self._last_grant = None
        # With the controller's tick-clock tolerance: 0.8 s of 0.1 s ticks sums a hair under
        # 0.8, and an exact test let the pulse run one tick long (0.9 s).
        if self._pulse_started is not None and (
            now - self._pulse_started >= self.params.max_on - CLOCK_EPSILON
        ):
            self.runtime.energy.withdraw(self.node_id, "max_on reached")
            self._pulse_started = None
            self._resume_at = now + self.runtime.energy.limits.min_off_gap
        if now < self._resume_at:
            return Status.RUNNING
        grant = self.request_energy(self.params.mode)
        if grant.granted:
            self._ever_granted = True
            self._last_grant = now
            if self._pulse_started is None:
                self._pulse_started = now
                self.pulses += 1
            return Status.RUNNING
        self._pulse_started = None
        if grant.verdict is Verdict.OFF_GAP or (
            self._ever_granted and grant.verdict in _RETRYABLE
        ):
            self._resume_at = now + self.runtime.energy.limits.min_off_gap
            return Status.RUNNING
        return self.fail(f"energy refused ({grant.verdict.value}) after {self.pulses} pulses, "
                         f"{self.on_time:.2f} s on: {grant.detail}")
