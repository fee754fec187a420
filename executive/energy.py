"""The energy interlock: the only path from the executive to electrosurgical energy.

DESIGN §3 and §8.7–8.10. A skill never switches the :class:`EnergyUnit`; it *asks* the
:class:`EnergyController` on every tick it wants energy, and the controller grants only while

* every named interlock holds (the executive adds: supervisor running, not paused, no fault;
  requester under an active energy guard; tip near the boundary; hook far enough from the
  forceps; data fresh; deadman held) — this module only provides the mechanism;
* the built-in *single energy source* check holds: while the surgeon's own pedal is pressed, an
  autonomous request is refused and an alarm is logged (§8.10); a unit reporting a fault is
  refused too;
* no on-time limit is reached: continuous cap per activation, minimum off gap between
  activations, cumulative cap per round and in total (§8.8);
* nothing has latched an inhibit (:meth:`EnergyController.force_off`).

The energy goes off the moment any of these stops holding:

* :meth:`EnergyController.request` refuses and switches off when the holder's own request fails;
* :meth:`EnergyController.check` (the safety monitor, before every tick) re-evaluates the
  interlocks and limits for the current holder, and raises :class:`EnergyUnitFault` for a unit
  error that a force-off (abort, pause, fault, from any thread) had to absorb;
* :meth:`EnergyController.end_tick` (the runner, after every tick) switches off when the holder
  did not renew its request during the tick — a skill that stopped asking, crashed or was
  preempted loses the energy by the end of that tick.

Cap enforcement reads the injected clock in all three calls, so it does not depend on a skill
behaving; its resolution is still one tick (energy can exceed a cap by at most the time
between two calls). :meth:`EnergyController.off_deadline` tells a runner when the next cap falls
due, so it can schedule a call then. The real hardware does not rely on any of this: the ESU
controller firmware enforces its own continuous cap and turns energy off by itself when
keep-alives stop (§8.9), whatever the host does.

Thread safety: the operator's abort arrives on another thread while a tick runs.
:meth:`EnergyController.force_off` first calls ``unit.off()`` *without* waiting for anything,
then takes the controller's lock to latch the inhibit and switch off again, so an ``on`` that a
tick was executing at that instant is undone as soon as it returns. The lock is held only for
bookkeeping, the unit call and one log line; interlock predicates (user code that may be slow
or may itself call into the controller) run outside it. ``EnergyUnit.off`` must therefore be
callable from any thread, concurrently with the other unit calls.

Every on/off edge is logged with its reason, requester and mode, and ``unit.off()`` always runs
before the log line that describes it, so a failing recorder never leaves energy on.
"""

from __future__ import annotations

import enum
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType, TracebackType
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.clock import Clock
from executive.devices.interfaces import EnergyMode, EnergyUnit
from executive.errors import EnergyRefused
from executive.events import EventSink
from executive.recorder import RecorderClosedError
from executive.tree.units import Duration

#: Name of the built-in interlock for DESIGN §8.10 (reserved; users cannot add it).
SINGLE_ENERGY_SOURCE = "single_energy_source"
#: Name of the built-in interlock that refuses while the unit reports a fault.
UNIT_HEALTHY = "unit_healthy"
_BUILT_IN = frozenset({SINGLE_ENERGY_SOURCE, UNIT_HEALTHY})


#: Seconds: clock readings that differ by less are the same instant (float sums of periods).
CLOCK_EPSILON = 1e-6


class EnergyUnitFault(RuntimeError):
    """The unit failed a call that :meth:`EnergyController.force_off` could not let raise (the
    energy had to go off first); :meth:`EnergyController.check` raises it on the next tick, and
    the runner makes it a fault of the run."""


class EnergyLimits(BaseModel):
    """On-time limits (DESIGN §8.8, §8.9). Durations accept units: ``"300 ms"``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_continuous: Duration = Field(1.0, gt=0, description="longest single activation")
    min_off_gap: Duration = Field(0.25, ge=0, description="shortest pause between activations")
    max_per_round: Duration = Field(15.0, gt=0, description="cumulative on-time per round")
    max_total: Duration = Field(120.0, gt=0, description="cumulative on-time per run")
    keepalive_period: Duration = Field(
        0.05,
        gt=0,
        description="host refresh period of the unit's watchdog; keep it well under the "
        "firmware's own timeout (200 ms on the Arduino ESU switch)",
    )

    @model_validator(mode="after")
    def _ordered(self) -> EnergyLimits:
        if not self.max_continuous <= self.max_per_round <= self.max_total:
            raise ValueError(
                "limits must satisfy max_continuous <= max_per_round <= max_total, got "
                f"{self.max_continuous} s, {self.max_per_round} s, {self.max_total} s"
            )
        return self


@dataclass(frozen=True)
class EnergyRequest:
    """What an interlock predicate is asked about: who wants which mode, at what time."""

    requester: str
    mode: EnergyMode
    t: float


@dataclass(frozen=True)
class InterlockResult:
    """An interlock's answer: ``ok`` and the values it decided on (logged on a trip)."""

    ok: bool
    values: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", MappingProxyType(dict(self.values)))


Interlock = Callable[[EnergyRequest], InterlockResult]


class Verdict(str, enum.Enum):
    """Why a request was granted or refused."""

    GRANTED = "granted"
    CLOSED = "closed"
    INHIBITED = "inhibited"
    BUSY = "busy"  # another requester holds the energy
    MODE_CHANGE = "mode_change"  # the holder asked for another mode: off, then a new activation
    PEDAL = "pedal_pressed"  # single energy source (§8.10)
    UNIT_FAULT = "unit_fault"
    INTERLOCK = "interlock"
    CONTINUOUS_CAP = "continuous_cap"
    OFF_GAP = "off_gap"
    ROUND_CAP = "round_cap"
    TOTAL_CAP = "total_cap"


class OffCause(str, enum.Enum):
    """Why an activation ended."""

    WITHDRAWN = "withdrawn"
    NOT_RENEWED = "not_renewed"
    INTERLOCK = "interlock"
    INTERLOCK_ERROR = "interlock_error"  # a predicate raised: off, then the exception goes on
    PEDAL = "pedal_pressed"
    UNIT_FAULT = "unit_fault"
    MODE_CHANGE = "mode_change"
    CONTINUOUS_CAP = "continuous_cap"
    ROUND_CAP = "round_cap"
    TOTAL_CAP = "total_cap"
    FORCED = "forced"
    UNIT_ERROR = "unit_error"


@dataclass(frozen=True)
class EnergyGrant:
    """The answer to one :meth:`EnergyController.request`. Truthy when granted.

    Attributes:
        failed: names of the interlocks (or the limit) that refused.
        values: per interlock name, the values it decided on.
        detail: a sentence for the skill's failure reason.
    """

    granted: bool
    verdict: Verdict
    requester: str
    mode: EnergyMode
    t: float
    failed: tuple[str, ...] = ()
    values: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    detail: str = ""

    def __bool__(self) -> bool:
        return self.granted

    def require(self) -> EnergyGrant:
        """Return self if granted; raise :class:`EnergyRefused` with the detail otherwise."""
        if not self.granted:
            raise EnergyRefused(f"energy refused for {self.requester}: {self.detail}")
        return self


@dataclass(frozen=True)
class EnergyInterval:
    """One activation: energy on from ``start`` to ``end`` (run clock, seconds)."""

    start: float
    end: float
    requester: str
    mode: EnergyMode
    cause: OffCause
    round_label: str

    @property
    def duration(self) -> float:
        return self.end - self.start


@dataclass(frozen=True)
class EnergyStats:
    """On-time statistics for metrics and for the fault-injection invariants."""

    total_on: float
    round_on: float
    round_label: str
    longest_continuous: float
    activations: int
    intervals: tuple[EnergyInterval, ...]  # closed activations, in order
    on_since: float | None  # start of the activation in progress, if any


@dataclass(frozen=True)
class _Activation:
    requester: str
    mode: EnergyMode
    since: float


@dataclass
class _Evaluation:
    failed: list[str]
    values: dict[str, Mapping[str, Any]]
    pedal_pressed: bool
    unit_fault: str | None


class EnergyController:
    """Grants, renews and withdraws energy; owns the unit's on/off switch.

    Args:
        unit: the electrosurgical unit; switched off here, at construction.
        clock: the run clock.
        limits: on-time limits.
        recorder: audit log for edges, refusals, alarms and inhibits.
        on_alarm: called (outside the controller's lock, so it may call :meth:`force_off`)
            with an alarm name and its values, e.g. ``("pedal_pressed", {...})``.

    Use it as a context manager: energy is forced off on exit, exception or not.
    """

    def __init__(
        self,
        unit: EnergyUnit,
        clock: Clock,
        limits: EnergyLimits,
        recorder: EventSink | None = None,
        *,
        on_alarm: Callable[[str, Mapping[str, Any]], None] | None = None,
    ) -> None:
        self._unit = unit
        self._clock = clock
        self._limits = limits
        self._recorder = recorder
        self._on_alarm = on_alarm
        self._lock = threading.Lock()
        self._interlocks: dict[str, Interlock] = {}
        # The activation in progress, None while off; one object so that "on" and "who holds
        # it in which mode since when" can never disagree.
        self._active: _Activation | None = None
        self._activation = 0
        self._renewed = False
        self._last_keepalive: float | None = None
        self._last_off: float | None = None
        # Accounting of closed activations.
        self._closed_total = 0.0
        self._closed_round = 0.0
        self._longest = 0.0
        self._intervals: list[EnergyInterval] = []
        self._round_label = ""
        self._round_start = clock.now()
        # Latches.
        self._inhibit: str | None = None
        #: A unit error that :meth:`force_off` absorbed (it must never raise before the energy
        #: is off), with the reason of that force-off; :meth:`check` raises it on the tick
        #: thread so that it reaches the supervisor as a fault.
        self._absorbed_error: tuple[str, Exception] | None = None
        self._closed = False
        self._last_refusal: dict[str, tuple[Verdict, tuple[str, ...]]] = {}
        # Off at start (§8.8), whatever state a previous process left the unit in.
        unit.off()
        self._log("energy.init", limits=limits, on=False)

    # ---------------------------------------------------------------- configuration

    @property
    def limits(self) -> EnergyLimits:
        return self._limits

    def add_interlock(self, name: str, check: Interlock) -> None:
        """Add a named predicate that must hold for every grant and while energy is on.

        Raises:
            ValueError: the name is taken (or is a built-in one).
        """
        with self._lock:
            if name in self._interlocks or name in _BUILT_IN:
                raise ValueError(f"interlock {name!r} already exists")
            self._interlocks[name] = check

    def remove_interlock(self, name: str) -> None:
        """Remove a user interlock (tests; a run adds its interlocks once).

        Raises:
            KeyError: no such interlock (built-in ones cannot be removed).
        """
        with self._lock:
            if name not in self._interlocks:
                raise KeyError(f"no interlock {name!r}; known: {sorted(self._interlocks)}")
            del self._interlocks[name]

    @property
    def interlock_names(self) -> tuple[str, ...]:
        with self._lock:
            return (SINGLE_ENERGY_SOURCE, UNIT_HEALTHY, *self._interlocks)

    # ---------------------------------------------------------------- state

    @property
    def is_on(self) -> bool:
        with self._lock:
            return self._active is not None

    @property
    def holder(self) -> str | None:
        with self._lock:
            return None if self._active is None else self._active.requester

    @property
    def mode(self) -> EnergyMode | None:
        with self._lock:
            return None if self._active is None else self._active.mode

    @property
    def inhibited(self) -> str | None:
        """The reason of the latched inhibit, or ``None``."""
        with self._lock:
            return self._inhibit

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def stats(self) -> EnergyStats:
        """A snapshot of the on-time statistics at the current clock time."""
        now = self._clock.now()
        with self._lock:
            active = self._active
            return EnergyStats(
                total_on=self._total_on(now),
                round_on=self._round_on(now),
                round_label=self._round_label,
                longest_continuous=max(self._longest, now - active.since if active else 0.0),
                activations=self._activation,
                intervals=tuple(self._intervals),
                on_since=None if active is None else active.since,
            )

    def off_deadline(self) -> float | None:
        """When the next cap falls due for the activation in progress (``None`` when off)."""
        now = self._clock.now()
        with self._lock:
            if self._active is None:
                return None
            return min(
                self._active.since + self._limits.max_continuous,
                now + self._limits.max_per_round - self._round_on(now),
                now + self._limits.max_total - self._total_on(now),
            )

    # ---------------------------------------------------------------- the tick protocol

    def request(self, requester: str, mode: EnergyMode) -> EnergyGrant:
        """Ask for energy for this tick. Call on every tick energy is wanted.

        Grants (switching the unit on at the first grant of an activation) only if nothing
        refuses; a refusal of the current holder also switches energy off. Exceptions raised
        by an interlock predicate or by the unit switch energy off and then propagate (a bug
        or a disconnect is a FAULT, not a refusal).
        """
        alarms: list[tuple[str, Mapping[str, Any]]] = []
        request = EnergyRequest(requester, EnergyMode(mode), self._clock.now())
        with self._lock:
            grant = self._precheck_locked(request)
        if grant is not None:
            return grant
        evaluation = self._evaluate_or_off(request)
        with self._lock:
            now = self._clock.now()
            # State may have changed while the predicates ran (an abort, another requester).
            grant = self._precheck_locked(request)
            if grant is None and evaluation.failed:
                grant = self._interlock_refusal_locked(request, evaluation, now, alarms)
            if grant is None:
                grant = self._limit_refusal_locked(request, now)
            if grant is None:
                if self._active is None:
                    self._switch_on_locked(request, evaluation, now)
                self._renewed = True
                self._last_refusal.pop(requester, None)
                grant = EnergyGrant(
                    True, Verdict.GRANTED, requester, request.mode, now,
                    values=evaluation.values, detail="all interlocks hold",
                )
        self._dispatch_alarms(alarms)
        return grant

    def withdraw(self, requester: str, reason: str) -> bool:
        """Give the energy back. Idempotent; a no-op unless ``requester`` holds it.

        Returns:
            True if this call switched energy off.
        """
        with self._lock:
            if self._active is None or self._active.requester != requester:
                return False
            self._off_locked(OffCause.WITHDRAWN, reason, self._clock.now())
            return True

    def end_tick(self) -> None:
        """After every tree tick: off unless renewed this tick; caps; keep-alive while on."""
        with self._lock:
            now = self._clock.now()
            renewed, self._renewed = self._renewed, False
            if self._active is None:
                return
            if not renewed:
                self._off_locked(
                    OffCause.NOT_RENEWED, f"{self._active.requester} did not renew its request",
                    now,
                )
                return
            cap = self._cap_reached_locked(now)
            if cap is not None:
                self._off_locked(cap[0], cap[1], now)
                return
            due = self._last_keepalive is None or (
                now - self._last_keepalive >= self._limits.keepalive_period
            )
            if due:
                try:
                    self._unit.keep_alive()
                except BaseException as exc:
                    self._inhibit = self._inhibit or f"energy unit error on keep-alive: {exc!r}"
                    self._off_locked(OffCause.UNIT_ERROR, f"keep-alive failed: {exc!r}", now)
                    raise
                self._last_keepalive = now

    def check(self) -> tuple[str, ...]:
        """Before every tick (safety monitor): re-check interlocks and caps for the holder.

        Returns:
            The names of what tripped (interlocks or a cap) if this call switched energy off;
            empty otherwise.

        Raises:
            EnergyUnitFault: a force-off since the last check met a unit error (once per error).
        """
        alarms: list[tuple[str, Mapping[str, Any]]] = []
        with self._lock:
            absorbed, self._absorbed_error = self._absorbed_error, None
        if absorbed is not None:
            reason, error = absorbed
            raise EnergyUnitFault(
                f"the energy unit failed while being switched off ({reason}): {error!r}"
            ) from error
        with self._lock:
            active = self._active
            if active is None:
                return ()
            request = EnergyRequest(active.requester, active.mode, self._clock.now())
            activation = self._activation
        evaluation = self._evaluate_or_off(request)
        with self._lock:
            now = self._clock.now()
            if self._active is None or self._activation != activation:
                return ()  # switched off (or re-granted) meanwhile: nothing of ours to stop
            tripped: tuple[str, ...] = ()
            if evaluation.failed:
                self._interlock_refusal_locked(request, evaluation, now, alarms)
                tripped = tuple(evaluation.failed)
            else:
                cap = self._cap_reached_locked(now)
                if cap is not None:
                    self._off_locked(cap[0], cap[1], now)
                    tripped = (cap[0].value,)
        self._dispatch_alarms(alarms)
        return tripped

    # ---------------------------------------------------------------- operator and lifecycle

    def force_off(self, reason: str) -> None:
        """Energy off now and latch an inhibit until :meth:`clear_inhibit`. Any thread.

        ``unit.off()`` is called first without taking the lock, so an abort never waits behind
        a tick; then, under the lock, the inhibit is latched and the unit switched off again
        (undoing an ``on`` that was in flight). A unit error in that second, authoritative
        ``off`` is raised after the inhibit is latched and the edge is logged.
        """
        early_error: Exception | None = None
        try:
            self._unit.off()
        except Exception as exc:  # retried under the lock below, where a failure is raised
            early_error = exc
        finally:
            with self._lock:
                now = self._clock.now()
                self._inhibit = self._inhibit or reason
                extra = {} if early_error is None else {"early_off_error": repr(early_error)}
                if early_error is not None:
                    self._absorb_locked(reason, early_error)
                try:
                    if self._active is not None:
                        self._off_locked(OffCause.FORCED, reason, now, **extra)
                    else:
                        try:
                            self._unit.off()
                        finally:
                            self._log("energy.inhibit", reason=reason, **extra)
                except RecorderClosedError:
                    raise  # the run's log is closed: the run is over, nothing to fault
                except Exception as exc:
                    self._absorb_locked(reason, exc)
                    raise

    def _absorb_locked(self, reason: str, error: Exception) -> None:
        """Keep the first unit error a force-off met for :meth:`check` to raise. A unit that
        failed a call is a fault of the run even when the retry switched it off: the fault
        campaign's run 499 (seed 2026) had a one-call link glitch land on a pause's off, the
        retry succeed, and the run resume and succeed on a link that had failed."""
        if self._absorbed_error is None:
            self._absorbed_error = (reason, error)

    def clear_inhibit(self, reason: str) -> None:
        """Lift the latched inhibit (an operator reset). A closed controller stays closed."""
        with self._lock:
            previous, self._inhibit = self._inhibit, None
            self._last_refusal.clear()
            self._log("energy.inhibit_cleared", reason=reason, was=previous)

    def start_round(self, label: str) -> None:
        """Start a new round: the per-round cumulative on-time starts again from zero."""
        with self._lock:
            now = self._clock.now()
            self._round_label = label
            self._round_start = now
            self._closed_round = 0.0
            self._log("energy.round", label=label)

    def close(self, reason: str = "controller closed") -> None:
        """Force energy off and refuse every later request. Idempotent."""
        if self._closed:
            return
        try:
            self.force_off(reason)
        finally:
            self._closed = True

    def __enter__(self) -> EnergyController:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        reason = "context exit" if exc_type is None else f"exception: {exc_type.__name__}: {exc}"
        self.close(reason)

    # ---------------------------------------------------------------- internals (lock held)

    def _precheck_locked(self, request: EnergyRequest) -> EnergyGrant | None:
        if self._closed:
            return self._refuse_locked(request, Verdict.CLOSED, (), "the controller is closed")
        if self._inhibit is not None:
            return self._refuse_locked(
                request, Verdict.INHIBITED, (), f"energy is inhibited: {self._inhibit}"
            )
        active = self._active
        if active is not None and active.requester != request.requester:
            return self._refuse_locked(
                request, Verdict.BUSY, (), f"{active.requester} holds the energy"
            )
        if active is not None and active.mode != request.mode:
            self._off_locked(
                OffCause.MODE_CHANGE,
                f"{request.requester} asked for {request.mode.value} while "
                f"{active.mode.value} was on",
                self._clock.now(),
            )
            return self._refuse_locked(
                request, Verdict.MODE_CHANGE, (), "mode changed: a new activation is needed"
            )
        return None

    def _interlock_refusal_locked(
        self,
        request: EnergyRequest,
        evaluation: _Evaluation,
        now: float,
        alarms: list[tuple[str, Mapping[str, Any]]],
    ) -> EnergyGrant:
        failed = tuple(evaluation.failed)
        if evaluation.pedal_pressed:
            verdict, cause = Verdict.PEDAL, OffCause.PEDAL
        elif evaluation.unit_fault is not None:
            verdict, cause = Verdict.UNIT_FAULT, OffCause.UNIT_FAULT
        else:
            verdict, cause = Verdict.INTERLOCK, OffCause.INTERLOCK
        failing_values = {name: evaluation.values.get(name, {}) for name in failed}
        detail = f"interlocks failed: {', '.join(failed)}"
        if self._active is not None and self._active.requester == request.requester:
            self._off_locked(cause, detail, now, failed=failed, values=failing_values)
        first = self._last_refusal.get(request.requester) != (verdict, failed)
        if evaluation.pedal_pressed and first:
            values = evaluation.values[SINGLE_ENERGY_SOURCE]
            self._log(
                "energy.alarm", alarm=Verdict.PEDAL, requester=request.requester,
                mode=request.mode, detail="autonomous energy requested while the surgeon's "
                "pedal is pressed", values=values,
            )
            alarms.append((Verdict.PEDAL.value, values))
        return self._refuse_locked(
            request, verdict, failed, detail, values=failing_values, all_values=evaluation.values
        )

    def _limit_refusal_locked(self, request: EnergyRequest, now: float) -> EnergyGrant | None:
        if self._active is not None:
            cap = self._cap_reached_locked(now)
            if cap is None:
                return None
            self._off_locked(cap[0], cap[1], now)
            return self._refuse_locked(request, Verdict(cap[0].value), (cap[0].value,), cap[1])
        limits = self._limits
        if self._last_off is not None and now - self._last_off < limits.min_off_gap:
            return self._refuse_locked(
                request, Verdict.OFF_GAP, (Verdict.OFF_GAP.value,),
                f"off for {now - self._last_off:.3f} s < min_off_gap {limits.min_off_gap} s",
            )
        # The same tolerance as the cut (_cap_reached_locked): a cap that cut the energy leaves
        # the on-time a hair under it from tick-clock drift, and an exact comparison here
        # granted the energy again (twin, tests/safety/test_energy_caps_twin.py).
        if self._round_on(now) >= limits.max_per_round - CLOCK_EPSILON:
            return self._refuse_locked(
                request, Verdict.ROUND_CAP, (Verdict.ROUND_CAP.value,),
                f"round on-time {self._round_on(now):.3f} s reached {limits.max_per_round} s",
            )
        if self._total_on(now) >= limits.max_total - CLOCK_EPSILON:
            return self._refuse_locked(
                request, Verdict.TOTAL_CAP, (Verdict.TOTAL_CAP.value,),
                f"total on-time {self._total_on(now):.3f} s reached {limits.max_total} s",
            )
        return None

    def _cap_reached_locked(self, now: float) -> tuple[OffCause, str] | None:
        if self._active is None:
            return None
        limits = self._limits
        continuous = now - self._active.since
        # A cap that falls on a tick must end the activation in that tick: clock readings are
        # sums of float periods, and 2.3 - 1.3 came out just under 1.0 s in the twin, so the
        # cut waited a whole tick more (1.1 s on against a 1.0 s cap).
        if continuous >= limits.max_continuous - CLOCK_EPSILON:
            return OffCause.CONTINUOUS_CAP, (
                f"on for {continuous:.3f} s, continuous cap {limits.max_continuous} s"
            )
        if self._round_on(now) >= limits.max_per_round - CLOCK_EPSILON:
            return OffCause.ROUND_CAP, f"round cap {limits.max_per_round} s reached"
        if self._total_on(now) >= limits.max_total - CLOCK_EPSILON:
            return OffCause.TOTAL_CAP, f"total cap {limits.max_total} s reached"
        return None

    def _refuse_locked(
        self,
        request: EnergyRequest,
        verdict: Verdict,
        failed: tuple[str, ...],
        detail: str,
        *,
        values: Mapping[str, Mapping[str, Any]] | None = None,
        all_values: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> EnergyGrant:
        # A skill that keeps asking while refused would log the same refusal every tick; the
        # audit log needs each *change* of verdict (a guard trip), not its repetition.
        key = (verdict, failed)
        if self._last_refusal.get(request.requester) != key:
            self._last_refusal[request.requester] = key
            self._log(
                "energy.refused", requester=request.requester, mode=request.mode,
                verdict=verdict, failed=failed, detail=detail, values=values or {},
            )
        return EnergyGrant(
            False, verdict, request.requester, request.mode, self._clock.now(), failed,
            all_values or values or {}, detail,
        )

    def _switch_on_locked(
        self, request: EnergyRequest, evaluation: _Evaluation, now: float
    ) -> None:
        # The audit record comes first: if it cannot be written, no energy is delivered.
        self._log(
            "energy.on", requester=request.requester, mode=request.mode,
            reason="all interlocks hold", values=evaluation.values,
            interlocks={name: name not in evaluation.failed for name in evaluation.values},
        )
        try:
            self._unit.on(request.mode)
        except BaseException as exc:
            self._inhibit = self._inhibit or f"energy unit error on switch-on: {exc!r}"
            try:
                self._unit.off()
            finally:
                self._log(
                    "energy.off", requester=request.requester, mode=request.mode,
                    cause=OffCause.UNIT_ERROR, reason=f"switch-on failed: {exc!r}", duration=0.0,
                )
            raise
        self._active = _Activation(request.requester, request.mode, now)
        self._activation += 1
        self._last_keepalive = None  # the first end_tick of an activation refreshes at once

    def _off_locked(self, cause: OffCause, reason: str, now: float, **extra: Any) -> None:
        active = self._active
        if active is None:  # callers check first; still, an "off" must always reach the unit
            self._unit.off()
            return
        interval = EnergyInterval(
            active.since, now, active.requester, active.mode, cause, self._round_label
        )
        self._closed_total += interval.duration
        self._closed_round += now - max(active.since, self._round_start)
        self._longest = max(self._longest, interval.duration)
        self._intervals.append(interval)
        self._active = None
        self._last_off = now
        self._renewed = False
        edge = {
            "requester": interval.requester, "mode": interval.mode, "cause": cause,
            "reason": reason, "duration": interval.duration, **extra,
        }
        try:
            self._unit.off()
        except BaseException as exc:
            # We no longer know the unit's state: latch, stop keep-alives (we are "off"), and
            # let the firmware watchdog finish the job while the error goes up.
            self._inhibit = self._inhibit or f"energy unit error on switch-off: {exc!r}"
            self._log("energy.off", unit_error=repr(exc), **edge)
            raise
        self._log("energy.off", **edge)

    def _total_on(self, now: float) -> float:
        active = self._active
        return self._closed_total + (0.0 if active is None else now - active.since)

    def _round_on(self, now: float) -> float:
        active = self._active
        current = 0.0 if active is None else now - max(active.since, self._round_start)
        return self._closed_round + current

    def _log(self, event: str, **fields: Any) -> None:
        if self._recorder is not None:
            self._recorder.event(event, **fields)

    # ---------------------------------------------------------------- internals (no lock)

    def _evaluate_or_off(self, request: EnergyRequest) -> _Evaluation:
        try:
            return self._evaluate(request)
        except BaseException as exc:
            with self._lock:
                if self._active is not None and self._active.requester == request.requester:
                    self._off_locked(
                        OffCause.INTERLOCK_ERROR, f"interlock evaluation raised {exc!r}",
                        self._clock.now(),
                    )
            raise

    def _evaluate(self, request: EnergyRequest) -> _Evaluation:
        # Every predicate is evaluated (no short-circuit) so a trip logs all that failed.
        with self._lock:
            interlocks = list(self._interlocks.items())
        state = self._unit.state().value
        failed: list[str] = []
        values: dict[str, Mapping[str, Any]] = {
            SINGLE_ENERGY_SOURCE: {"pedal_pressed": state.pedal_pressed},
            UNIT_HEALTHY: {"fault": state.fault},
        }
        if state.pedal_pressed:
            failed.append(SINGLE_ENERGY_SOURCE)
        if state.fault is not None:
            failed.append(UNIT_HEALTHY)
        for name, interlock in interlocks:
            result = interlock(request)
            values[name] = dict(result.values)
            if not result.ok:
                failed.append(name)
        return _Evaluation(failed, values, state.pedal_pressed, state.fault)

    def _dispatch_alarms(self, alarms: list[tuple[str, Mapping[str, Any]]]) -> None:
        if self._on_alarm is not None:
            for name, values in alarms:
                self._on_alarm(name, values)
