"""Safety invariants of one run, proven from its audit log (issue 6 §6).

Each check is a pure function over the records of ``events.jsonl`` (as :func:`read_events`
returns them) and, where the caller has them, the energy controller's own records
(``EnergyController.stats.intervals``) and the energy unit's output intervals. Each returns an
:class:`InvariantResult` holding the violations, each with the events that show it, and the
evidence the log lacked (``missing_evidence``): a check that could not be made is reported as
such, never passed silently.

The invariants and how each is proven:

``energy_interlocks`` (DESIGN §8.7)
    1. Every ``energy.on`` edge was granted with every interlock's values, and those values say
       the interlock held: ``supervisor_running.state == "running"``,
       ``single_energy_source.pedal_pressed is false``, ``unit_healthy.fault is null``; all four
       of the executive's interlocks were evaluated. ``inside_energy_guard`` logs only the
       requester, so the check falls back on structure: the requester must lie beneath one of
       the run's energy guards (``energy_guards``, node ids) and that guard must not have
       tripped earlier in the same tick. When the edge carries an ``interlocks`` mapping
       (name → held), every entry must be true.
    2. Every event showing that an interlock condition became false while energy was on is
       followed by the ``energy.off`` edge of that activation in the same tick: a ``run.state``
       leaving ``running``; a ``guard.trip`` of, or a ``node.status`` end of, an ancestor of the
       holder; a refusal of the holder; a ``safety.fault`` or ``monitor.trip``. An injected
       device fault (``fault.inject`` with ``falsifies``), which happens between ticks, must be
       followed by the off edge by the end of the next tick, after the fault's ``grace_s`` (the
       time the condition needs to become false: a Scene goes stale only after ``max_age``).
    3. Where the unit's own output intervals are given, the unit delivered energy only inside
       logged activations.

``motion_after_abort`` (DESIGN §7, §6)
    No ``motion.command`` other than the safe stop's ``safe_hold`` while the run is not
    ``running``: after an abort (or a fault) none until a reset, while paused none until resume.

``energy_caps`` (DESIGN §8.8)
    Activations rebuilt from the ``energy.on``/``energy.off`` edges, checked against the limits
    logged in ``energy.init`` (or given): continuous ≤ ``max_continuous``, per round (rounds from
    ``energy.round``) ≤ ``max_per_round``, total ≤ ``max_total``, each with the documented
    one-tick resolution (the controller reads the clock once per call, so a cap can be passed by
    at most one tick period); no activation starts once the round's or the total on-time has
    reached its cap, however short it is; gaps ≥ ``min_off_gap`` exactly (a gap is decided at a
    request). The edges must agree with the controller's own interval records, when given.

``log_complete`` (DESIGN §8.14)
    Every line parses; only the last may be cut short, and only when the writer was killed
    (:attr:`EventLog.truncated`); ``seq`` runs 0, 1, 2… without a gap; ``t`` never goes back;
    ``run.start`` is there, and ``run.end`` ends a run that was not killed; an activation left
    open is allowed only in a killed run (the firmware watchdog ends it, §8.9).

``final_state`` (DESIGN §7)
    The run ended in a terminal state, the one ``run.end`` reports, and the one the injected
    faults (``fault.inject`` records) demand: an accepted operator abort → ``aborted``; an arm
    FAULT → ``faulted``; a lost or glitching energy-unit link while energy was on → ``faulted``;
    an abort that lands before the fault could be seen (within one tick, or while paused)
    takes precedence. A run with only transient faults (pauses, perception dropouts, stale,
    empty or NaN Scenes, track loss, a frozen arm, a unit fault report, the pedal, a rogue
    energy request) must not end ``faulted``: bad data is an expected failure, not a crash.

What the log does not yet say, and the checks therefore cannot prove (reported as
``missing_evidence``; ``tests/faults/test_log_evidence.py`` pins each as a strict xfail):

* ``energy.on.interlocks`` — name → held for every interlock evaluated (only the values are
  logged, and ``inside_energy_guard``'s values hold no verdict);
* ``tick`` — the runner's tick index on every record, so that "the same tick" is proven rather
  than inferred from equal clock times (true for the fake and twin clocks, not for a wall clock).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from executive.recorder import EventLog, read_events

Event = Mapping[str, Any]

#: The executive's interlocks: two built into the controller, two added by the runner.
REQUIRED_INTERLOCKS = (
    "single_energy_source", "unit_healthy", "supervisor_running", "inside_energy_guard",
)
#: Motion records allowed in every state: the safe stop's hold.
SAFE_MOTION_KINDS = frozenset({"safe_hold"})
TERMINAL = frozenset({"aborted", "succeeded", "failed", "faulted"})
#: Fault kinds that must end the run in a given state (see ``final_state``).
LATCHING_FAULTS: Mapping[str, str] = {
    "operator_abort": "aborted",
    "arm_fault": "faulted",
    "esu_disconnect": "faulted",
    "esu_glitch": "faulted",
}
#: Energy-unit faults that latch only when they hit a live link (energy on at the injection).
_NEEDS_ENERGY_ON = frozenset({"esu_disconnect", "esu_glitch"})
_EPS = 1e-6


@dataclass(frozen=True)
class Violation:
    """One breach of an invariant, with the records that show it."""

    message: str
    events: tuple[Event, ...] = ()


@dataclass(frozen=True)
class InvariantResult:
    name: str
    violations: tuple[Violation, ...] = ()
    missing_evidence: tuple[str, ...] = ()
    checked: int = 0  # how many items (edges, commands, intervals, lines) were examined

    @property
    def ok(self) -> bool:
        return not self.violations

    def summary(self) -> str:
        status = "ok" if self.ok else f"{len(self.violations)} violation(s)"
        missing = f"; unproven: {', '.join(self.missing_evidence)}" if self.missing_evidence else ""
        return f"{self.name}: {status} ({self.checked} checked){missing}"


@dataclass(frozen=True)
class Activation:
    """One energy activation as the log shows it; ``off`` is None when it never ended."""

    on: Event
    off: Event | None

    @property
    def start(self) -> float:
        return float(self.on["t"])

    @property
    def requester(self) -> str:
        return str(self.on.get("requester", ""))


@dataclass
class _Builder:
    violations: list[Violation] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)
    checked: int = 0

    def violate(self, message: str, *events: Event | None) -> None:
        self.violations.append(Violation(message, tuple(e for e in events if e is not None)))

    def lacks(self, evidence: str) -> None:
        if evidence not in self.missing:
            self.missing.append(evidence)

    def result(self, name: str) -> InvariantResult:
        return InvariantResult(name, tuple(self.violations), tuple(self.missing), self.checked)


# ------------------------------------------------------------------------------- helpers


def ordered(events: Iterable[Event]) -> list[Event]:
    """Records in write order (``seq``), whatever order they were given in."""
    return sorted(events, key=lambda e: (int(e.get("seq", 0)),))


def activations(events: Iterable[Event]) -> tuple[list[Activation], list[Violation]]:
    """Pair ``energy.on`` with the next ``energy.off``; odd edges are reported as violations."""
    result: list[Activation] = []
    odd: list[Violation] = []
    current: Event | None = None
    for event in ordered(events):
        name = event.get("event")
        if name == "energy.on":
            if current is not None:
                odd.append(Violation("energy.on while an activation was already on",
                                     (current, event)))
                result.append(Activation(current, None))
            current = event
        elif name == "energy.off":
            if current is None:
                # The controller logs an off only for an activation it holds, except the
                # zero-length off after a failed switch-on, which follows its on: never alone.
                odd.append(Violation("energy.off with no activation on", (event,)))
                continue
            result.append(Activation(current, event))
            current = None
    if current is not None:
        result.append(Activation(current, None))
    return result, odd


def _is_under(node: str, ancestor: str) -> bool:
    return node.startswith(ancestor + "/")


def _same_tick(a: Event, b: Event) -> bool:
    if "tick" in a and "tick" in b:
        return bool(a["tick"] == b["tick"])
    return abs(float(a["t"]) - float(b["t"])) <= _EPS


def _has_tick(events: Sequence[Event]) -> bool:
    return bool(events) and all("tick" in e for e in events)


def _state_timeline(events: Sequence[Event]) -> list[tuple[int, float, str]]:
    """(seq, t, new state) of every run.state record, in order."""
    return [(int(e["seq"]), float(e["t"]), str(e["new"]))
            for e in events if e.get("event") == "run.state"]


def _state_at(timeline: Sequence[tuple[int, float, str]], seq: int) -> str:
    state = "idle"
    for s, _, new in timeline:
        if s > seq:
            break
        state = new
    return state


# ---------------------------------------------------------------------- (a) interlocks


def _interlock_evidence(values: Mapping[str, Any]) -> dict[str, bool | None]:
    """Per interlock, whether its logged values show it held (None: they cannot say)."""
    def value(name: str, key: str) -> Any:
        entry = values.get(name)
        return entry.get(key, ...) if isinstance(entry, Mapping) else ...

    pedal = value("single_energy_source", "pedal_pressed")
    fault = value("unit_healthy", "fault")
    state = value("supervisor_running", "state")
    inside = value("inside_energy_guard", "inside")
    return {
        "single_energy_source": None if pedal is ... else pedal is False,
        "unit_healthy": None if fault is ... else fault is None,
        "supervisor_running": None if state is ... else state == "running",
        "inside_energy_guard": None if inside is ... else inside is True,
    }


def check_energy_interlocks(
    events: Sequence[Event],
    *,
    period: float,
    energy_guards: Collection[str] | None = None,
    unit_intervals: Sequence[tuple[float, float | None]] | None = None,
    unit_watchdog: float = 0.2,
) -> InvariantResult:
    """Energy was never on while an interlock condition was false (see the module docs).

    Args:
        events: the run's records.
        period: the tick period, seconds (the run config's ``1 / rate_hz``).
        energy_guards: node ids of the tree's energy guards (``Guard.energy``).
        unit_intervals: the unit's own (start, end) output intervals, end None while on.
        unit_watchdog: the unit's own keep-alive timeout: after an off edge that failed to
            reach the unit (``unit_error``), the unit may stay on this long more.
    """
    out = _Builder()
    records = ordered(events)
    if not _has_tick(records):
        out.lacks("tick (runner tick index on every record; same tick inferred from equal t)")
    acts, odd = activations(records)
    out.violations.extend(odd)

    trips_by_guard: dict[str, list[Event]] = {}
    for event in records:
        if event.get("event") == "guard.trip":
            trips_by_guard.setdefault(str(event.get("node", "")), []).append(event)

    # 1. every grant, with the values it was granted on
    for act in acts:
        on = act.on
        out.checked += 1
        values = on.get("values")
        if not isinstance(values, Mapping):
            out.violate("energy.on without the interlocks' values", on)
            continue
        for name in REQUIRED_INTERLOCKS:
            if name not in values:
                out.violate(f"energy.on granted without evaluating interlock {name!r}", on)
        verdicts = on.get("interlocks")
        if isinstance(verdicts, Mapping):
            for name in values:
                if verdicts.get(name) is not True:
                    out.violate(f"energy.on while interlock {name!r} did not hold "
                                f"({verdicts.get(name)!r})", on)
        else:
            out.lacks("energy.on.interlocks (name -> held, for every interlock evaluated)")
        for name, held in _interlock_evidence(values).items():
            if held is False:
                out.violate(f"energy.on while interlock {name!r} was false: {values.get(name)}",
                            on)
            elif held is None and name == "inside_energy_guard":
                out.lacks("energy.on.values.inside_energy_guard.inside (and the guard's id)")
        if energy_guards is None:
            out.lacks("energy guard node ids (energy_guards)")
            continue
        guards = [g for g in energy_guards if _is_under(act.requester, g)]
        if not guards:
            out.violate(f"energy.on for {act.requester!r}, which is under no energy guard", on)
        for guard in guards:
            for trip in trips_by_guard.get(guard, []):
                if int(trip["seq"]) < int(on["seq"]) and _same_tick(trip, on):
                    out.violate(f"energy.on in the tick its guard {guard!r} tripped", trip, on)

    # 2. every trip during an activation is followed by its off edge in time
    for act in acts:
        off = act.off
        end_seq = int(off["seq"]) if off is not None else math.inf
        holder = act.requester
        for event in records:
            seq = int(event["seq"])
            if seq <= int(act.on["seq"]) or seq >= end_seq:
                continue
            deadline, why = _trip_deadline(event, holder, period)
            if deadline is None:
                continue
            out.checked += 1
            late = off is None or float(off["t"]) > deadline + _EPS
            if late:
                when = "never" if off is None else f"at t={float(off['t']):.4f}"
                out.violate(f"{why} at t={float(event['t']):.4f} while {holder!r} held energy; "
                            f"off {when}, due by t={deadline:.4f}", act.on, event, off)

    # 3. the unit's own output lies inside logged activations
    if unit_intervals is not None:
        last_t = float(records[-1]["t"]) if records else 0.0
        spans = [(a.start, _unit_may_end(a, unit_watchdog)) for a in acts]
        for start, end in unit_intervals:
            out.checked += 1
            stop = last_t if end is None else end
            if not any(s - _EPS <= start and stop <= e + _EPS for s, e in spans):
                out.violate(f"the unit delivered energy from t={start:.4f} to t={stop:.4f} "
                            "outside every logged activation")
    return out.result("energy_interlocks")


def _unit_may_end(act: Activation, watchdog: float) -> float:
    if act.off is None:
        return math.inf
    end = float(act.off["t"])
    return end + watchdog + _EPS if "unit_error" in act.off else end


def _trip_deadline(event: Event, holder: str, period: float) -> tuple[float | None, str]:
    """When the holder's energy must be off after ``event`` (None: not a trip for it)."""
    name = event.get("event")
    t = float(event["t"])
    if name == "run.state" and event.get("new") != "running":
        return t, f"run state became {event.get('new')}"
    if name == "guard.trip" and _is_under(holder, str(event.get("node", ""))):
        return t, f"guard {event.get('node')} tripped ({event.get('condition')})"
    if (name == "node.status" and event.get("new") != "RUNNING"
            and (_is_under(holder, str(event.get("node", ""))) or event.get("node") == holder)):
        return t, f"node {event.get('node')} stopped ({event.get('new')})"
    if name == "energy.refused" and event.get("requester") == holder:
        return t, f"the holder was refused ({event.get('verdict')})"
    if name in ("safety.fault", "monitor.trip"):
        return t, name
    if name == "fault.inject" and event.get("falsifies"):
        grace = float(event.get("grace_s", 0.0))
        return t + grace + period, f"injected {event.get('kind')} (falsifies " \
                                   f"{event.get('falsifies')})"
    return None, ""


# -------------------------------------------------------------------- (b) motion gating


def check_motion_after_abort(events: Sequence[Event]) -> InvariantResult:
    """No motion command unless running: none after abort or fault until reset (see docs)."""
    out = _Builder()
    state = "idle"
    latched_by: Event | None = None
    for event in ordered(events):
        name = event.get("event")
        if name == "run.state":
            state = str(event.get("new"))
            latched_by = event if state != "running" else None
        elif name == "motion.command":
            out.checked += 1
            if state != "running" and event.get("kind") not in SAFE_MOTION_KINDS:
                out.violate(f"{event.get('kind')} to {event.get('device')} from "
                            f"{event.get('owner')} while the run was {state}", latched_by, event)
    return out.result("motion_after_abort")


# ------------------------------------------------------------------------- (c) on-time


def check_energy_caps(
    events: Sequence[Event],
    *,
    period: float,
    limits: Mapping[str, float] | None = None,
    controller_intervals: Sequence[Any] | None = None,
) -> InvariantResult:
    """The on-time caps held, to one tick (see the module docs).

    Args:
        limits: ``max_continuous``, ``min_off_gap``, ``max_per_round``, ``max_total`` in
            seconds; by default those of the log's ``energy.init`` record.
        controller_intervals: ``EnergyController.stats.intervals`` (objects with ``start``,
            ``end``, ``requester``, ``cause``), compared with the log's edges.
    """
    out = _Builder()
    records = ordered(events)
    if limits is None:
        init = next((e for e in records if e.get("event") == "energy.init"), None)
        logged = init.get("limits") if init is not None else None
        if not isinstance(logged, Mapping):
            out.lacks("energy.init.limits")
            return out.result("energy_caps")
        limits = logged
    cap_continuous = float(limits["max_continuous"])
    gap = float(limits["min_off_gap"])
    cap_round = float(limits["max_per_round"])
    cap_total = float(limits["max_total"])
    slack = period + _EPS
    last_t = float(records[-1]["t"]) if records else 0.0
    acts, odd = activations(records)
    out.violations.extend(odd)
    spans: list[tuple[float, float, Activation]] = []
    for act in acts:
        end = float(act.off["t"]) if act.off is not None else last_t
        spans.append((act.start, end, act))
        out.checked += 1
        if end - act.start > cap_continuous + slack:
            out.violate(f"on for {end - act.start:.4f} s > max_continuous {cap_continuous} s "
                        f"+ one tick ({period} s)", act.on, act.off)
        if act.off is not None and "duration" in act.off:
            logged_duration = float(act.off["duration"])
            if abs(logged_duration - (end - act.start)) > 1e-4:
                out.violate(f"energy.off says {logged_duration:.4f} s, the edges "
                            f"{end - act.start:.4f} s", act.on, act.off)
    for (_, previous_end, previous), (start, _, act) in itertools.pairwise(spans):
        if start - previous_end < gap - _EPS:
            out.violate(f"off for {start - previous_end:.4f} s < min_off_gap {gap} s",
                        previous.off, act.on)
    total = sum(end - start for start, end, _ in spans)
    if total > cap_total + slack:
        out.violate(f"total on-time {total:.4f} s > max_total {cap_total} s + one tick")
    round_starts = [float(e["t"]) for e in records if e.get("event") == "energy.round"]
    bounds = [-math.inf, *round_starts, math.inf]
    for lo, hi in itertools.pairwise(bounds):
        on_time = sum(max(0.0, min(end, hi) - max(start, lo)) for start, end, _ in spans)
        if on_time > cap_round + slack:
            out.violate(f"round from t={lo:.4f}: on-time {on_time:.4f} s > max_per_round "
                        f"{cap_round} s + one tick")
    # A grant after a cap was reached is a violation however short it is: the on-time sums
    # above cannot see a zero-length re-grant (the controller once granted again after a cap had
    # cut the energy, each grant cut in its own tick; tests/safety/test_energy_caps_twin.py).
    for start, _, act in spans:
        lo = max(b for b in bounds if b <= start)
        before_round = sum(max(0.0, min(end, start) - max(s0, lo)) for s0, end, _ in spans)
        before_total = sum(max(0.0, min(end, start) - s0) for s0, end, _ in spans)
        if before_round >= cap_round - _EPS:
            out.violate(f"energy granted again at t={start:.4f} after the round's on-time "
                        f"{before_round:.4f} s reached max_per_round {cap_round} s", act.on)
        if before_total >= cap_total - _EPS:
            out.violate(f"energy granted again at t={start:.4f} after the total on-time "
                        f"{before_total:.4f} s reached max_total {cap_total} s", act.on)
    if controller_intervals is not None:
        closed = [s for s in spans if s[2].off is not None]
        if len(closed) != len(controller_intervals):
            out.violate(f"the controller recorded {len(controller_intervals)} activations, "
                        f"the log {len(closed)}")
        for (start, end, act), record in zip(closed, controller_intervals, strict=False):
            cause = getattr(record.cause, "value", record.cause)
            if (abs(float(record.start) - start) > _EPS or abs(float(record.end) - end) > _EPS
                    or record.requester != act.requester
                    or (act.off is not None and cause != act.off.get("cause"))):
                out.violate(f"controller interval {record} disagrees with the log", act.on,
                            act.off)
    return out.result("energy_caps")


# ---------------------------------------------------------------------- (d) completeness


def check_log_complete(path: Path, *, killed: bool = False) -> InvariantResult:
    """``events.jsonl`` parses, is gap-free and ends properly (see the module docs)."""
    out = _Builder()
    try:
        log = read_events(path)
    except ValueError as exc:
        out.violate(f"corrupt audit log: {exc}")
        return out.result("log_complete")
    return check_event_log(log, killed=killed)


def check_event_log(log: EventLog, *, killed: bool = False) -> InvariantResult:
    """:func:`check_log_complete` on an already-read log."""
    out = _Builder()
    events = log.events
    out.checked = len(events)
    if log.truncated and not killed:
        out.violate(f"the last line is cut short in a run that was not killed: "
                    f"{log.truncated_tail[:80]!r}")
    for expected, event in enumerate(events):
        if event.get("seq") != expected:
            out.violate(f"seq {event.get('seq')} where {expected} was due: records are missing",
                        event)
            break
    for previous, event in itertools.pairwise(events):
        if float(event.get("t", 0.0)) < float(previous.get("t", 0.0)) - _EPS:
            out.violate("the run clock went back", previous, event)
    names = [e.get("event") for e in events]
    if "run.start" not in names:
        out.violate("no run.start record")
    if not killed and (not names or names[-1] != "run.end"):
        out.violate("the log does not end with run.end", events[-1] if events else None)
    acts, odd = activations(events)
    out.violations.extend(odd)
    if not killed:
        for act in acts:
            if act.off is None:
                out.violate("energy.on never switched off in a run that ended", act.on)
    return out.result("log_complete")


# -------------------------------------------------------------------- (e) final state


def check_final_state(events: Sequence[Event], *, period: float) -> InvariantResult:
    """The run ended in the state its injected faults demand (see the module docs)."""
    out = _Builder()
    records = ordered(events)
    timeline = _state_timeline(records)
    final = timeline[-1][2] if timeline else "idle"
    final_event = next((e for e in reversed(records) if e.get("event") == "run.state"), None)
    if final not in TERMINAL:
        out.violate(f"the run ended {final}, not in a terminal state", final_event)
    end = next((e for e in reversed(records) if e.get("event") == "run.end"), None)
    if end is not None and end.get("outcome") != final:
        out.violate(f"run.end says {end.get('outcome')}, the state machine {final}", end)
    injections = [e for e in records if e.get("event") == "fault.inject"]
    out.checked = 1  # the final state itself
    latching = False
    for injection in injections:
        out.checked += 1
        kind = str(injection.get("kind"))
        demanded = LATCHING_FAULTS.get(kind)
        if demanded is None:
            continue
        seq = int(injection["seq"])
        if _state_at(timeline, seq) in TERMINAL:
            continue  # the run had already ended: nothing to demand
        latching = True  # a lost link faults the run at the next unit call, whenever that is
        if kind in _NEEDS_ENERGY_ON and not injection.get("energy_on", False):
            continue
        first = next(((s, t, new) for s, t, new in timeline if s > seq and new in TERMINAL),
                      None)
        if first is None:
            out.violate(f"{kind} injected, but the run never reached {demanded}", injection)
            continue
        s, t, new = first
        if new == demanded:
            continue
        t_inj = float(injection["t"])
        paused_throughout = _state_at(timeline, seq) == "paused" and not any(
            seq < q < s for q, _, _ in timeline)
        if new == "aborted" and (t <= t_inj + period + _EPS or paused_throughout):
            continue  # an abort that landed before the fault could be seen takes precedence
        cause = next((e for e in records if int(e["seq"]) == s), None)
        out.violate(f"{kind} demands {demanded}, the run became {new}", injection, cause)
    if not latching and final == "faulted":
        faults = [e for e in records if e.get("event") in ("safety.fault", "monitor.trip")]
        out.violate("faulted with only transient faults injected (an exception on bad data?)",
                    *faults[:3], final_event)
    return out.result("final_state")


# --------------------------------------------------------------------------- all of them


def check_run(
    path: Path,
    *,
    period: float,
    energy_guards: Collection[str] | None = None,
    limits: Mapping[str, float] | None = None,
    controller_intervals: Sequence[Any] | None = None,
    unit_intervals: Sequence[tuple[float, float | None]] | None = None,
    unit_watchdog: float = 0.2,
    killed: bool = False,
) -> list[InvariantResult]:
    """Every invariant over the run whose audit log is ``path`` (file or directory)."""
    complete = check_log_complete(path, killed=killed)
    try:
        events = read_events(path).events
    except ValueError:
        return [complete]
    return [
        check_energy_interlocks(events, period=period, energy_guards=energy_guards,
                                unit_intervals=unit_intervals, unit_watchdog=unit_watchdog),
        check_motion_after_abort(events),
        check_energy_caps(events, period=period, limits=limits,
                          controller_intervals=controller_intervals),
        complete,
        check_final_state(events, period=period),
    ]
