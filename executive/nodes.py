"""Composites and decorators of the tree language, with the executive's lifecycle guarantees.

Where py_trees' own node does what the language promises, it is used as is (``sequence``,
``invert``, ``force_success``, ``force_failure``). The nodes here exist because py_trees'
versions do not hold what DESIGN §6 requires:

* :class:`Selector` — py_trees ticks a higher-priority branch before stopping the running one.
  Ours marks the running branch preemptible while the branches above it tick, so the first
  device command from outside it stops it (safe stop included) before the command goes out.
* :class:`Parallel` — an explicit policy (all / one / n); py_trees has no "n of m".
* :class:`Guard` — conditions re-checked on *every* tick before the child, the child halted
  safely on a trip, and the trip logged with the values that caused it. An energy guard also
  marks its branch as the one place energy may be granted.
* :class:`Timeout` — measured on the run's *active* time (injected clock, pauses excluded),
  not the wall clock py_trees' Timeout reads.
* :class:`Retry` — a recovery branch between attempts and a backoff on the injected clock; a
  FAULT is never retried.
* :class:`Repeat` — count or until-condition, each pass a new round (per-round energy caps).
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator, Sequence
from typing import Any

import py_trees
from py_trees.behaviour import Behaviour
from py_trees.common import Status

from executive.conditions import Condition, ConditionResult
from executive.runtime import Runtime
from executive.supervisor import RunState


class RuntimeNode:
    """Mixin: keeps the runtime handed to ``setup(runtime=…)``."""

    _runtime: Runtime | None = None
    node_id: str = ""
    #: Why the node last failed, for the run's end record ("" while it has not).
    end_reason: str = ""

    def _take_runtime(self, kwargs: dict[str, Any]) -> None:
        runtime = kwargs.get("runtime")
        if isinstance(runtime, Runtime):
            self._runtime = runtime

    @property
    def runtime(self) -> Runtime:
        if self._runtime is None:
            raise RuntimeError(f"node {self.node_id!r} used before setup(runtime=...)")
        return self._runtime

    def _faulted(self) -> bool:
        supervisor = self._runtime.supervisor if self._runtime is not None else None
        return supervisor is not None and supervisor.state is RunState.FAULTED

    def _event(self, event: str, **fields: Any) -> None:
        if self._runtime is not None:
            self._runtime.events.event(event, node=self.node_id, **fields)


# ------------------------------------------------------------------------------ composites


class Sequence_(RuntimeNode, py_trees.composites.Sequence):
    def __init__(self, name: str, memory: bool, children: Sequence[Behaviour], node_id: str):
        super().__init__(name=name, memory=memory, children=list(children))
        self.node_id = node_id

    def setup(self, **kwargs: Any) -> None:
        self._take_runtime(kwargs)


class Selector(RuntimeNode, py_trees.composites.Selector):
    """A selector whose preemptions stop the old branch before the new one commands."""

    def __init__(self, name: str, memory: bool, children: Sequence[Behaviour], node_id: str):
        super().__init__(name=name, memory=memory, children=list(children))
        self.node_id = node_id

    def setup(self, **kwargs: Any) -> None:
        self._take_runtime(kwargs)

    def tick(self) -> Iterator[Behaviour]:
        running = self.current_child if self.status is Status.RUNNING else None
        if running is None or running.status is not Status.RUNNING or self._runtime is None:
            yield from super().tick()
            return

        def stop_running_branch() -> None:
            if running.status is Status.RUNNING:
                running.stop(Status.INVALID)

        with self._runtime.preemptible(running, stop_running_branch):
            yield from super().tick()


class Parallel(RuntimeNode, py_trees.composites.Composite):
    """Tick every unfinished child each tick.

    Policies: ``all`` succeeds when every child has succeeded; ``one`` at the first success;
    ``n`` when ``n`` children have succeeded. ``all`` and ``one`` fail at the first failure (as
    py_trees' parallels do): the children are parts of one action, and a part that failed
    must not leave the others running. ``one`` once failed only when *every* child had: the
    twin showed why that is wrong -- ``follow_boundary`` refused an unsafe target, and the
    ``energize`` beside it kept the energy on, the hook held still, until the round's 30 s
    on-time cap. ``n`` fails as soon as ``n`` successes have become impossible. When the
    parallel finishes, children still running are stopped (safe stop included).
    """

    def __init__(
        self, name: str, policy: str, n: int | None, children: Sequence[Behaviour], node_id: str
    ):
        super().__init__(name=name, children=list(children))
        if policy not in ("all", "one", "n"):
            raise ValueError(f"unknown parallel policy {policy!r}")
        count = len(self.children)
        self.required = {"all": count, "one": 1, "n": n or 0}[policy]
        if not 1 <= self.required <= count:
            raise ValueError(f"parallel needs 1..{count} successes, got {self.required}")
        self.policy_name = policy
        self.node_id = node_id

    def setup(self, **kwargs: Any) -> None:
        self._take_runtime(kwargs)

    def tick(self) -> Iterator[Behaviour]:
        if self.status is not Status.RUNNING:
            for child in self.children:
                if child.status is not Status.INVALID:
                    child.stop(Status.INVALID)
            self.initialise()
        for child in self.children:
            if child.status in (Status.SUCCESS, Status.FAILURE):
                continue  # finished children are not re-run within one activation
            yield from child.tick()
        succeeded = sum(c.status is Status.SUCCESS for c in self.children)
        failed = sum(c.status is Status.FAILURE for c in self.children)
        new_status = Status.RUNNING
        if succeeded >= self.required:
            new_status = Status.SUCCESS
        elif (failed and self.policy_name != "n") or len(self.children) - failed < self.required:
            new_status = Status.FAILURE
        if new_status is not Status.RUNNING:
            self.stop(new_status)
        self.status = new_status
        yield self

    def stop(self, new_status: Status = Status.INVALID) -> None:
        for child in self.children:
            if child.status is Status.RUNNING:
                child.stop(Status.INVALID)
        if new_status is Status.INVALID:
            for child in self.children:
                if child.status is not Status.INVALID:
                    child.stop(Status.INVALID)
        self.terminate(new_status)
        self.status = new_status
        self.iterator = self.tick()


# ------------------------------------------------------------------------------ decorators


class _Decorator(RuntimeNode, py_trees.decorators.Decorator):
    def __init__(self, name: str, child: Behaviour, node_id: str) -> None:
        super().__init__(name=name, child=child)
        self.node_id = node_id

    def setup(self, **kwargs: Any) -> None:
        self._take_runtime(kwargs)

    def update(self) -> Status:
        # Our decorators implement tick() themselves; update() is never reached through it.
        return self.decorated.status

    def _finish(self, status: Status) -> Iterator[Behaviour]:
        self.stop(status)
        yield self


class Guard(_Decorator):
    """Check ``conditions`` every tick before the child; a trip halts the child and FAILS."""

    def __init__(
        self,
        name: str,
        conditions: Sequence[Condition[Any]],
        child: Behaviour,
        node_id: str,
        energy: bool = False,
    ) -> None:
        super().__init__(name, child, node_id)
        self.conditions = list(conditions)
        self.energy = energy
        #: True while this guard's conditions hold in the current activation (energy zone).
        self.holding = False
        self.last_trip: ConditionResult | None = None

    def evaluate(self) -> tuple[Condition[Any], ConditionResult] | None:
        """The first failing condition with its result, or None when all hold."""
        for condition in self.conditions:
            try:
                result = condition.check(self.runtime)
            except Exception as exc:
                result = ConditionResult(False, f"{type(exc).__name__}: {exc}")
            if not result.ok:
                return condition, result
        return None

    def tick(self) -> Iterator[Behaviour]:
        if self.status is not Status.RUNNING:
            self.initialise()
        trip = self.evaluate()
        if trip is not None:
            condition, result = trip
            self.holding = False
            self.last_trip = result
            self._event("guard.trip", condition=condition.name, reason=result.reason,
                        values=result.values)
            self.end_reason = f"guard {condition.name} tripped: {result.reason}"
            if self.decorated.status is Status.RUNNING:
                self.decorated.stop(Status.INVALID)
            yield from self._finish(Status.FAILURE)
            return
        self.holding = True
        yield from self.decorated.tick()
        status = self.decorated.status
        if status is not Status.RUNNING:
            self.stop(status)
        self.status = status
        yield self

    def terminate(self, new_status: Status) -> None:
        self.holding = False


class Timeout(_Decorator):
    """FAIL (child safely stopped) once the child has run ``duration`` of active time."""

    def __init__(self, name: str, duration: float, child: Behaviour, node_id: str) -> None:
        super().__init__(name, child, node_id)
        self.duration = duration
        self._started_at = 0.0

    def initialise(self) -> None:
        self._started_at = self.runtime.active_time()

    def elapsed(self) -> float:
        return self.runtime.active_time() - self._started_at

    def tick(self) -> Iterator[Behaviour]:
        if self.status is not Status.RUNNING:
            self.initialise()
        if self.elapsed() >= self.duration:
            yield from self._expire()
            return
        yield from self.decorated.tick()
        status = self.decorated.status
        if status is Status.RUNNING and self.elapsed() >= self.duration:
            yield from self._expire()
            return
        if status is not Status.RUNNING:
            self.stop(status)
        self.status = status
        yield self

    def _expire(self) -> Iterator[Behaviour]:
        self._event("timeout.expired", duration_s=self.duration, elapsed_s=self.elapsed())
        self.end_reason = f"timeout after {self.duration:g} s"
        if self.decorated.status is Status.RUNNING:
            self.decorated.stop(Status.INVALID)
        yield from self._finish(Status.FAILURE)


class Repeat(_Decorator):
    """Run the child ``count`` times, or until ``until`` holds; each pass is a round."""

    def __init__(
        self,
        name: str,
        child: Behaviour,
        node_id: str,
        count: int | None = None,
        until: Condition[Any] | None = None,
        max_repetitions: int = 20,
    ) -> None:
        super().__init__(name, child, node_id)
        if (count is None) == (until is None):
            raise ValueError("repeat needs exactly one of count or until")
        self.count = count
        self.until = until
        self.max_repetitions = max_repetitions
        self.passes = 0
        self._round_open = False

    def initialise(self) -> None:
        self.passes = 0
        self._round_open = False

    def tick(self) -> Iterator[Behaviour]:
        if self.status is not Status.RUNNING:
            self.initialise()
        starting = self.passes == 0 and not self._round_open
        if self.until is not None and starting:
            result = self.until.check(self.runtime)
            if result.ok:
                # Nothing to do: already true. The values say why, for the audit log.
                self._event("repeat.until", passes=self.passes, values=result.values)
                yield from self._finish(Status.SUCCESS)
                return
        if not self._round_open:
            self._round_open = True
            self.runtime.start_round(self.name)
        yield from self.decorated.tick()
        status = self.decorated.status
        if status is Status.RUNNING:
            self.status = Status.RUNNING
            yield self
            return
        self._round_open = False
        self._event("round.end", round=self.runtime.round, status=status.value)
        if status is Status.FAILURE:
            yield from self._finish(Status.FAILURE)
            return
        self.passes += 1
        # The child's SUCCESS must not carry into its next pass: reset it for a fresh start.
        self.decorated.stop(Status.INVALID)
        if self.count is not None and self.passes >= self.count:
            yield from self._finish(Status.SUCCESS)
            return
        if self.until is not None:
            result = self.until.check(self.runtime)
            if result.ok:
                # What the run's end rests on (e.g. "separated"): its evidence, in the log.
                self._event("repeat.until", passes=self.passes, values=result.values)
                yield from self._finish(Status.SUCCESS)
                return
            if self.passes >= self.max_repetitions:
                self._event("repeat.exhausted", passes=self.passes, reason=result.reason)
                self.end_reason = f"not done after {self.passes} repetitions: {result.reason}"
                yield from self._finish(Status.FAILURE)
                return
        self.status = Status.RUNNING
        yield self


class Retry(RuntimeNode, py_trees.composites.Composite):
    """Up to ``attempts`` tries of ``child``; ``recovery`` (if any) and a backoff in between.

    A failed recovery fails the retry: a robot that cannot get back to a known state must not
    try again. A FAULT is never retried.
    """

    def __init__(
        self,
        name: str,
        attempts: int,
        child: Behaviour,
        node_id: str,
        recovery: Behaviour | None = None,
        backoff: float = 0.0,
    ) -> None:
        children = [child] + ([recovery] if recovery is not None else [])
        super().__init__(name=name, children=children)
        self.attempts = attempts
        self.child = child
        self.recovery = recovery
        self.backoff = backoff
        self.node_id = node_id
        self.attempt = 0
        self._phase = "child"
        self._wait_until = 0.0

    def setup(self, **kwargs: Any) -> None:
        self._take_runtime(kwargs)

    def initialise(self) -> None:
        self.attempt = 1
        self._phase = "child"

    def tick(self) -> Iterator[Behaviour]:
        if self.status is not Status.RUNNING:
            for c in self.children:
                if c.status is not Status.INVALID:
                    c.stop(Status.INVALID)
            self.initialise()
        for _ in itertools.count():
            if self._phase == "backoff":
                if self.runtime.active_time() < self._wait_until:
                    self.status = Status.RUNNING
                    yield self
                    return
                self._phase = "child"
                self.child.stop(Status.INVALID)
            node = self.child if self._phase == "child" else self.recovery
            assert node is not None
            yield from node.tick()
            if node.status is Status.RUNNING:
                self.status = Status.RUNNING
                yield self
                return
            if self._phase == "child":
                if node.status is Status.SUCCESS:
                    yield from self._done(Status.SUCCESS)
                    return
                if self._faulted() or self.attempt >= self.attempts:
                    self.end_reason = f"failed {self.attempt} of {self.attempts} attempts"
                    yield from self._done(Status.FAILURE)
                    return
                self._event("retry.failed_attempt", attempt=self.attempt, of=self.attempts)
                self.attempt += 1
                if self.recovery is not None:
                    self.recovery.stop(Status.INVALID)
                    self._phase = "recovery"
                    continue  # recovery starts in this same tick
            elif node.status is Status.FAILURE:
                self._event("retry.recovery_failed", attempt=self.attempt)
                self.end_reason = f"recovery failed after attempt {self.attempt - 1}"
                yield from self._done(Status.FAILURE)
                return
            self._wait_until = self.runtime.active_time() + self.backoff
            self._phase = "backoff"
        raise AssertionError("unreachable")  # pragma: no cover

    def _done(self, status: Status) -> Iterator[Behaviour]:
        self.stop(status)
        yield self

    def stop(self, new_status: Status = Status.INVALID) -> None:
        for c in self.children:
            if c.status is Status.RUNNING:
                c.stop(Status.INVALID)
        self.terminate(new_status)
        self.status = new_status
        self.iterator = self.tick()


class ConditionLeaf(RuntimeNode, Behaviour):
    """A condition as a leaf: SUCCESS while it holds, FAILURE (with the reason) otherwise."""

    def __init__(self, name: str, condition: Condition[Any], node_id: str) -> None:
        super().__init__(name=name)
        self.condition = condition
        self.node_id = node_id
        self.last: ConditionResult | None = None

    def setup(self, **kwargs: Any) -> None:
        self._take_runtime(kwargs)

    def update(self) -> Status:
        previous = self.last
        try:
            self.last = self.condition.check(self.runtime)
        except Exception as exc:
            self.last = ConditionResult(False, f"{type(exc).__name__}: {exc}")
        # A leaf decides which branch runs (a regrasp, a round, a look), so the audit log says
        # what it held on; only when its outcome or reason changes, as a leaf polled by a
        # running selector is checked every tick.
        if previous is None or (previous.ok, previous.reason) != (self.last.ok, self.last.reason):
            self._event("condition.result", ok=self.last.ok,
                        reason=self.last.reason, values=self.last.values)
        return Status.SUCCESS if self.last.ok else Status.FAILURE


def ancestors(node: Behaviour) -> Iterator[Behaviour]:
    current = node.parent
    while current is not None:
        yield current
        current = current.parent


def energy_guard_of(node: Behaviour) -> Guard | None:
    """The holding energy guard above ``node``, if any (DESIGN §8.7 "inside the branch")."""
    for ancestor in ancestors(node):
        if isinstance(ancestor, Guard) and ancestor.energy and ancestor.holding:
            return ancestor
    return None


def in_energy_zone(node: Behaviour) -> bool:
    """True while an energy guard above ``node`` holds."""
    return energy_guard_of(node) is not None
