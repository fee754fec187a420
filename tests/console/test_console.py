"""The supervision console, headless: keys drive the supervisor, panels show the run.

Most tests tick a :class:`Rig` themselves between key presses (no run thread: deterministic,
no waiting); one runs a whole session on the fake backend in the console's own tick thread.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from pathlib import Path

import pytest

pytest.importorskip("textual")

from textual.pilot import Pilot

from executive.config import load_run_config
from executive.console import EventFeed, RunMonitor, SupervisionConsole
from executive.deadman import DEADMAN_INTERLOCK, Deadman
from executive.operator_input import CommandDispatcher
from executive.recorder import read_events
from executive.session import Session
from executive.supervisor import Autonomy, CommandSource, RunState
from executive.testing import Rig
from tests.console.conftest import CHECKPOINT_TREE, commands, energised_rig

ROOT = Path(__file__).resolve().parents[2]
Scenario = Callable[[Pilot[RunState], SupervisionConsole], Awaitable[None]]


def console_for(rig: Rig) -> SupervisionConsole:
    feed = EventFeed()
    dispatcher = CommandDispatcher(rig.supervisor, events=rig.events, reply=feed.say)
    return SupervisionConsole(RunMonitor(rig.runner), dispatcher, feed)


def drive(app: SupervisionConsole, scenario: Scenario) -> None:
    async def main() -> None:
        async with app.run_test(size=(160, 50)) as pilot:
            await scenario(pilot, app)

    asyncio.run(main())


@pytest.mark.parametrize("key", ["a", "escape"])
def test_the_abort_key_aborts_and_energy_goes_off_before_the_next_tick(key: str) -> None:
    rig = energised_rig()
    app = console_for(rig)

    async def scenario(pilot: Pilot[RunState], app: SupervisionConsole) -> None:
        assert "ENERGY ON" in app.panels["energy"]
        ticks = rig.runner.stats.ticks
        await pilot.press(key)
        assert rig.runner.stats.ticks == ticks  # made safe by the key handler itself
        assert rig.state is RunState.ABORTED
        assert not rig.energy_unit.is_on
        assert all(arm.commands[-1].kind == "hold" for arm in rig.arms.values())
        assert "ABORTED" in app.panels["status"]
        assert "energy off" in app.panels["energy"]
        assert "abort (console): operator abort" in app.panels["energy"]  # the inhibit

    drive(app, scenario)
    assert commands(rig.events)[-1] == ("abort", "console", True)


def test_space_pauses_and_resumes() -> None:
    rig = energised_rig()
    app = console_for(rig)

    async def scenario(pilot: Pilot[RunState], app: SupervisionConsole) -> None:
        await pilot.press("space")
        assert rig.state is RunState.PAUSED
        assert not rig.energy_unit.is_on  # pause withdraws energy at once
        assert "PAUSED" in app.panels["status"]
        rig.tick(3)  # paused ticks move nothing
        await pilot.press("space")
        assert rig.state is RunState.RUNNING
        rig.tick_until(lambda r: r.energy_unit.is_on, max_ticks=20)

    drive(app, scenario)
    assert [c for c in commands(rig.events) if c[1] == "console"] == [
        ("pause", "console", True), ("resume", "console", True)]


def test_c_confirms_the_pending_confirmation() -> None:
    rig = Rig.from_yaml(CHECKPOINT_TREE, autonomy=Autonomy.SUPERVISED).start()
    rig.tick()
    app = console_for(rig)

    async def scenario(pilot: Pilot[RunState], app: SupervisionConsole) -> None:
        (pending,) = rig.supervisor.pending_confirmations
        app.refresh_view()
        assert "Proceed to the line?" in app.panels["confirmations"]
        await pilot.press("c")
        assert pending.granted
        assert pending.source is CommandSource.CONSOLE
        assert "no confirmation pending" in app.panels["confirmations"]
        rig.tick_until(lambda r: r.state.terminal, max_ticks=200)
        app.refresh_view()
        assert "SUCCEEDED" in app.panels["status"]

    drive(app, scenario)
    assert rig.state is RunState.SUCCEEDED


def test_r_resets_an_aborted_run_and_q_quits_when_no_run_is_in_progress() -> None:
    rig = energised_rig()
    app = console_for(rig)

    async def scenario(pilot: Pilot[RunState], app: SupervisionConsole) -> None:
        await pilot.press("r")
        assert "reset: refused, not allowed in running" in app.panels["message"]
        await pilot.press("a", "r")
        assert rig.state is RunState.IDLE
        await pilot.press("q")

    drive(app, scenario)
    assert app.return_value is None


def test_the_panels_show_tree_round_deviation_energy_and_guards() -> None:
    rig = energised_rig()
    app = console_for(rig)

    async def scenario(pilot: Pilot[RunState], app: SupervisionConsole) -> None:
        tree = app.panels["left"]
        assert "energy guard energy_zone  RUNNING" in tree
        assert "MoveTo hook_along_line  RUNNING" in tree
        assert "MoveTo retract_hook  INVALID" in tree
        assert "round 0" in app.panels["status"]
        assert "boundary deviation" in app.panels["scene"]
        assert " mm" in app.panels["scene"]
        energy = app.panels["energy"]
        assert "ENERGY ON" in energy
        assert "cut" in energy
        assert "holder cut/energy_zone/cut_line/energize" in energy
        assert "holding" in app.panels["guards"]
        assert "cut/energy_zone" in app.panels["guards"]
        rig.arms["psm1"].fault()  # the guard's arm_ready condition stops holding
        rig.tick()
        app.refresh_view()
        guards = app.panels["guards"]
        assert "tripped" in guards
        assert "cut/energy_zone" in guards
        assert "energy off" in app.panels["energy"]

    drive(app, scenario)


def test_the_monitor_reads_the_tree_only_in_the_tick_thread_hook() -> None:
    rig = energised_rig()
    monitor = RunMonitor(rig.runner)
    before = monitor.snapshot().tree.ticks
    rig.tick(2)
    assert monitor.snapshot().tree.ticks == before + 2
    assert monitor.wait_for(lambda s: s.energy.on, timeout=0.0)
    rig.supervisor.abort(CommandSource.API)
    # The state is live (no tick needed); the tree view waits for the next tick.
    assert monitor.wait_for(lambda s: s.state is RunState.ABORTED and not s.energy.on, 0.0)


#: A checkpoint, then energy under an energy guard while a long wait runs (the wait keeps the
#: run going until the operator aborts).
LONG_CUT_TREE = """
name: long_cut
version: 1
root:
  sequence:
    name: long_cut
    children:
      - skill: confirm
        name: checkpoint
        params: {message: "Deliver energy?"}
      - guard:
          name: energy_zone
          energy: true
          conditions:
            - condition: arm_ready
              params: {arm: psm1}
          child:
            parallel:
              name: cut
              policy: one
              children:
                - skill: wait
                  params: {duration: 3600 s}
                - skill: energize
                  params: {mode: cut, max_on: 1 s}
"""


def test_a_whole_run_in_the_console_thread_confirmed_then_aborted_by_keys(
    tmp_path: Path,
) -> None:
    tree = tmp_path / "long_cut.yaml"
    tree.write_text(LONG_CUT_TREE)
    config = load_run_config(str(ROOT / "config" / "demo.yaml"))
    config = config.model_validate({**config.model_dump(), "max_duration": 1e6,
                                    "autonomy": "supervised"})
    feed = EventFeed()
    session = Session.create(tree, config, out=tmp_path / "run", console=feed)
    session.runner.pace_to_wall_clock = True  # ticks at 10 Hz, as with --realtime
    dispatcher = CommandDispatcher(session.supervisor, events=session.recorder, reply=feed.say)
    monitor = RunMonitor(session.runner)
    app = SupervisionConsole(monitor, dispatcher, feed, run=session.run)

    async def scenario(pilot: Pilot[RunState], app: SupervisionConsole) -> None:
        try:
            for _ in ("checkpoint", "energize"):  # supervised: every energize activation too
                assert monitor.wait_for(lambda s: len(s.confirmations) > 0, timeout=30)
                await pilot.press("c")
                assert "confirm: accepted" in app.message
            assert monitor.wait_for(lambda s: s.energy.on, timeout=30)
            await pilot.press("q")  # refused: the run is in progress
            assert "abort (a) first" in app.message
            await pilot.press("a")
            assert not session.backend.energy_unit.is_on
            assert app.run_done.wait(30)
            app.refresh_view()
            assert "run ended: aborted" in app.panels["message"]
            assert any("run.state" in line and "new=aborted" in line
                       for line in feed.latest(50))
            await pilot.press("q")
        finally:
            if not app.run_done.is_set():
                session.supervisor.abort(CommandSource.API, "test cleanup")
                app.run_done.wait(30)

    drive(app, scenario)
    assert app.return_value is RunState.ABORTED
    assert session.summary["outcome"] == "aborted"
    assert session.summary["energy_on_s"] > 0
    events = read_events(tmp_path / "run").events
    operator = [(e["command"], e["source"], e["accepted"]) for e in events
                if e["event"] == "operator.command" and e["source"] == "console"]
    assert operator == [("confirm", "console", True), ("confirm", "console", True),
                        ("abort", "console", True)]


def test_holding_d_holds_the_required_deadman_and_the_energy_panel_shows_it() -> None:
    rig = energised_rig()
    deadman = Deadman(rig.clock.now, timeout=0.5, events=rig.events)
    rig.runtime.deadman = deadman
    feed = EventFeed()
    dispatcher = CommandDispatcher(rig.supervisor, events=rig.events, reply=feed.say,
                                   deadman=deadman)
    app = SupervisionConsole(RunMonitor(rig.runner), dispatcher, feed)

    async def scenario(pilot: Pilot[RunState], app: SupervisionConsole) -> None:
        app.refresh_view()
        assert "deadman released (not required)" in app.panels["energy"]
        rig.energy.add_interlock(DEADMAN_INTERLOCK, deadman.interlock)  # now required
        for _ in range(3):  # a held key: the press and its repeats, a tick apart
            await pilot.press("d")
            rig.tick()
            assert rig.energy_unit.is_on
        app.refresh_view()
        assert "deadman held (required for energy)" in app.panels["energy"]
        rig.clock.advance(0.6)  # the key let go: no more repeats
        rig.tick()
        assert not rig.energy_unit.is_on
        app.refresh_view()
        assert "deadman not refreshed (required for energy)" in app.panels["energy"]

    drive(app, scenario)
    assert [e["source"] for e in rig.events.named("deadman.press")] == ["console"]
