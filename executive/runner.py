"""The tick loop: a fixed rate on an injected clock, safety checks before every tick.

One iteration (:meth:`Runner.tick_once`)::

    1. copy the newest Scene onto the blackboard (every node of the tick sees the same one)
    2. the energy controller re-checks its interlocks (energy off at once if one fails)
    3. the safety monitors run; a trip is a latched FAULT, which makes the hardware safe
    4. if the supervisor is running: tick the tree; its SUCCESS/FAILURE ends the run
    5. if the run was aborted or faulted: halt the tree (every running skill safe-stopped)
    6. the energy controller drops requests that were not renewed during this tick
    7. node status changes go to the audit log

An exception anywhere in the tick is a FAULT, never a crash with energy on. ``SIGINT`` during
:meth:`Runner.run` takes the abort path.

Deadline overruns (the tick finishing after the next tick was due on the run clock) are logged
and counted; with the twin's clock time only moves in ``sleep_until``, so overruns there mean
the host is slower than the simulated rate, which the per-tick compute times show instead.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import FrameType
from typing import Any

from py_trees.behaviour import Behaviour
from py_trees.common import Status

from executive.builder import BuiltTree
from executive.conditions import ConditionResult
from executive.energy import EnergyRequest, InterlockResult
from executive.nodes import energy_guard_of
from executive.runtime import Runtime
from executive.supervisor import CommandSource, RunState, Supervisor

#: A safety monitor: checked before every tick; a failing result is a latched FAULT.
Monitor = Callable[[Runtime], ConditionResult]


@dataclass
class TickStats:
    ticks: int = 0
    overruns: int = 0
    compute_s: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        if not self.compute_s:
            return {"ticks": 0, "overruns": 0}
        ordered = sorted(self.compute_s)
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "compute_p50_ms": 1e3 * ordered[len(ordered) // 2],
            "compute_max_ms": 1e3 * ordered[-1],
        }


class Runner:
    """Runs a built tree under a supervisor on the runtime's clock."""

    def __init__(
        self,
        built: BuiltTree,
        runtime: Runtime,
        supervisor: Supervisor,
        *,
        rate_hz: float = 10.0,
        monitors: Sequence[tuple[str, Monitor]] = (),
        on_tick: Callable[[Runner], None] | None = None,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.built = built
        self.runtime = runtime
        self.supervisor = supervisor
        self.period = 1.0 / rate_hz
        self.monitors = list(monitors)
        self.on_tick = on_tick
        self.stats = TickStats()
        #: Also wait for the wall clock (``--realtime``): with the twin's clock, a run then
        #: unfolds at the speed it would on the robot, for people watching it.
        self.pace_to_wall_clock = False
        self._statuses: dict[str, Status] = {}
        self._is_set_up = False
        runtime.attach(supervisor)

    # ----------------------------------------------------------------------------- setup

    def setup(self) -> None:
        """Hand the runtime to every node and install the executive's energy interlocks."""
        if self._is_set_up:
            return
        for node_id, node in self.built.nodes.items():
            self.runtime.register_node(node_id, node)
        self.built.tree.setup(runtime=self.runtime)
        energy = self.runtime.energy
        energy.add_interlock("supervisor_running", self._interlock_running)
        energy.add_interlock("inside_energy_guard", self._interlock_zone)
        self._is_set_up = True

    def _interlock_running(self, request: EnergyRequest) -> InterlockResult:
        state = self.supervisor.state
        return InterlockResult(state is RunState.RUNNING, {"state": state.value})

    def _interlock_zone(self, request: EnergyRequest) -> InterlockResult:
        node = self.runtime.node(request.requester)
        guard = energy_guard_of(node) if node is not None else None
        inside = guard is not None
        return InterlockResult(inside, {
            "requester": request.requester,
            "inside": inside,
            "guard": getattr(guard, "node_id", None),
        })

    # ------------------------------------------------------------------------------ tick

    @property
    def root(self) -> Behaviour:
        return self.built.root

    def tick_once(self) -> RunState:
        self.setup()
        runtime, supervisor = self.runtime, self.supervisor
        # Every record of this tick carries its index, so "within the same tick" is provable
        # from the audit log alone; records from other threads carry the tick in progress.
        set_context = getattr(runtime.events, "set_context", None)
        if set_context is not None:
            set_context(tick=self.stats.ticks)
        started = time.perf_counter()
        try:
            runtime.refresh_scene()
            runtime.energy.check()
            if supervisor.state is RunState.RUNNING:
                self._run_monitors()
            if supervisor.state is RunState.RUNNING:
                self.built.tree.tick()
                self._finish_if_done()
        except Exception as exc:
            runtime.fault("runner", f"{type(exc).__name__}: {exc}")
        if supervisor.state in (RunState.ABORTED, RunState.FAULTED):
            self.halt(supervisor.state.value)
        try:
            runtime.energy.end_tick()
        except Exception as exc:
            runtime.fault("energy", f"end_tick: {type(exc).__name__}: {exc}")
        self._log_transitions()
        self.stats.ticks += 1
        self.stats.compute_s.append(time.perf_counter() - started)
        if self.on_tick is not None:
            self.on_tick(self)
        return supervisor.state

    def _run_monitors(self) -> None:
        for name, monitor in self.monitors:
            try:
                result = monitor(self.runtime)
            except Exception as exc:
                result = ConditionResult(False, f"{type(exc).__name__}: {exc}")
            if not result.ok:
                self.runtime.events.event("monitor.trip", monitor=name, reason=result.reason,
                                          values=result.values)
                self.runtime.fault(f"monitor:{name}", result.reason)
                return

    def _finish_if_done(self) -> None:
        status = self.root.status
        if status is Status.SUCCESS:
            self.supervisor.finish(True, "tree succeeded")
        elif status is Status.FAILURE:
            self.supervisor.finish(False, self._failure_reason())

    def _failure_reason(self) -> str:
        """The deepest failed node with a reason of its own on the root's failure path, for the
        run-end record.

        Only a node whose ancestors all failed too caused the root's failure: a node keeps its
        last status after its parent moved on, so a FAILURE under a ``force_success``, a
        selector that then succeeded, or an earlier pass is no cause (`make run`'s seed 30 ended
        on an exhausted repeat, and the record named a re-tension that had failed under a
        ``force_success`` passes before).
        """
        for node in self.root.iterate():  # children before their parents
            detail = getattr(node, "end_reason", "")
            if node.status is Status.FAILURE and detail and _ancestors_failed(node):
                return f"{getattr(node, 'node_id', node.name)}: {detail}"
        return "tree failed"

    def halt(self, reason: str) -> None:
        """Stop every running node (safe stop on each); idempotent."""
        if self.root.status is not Status.RUNNING:
            return
        self.runtime.extras["halting"] = True
        try:
            self.root.stop(Status.INVALID)
        except Exception as exc:
            self.runtime.events.event("runner.halt_error", error=repr(exc))
            self.runtime.make_safe(f"halt error: {exc!r}")
        finally:
            self.runtime.extras["halting"] = False
        self.runtime.events.event("tree.halted", reason=reason)

    def _log_transitions(self) -> None:
        for node in self.root.iterate():
            node_id = getattr(node, "node_id", node.name)
            previous = self._statuses.get(node_id, Status.INVALID)
            if node.status is not previous:
                self._statuses[node_id] = node.status
                self.runtime.events.event("node.status", node=node_id, old=previous.value,
                                          new=node.status.value)

    # ------------------------------------------------------------------------------- run

    def run(self, max_duration: float | None = None) -> RunState:
        """Start (if idle) and tick until a terminal state; ``max_duration`` aborts a run."""
        self.setup()
        clock = self.runtime.clock
        if self.supervisor.state is RunState.IDLE:
            self.supervisor.start(CommandSource.EXECUTIVE)
        start = clock.now()
        wall_start = time.monotonic()
        deadline = start
        previous_handler = self._install_sigint()
        try:
            while not self.supervisor.state.terminal:
                self.tick_once()
                if self.supervisor.state.terminal:
                    break
                if max_duration is not None and clock.now() - start >= max_duration:
                    self.supervisor.abort(CommandSource.EXECUTIVE,
                                          f"max duration {max_duration:.1f} s reached")
                    self.tick_once()  # halts the tree under the abort
                    break
                deadline += self.period
                now = clock.now()
                if now > deadline:
                    self.stats.overruns += 1
                    self.runtime.events.event("tick.overrun", late_s=now - deadline)
                    deadline = now
                clock.sleep_until(deadline)
                if self.pace_to_wall_clock:
                    lag = (deadline - start) - (time.monotonic() - wall_start)
                    if lag > 0:
                        time.sleep(lag)
        finally:
            self._restore_sigint(previous_handler)
            self.halt("run ended")
            self.runtime.make_safe("run ended")
        return self.supervisor.state

    def _install_sigint(self) -> Any:
        if threading.current_thread() is not threading.main_thread():
            return None

        def on_sigint(signum: int, frame: FrameType | None) -> None:
            self.supervisor.abort(CommandSource.SIGNAL, "SIGINT")

        return signal.signal(signal.SIGINT, on_sigint)

    @staticmethod
    def _restore_sigint(previous: Any) -> None:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)


def _ancestors_failed(node: Behaviour) -> bool:
    parent = node.parent
    while parent is not None:
        if parent.status is not Status.FAILURE:
            return False
        parent = parent.parent
    return True
