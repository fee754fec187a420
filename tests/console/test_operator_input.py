"""Operator commands as text lines: parsing, dispatch with sources, stdin, files and FIFOs."""

from __future__ import annotations

import io
import os
import threading
from pathlib import Path

import pytest

from executive.operator_input import (
    Command,
    CommandDispatcher,
    OperatorInput,
    ParsedCommand,
    UnknownCommand,
    parse_command,
)
from executive.supervisor import Autonomy, CommandSource, RunState
from executive.testing import Rig
from tests.console.conftest import CHECKPOINT_TREE, Replies, commands

# ----------------------------------------------------------------------------------- parsing


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("pause\n", ParsedCommand(Command.PAUSE)),
        ("  RESUME \r\n", ParsedCommand(Command.RESUME)),
        ("start", ParsedCommand(Command.START)),
        ("reset", ParsedCommand(Command.RESET)),
        ("abort", ParsedCommand(Command.ABORT)),
        ("abort bleeding at the liver bed", ParsedCommand(Command.ABORT,
                                                         reason="bleeding at the liver bed")),
        ("confirm", ParsedCommand(Command.CONFIRM)),
        ("confirm 7", ParsedCommand(Command.CONFIRM, ident=7)),
        ("toggle", ParsedCommand(Command.TOGGLE)),
        ("a", ParsedCommand(Command.ABORT)),
        ("c\n", ParsedCommand(Command.CONFIRM)),
        ("r", ParsedCommand(Command.RESET)),
        ("p", ParsedCommand(Command.TOGGLE)),
        (" \n", ParsedCommand(Command.TOGGLE)),  # the space bar
    ],
)
def test_words_and_key_letters_parse_to_commands(line: str, expected: ParsedCommand) -> None:
    assert parse_command(line) == expected


@pytest.mark.parametrize("line", ["", "\n", "   \n", "# a comment", "  # indented comment"])
def test_blank_lines_and_comments_are_no_command(line: str) -> None:
    assert parse_command(line) is None


def test_an_unknown_word_is_answered_with_the_nearest_command_and_the_list() -> None:
    with pytest.raises(UnknownCommand) as error:
        parse_command("pase")
    message = str(error.value)
    assert "unknown command 'pase'" in message
    assert "did you mean 'pause'" in message
    assert "abort" in message
    assert "confirm [ID]" in message


@pytest.mark.parametrize("line", ["pause now", "confirm first", "x", "stop"])
def test_arguments_where_none_belong_and_strangers_are_refused(line: str) -> None:
    with pytest.raises(UnknownCommand):
        parse_command(line)


# ---------------------------------------------------------------------------------- dispatch


def test_each_command_reaches_the_supervisor_with_its_source(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], replies: Replies
) -> None:
    rig, dispatcher = rig_and_dispatcher
    dispatcher.handle_line("pause", CommandSource.CONSOLE)
    assert rig.state is RunState.PAUSED
    assert not rig.energy_unit.is_on  # pause withdraws energy before it returns
    dispatcher.handle_line("resume", CommandSource.PEDAL)
    assert rig.state is RunState.RUNNING
    dispatcher.handle_line("p", CommandSource.TOPIC)  # toggle: pause
    dispatcher.handle_line(" ", CommandSource.CONSOLE)  # toggle: resume
    assert rig.state is RunState.RUNNING
    dispatcher.handle_line("start", CommandSource.CONSOLE)  # refused: already running
    dispatcher.handle_line("abort", CommandSource.CONSOLE)
    assert rig.state is RunState.ABORTED
    dispatcher.handle_line("r", CommandSource.CONSOLE)
    assert rig.state is RunState.IDLE
    assert commands(rig.events)[1:] == [  # [0] is the rig's own start
        ("pause", "console", True),
        ("resume", "pedal", True),
        ("pause", "topic", True),
        ("resume", "console", True),
        ("start", "console", False),
        ("abort", "console", True),
        ("reset", "console", True),
    ]
    assert replies.all[0] == "pause: accepted, run is paused"
    assert replies.all[4] == "start: refused, not allowed in running"


def test_abort_with_a_reason_records_the_reason(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher],
) -> None:
    rig, dispatcher = rig_and_dispatcher
    dispatcher.handle_line("abort smoke obscures the view", CommandSource.CONSOLE)
    assert rig.state is RunState.ABORTED
    assert rig.supervisor.reason == "smoke obscures the view"


def test_confirm_grants_the_pending_confirmation_by_default_or_by_id(replies: Replies) -> None:
    rig = Rig.from_yaml(CHECKPOINT_TREE, autonomy=Autonomy.SUPERVISED).start()
    dispatcher = CommandDispatcher(rig.supervisor, events=rig.events, reply=replies)
    rig.tick()
    (pending,) = rig.supervisor.pending_confirmations
    dispatcher.handle_line(f"confirm {pending.ident + 100}", CommandSource.CONSOLE)
    assert replies.next() == "confirm: refused, nothing to confirm"
    dispatcher.handle_line(f"confirm {pending.ident}", CommandSource.CONSOLE)
    assert pending.granted
    assert pending.source is CommandSource.CONSOLE
    rig.tick_until(lambda r: r.state.terminal, max_ticks=200)
    assert rig.state is RunState.SUCCEEDED


def test_an_unknown_line_is_answered_logged_and_does_nothing(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], replies: Replies
) -> None:
    rig, dispatcher = rig_and_dispatcher
    before = len(rig.named("operator.command"))
    assert dispatcher.handle_line("abrot", CommandSource.CONSOLE) is None
    assert rig.state is RunState.RUNNING
    assert rig.energy_unit.is_on
    assert len(rig.named("operator.command")) == before
    (rejected,) = rig.named("operator.input_rejected")
    assert rejected["line"] == "abrot"
    assert rejected["source"] == "console"
    assert "did you mean 'abort'" in rejected["reason"]
    assert "did you mean 'abort'" in replies.next()


def test_after_the_run_ended_commands_are_answered_not_sent(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], replies: Replies
) -> None:
    rig, dispatcher = rig_and_dispatcher
    dispatcher.close()
    assert dispatcher.handle_line("pause", CommandSource.CONSOLE) is None
    assert rig.state is RunState.RUNNING
    assert replies.next() == "pause: not sent, the run has ended"


def test_a_reader_speaks_only_for_the_console_or_the_pedal(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher],
) -> None:
    _, dispatcher = rig_and_dispatcher
    with pytest.raises(ValueError, match="not 'topic'"):
        OperatorInput(dispatcher, io.StringIO(""), source=CommandSource.TOPIC)


def test_a_missing_path_is_refused_at_once(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], tmp_path: Path
) -> None:
    _, dispatcher = rig_and_dispatcher
    with pytest.raises(FileNotFoundError, match="does not exist"):
        OperatorInput(dispatcher, tmp_path / "nope.fifo")


# ------------------------------------------------------------------------------- the readers


def test_a_stream_without_a_descriptor_is_read_to_its_end(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher],
) -> None:
    rig, dispatcher = rig_and_dispatcher
    reader = OperatorInput(dispatcher, io.StringIO("# script\npause\n\nresume\nabort\n")).start()
    assert reader.finished.wait(10)
    assert reader.lines_read == 5
    assert [c for c, _, _ in commands(rig.events)[1:]] == ["pause", "resume", "abort"]
    assert rig.state is RunState.ABORTED


def test_a_pipe_like_stdin_is_read_line_by_line_until_end_of_file(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], replies: Replies
) -> None:
    rig, dispatcher = rig_and_dispatcher
    read_end, write_end = os.pipe()
    with os.fdopen(read_end, "r") as stdin:
        reader = OperatorInput(dispatcher, stdin).start()  # a text stream with a descriptor
        os.write(write_end, b"pause\n")
        assert replies.next() == "pause: accepted, run is paused"
        os.write(write_end, b"res")  # half a line is not a command yet
        os.write(write_end, b"ume\nfly\n")
        assert replies.next() == "resume: accepted, run is running"
        assert replies.next().startswith("unknown command 'fly'")
        os.write(write_end, b"a")  # a last line without its newline still counts at EOF
        os.close(write_end)
        assert reader.finished.wait(10)
    assert rig.state is RunState.ABORTED
    assert reader.error is None


def test_abort_from_the_reader_makes_safe_in_the_reader_thread_before_any_tick(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], replies: Replies
) -> None:
    rig, dispatcher = rig_and_dispatcher
    off_threads: list[str] = []
    unit_off = rig.energy_unit.off

    def recording_off() -> None:
        off_threads.append(threading.current_thread().name)
        unit_off()

    rig.energy_unit.off = recording_off  # type: ignore[method-assign]
    ticks = rig.runner.stats.ticks
    read_end, write_end = os.pipe()
    reader = OperatorInput(dispatcher, read_end).start()
    os.write(write_end, b"abort\n")
    answer, thread = replies.next_with_thread()
    assert answer == "abort: accepted, run is aborted"
    assert thread == "operator-input"
    # No tick ran in between: the reader thread itself switched the energy off and held the arms.
    assert rig.runner.stats.ticks == ticks
    assert not rig.energy_unit.is_on
    assert off_threads[0] == "operator-input"
    for arm in rig.arms.values():
        assert arm.commands[-1].kind == "hold"
    reader.stop()
    os.close(write_end)
    os.close(read_end)


def test_a_fifo_is_reopened_for_each_writer_and_stop_is_prompt(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], replies: Replies, tmp_path: Path
) -> None:
    rig, dispatcher = rig_and_dispatcher
    fifo = tmp_path / "commands.fifo"
    os.mkfifo(fifo)
    reader = OperatorInput(dispatcher, fifo, source=CommandSource.PEDAL).start()
    assert reader.is_fifo
    with open(fifo, "w") as writer:  # `echo pause > commands.fifo`
        writer.write("pause\n")
    assert replies.next() == "pause: accepted, run is paused"
    with open(fifo, "w") as writer:  # a second writer, after the first closed the FIFO
        writer.write("resume\n")
    assert replies.next() == "resume: accepted, run is running"
    assert not reader.finished.is_set()  # a FIFO outlives its writers
    reader.stop()
    assert reader.finished.wait(5)
    assert commands(rig.events)[1:] == [("pause", "pedal", True), ("resume", "pedal", True)]


def test_stop_returns_even_when_nobody_ever_opened_the_fifo(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], tmp_path: Path
) -> None:
    _, dispatcher = rig_and_dispatcher
    fifo = tmp_path / "idle.fifo"
    os.mkfifo(fifo)
    reader = OperatorInput(dispatcher, fifo).start()
    reader.stop(timeout=5)
    assert reader.finished.is_set()
    assert reader.lines_read == 0


def test_a_regular_file_is_a_script_read_once(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], tmp_path: Path
) -> None:
    rig, dispatcher = rig_and_dispatcher
    script = tmp_path / "commands.txt"
    script.write_text("pause\nresume\n")
    reader = OperatorInput(dispatcher, script).start()
    assert reader.finished.wait(10)
    assert reader.error is None
    assert [c for c, _, _ in commands(rig.events)[1:]] == ["pause", "resume"]


def test_stdin_redirected_from_a_file_is_read_too(
    rig_and_dispatcher: tuple[Rig, CommandDispatcher], tmp_path: Path
) -> None:
    rig, dispatcher = rig_and_dispatcher
    script = tmp_path / "commands.txt"
    script.write_text("pause\n")
    with open(script) as stdin:  # `surgex run … --commands - < commands.txt`
        reader = OperatorInput(dispatcher, stdin).start()
        assert reader.finished.wait(10)
    assert reader.error is None
    assert rig.state is RunState.PAUSED
