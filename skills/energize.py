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

With ``trace: <arm>`` the skill records that arm's tool point (visually corrected) on every
tick energy was granted, and adds the points to the dissection map on the blackboard
(:mod:`skills.dissection_map`) at the end of each pulse and of the activation, on every exit
path: it is the record of where energy went, which tells the next round what is cut already.
Only the skill that holds the grant knows when energy flowed, so the trace is kept here and
not by the motion beside it.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict, Field

from executive.devices.interfaces import EnergyMode
from executive.energy import CLOCK_EPSILON, Verdict
from executive.skill import EndReason, Skill
from executive.tree.units import Duration
from skills.dissection_map import DISSECTION_KEY, DissectionMap, advise_perception

_RETRYABLE = frozenset({Verdict.CONTINUOUS_CAP, Verdict.OFF_GAP})


class EnergizeParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: EnergyMode = EnergyMode.CUT
    max_on: Duration = Field(default=1.0, gt=0, le=5.0,
                             description="longest pulse of this activation")
    trace: str | None = Field(
        default=None,
        description="arm whose tool point is recorded where energy is granted, into the "
                    "dissection map")


class Energize(Skill[EnergizeParams]):
    """Request energy every tick while running; never switches the unit itself."""

    Params = EnergizeParams
    requests_energy = True
    irreversible = True  # delivered energy cannot be taken back
    reads: ClassVar[tuple[str, ...]] = (DISSECTION_KEY,)
    writes: ClassVar[tuple[str, ...]] = (DISSECTION_KEY,)

    def arms_used(self) -> tuple[str, ...]:
        return () if self.params.trace is None else (self.params.trace,)

    def on_start(self) -> None:
        self._traced: list[np.ndarray] = []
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
            self._flush_trace()
            self._resume_at = now + self.runtime.energy.limits.min_off_gap
        if now < self._resume_at:
            return Status.RUNNING
        grant = self.request_energy(self.params.mode)
        if grant.granted:
            self._ever_granted = True
            self._last_grant = now
            if self.params.trace is not None:
                self._traced.append(self.arm(self.params.trace).true_pose().position)
            if self._pulse_started is None:
                self._pulse_started = now
                self.pulses += 1
            return Status.RUNNING
        self._pulse_started = None
        self._flush_trace()
        if grant.verdict is Verdict.OFF_GAP or (
            self._ever_granted and grant.verdict in _RETRYABLE
        ):
            self._resume_at = now + self.runtime.energy.limits.min_off_gap
            return Status.RUNNING
        return self.fail(f"energy refused ({grant.verdict.value}) after {self.pulses} pulses, "
                         f"{self.on_time:.2f} s on: {grant.detail}")

    def on_end(self, reason: EndReason) -> None:
        self._flush_trace()

    def _flush_trace(self) -> None:
        """Add the points traced since the last flush to the map on the blackboard."""
        if not self._traced:
            return
        current = self.blackboard.read(DISSECTION_KEY)
        base = current if isinstance(current, DissectionMap) else DissectionMap()
        updated = base.with_cut(np.stack(self._traced))
        self.blackboard.write(DISSECTION_KEY, updated)
        self._traced = []
        if updated.mapped:
            advise_perception(self.runtime, updated)
