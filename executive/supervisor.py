"""Operator supervision: the run's state machine, operator commands and confirmations.

States (DESIGN §7)::

    idle ──start──► running ◄──resume── paused
                      │  └────pause──────►┘
                      ├─► succeeded / failed        (the tree finished)
                      ├─► faulted                   (an exception or a safety monitor)
                      └─► aborted                   (the operator, or a signal)
    aborted, faulted, succeeded, failed ──reset──► idle

``aborted`` and ``faulted`` are latched: nothing moves and no energy flows until ``reset``.

Commands arrive from any thread (console, ROS 2 topic, foot pedal, Python API) and each one is
logged with its source. ``abort`` and ``pause`` make the hardware safe *in the caller's thread*,
before they return — they do not wait for the next tick (DESIGN §7). ``make_safe`` is the
runtime's: energy forced off, every arm held.

Autonomy levels (after FlexBE): ``full`` asks for no confirmation, ``supervised`` asks at nodes
marked ``confirm:`` and at the first energy request of every energize activation, ``step`` asks
before every skill.
"""

from __future__ import annotations

import enum
import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from executive.events import EventSink, NullSink

#: Seconds a finishing tree waits for an abort already making the system safe to latch.
ABORT_LATCH_WAIT = 0.5


class RunState(str, enum.Enum):
    IDLE = "idle"
    RUNNING = "running"
    PAUSED = "paused"
    ABORTED = "aborted"
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    FAULTED = "faulted"

    @property
    def terminal(self) -> bool:
        return self in TERMINAL_STATES


TERMINAL_STATES = frozenset(
    {RunState.ABORTED, RunState.SUCCEEDED, RunState.FAILED, RunState.FAULTED}
)


class Autonomy(str, enum.Enum):
    FULL = "full"
    SUPERVISED = "supervised"
    STEP = "step"


class CommandSource(str, enum.Enum):
    API = "api"
    CONSOLE = "console"
    TOPIC = "topic"
    PEDAL = "pedal"
    SIGNAL = "signal"
    AUTO = "auto"  # auto-confirmation in unattended runs (CI); not an operator intervention
    EXECUTIVE = "executive"  # the executive's own transitions (tree outcome, fault)


#: Sources that count as a human intervention in the metrics.
HUMAN_SOURCES = frozenset(
    {CommandSource.API, CommandSource.CONSOLE, CommandSource.TOPIC, CommandSource.PEDAL}
)


@dataclass
class Confirmation:
    """A pending request for the operator's go-ahead."""

    ident: int
    node: str
    message: str
    granted: bool = False
    source: CommandSource | None = None


@dataclass(frozen=True)
class CommandResult:
    accepted: bool
    state: RunState
    reason: str = ""


@dataclass
class _Counters:
    interventions: int = 0
    commands: list[tuple[str, str, bool]] = field(default_factory=list)


class Supervisor:
    """The run's state, changed only by commands and the executive's own transitions.

    Args:
        make_safe: called with a reason on abort, pause and fault — before the command returns.
        release: called on resume and reset to lift the energy inhibit that make_safe latched.
        autonomy: the confirmation policy.
        auto_confirm: confirm every request at once (source ``auto``), for unattended runs.
    """

    def __init__(
        self,
        make_safe: Callable[[str], None],
        release: Callable[[str], None] | None = None,
        *,
        autonomy: Autonomy = Autonomy.SUPERVISED,
        auto_confirm: bool = False,
        events: EventSink | None = None,
    ) -> None:
        self._make_safe = make_safe
        self._release = release or (lambda reason: None)
        self.autonomy = Autonomy(autonomy)
        self.auto_confirm = auto_confirm
        self._events: EventSink = events or NullSink()
        self._state = RunState.IDLE
        self._reason = ""
        self._lock = threading.RLock()
        self._in_flight_lock = threading.Lock()
        self._aborts_in_flight = 0
        self._ids = itertools.count(1)
        self._pending: list[Confirmation] = []
        self._counters = _Counters()
        self._listeners: list[Callable[[RunState, RunState, str], None]] = []

    # --------------------------------------------------------------------------- queries

    @property
    def state(self) -> RunState:
        return self._state

    @property
    def reason(self) -> str:
        return self._reason

    @property
    def motion_allowed(self) -> bool:
        """Only a running supervisor lets anything move."""
        return self._state is RunState.RUNNING

    @property
    def operator_interventions(self) -> int:
        return self._counters.interventions

    @property
    def pending_confirmations(self) -> list[Confirmation]:
        with self._lock:
            return [c for c in self._pending if not c.granted]

    def add_listener(self, listener: Callable[[RunState, RunState, str], None]) -> None:
        """Called with (old, new, reason) after every state change."""
        self._listeners.append(listener)

    # ------------------------------------------------------------------ operator commands

    def start(self, source: CommandSource = CommandSource.API) -> CommandResult:
        return self._command("start", source, {RunState.IDLE}, RunState.RUNNING)

    def pause(self, source: CommandSource = CommandSource.API) -> CommandResult:
        with self._lock:
            result = self._command("pause", source, {RunState.RUNNING}, RunState.PAUSED)
            if result.accepted:
                self._safe("pause")
            return result

    def resume(self, source: CommandSource = CommandSource.API) -> CommandResult:
        with self._lock:
            result = self._command("resume", source, {RunState.PAUSED}, RunState.RUNNING)
            if result.accepted:
                self._release("resume")
            return result

    def abort(
        self, source: CommandSource = CommandSource.API, reason: str = "operator abort"
    ) -> CommandResult:
        """Make safe first, then latch ``aborted``. Always makes safe, even when refused."""
        # Deliberately before taking the lock: an abort must never wait behind a tick that
        # holds it. make_safe is itself thread-safe and idempotent.
        with self._in_flight_lock:
            self._aborts_in_flight += 1
        try:
            self._safe(f"abort ({source.value}): {reason}")
            with self._lock:
                return self._command(
                    "abort",
                    source,
                    {RunState.IDLE, RunState.RUNNING, RunState.PAUSED},
                    RunState.ABORTED,
                    reason=reason,
                )
        finally:
            with self._in_flight_lock:
                self._aborts_in_flight -= 1

    def reset(self, source: CommandSource = CommandSource.API) -> CommandResult:
        with self._lock:
            result = self._command("reset", source, set(TERMINAL_STATES), RunState.IDLE)
            if result.accepted:
                self._pending.clear()
                self._release("reset")
            return result

    def confirm(
        self, source: CommandSource = CommandSource.API, ident: int | None = None
    ) -> CommandResult:
        """Grant the oldest pending confirmation (or the one with ``ident``)."""
        with self._lock:
            pending = [c for c in self._pending if not c.granted and ident in (None, c.ident)]
            if not pending or self._state is not RunState.RUNNING:
                why = "nothing to confirm" if not pending else f"not running ({self._state.value})"
                return self._log_command("confirm", source, False, why)
            target = pending[0]
            target.granted = True
            target.source = source
            self._log_command("confirm", source, True, f"{target.node}: {target.message}")
            return CommandResult(True, self._state)

    # ----------------------------------------------------------- the executive's own calls

    def request_confirmation(self, node: str, message: str) -> Confirmation:
        """Ask the operator; returns a token the caller polls (``granted``)."""
        with self._lock:
            token = Confirmation(next(self._ids), node, message)
            self._events.event("confirm.request", node=node, message=message, id=token.ident)
            if self.auto_confirm:
                token.granted = True
                token.source = CommandSource.AUTO
                self._events.event("operator.command", command="confirm", source="auto",
                                   accepted=True, detail=node)
            else:
                self._pending.append(token)
            return token

    def withdraw_confirmation(self, token: Confirmation) -> None:
        with self._lock:
            if token in self._pending:
                self._pending.remove(token)

    def needs_confirmation(self, *, marked: bool, energy: bool) -> bool:
        """Whether a skill activation must wait for the operator under this autonomy level."""
        if self.autonomy is Autonomy.FULL:
            return False
        if self.autonomy is Autonomy.STEP:
            return True
        return marked or energy

    def fault(self, reason: str, source: CommandSource = CommandSource.EXECUTIVE) -> None:
        """Latch ``faulted`` (from any non-terminal state) and make safe."""
        self._safe(f"fault: {reason}")
        with self._lock:
            if not self._state.terminal:
                self._transition(RunState.FAULTED, reason, source)

    def finish(self, succeeded: bool, reason: str = "") -> None:
        """The tree reached a terminal status.

        An abort in flight wins: its make-safe (energy off and inhibited) runs before it takes
        the lock to latch ``aborted``, and a tick in between sees a skill refused by that
        inhibit and the tree fail. Finishing then would latch ``failed`` for a run the operator
        aborted (the abort benchmark hit it about once in 600 aborts), so this waits for it.
        """
        deadline = time.monotonic() + ABORT_LATCH_WAIT
        while self._aborts_in_flight and time.monotonic() < deadline:
            time.sleep(0.0002)
        with self._lock:
            if self._state is RunState.RUNNING:
                new = RunState.SUCCEEDED if succeeded else RunState.FAILED
                self._transition(new, reason, CommandSource.EXECUTIVE)
                self._safe(f"run {new.value}")

    # ---------------------------------------------------------------------------- internals

    def _safe(self, reason: str) -> None:
        self._make_safe(reason)

    def _command(
        self,
        name: str,
        source: CommandSource,
        allowed_from: set[RunState],
        target: RunState,
        reason: str = "",
    ) -> CommandResult:
        with self._lock:
            if self._state not in allowed_from:
                return self._log_command(name, source, False, f"not allowed in {self._state.value}")
            self._log_command(name, source, True, reason)
            self._transition(target, reason or name, source)
            return CommandResult(True, self._state)

    def _log_command(
        self, name: str, source: CommandSource, accepted: bool, detail: str
    ) -> CommandResult:
        if source in HUMAN_SOURCES and accepted and name != "start":
            self._counters.interventions += 1
        self._counters.commands.append((name, source.value, accepted))
        self._events.event(
            "operator.command", command=name, source=source.value, accepted=accepted,
            detail=detail, state=self._state.value,
        )
        return CommandResult(accepted, self._state, "" if accepted else detail)

    def _transition(self, new: RunState, reason: str, source: CommandSource) -> None:
        old = self._state
        self._state = new
        self._reason = reason
        self._events.event(
            "run.state", old=old.value, new=new.value, reason=reason, source=source.value
        )
        for listener in self._listeners:
            listener(old, new, reason)
