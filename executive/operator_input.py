"""Operator commands as text: the console's keys, typed or scripted, from stdin or a FIFO.

One vocabulary for every text input (DESIGN §7): the words ``start``, ``pause``, ``resume``,
``abort [REASON]``, ``confirm [ID]``, ``reset``, ``toggle``, and the single letters of the
console's keys — ``a`` abort, ``c`` confirm, ``r`` reset, ``p`` (or a line holding one space,
the space bar) pause-or-resume. Blank lines and ``#`` comments are ignored, so a command file
can be annotated. Anything else is answered with a message that lists what is understood, logged
as ``operator.input_rejected``, and otherwise ignored: a typo never does anything.

Two layers:

* :class:`CommandDispatcher` turns a parsed command into the :class:`Supervisor` call with the
  command's :class:`CommandSource` (the supervisor logs it as ``operator.command``). The console
  UI uses it for its keys, so keys and lines share one path.
* :class:`OperatorInput` reads lines in a background thread from a stream (stdin), a FIFO or a
  file and hands each to the dispatcher *in that thread*. Nothing is queued for the tick loop:
  an ``abort`` calls :meth:`Supervisor.abort` from the reader thread, which forces the energy
  off and holds the arms before it returns, whatever the tick loop is doing.

Sources: a reader is ``console`` (a person at a keyboard or a script standing in for one) or
``pedal`` (a foot-pedal bridge writing into a FIFO). ``topic`` is the ROS 2 bridge's, which
calls the dispatcher itself; ``api`` is Python callers'; ``signal``, ``auto`` and ``executive``
are not operator inputs.

An abort line wakes the reader thread, which then needs the GIL; a tick in progress may hold it
for the interpreter's switch interval (5 ms by default), so ``surgex run`` shortens that to 1 ms
while an operator input is attached (:func:`favour_operator_threads`).

A FIFO is held open read-write, so writers may come and go (``echo pause > cmd.fifo`` works
any number of times during a run) and no line is lost between two of them; stdin and regular
files end the reader at end of file. A reader
waits in ``select`` on its input and on a wake-up pipe, so :meth:`OperatorInput.stop` returns
promptly even when nobody ever writes.
"""

from __future__ import annotations

import difflib
import enum
import io
import os
import selectors
import stat
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from executive.deadman import Deadman
from executive.events import EventSink, NullSink
from executive.recorder import RecorderClosedError
from executive.supervisor import CommandResult, CommandSource, RunState, Supervisor

#: Sources a text reader may speak for (the others belong to other inputs, see the module doc).
READER_SOURCES = frozenset({CommandSource.CONSOLE, CommandSource.PEDAL})

#: The interpreter's thread switch interval while an operator input is attached (seconds).
#: A reader woken by an ``abort`` line needs the GIL; with Python's default 5 ms a tick in
#: progress can keep it that long. 1 ms bounds that wait (benchmarks/bench_abort.py).
OPERATOR_SWITCH_INTERVAL_S = 0.001


def favour_operator_threads() -> float:
    """Shorten the GIL switch interval to :data:`OPERATOR_SWITCH_INTERVAL_S` (never lengthen
    it); returns the previous value, for ``sys.setswitchinterval`` to restore."""
    previous = sys.getswitchinterval()
    sys.setswitchinterval(min(previous, OPERATOR_SWITCH_INTERVAL_S))
    return previous


#: Seconds of quiet after which a FIFO's unterminated last line is taken as a command.
PARTIAL_LINE_WAIT = 0.2


class Command(str, enum.Enum):
    START = "start"
    PAUSE = "pause"
    RESUME = "resume"
    ABORT = "abort"
    CONFIRM = "confirm"
    RESET = "reset"
    TOGGLE = "toggle"  # pause when running, resume when paused: the space bar
    DEADMAN = "deadman"  # press or refresh the dead-man switch; "deadman off" lets go


#: The console's keys as letters on a line.
KEY_LETTERS: dict[str, Command] = {
    "a": Command.ABORT,
    "c": Command.CONFIRM,
    "r": Command.RESET,
    "p": Command.TOGGLE,
    "d": Command.DEADMAN,
}

HELP = (
    "commands: start, pause, resume, abort [REASON], confirm [ID], reset, toggle, "
    "deadman [on|off]; keys: a abort, c confirm, r reset, p or space pause/resume, "
    "d deadman (held: repeated)"
)


class UnknownCommand(ValueError):
    """A line that is not a command; the message says what is understood instead."""


@dataclass(frozen=True)
class ParsedCommand:
    """One command from a line: what to do, the confirmation's id, the abort's reason."""

    command: Command
    ident: int | None = None
    reason: str = ""
    #: ``deadman off``: let go of the dead-man switch (``deadman`` and ``deadman on`` press it)
    release: bool = False


def parse_command(line: str) -> ParsedCommand | None:
    """Parse one line; ``None`` for a blank line or a ``#`` comment.

    Raises:
        UnknownCommand: the line is not a command (the message suggests the nearest one).
    """
    raw = line.rstrip("\r\n")
    if raw == " ":  # the space bar, typed or scripted
        return ParsedCommand(Command.TOGGLE)
    text = raw.strip()
    if not text or text.startswith("#"):
        return None
    word, _, rest = text.partition(" ")
    word, rest = word.lower(), rest.strip()
    command = KEY_LETTERS.get(word)
    if command is None:
        try:
            command = Command(word)
        except ValueError:
            names = [c.value for c in Command]
            close = difflib.get_close_matches(word, names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UnknownCommand(f"unknown command {word!r}{hint}; {HELP}") from None
    if command is Command.ABORT:
        return ParsedCommand(command, reason=rest)
    if command is Command.CONFIRM and rest:
        if not rest.isdigit():
            raise UnknownCommand(f"confirm takes a confirmation id (a number), got {rest!r}")
        return ParsedCommand(command, ident=int(rest))
    if command is Command.DEADMAN and rest:
        if rest.lower() not in ("on", "off"):
            raise UnknownCommand(f"deadman takes on or off, got {rest!r}")
        return ParsedCommand(command, release=rest.lower() == "off")
    if rest:
        raise UnknownCommand(f"{command.value} takes no argument, got {rest!r}; {HELP}")
    return ParsedCommand(command)


class CommandDispatcher:
    """Hands commands to the supervisor, each with its source, and answers every one.

    Args:
        supervisor: the run's supervisor.
        events: the audit log, for rejected lines (commands are logged by the supervisor).
        reply: receives one human-readable answer per command or rejected line.
        deadman: the run's dead-man switch (``deadman`` and the ``d`` key); None: those are
            refused.

    Thread-safe: keys (the UI thread) and readers (their own threads) dispatch concurrently;
    nothing here holds a lock while the supervisor makes the hardware safe.
    """

    def __init__(
        self,
        supervisor: Supervisor,
        *,
        events: EventSink | None = None,
        reply: Callable[[str], None] | None = None,
        deadman: Deadman | None = None,
    ) -> None:
        self.supervisor = supervisor
        self.deadman = deadman
        self._events: EventSink = events or NullSink()
        self._reply = reply or (lambda message: None)
        self._ended: str | None = None

    def say(self, message: str) -> None:
        """Answer the operator (what a reader reports about its own input, say)."""
        self._reply(message)

    def close(self, why: str = "the run has ended") -> None:
        """The run is over (its audit log closed): later commands are answered, not sent."""
        self._ended = why

    def handle_line(self, line: str, source: CommandSource) -> CommandResult | None:
        """Parse and dispatch one line; ``None`` for blank, comment or rejected lines."""
        try:
            parsed = parse_command(line)
        except UnknownCommand as exc:
            self._reject(line, source, str(exc))
            return None
        if parsed is None:
            return None
        return self.dispatch(parsed, source)

    def dispatch(self, parsed: ParsedCommand, source: CommandSource) -> CommandResult | None:
        """Call the supervisor; ``None`` when the run has already ended."""
        if self._ended is not None:
            self._reply(f"{parsed.command.value}: not sent, {self._ended}")
            return None
        name = parsed.command.value
        supervisor = self.supervisor
        if parsed.command is Command.DEADMAN:
            return self._deadman(parsed, source)
        try:
            if parsed.command is Command.ABORT:
                result = supervisor.abort(source, parsed.reason or "operator abort")
            elif parsed.command is Command.TOGGLE:
                paused = supervisor.state is RunState.PAUSED
                name = "resume" if paused else "pause"
                result = supervisor.resume(source) if paused else supervisor.pause(source)
            elif parsed.command is Command.CONFIRM:
                result = supervisor.confirm(source, parsed.ident)
            elif parsed.command is Command.PAUSE:
                result = supervisor.pause(source)
            elif parsed.command is Command.RESUME:
                result = supervisor.resume(source)
            elif parsed.command is Command.RESET:
                result = supervisor.reset(source)
            else:
                result = supervisor.start(source)
        except RecorderClosedError:
            # The session closed its audit log while this command was on its way: the run
            # is over and its end made the hardware safe; there is nothing left to command.
            self.close()
            self._reply(f"{name}: not sent, the run has ended")
            return None
        if result.accepted:
            self._reply(f"{name}: accepted, run is {result.state.value}")
        else:
            self._reply(f"{name}: refused, {result.reason}")
        return result

    def _deadman(self, parsed: ParsedCommand, source: CommandSource) -> CommandResult | None:
        """Press, refresh or release the switch. Not a supervisor command: holding it is
        supervision, not an intervention, and it changes no run state. A held key repeats
        30 times a second, so only changes are answered."""
        state = self.supervisor.state
        if self.deadman is None:
            why = "this run has no dead-man switch"
            self._reply(f"deadman: refused, {why}")
            return CommandResult(False, state, why)
        try:
            before = self.deadman.state().held
            if parsed.release:
                self.deadman.release(source.value)
            else:
                self.deadman.press(source.value)
        except RecorderClosedError:
            self.close()
            self._reply("deadman: not sent, the run has ended")
            return None
        held = self.deadman.state().held
        if held != before or parsed.release:
            self._reply(f"deadman: {'held' if held else 'released'}")
        return CommandResult(True, state)

    def _reject(self, line: str, source: CommandSource, why: str) -> None:
        self._reply(why)
        if self._ended is None:
            try:
                self._events.event("operator.input_rejected", line=line.rstrip("\r\n")[:200],
                                   source=source.value, reason=why)
            except RecorderClosedError:
                self.close()


class OperatorInput:
    """Reads command lines in a background thread and dispatches each from that thread.

    Args:
        dispatcher: where commands go.
        target: ``"-"`` for stdin, a path (a FIFO or a file), an open text stream, or a raw
            file descriptor (not closed by the reader).
        source: ``console`` or ``pedal`` (see the module doc).

    Raises:
        ValueError: ``source`` is not a text reader's source.
        FileNotFoundError: ``target`` names a path that does not exist.
    """

    def __init__(
        self,
        dispatcher: CommandDispatcher,
        target: str | Path | TextIO | int,
        *,
        source: CommandSource = CommandSource.CONSOLE,
    ) -> None:
        if source not in READER_SOURCES:
            raise ValueError(
                f"a command reader speaks for {sorted(s.value for s in READER_SOURCES)}, "
                f"not {source.value!r}"
            )
        self.dispatcher = dispatcher
        self.source = source
        self._path: Path | None = None
        self._fd: int | None = None
        self._stream: TextIO | None = None
        if isinstance(target, int):
            self._fd = target
        elif isinstance(target, str | Path) and str(target) == "-":
            self._fd = 0
        elif isinstance(target, str | Path):
            self._path = Path(target)
            if not self._path.exists():
                raise FileNotFoundError(f"command input {self._path} does not exist")
        else:
            try:
                self._fd = target.fileno()
            except (OSError, io.UnsupportedOperation, AttributeError):
                self._stream = target
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake_r, self._wake_w = os.pipe()
        self._wake_lock = threading.Lock()
        self._wake_open = True
        #: Set once the reader has stopped: end of input, :meth:`stop`, or an input error.
        self.finished = threading.Event()
        #: Lines read so far (handled or rejected), for reports and tests.
        self.lines_read = 0
        self.error: BaseException | None = None

    @property
    def is_fifo(self) -> bool:
        return self._path is not None and stat.S_ISFIFO(self._path.stat().st_mode)

    def start(self) -> OperatorInput:
        """Start the reader thread (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="operator-input", daemon=True)
            self._thread.start()
        return self

    @property
    def started(self) -> bool:
        return self._thread is not None

    def stop(self, timeout: float | None = 2.0) -> None:
        """Stop reading (lines not yet read are dropped) and wait for the thread."""
        self._stop.set()
        with self._wake_lock:
            # Only while open: a closed descriptor's number may already belong to another file.
            if self._wake_open:
                os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(timeout)
        else:
            self._close_wake_pipe()

    def __enter__(self) -> OperatorInput:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ---------------------------------------------------------------------------- internals

    def _run(self) -> None:
        try:
            if self._stream is not None:
                self._read_stream(self._stream)
            elif self._fd is not None:
                # stdin redirected from a file (`< script.txt`) cannot wait in select.
                self._read_fd(self._fd, wait=not stat.S_ISREG(os.fstat(self._fd).st_mode))
            else:
                self._read_path()
        except OSError as exc:
            self.error = exc
            self.dispatcher.say(f"command input stopped: {exc}")
        finally:
            self._close_wake_pipe()
            self.finished.set()

    def _close_wake_pipe(self) -> None:
        with self._wake_lock:
            if self._wake_open:
                self._wake_open = False
                os.close(self._wake_r)
                os.close(self._wake_w)

    def _handle(self, line: str) -> None:
        self.lines_read += 1
        self.dispatcher.handle_line(line, self.source)

    def _read_stream(self, stream: TextIO) -> None:
        """A stream without a file descriptor (an in-memory one): it never blocks."""
        for line in stream:
            if self._stop.is_set():
                return
            self._handle(line)

    def _read_path(self) -> None:
        assert self._path is not None
        fifo = self.is_fifo
        # A FIFO is opened read-write (Linux and macOS allow it): holding a write end ourselves,
        # the reader never sees end of file when a writer closes, so it never has to reopen.
        # Reopening lost commands: a second writer that opened the FIFO while the old read end
        # was still open wrote into it, and closing that end after its EOF discarded the line
        # (the console test of two successive writers failed so, now and then, under load).
        # Non-blocking, so neither the open nor a read can hang the reader (or stop()).
        flags = os.O_RDWR | os.O_NONBLOCK if fifo else os.O_RDONLY
        fd = os.open(self._path, flags)
        try:
            # epoll refuses regular files, and reading one never blocks anyway.
            self._read_fd(fd, wait=fifo)
        finally:
            os.close(fd)

    def _read_fd(self, fd: int, *, wait: bool = True) -> None:
        """Read lines until end of input or stop; a partial last line is handled at EOF.

        With ``wait``, each read waits in ``select`` for input or the wake-up pipe.
        """
        pending = b""
        with selectors.DefaultSelector() as selector:
            if wait:
                selector.register(fd, selectors.EVENT_READ)
                selector.register(self._wake_r, selectors.EVENT_READ)
            while not self._stop.is_set():
                # A FIFO gives no end of file (see _read_path): a last line without its newline
                # (`printf pause > cmd.fifo`) is taken once the input has been quiet a moment.
                timeout = PARTIAL_LINE_WAIT if wait and pending else None
                ready = ({key.fd for key, _ in selector.select(timeout)} if wait else {fd})
                if self._wake_r in ready or self._stop.is_set():
                    return
                if wait and not ready:
                    self._handle(pending.decode("utf-8", errors="replace"))
                    pending = b""
                    continue
                try:
                    chunk = os.read(fd, 4096)
                except BlockingIOError:
                    continue
                if not chunk:
                    if pending:
                        self._handle(pending.decode("utf-8", errors="replace"))
                    return
                pending += chunk
                *lines, pending = pending.split(b"\n")
                for line in lines:
                    if self._stop.is_set():
                        return
                    self._handle(line.decode("utf-8", errors="replace"))
