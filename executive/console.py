"""The supervision console: ``surgex run … --console``, a terminal UI over a running tree.

What the surgeon sees: the run's state, the tree with every node's status, the current round,
the boundary deviation of the newest Scene, the energy (on or off, holder, mode, on-times,
inhibit), every guard's last evaluation (holding, or tripped and why), the confirmations waiting
for a go-ahead, and the latest audit events. Keys: space (or ``p``) pauses or resumes, ``a``,
Esc or Ctrl+C aborts, ``c`` confirms the oldest pending confirmation, ``r`` resets, ``d`` held
down holds the dead-man switch (executive.deadman; the energy panel shows it), ``q`` quits once
the run has ended.

Threads, and why the UI cannot change how a run behaves:

* The tick loop runs in its own thread (:meth:`Session.run`, unchanged). The UI thread never
  touches the tree: :class:`RunMonitor` takes a :class:`TreeView` in the tick thread, from the
  runner's ``on_tick`` hook at the end of every tick, and swaps it in under a lock; the UI
  reads the latest one. Supervisor state, pending confirmations and the energy are read live
  through their own thread-safe accessors, so an abort shows at once, not one tick later.
* Audit events reach the UI through the recorder's console stream (:class:`EventFeed`, a
  locked ring of the recorder's human-readable lines) — the same filter as the plain console.
* Keys go through :class:`~executive.operator_input.CommandDispatcher`, the path every text
  input takes, with source ``console``. The key handler calls the supervisor in the UI thread,
  so an abort makes the hardware safe before the key handler returns.
* Closing the console while the run is in progress aborts the run (source ``executive``):
  a run never goes on unsupervised behind a closed UI.

The monitor and the views are plain Python (no textual); only :class:`SupervisionConsole`
needs ``textual``.
"""

from __future__ import annotations

import collections
import contextlib
import io
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import FrameType
from typing import TYPE_CHECKING, Any, ClassVar

from py_trees.behaviour import Behaviour
from py_trees.common import Status
from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding, BindingType
from textual.containers import Horizontal, Vertical
from textual.timer import Timer
from textual.widgets import Footer, Static

from executive.deadman import DEADMAN_INTERLOCK
from executive.nodes import (
    ConditionLeaf,
    Guard,
    Parallel,
    Repeat,
    Retry,
    Selector,
    Sequence_,
    Timeout,
)
from executive.operator_input import Command, CommandDispatcher, ParsedCommand
from executive.recorder import RecorderClosedError
from executive.runner import Runner
from executive.supervisor import CommandSource, RunState

if TYPE_CHECKING:
    from executive.runtime import Runtime
    from executive.session import Session

# ---------------------------------------------------------------------------------- the feed


class EventFeed(io.StringIO):
    """The recorder's console stream for the UI: keeps the latest lines, from any thread.

    Pass it as ``console=`` to :meth:`Session.create`; the recorder writes one line per
    console-worthy event. Operator answers (:meth:`say`) are kept in the same ring, marked
    ``»``, so the operator sees them in order with the events they caused.
    """

    def __init__(self, keep: int = 200) -> None:
        super().__init__()
        self._lines: collections.deque[str] = collections.deque(maxlen=keep)
        self._partial = ""
        self._lock = threading.Lock()
        self._count = 0

    def write(self, text: str) -> int:
        with self._lock:
            self._partial += text
            *lines, self._partial = self._partial.split("\n")
            for line in lines:
                self._lines.append(line)
                self._count += 1
        return len(text)

    def flush(self) -> None:
        pass

    def say(self, message: str) -> None:
        self.write(f"» {message}\n")

    def latest(self, n: int) -> list[str]:
        with self._lock:
            return list(self._lines)[-n:]

    @property
    def count(self) -> int:
        """Lines written so far (for a UI to notice that something new arrived)."""
        with self._lock:
            return self._count


# -------------------------------------------------------------------------------- the views


@dataclass(frozen=True)
class NodeView:
    node_id: str
    name: str
    kind: str
    depth: int
    status: str  # py_trees Status value: INVALID, RUNNING, SUCCESS, FAILURE


@dataclass(frozen=True)
class GuardView:
    """A guard's last evaluation: ``holding``, ``tripped`` (with the reason), ``passed`` (its
    child finished while it held), or ``not evaluated``."""

    node_id: str
    energy: bool
    verdict: str
    reason: str = ""


@dataclass(frozen=True)
class TreeView:
    """What only the tick thread may read: the tree, the round, the Scene of the last tick."""

    t: float
    ticks: int
    round: int
    nodes: tuple[NodeView, ...]
    guards: tuple[GuardView, ...]
    deviation_mm: float | None
    deviation_max_mm: float | None
    scene_age_s: float | None


@dataclass(frozen=True)
class EnergyView:
    on: bool
    holder: str | None
    mode: str | None
    on_for_s: float  # the activation in progress
    round_on_s: float
    total_on_s: float
    activations: int
    inhibited: str | None
    #: the dead-man switch: "held", "released", "not refreshed" or None (no switch in the run)
    deadman: str | None = None
    deadman_required: bool = False


@dataclass(frozen=True)
class ConfirmationView:
    ident: int
    node: str
    message: str


@dataclass(frozen=True)
class RunSnapshot:
    """Everything the console shows, at one instant."""

    state: RunState
    reason: str
    autonomy: str
    tree: TreeView
    energy: EnergyView
    confirmations: tuple[ConfirmationView, ...]


_KINDS: tuple[tuple[type, str], ...] = (
    (Sequence_, "sequence"), (Selector, "selector"), (Parallel, "parallel"), (Guard, "guard"),
    (Timeout, "timeout"), (Repeat, "repeat"), (Retry, "retry"), (ConditionLeaf, "condition"),
)


def _kind(node: Behaviour) -> str:
    for cls, label in _KINDS:
        if isinstance(node, cls):
            return "energy guard" if isinstance(node, Guard) and node.energy else label
    return type(node).__name__  # a skill's class, or a py_trees decorator (Inverter, …)


def _walk(node: Behaviour, depth: int = 0) -> Iterator[tuple[int, Behaviour]]:
    yield depth, node
    for child in node.children:
        yield from _walk(child, depth + 1)


def _guard_view(guard: Guard) -> GuardView:
    node_id = getattr(guard, "node_id", guard.name)
    if guard.holding:
        return GuardView(node_id, guard.energy, "holding")
    trip = guard.last_trip
    if guard.status is Status.FAILURE and trip is not None:
        return GuardView(node_id, guard.energy, "tripped", trip.reason)
    if guard.status is Status.SUCCESS:
        return GuardView(node_id, guard.energy, "passed")
    if trip is not None:  # stopped since, but its last evaluation was a trip
        return GuardView(node_id, guard.energy, "tripped", trip.reason)
    return GuardView(node_id, guard.energy, "not evaluated")


class RunMonitor:
    """Thread-safe snapshots of a run for a UI.

    Chains itself onto ``runner.on_tick`` (keeping the hook already there), so the tree is read
    in the tick thread, at the end of each tick, and never while a tick runs. Call
    :meth:`capture` yourself only where no tick can run (before the run, after it ended).
    """

    def __init__(self, runner: Runner) -> None:
        self.runner = runner
        self.runtime = runner.runtime
        self.supervisor = runner.supervisor
        self._changed = threading.Condition()
        self._tree: TreeView | None = None
        self._version = 0  # bumped at every capture and state change; wait_for watches it
        previous = runner.on_tick

        def on_tick(ticked: Runner) -> None:
            if previous is not None:
                previous(ticked)
            self.capture()

        runner.on_tick = on_tick
        # Supervisor listeners run in the commanding thread, inside the supervisor's lock:
        # notify only, never call back into the supervisor from here.
        self.supervisor.add_listener(lambda old, new, reason: self._notify())
        self.capture()

    def capture(self) -> TreeView:
        """Read the tree now (tick thread, or while no tick runs) and publish the view."""
        runtime = self.runtime
        now = runtime.clock.now()
        nodes: list[NodeView] = []
        guards: list[GuardView] = []
        for depth, node in _walk(self.runner.root):
            node_id = getattr(node, "node_id", node.name)
            nodes.append(NodeView(node_id, node.name, _kind(node), depth, node.status.value))
            if isinstance(node, Guard):
                guards.append(_guard_view(node))
        scene = runtime.scene
        deviation = scene.boundary_deviation if scene is not None else None
        deviation_max = scene.boundary_deviation_max if scene is not None else None
        view = TreeView(
            t=now,
            ticks=self.runner.stats.ticks,
            round=runtime.round,
            nodes=tuple(nodes),
            guards=tuple(guards),
            deviation_mm=None if deviation is None else 1e3 * deviation,
            deviation_max_mm=None if deviation_max is None else 1e3 * deviation_max,
            scene_age_s=None if scene is None else now - scene.stamp,
        )
        with self._changed:
            self._tree = view
            self._version += 1
            self._changed.notify_all()
        return view

    def snapshot(self) -> RunSnapshot:
        """The latest tree view with the live supervisor and energy state; any thread."""
        with self._changed:
            tree = self._tree
        assert tree is not None  # captured at construction
        energy = self.runtime.energy
        stats = energy.stats
        mode = energy.mode
        supervisor = self.supervisor
        return RunSnapshot(
            state=supervisor.state,
            reason=supervisor.reason,
            autonomy=supervisor.autonomy.value,
            tree=tree,
            energy=EnergyView(
                on=energy.is_on,
                holder=energy.holder,
                mode=None if mode is None else mode.value,
                on_for_s=0.0 if stats.on_since is None else self.runtime.clock.now()
                - stats.on_since,
                round_on_s=stats.round_on,
                total_on_s=stats.total_on,
                activations=stats.activations,
                inhibited=energy.inhibited,
                deadman=_deadman_word(self.runtime),
                deadman_required=DEADMAN_INTERLOCK in energy.interlock_names,
            ),
            confirmations=tuple(
                ConfirmationView(c.ident, c.node, c.message)
                for c in supervisor.pending_confirmations
            ),
        )

    def wait_for(self, predicate: Callable[[RunSnapshot], bool], timeout: float) -> bool:
        """Block until ``predicate(snapshot)`` holds, re-checked after every tick and command.

        The predicate runs without the monitor's lock: a snapshot takes the supervisor's and
        the energy controller's locks, and a supervisor listener takes the monitor's lock
        while holding the supervisor's, so holding both here could deadlock.
        """
        deadline = time.monotonic() + timeout
        while True:
            with self._changed:
                seen = self._version
            if predicate(self.snapshot()):
                return True
            with self._changed:
                while self._version == seen:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return False
                    self._changed.wait(remaining)

    def _notify(self) -> None:
        with self._changed:
            self._version += 1
            self._changed.notify_all()


# ------------------------------------------------------------------------------- rendering

_STATE_STYLE = {
    RunState.IDLE: "bold white on grey37",
    RunState.RUNNING: "bold black on green",
    RunState.PAUSED: "bold black on yellow",
    RunState.ABORTED: "bold white on red",
    RunState.FAULTED: "bold white on dark_red",
    RunState.SUCCEEDED: "bold black on bright_green",
    RunState.FAILED: "bold white on magenta",
}
_STATUS_STYLE = {"RUNNING": "bold cyan", "SUCCESS": "green", "FAILURE": "red", "INVALID": "dim"}
_STATUS_MARK = {"RUNNING": "▶", "SUCCESS": "✓", "FAILURE": "✗", "INVALID": "·"}


def render_status(s: RunSnapshot) -> Text:
    text = Text()
    text.append(f" {s.state.value.upper()} ", _STATE_STYLE[s.state])
    text.append(f"  t {s.tree.t:8.2f} s   tick {s.tree.ticks}   round {s.tree.round}   "
                f"autonomy {s.autonomy}")
    if s.reason and s.state is not RunState.RUNNING:
        text.append(f"   {s.reason}", "italic")
    return text


def render_tree(s: RunSnapshot) -> Text:
    text = Text()
    for node in s.tree.nodes:
        style = _STATUS_STYLE.get(node.status, "")
        text.append("  " * node.depth + f"{_STATUS_MARK.get(node.status, '?')} ", style)
        text.append(f"{node.kind} ", "dim")
        text.append(f"{node.name}", style)
        text.append(f"  {node.status}\n", style)
    return text


def render_energy(s: RunSnapshot) -> Text:
    e = s.energy
    text = Text()
    if e.on:
        text.append(" ENERGY ON ", "bold white on red")
        text.append(f" {e.mode}  holder {e.holder}  on for {e.on_for_s:.2f} s\n")
    else:
        text.append(" energy off ", "bold black on grey70")
        text.append("\n")
    text.append(f"round {e.round_on_s:.2f} s   total {e.total_on_s:.2f} s   "
                f"activations {e.activations}\n")
    if e.deadman is not None:
        style = "green" if e.deadman == "held" else ("bold red" if e.deadman_required else "dim")
        text.append("deadman ")
        text.append(e.deadman, style)
        text.append(" (required for energy)\n" if e.deadman_required else " (not required)\n")
    if e.inhibited:
        text.append(f"inhibited: {e.inhibited}", "yellow")
    return text


def _deadman_word(runtime: Runtime) -> str | None:
    if runtime.deadman is None:
        return None
    state = runtime.deadman.state()
    if state.held:
        return "held"
    return "not refreshed" if state.pressed else "released"


def render_scene(s: RunSnapshot) -> Text:
    tree = s.tree
    if tree.scene_age_s is None:
        return Text("no scene yet", "dim")
    text = Text("boundary deviation ")
    if tree.deviation_mm is None:
        text.append("—", "dim")
    else:
        text.append(f"{tree.deviation_mm:.2f} mm", "bold")
        if tree.deviation_max_mm is not None:
            text.append(f" (max {tree.deviation_max_mm:.2f} mm)")
    text.append(f"   scene age {1e3 * tree.scene_age_s:.0f} ms")
    return text


def render_guards(s: RunSnapshot) -> Text:
    if not s.tree.guards:
        return Text("no guards in this tree", "dim")
    text = Text()
    styles = {"holding": "green", "tripped": "bold red", "passed": "green", "not evaluated": "dim"}
    for g in s.tree.guards:
        label = f"{'⚡ ' if g.energy else ''}{g.node_id}"
        text.append(f"{g.verdict:<13}", styles.get(g.verdict, ""))
        text.append(f" {label}")
        if g.reason:
            text.append(f": {g.reason}", "red")
        text.append("\n")
    return text


def render_confirmations(s: RunSnapshot) -> Text:
    if not s.confirmations:
        return Text("no confirmation pending", "dim")
    text = Text()
    for i, c in enumerate(s.confirmations):
        text.append(f"#{c.ident} {c.node}: ", "bold yellow" if i == 0 else "yellow")
        text.append(f"{c.message}{'   [c] confirm' if i == 0 else ''}\n")
    return text


# --------------------------------------------------------------------------------- the app


class SupervisionConsole(App[RunState]):
    """The terminal UI. ``run`` (optional) is the run itself, started in a thread on mount.

    Args:
        monitor: snapshots of the run.
        dispatcher: where the keys' commands go (source ``console``).
        feed: the recorder's console stream.
        run: runs the tree to its end (``Session.run``); ``None`` when someone else ticks
            (a test driving a :class:`~executive.testing.Rig`).
        refresh_s: how often the UI redraws.
    """

    TITLE = "surgex supervision console"
    CSS = """
    #status { height: 1; }
    #body { height: 1fr; }
    #left { width: 1fr; border: round $primary; padding: 0 1; }
    #right { width: 1fr; }
    .panel { border: round $secondary; padding: 0 1; height: auto; }
    #events { height: 1fr; border: round $secondary; padding: 0 1; }
    #message { height: 1; }
    """
    BINDINGS: ClassVar[list[BindingType]] = [
        Binding("space", "toggle_pause", "pause/resume", priority=True),
        Binding("p", "toggle_pause", "pause/resume", show=False, priority=True),
        Binding("a,escape", "abort", "abort", priority=True),
        Binding("ctrl+c", "abort", "abort", show=False, priority=True),
        Binding("c", "confirm", "confirm", priority=True),
        Binding("r", "reset", "reset", priority=True),
        # Held: the terminal's auto-repeat refreshes it (executive.deadman).
        Binding("d", "deadman", "deadman (hold)", priority=True),
        Binding("q", "quit_console", "quit", priority=True),
    ]

    def __init__(
        self,
        monitor: RunMonitor,
        dispatcher: CommandDispatcher,
        feed: EventFeed,
        *,
        run: Callable[[], RunState] | None = None,
        refresh_s: float = 0.1,
        event_lines: int = 14,
    ) -> None:
        super().__init__()
        self.monitor = monitor
        self.dispatcher = dispatcher
        self.feed = feed
        self._run = run
        self._refresh_s = refresh_s
        self._event_lines = event_lines
        self.run_thread: threading.Thread | None = None
        #: Set when ``run`` has returned (or raised).
        self.run_done = threading.Event()
        self.outcome: RunState | None = None
        self.run_error: BaseException | None = None
        #: The plain text of every panel as last drawn (for tests and screen readers).
        self.panels: dict[str, str] = {}
        self.message = ""
        self._widgets: dict[str, Static] = {}
        self._timer: Timer | None = None

    def compose(self) -> ComposeResult:
        yield Static(id="status")
        with Horizontal(id="body"):
            yield Static(id="left")
            with Vertical(id="right"):
                yield Static(id="energy", classes="panel")
                yield Static(id="scene", classes="panel")
                yield Static(id="guards", classes="panel")
                yield Static(id="confirmations", classes="panel")
                yield Static(id="events")
        yield Static(id="message")
        yield Footer()

    def on_mount(self) -> None:
        titles = {"left": "tree", "energy": "energy", "scene": "scene", "guards": "guards",
                  "confirmations": "confirmations", "events": "latest events"}
        self._widgets = {
            ident: self.query_one(f"#{ident}", Static)
            for ident in ("status", "left", "energy", "scene", "guards", "confirmations",
                          "events", "message")
        }
        for ident, title in titles.items():
            self._widgets[ident].border_title = title
        if self._run is not None:
            self.run_thread = threading.Thread(target=self._run_in_thread, name="tick-loop",
                                               daemon=True)
            self.run_thread.start()
        self.refresh_view()
        self._timer = self.set_interval(self._refresh_s, self.refresh_view)

    def on_unmount(self) -> None:
        if self._timer is not None:
            self._timer.stop()

    @property
    def run_in_progress(self) -> bool:
        return self.run_thread is not None and not self.run_done.is_set()

    def _run_in_thread(self) -> None:
        assert self._run is not None
        try:
            self.outcome = self._run()
        except BaseException as exc:  # re-raised by supervise() once the UI has closed
            self.run_error = exc
        finally:
            self.dispatcher.close()
            self.run_done.set()
        try:
            self.monitor.capture()  # the tree as the run left it; no tick runs any more
        except Exception as exc:  # the view only: the run itself is over and reported
            self.feed.say(f"final view unavailable: {exc!r}")

    # ---------------------------------------------------------------------------- drawing

    def refresh_view(self) -> None:
        """Redraw every panel from a fresh snapshot (UI thread)."""
        s = self.monitor.snapshot()
        rendered = {
            "status": render_status(s),
            "left": render_tree(s),
            "energy": render_energy(s),
            "scene": render_scene(s),
            "guards": render_guards(s),
            "confirmations": render_confirmations(s),
            "events": Text("\n".join(self.feed.latest(self._event_lines))),
            "message": Text(self._footer_message(), "bold"),
        }
        for ident, text in rendered.items():
            self.panels[ident] = text.plain
            widget = self._widgets.get(ident)
            if widget is not None:  # None before mount and after the screen is gone
                widget.update(text)

    def _footer_message(self) -> str:
        if self.run_thread is not None and self.run_done.is_set():
            outcome = self.outcome.value if self.outcome is not None else "error"
            return f"run ended: {outcome}; q quits   {self.message}"
        return self.message

    # ---------------------------------------------------------------------------- keys

    def _send(self, command: Command) -> None:
        result = self.dispatcher.dispatch(ParsedCommand(command), CommandSource.CONSOLE)
        if result is None:
            self.message = f"{command.value}: the run has ended"
        elif result.accepted:
            self.message = f"{command.value}: accepted, run is {result.state.value}"
        else:
            self.message = f"{command.value}: refused, {result.reason}"
        self.refresh_view()

    def action_abort(self) -> None:
        self._send(Command.ABORT)

    def action_toggle_pause(self) -> None:
        self._send(Command.TOGGLE)

    def action_confirm(self) -> None:
        self._send(Command.CONFIRM)

    def action_reset(self) -> None:
        self._send(Command.RESET)

    def action_deadman(self) -> None:
        # Not through _send: a held key repeats 30 times a second, and a redraw per repeat
        # would load the UI thread for nothing; the panel redraws on its own timer.
        result = self.dispatcher.dispatch(ParsedCommand(Command.DEADMAN), CommandSource.CONSOLE)
        if result is not None and not result.accepted:
            self.message = f"deadman: refused, {result.reason}"

    def action_quit_console(self) -> None:
        if self.run_in_progress:
            self.message = "the run is in progress: abort (a) first, then q"
            self.refresh_view()
            return
        self.exit(self.outcome)


# ------------------------------------------------------------------------- for surgex run


def supervise(session: Session, feed: EventFeed, dispatcher: CommandDispatcher) -> RunState:
    """Run ``session`` under the console; returns the outcome once the operator quits.

    ``feed`` must be the session's recorder console stream. SIGINT aborts (source
    ``signal``), as it does without the console. Leaving the UI during the run aborts it.
    """
    monitor = RunMonitor(session.runner)
    app = SupervisionConsole(monitor, dispatcher, feed, run=session.run)
    supervisor = session.supervisor

    def on_sigint(signum: int, frame: FrameType | None) -> None:
        supervisor.abort(CommandSource.SIGNAL, "SIGINT")

    previous: Any = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        app.run()
        if app.run_thread is None:
            # The UI closed before it started the run: end the run unstarted, through the
            # session's own end (audit log closed, summary written, outcome aborted).
            supervisor.abort(CommandSource.EXECUTIVE, "console closed before the run started")
            session.run()
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
        if app.run_in_progress:
            # RecorderClosedError: the run ended just now, and its end made the hardware safe.
            with contextlib.suppress(RecorderClosedError):
                supervisor.abort(CommandSource.EXECUTIVE, "console closed during the run")
        if app.run_thread is not None:
            app.run_thread.join()
    if app.run_error is not None:
        raise app.run_error
    return supervisor.state
