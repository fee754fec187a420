"""What a running tree's nodes are given in ``setup()``: devices, perception, blackboard, clock.

The runtime is also where three guarantees of the lifecycle contract (DESIGN §6) are enforced,
because they concern the devices rather than any one node:

* **The command gate.** Every arm command and energy request passes :meth:`Runtime.gate` first.
  It refuses while the supervisor is not running (paused, aborted, faulted), so nothing moves
  after an abort until reset, whichever node tries.
* **Preemption before command.** py_trees' selector ticks a higher-priority branch *before* it
  stops the running lower-priority one, so the new branch could command an arm the old branch
  still drives. Our selector registers the running branch as *preemptible* while it ticks the
  branches above it; the first command from outside that branch stops it (safe stop included)
  before the command is let through.
* **Make safe.** :meth:`Runtime.make_safe` forces energy off and holds every arm, from any
  thread, at any instant. Abort, pause and fault all call it before they return.

Active time (:meth:`Runtime.active_time`) stops while the supervisor is paused, so a timeout
measures how long a node *ran*, and a pause never turns into a timeout failure on resume.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy.typing as npt

from executive.blackboard import SCENE_KEY, Blackboard
from executive.clock import Clock
from executive.errors import CommandInhibited
from executive.events import EventSink, NullSink
from executive.supervisor import RunState, Supervisor
from perception.scene import BoundaryPriorSink, Scene, SceneSource

if TYPE_CHECKING:
    import py_trees

    from executive.deadman import Deadman
    from executive.energy import EnergyController
    from executive.motion import ArmDriver
    from executive.visual import VisualCorrection


@dataclass
class _Preemptible:
    branch: py_trees.behaviour.Behaviour
    stop: Callable[[], None]
    fired: bool = False


@dataclass
class Runtime:
    """Shared services of one run. Built by the runner; handed to every node's ``setup()``."""

    clock: Clock
    arms: Mapping[str, ArmDriver]
    energy: EnergyController
    blackboard: Blackboard
    events: EventSink = field(default_factory=NullSink)
    perception: SceneSource | None = None
    supervisor: Supervisor | None = None
    #: Anything backend-specific a skill may need (e.g. the twin's ground truth for metrics).
    extras: dict[str, Any] = field(default_factory=dict)
    #: Per arm, the vision-based correction of its kinematic bias (executive.visual).
    visual: dict[str, VisualCorrection] = field(default_factory=dict)
    #: The operator's dead-man switch (executive.deadman); gates energy only when required.
    deadman: Deadman | None = None

    def __post_init__(self) -> None:
        self._nodes: dict[str, py_trees.behaviour.Behaviour] = {}
        self._preemptible: list[_Preemptible] = []
        self._lock = threading.RLock()
        self._paused_total = 0.0
        self._paused_since: float | None = None
        self._round = 0
        self._round_listeners: list[Callable[[int, str], None]] = []

    # ----------------------------------------------------------------------- supervision

    def attach(self, supervisor: Supervisor) -> None:
        self.supervisor = supervisor
        supervisor.add_listener(self._on_state)

    def _on_state(self, old: RunState, new: RunState, reason: str) -> None:
        now = self.clock.now()
        if new is RunState.PAUSED and self._paused_since is None:
            self._paused_since = now
        elif old is RunState.PAUSED and self._paused_since is not None:
            self._paused_total += now - self._paused_since
            self._paused_since = None

    def active_time(self) -> float:
        """Run-clock time minus the time spent paused."""
        now = self.clock.now()
        paused = self._paused_total
        if self._paused_since is not None:
            paused += now - self._paused_since
        return now - paused

    def make_safe(self, reason: str) -> None:
        """Energy off and every arm held, now. Callable from any thread; never raises.

        Each device is made safe independently: a failing arm must not keep energy on, and a
        failing energy unit must not keep an arm moving.
        """
        failures: list[str] = []
        try:
            self.energy.force_off(reason)
        except Exception as exc:
            failures.append(f"energy: {exc!r}")
        for name, arm in self.arms.items():
            try:
                # Ungated on purpose: holding is the safe action, allowed in every state, and
                # must not run preemptions on the operator's thread.
                arm.safe_hold(reason)
            except Exception as exc:
                failures.append(f"{name}: {exc!r}")
        self.events.event("safety.make_safe", reason=reason, failures=failures)

    def release(self, reason: str) -> None:
        """Lift the energy inhibit latched by make_safe (resume, reset)."""
        self.energy.clear_inhibit(reason)

    def fault(self, source: str, reason: str) -> None:
        """A FAULT: latched in the supervisor, which makes safe before returning."""
        self.events.event("safety.fault", node=source, reason=reason)
        if self.supervisor is not None:
            self.supervisor.fault(f"{source}: {reason}")
        else:
            self.make_safe(f"fault in {source}: {reason}")

    # ------------------------------------------------------------------------ the gate

    def gate(self, device: str, owner: str) -> None:
        """Called before every device command. Raises :class:`CommandInhibited`."""
        supervisor = self.supervisor
        if supervisor is not None and not supervisor.motion_allowed:
            raise CommandInhibited(
                f"{device}: command from {owner} refused: run is {supervisor.state.value}"
            )
        self._run_preemptions(owner)

    def register_node(self, node_id: str, node: py_trees.behaviour.Behaviour) -> None:
        if node_id in self._nodes:
            raise ValueError(f"duplicate node id {node_id!r}")
        self._nodes[node_id] = node

    def node(self, node_id: str) -> py_trees.behaviour.Behaviour | None:
        return self._nodes.get(node_id)

    def nodes(self) -> Mapping[str, py_trees.behaviour.Behaviour]:
        """Every node of the running tree by id (empty until the runner is set up)."""
        return MappingProxyType(self._nodes)

    @contextmanager
    def preemptible(
        self, branch: py_trees.behaviour.Behaviour, stop: Callable[[], None]
    ) -> Iterator[_Preemptible]:
        """While inside, a command from outside ``branch`` first calls ``stop``."""
        entry = _Preemptible(branch, stop)
        with self._lock:
            self._preemptible.append(entry)
        try:
            yield entry
        finally:
            with self._lock:
                self._preemptible.remove(entry)

    def _run_preemptions(self, owner: str) -> None:
        node = self._nodes.get(owner)
        with self._lock:
            due = [
                p for p in self._preemptible
                if not p.fired and (node is None or not _is_within(node, p.branch))
            ]
            for p in due:
                p.fired = True
        for p in due:
            self.events.event("node.preempt", branch=p.branch.name, by=owner)
            p.stop()

    # -------------------------------------------------------------------------- rounds

    def start_round(self, label: str) -> int:
        """A new dissection round: resets per-round energy accounting."""
        self._round += 1
        self.energy.start_round(f"{label}#{self._round}")
        self.events.event("round.start", round=self._round, label=label)
        for listener in self._round_listeners:
            listener(self._round, label)
        return self._round

    @property
    def round(self) -> int:
        return self._round

    def add_round_listener(self, listener: Callable[[int, str], None]) -> None:
        self._round_listeners.append(listener)

    # ------------------------------------------------------------------------ perception

    def refresh_scene(self) -> Scene | None:
        """Copy the newest Scene onto the blackboard: every node of one tick sees the same."""
        scene = self.perception.latest() if self.perception is not None else None
        self.blackboard.write(SCENE_KEY, scene, "runner")
        for correction in self.visual.values():
            correction.update(scene)
        return scene

    @property
    def scene(self) -> Scene | None:
        value = self.blackboard.read(SCENE_KEY)
        return value if isinstance(value, Scene) else None

    def set_boundary_prior(self, points: npt.ArrayLike | None) -> bool:
        """Tell perception where the boundary is attached (:class:`BoundaryPriorSink`), for
        the frames it processes from now on; ``False`` when the source takes no such advice."""
        if not isinstance(self.perception, BoundaryPriorSink):
            return False
        self.perception.set_boundary_prior(points)
        return True


def _is_within(node: py_trees.behaviour.Behaviour, branch: py_trees.behaviour.Behaviour) -> bool:
    current: py_trees.behaviour.Behaviour | None = node
    while current is not None:
        if current is branch:
            return True
        current = current.parent
    return False
