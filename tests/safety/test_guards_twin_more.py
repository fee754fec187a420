"""DESIGN §8.1-8.4, §8.7 (the deadman included), §8.8, §8.10 and §8.12, each broken in the twin.

The companion of ``test_guards_twin.py`` (whose harness this reuses): each test runs a short
tree on the MuJoCo twin (backend ``sim``, ``config/run.yaml``'s limits, oracle perception),
breaks one guard through the twin's own hooks and checks the reaction from the outside: the
run's outcome, energy off (the twin ESU's own intervals), the arms held (the twin's true tool
poses), and the audit-log line that names the guard and the values that tripped it.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from executive.config import RunConfig
from executive.devices.interfaces import OperatingState
from executive.geometry import Pose
from executive.runner import Runner
from executive.session import Session
from sim.executive_backend import SimRunBackend, create
from tests.safety import test_guards_twin as guards_twin
from tests.safety.test_guards_twin import (
    SIM_CONFIG,
    Event,
    TwinRun,
    _boundary_at_start,
    assert_safe_reaction,
    node_failure,
    run_twin,
)


def tree(root: dict[str, Any], name: str = "guard_more") -> str:
    return yaml.safe_dump({"name": name, "version": 1, "root": root})


def energy_guard(conditions: list[dict[str, Any]], child: dict[str, Any]) -> dict[str, Any]:
    return {"guard": {"name": "energy_zone", "energy": True,
                      "conditions": [{"condition": "arm_ready", "params": {"arm": "psm1"}},
                                     *conditions],
                      "child": child}}


def energize(max_on: str = "1 s") -> dict[str, Any]:
    return {"skill": "energize", "name": "zap", "params": {"mode": "cut", "max_on": max_on}}


RETRACT = {"skill": "retract", "name": "back_off",
           "params": {"arm": "psm1", "distance": "5 mm", "along": "-z", "speed": "5 mm/s"}}


def with_timeout(child: dict[str, Any], duration: str) -> dict[str, Any]:
    return {"timeout": {"duration": duration, "child": child}}


def guard_trip(run: TwinRun, condition: str) -> Event:
    (trip,) = run.named("guard.trip")
    assert trip["condition"] == condition, trip
    return trip


def host_intervals(run: TwinRun) -> list[Any]:
    return [iv for iv in run.backend.twin.esu.intervals if iv.source == "host"]


def at(when: float, action: Callable[[SimRunBackend], None]
       ) -> Callable[[Runner, SimRunBackend], None]:
    """An ``on_tick`` hook doing ``action`` once, at the first tick at or after ``when`` s."""
    done: list[bool] = []

    def hook(runner: Runner, backend: SimRunBackend) -> None:
        if done or runner.runtime.clock.now() < when - 1e-9:
            return
        done.append(True)
        action(backend)
        runner.runtime.events.event("test.inject", at=when)

    return hook


def _hook_camera_position() -> np.ndarray:
    """Where the hook's kinematics put its tip at the start of a run (camera frame)."""
    probe = create({"config": str(SIM_CONFIG), "perception": "none", "bias_mm": 0.0}, 0)
    try:
        psm = probe.twin.psm("psm1")
        to_base = probe.registrations["psm1"]
        position = to_base.inverse().apply(psm.measured_cp().value.position)
    finally:
        probe.close()
    return np.asarray(position, dtype=np.float64)


# ------------------------------------------------------------------------ §8.1 readiness


@pytest.mark.parametrize(("breakage", "why"), [
    ("disabled", "arm is DISABLED, not ENABLED"),
    ("not_homed", "arm is not homed"),
    ("wrong_tool", "tool is 'fbf', expected 'pch'"),
])
def test_motion_is_refused_on_an_arm_that_is_not_ready(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, breakage: str, why: str) -> None:
    def break_arm(backend: SimRunBackend) -> None:
        psm = backend.twin.psm("psm1")
        if breakage == "disabled":
            psm.set_operating_state(OperatingState.DISABLED)
        elif breakage == "not_homed":
            psm.set_operating_state(OperatingState.ENABLED, homed=False)
        else:
            monkeypatch.setattr(psm, "_tool", "fbf")
        start["p"] = psm.true_pose.position.copy()

    start: dict[str, np.ndarray] = {}
    run = run_twin(tmp_path, monkeypatch, tree(with_timeout(RETRACT, "2 s")),
                   max_duration=1.0, before=break_arm)
    end = node_failure(run, "back_off")
    assert f"PSM1 not ready: {why}" in end["detail"], end["detail"]
    (refused,) = run.named("motion.refused")
    assert refused["device"] == "PSM1"
    assert why in refused["reason"]
    assert not [e for e in run.named("motion.command") if e["kind"] == "servo_cp"]
    assert_safe_reaction(run, end, "failed")
    moved = np.linalg.norm(run.backend.twin.psm("psm1").true_pose.position - start["p"])
    assert moved < 1e-9


# ------------------------------------------------------------------------ §8.2 freshness


def test_stale_kinematics_inside_a_guard_trip_it_with_the_age(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The arm-health monitor would trip on the same stall (it runs before the tree ticks), so
    # here it watches FAULT only, as in the fault campaign: the guard alone must catch it.
    real_load = guards_twin.load_run_config

    def fault_only_arm_health(path: Path) -> RunConfig:
        config = real_load(path)
        data = config.model_dump()
        data["safety"]["arm_health"]["max_kinematic_age"] = None
        return RunConfig.model_validate(data)

    monkeypatch.setattr(guards_twin, "load_run_config", fault_only_arm_health)
    guarded = {"guard": {"name": "fresh", "conditions": [
        {"condition": "kinematics_fresh", "params": {"arm": "psm1"}}],
        "child": with_timeout(RETRACT, "3 s")}}
    run = run_twin(tmp_path, monkeypatch, tree(guarded), max_duration=2.0,
                   on_tick=at(0.4, lambda b: b.twin.psm("psm1").inject_fault("stale")))
    (inject,) = run.named("test.inject")
    trip = guard_trip(run, "KinematicsFresh")
    assert trip["values"]["arm"] == "psm1"
    age = trip["values"]["age_s"]
    assert 0.1 < age <= 0.2 + 1e-6, age  # the first tick past the default 100 ms
    match = re.fullmatch(r"kinematics ([\d.]+) s old", trip["reason"])
    assert match is not None, trip["reason"]
    assert float(match.group(1)) == pytest.approx(age, abs=1e-3)
    assert trip["t"] > inject["t"]
    assert run.named("monitor.trip") == []  # the guard, not the monitor
    assert_safe_reaction(run, trip, "failed")


def test_a_stale_scene_inside_a_guard_trips_it_with_the_age(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Scenes only every 600 ms: past 300 ms the guard's scene_fresh (default limit) trips.
    guarded = {"guard": {"name": "fresh", "conditions": [{"condition": "scene_fresh"}],
                         "child": with_timeout(RETRACT, "3 s")}}
    run = run_twin(tmp_path, monkeypatch, tree(guarded), max_duration=2.0,
                   options={"perception_period": "600 ms"})
    trip = guard_trip(run, "SceneFresh")
    age = trip["values"]["age_s"]
    assert 0.3 < age <= 0.4 + 1e-6, age  # the first tick past 300 ms
    match = re.fullmatch(r"scene ([\d.]+) s old > 0\.3 s", trip["reason"])
    assert match is not None, trip["reason"]
    assert float(match.group(1)) == pytest.approx(age, abs=1e-3)
    assert_safe_reaction(run, trip, "failed")


# -------------------------------------------------------------------- §8.3 per-step cap


def test_a_jump_beyond_the_cap_moves_the_twin_arm_at_most_the_cap_per_tick(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # move_to asks for 100 mm/s towards a point 20 mm away; the driver caps each 100 ms tick
    # at 0.5 mm (and 20 mm/s): the true tool (bias-free twin) never moves more per tick.
    goal = _hook_camera_position() + np.array([0.02, 0.0, 0.0])
    body = {"skill": "move_to", "name": "jump",
            "params": {"arm": "psm1", "target": [float(v) for v in goal], "speed": "100 mm/s"}}
    samples: list[np.ndarray] = []

    def watch(runner: Runner, backend: SimRunBackend) -> None:
        samples.append(backend.twin.psm("psm1").true_pose.position.copy())

    run = run_twin(tmp_path, monkeypatch, tree(with_timeout(body, "1 s")), max_duration=1.5,
                   options={"bias_mm": 0.0}, on_tick=watch)
    commands = [e for e in run.named("motion.command") if e["kind"] == "servo_cp"]
    assert len(commands) >= 8
    assert all(e["clamped"] for e in commands)
    assert all(e["speed"] == pytest.approx(0.02) for e in commands)
    assert all(e["cap"] <= 0.5e-3 + 1e-12 for e in commands)
    assert all(e["step"] <= e["cap"] + 1e-9 for e in commands)
    moves = [float(np.linalg.norm(p1 - p0)) for p0, p1 in itertools.pairwise(samples)]
    assert len(moves) >= 8
    assert max(moves) <= 0.5e-3 * 1.02, max(moves)
    total = float(np.linalg.norm(samples[-1] - samples[0]))
    assert 0.5 * 0.5e-3 * len(moves) < total <= 0.5e-3 * 1.02 * len(moves), (total, len(moves))
    assert total < 0.01  # nowhere near the 20 mm the skill asked for


# ------------------------------------------------------------------ §8.4 workspace envelope


def test_a_target_outside_the_envelope_is_refused_and_the_twin_arm_stays(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    body = {"skill": "move_to", "name": "reach",
            "params": {"arm": "psm1", "target": [0.0, 0.0, 0.2]}}
    start: dict[str, np.ndarray] = {}

    def remember(backend: SimRunBackend) -> None:
        start["p"] = backend.twin.psm("psm1").true_pose.position.copy()

    run = run_twin(tmp_path, monkeypatch, tree(with_timeout(body, "2 s")), max_duration=1.0,
                   before=remember)
    end = node_failure(run, "reach")
    assert end["detail"].startswith("TargetRefused: PSM1: target (0.0, 0.0, 200.0) mm is "
                                    "outside the workspace envelope"), end["detail"]
    (refused,) = run.named("motion.refused")
    assert "outside the workspace envelope" in refused["reason"]
    assert not [e for e in run.named("motion.command") if e["kind"] == "servo_cp"]
    assert_safe_reaction(run, end, "failed")
    moved = np.linalg.norm(run.backend.twin.psm("psm1").true_pose.position - start["p"])
    assert moved < 1e-9


# ---------------------------------------------------------------------- §8.8 on-time caps


# Found by this test: float drift on the tick clock (2.2999999 - 1.3000001 < 1.0) let the
# second pulse run one 100 ms tick past the 1 s cap; the caps now allow for it
# (executive/energy.py, CLOCK_EPSILON).
def test_an_energize_longer_than_the_continuous_cap_is_cut_and_the_gap_holds(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # energize asks for 5 s pulses; the controller cuts each at 1 s and keeps 250 ms off.
    body = energy_guard([], with_timeout(energize("5 s"), "2.5 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=3.0)
    caps = [e for e in run.named("energy.off") if e["cause"] == "continuous_cap"]
    assert len(caps) >= 2, run.named("energy.off")
    assert all(re.match(r"on for 1\.\d{3} s, continuous cap 1\.0 s", e["reason"])
               for e in caps), caps
    intervals = host_intervals(run)
    assert len(intervals) >= 2
    assert all(iv.end is not None for iv in intervals)
    assert all(iv.end - iv.start <= 1.0 + 1e-6 for iv in intervals), intervals
    assert all(iv.end - iv.start >= 0.9 for iv in intervals[:2]), intervals
    gaps = [b.start - a.end for a, b in itertools.pairwise(intervals)]
    assert gaps
    assert all(g >= 0.25 - 1e-9 for g in gaps), gaps
    assert not run.delivering
    assert run.open_activations == 0


# ------------------------------------------------------------------ §8.7 energy interlock


def test_the_forceps_coming_within_5_mm_of_the_hook_switches_energy_off(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Energy is on beside a still hook; at 0.5 s the forceps is put 3 mm from the hook's tip.
    def forceps_to_hook(backend: SimRunBackend) -> None:
        twin = backend.twin
        hook_world = twin.psm("psm1").true_pose_world
        forceps = twin.psm("psm2")
        near = Pose(hook_world.position + np.array([0.003, 0.0, 0.0]), hook_world.rotation)
        forceps.teleport(forceps.base_in_world.inverse() @ near)

    body = energy_guard([{"condition": "hook_clear_of_forceps"}],
                        with_timeout(energize("1 s"), "2 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=2.0,
                   options={"bias_mm": 0.0}, on_tick=at(0.5, forceps_to_hook))
    (inject,) = run.named("test.inject")
    trip = guard_trip(run, "HookClearOfForceps")
    assert trip["tick"] == inject["tick"] + 1
    distance = trip["values"]["distance_mm"]
    assert distance < 5.0
    assert trip["values"]["min_distance_mm"] == pytest.approx(5.0)
    assert re.fullmatch(r"hook [\d.]+ mm from the forceps < 5\.00 mm", trip["reason"])
    assert run.named("energy.on")[0]["t"] < inject["t"]
    assert_safe_reaction(run, trip, "failed")
    (interval,) = host_intervals(run)
    assert interval.end == pytest.approx(trip["t"])


def test_the_hook_lifting_more_than_2_mm_off_the_boundary_switches_energy_off(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The hook starts 1 mm above the boundary's middle point (no bias: the tip the guard uses
    # is the twin's) with energy on; at 0.5 s it is lifted 8 mm towards the camera.
    boundary = _boundary_at_start(0)
    on_boundary = boundary[len(boundary) // 2] + np.array([0.0, 0.0, -0.001])

    def place(backend: SimRunBackend, camera_point: np.ndarray) -> None:
        psm = backend.twin.psm("psm1")
        to_base = backend.registrations["psm1"]
        psm.teleport(Pose(to_base.apply(camera_point), psm.true_pose.rotation))

    body = energy_guard([{"condition": "tip_near_boundary", "params": {"arm": "psm1"}}],
                        with_timeout(energize("1 s"), "2 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=2.0,
                   options={"bias_mm": 0.0}, before=lambda b: place(b, on_boundary),
                   on_tick=at(0.5, lambda b: place(b, on_boundary
                                                   + np.array([0.0, 0.0, -0.008]))))
    (inject,) = run.named("test.inject")
    trip = guard_trip(run, "TipNearBoundary")
    assert inject["tick"] < trip["tick"] <= inject["tick"] + 2
    values = trip["values"]
    assert values["arm"] == "psm1"
    assert values["distance_mm"] > 2.0
    assert values["max_distance_mm"] == pytest.approx(2.0)
    assert re.fullmatch(r"psm1 tip [\d.]+ mm from the boundary > 2\.00 mm", trip["reason"])
    assert run.named("energy.on")[0]["t"] < inject["t"]
    assert_safe_reaction(run, trip, "failed")
    (interval,) = host_intervals(run)
    assert interval.end == pytest.approx(trip["t"])


def _press_before_the_start(session: Session) -> None:
    assert session.runtime.deadman is not None
    session.runtime.deadman.press("pedal")


def _deadman_hook(*, refresh_until: float, release_at: float | None
                  ) -> Callable[[Runner, SimRunBackend], None]:
    """An ``on_tick`` hook: the operator, who pressed the deadman before the start, holds it
    (a press every tick, as a held key or a pedal bridge repeats it) until ``refresh_until``,
    then lets go at ``release_at`` (None: just stops refreshing, as a dead input path does)."""
    released: list[bool] = []

    def hook(runner: Runner, backend: SimRunBackend) -> None:
        deadman = runner.runtime.deadman
        assert deadman is not None
        now = runner.runtime.clock.now()
        if now < refresh_until - 1e-9:
            deadman.press("pedal")
        elif release_at is not None and now >= release_at - 1e-9 and not released:
            released.append(True)
            deadman.release("pedal")
            runner.runtime.events.event("test.inject", at=release_at)

    return hook


def _assert_deadman_cut(run: TwinRun, why: str) -> Event:
    """Energy went off on the deadman, nothing came on again, the round failed, arms held."""
    (off,) = run.named("energy.off")
    assert off["cause"] == "interlock", off
    assert off["failed"] == ["deadman_held"], off
    values = off["values"]["deadman_held"]
    assert values["why"].startswith(why), values
    assert run.outcome == "failed", run.session.supervisor.reason
    assert [e for e in run.events if e["event"] == "energy.on" and e["seq"] > off["seq"]] == []
    (interval,) = host_intervals(run)
    assert interval.end == pytest.approx(off["t"])
    assert not run.delivering
    assert run.open_activations == 0
    assert "deadman_held" in node_failure(run, "zap")["detail"]
    for name in ("psm1", "psm2"):
        assert run.hold_error[name] < 1e-9, (name, run.hold_error)
        assert run.drift[name] < 1e-6, (name, run.drift)
    return off


def test_letting_go_of_the_required_deadman_switches_energy_off(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The operator holds the deadman for the first 0.5 s of a 1 s pulse, then lets go.
    body = energy_guard([], with_timeout(energize("1 s"), "2 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=2.0,
                   safety={"deadman": {"required": True}}, prepare=_press_before_the_start,
                   on_tick=_deadman_hook(refresh_until=0.5, release_at=0.5))
    (start,) = run.named("run.start")
    assert start["deadman_required"] is True
    (inject,) = run.named("test.inject")
    assert run.named("energy.on")[0]["t"] < inject["t"]
    off = _assert_deadman_cut(run, "released")
    assert off["tick"] == inject["tick"] + 1  # the next tick's check
    (release,) = run.named("deadman.release")
    assert release["source"] == "pedal"


def test_a_deadman_press_that_stops_being_refreshed_switches_energy_off(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # One press before the start and nothing after (the pedal bridge died): with a 400 ms
    # timeout the energy goes off in the first tick that sees the press older than that.
    body = energy_guard([], with_timeout(energize("1 s"), "2 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=2.0,
                   safety={"deadman": {"required": True, "timeout": "400 ms"}},
                   prepare=_press_before_the_start,
                   on_tick=_deadman_hook(refresh_until=0.0, release_at=None))
    (press,) = run.named("deadman.press")
    off = _assert_deadman_cut(run, "not refreshed")
    age = off["values"]["deadman_held"]["age_s"]
    assert 0.4 < age <= 0.4 + 0.1 + 1e-6  # within one 100 ms tick of the timeout
    assert off["t"] - press["t"] == pytest.approx(age)
    assert run.named("deadman.release") == []


def test_the_deadman_gates_nothing_unless_required(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # config/run.yaml leaves it not required (unattended twin runs): nobody presses, and the
    # pulse runs to its 1 s end.
    body = energy_guard([], with_timeout(energize("1 s"), "2 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=1.5)
    (start,) = run.named("run.start")
    assert start["deadman_required"] is False
    assert run.session.runtime.deadman is not None
    assert "deadman_held" not in run.session.runtime.energy.interlock_names
    first = host_intervals(run)[0]
    assert first.end - first.start == pytest.approx(1.0)


def test_a_required_deadman_nobody_pressed_refuses_the_first_energy(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    body = energy_guard([], with_timeout(energize("1 s"), "2 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=1.0,
                   safety={"deadman": {"required": True}})
    assert run.outcome == "failed", run.session.supervisor.reason
    assert run.named("energy.on") == []
    (refused,) = run.named("energy.refused")
    assert refused["failed"] == ["deadman_held"]
    assert refused["values"]["deadman_held"]["why"] == "never pressed"
    assert "interlocks failed: deadman_held" in node_failure(run, "zap")["detail"]
    assert host_intervals(run) == []
    assert run.hold_error["psm1"] < 1e-9


# ---------------------------------------------------------------- §8.10 single energy source


def test_energy_is_refused_and_alarmed_while_the_twin_pedal_is_pressed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def press(backend: SimRunBackend) -> None:
        backend.twin.esu.pedal_pressed = True

    body = energy_guard([], with_timeout(energize("1 s"), "2 s"))
    run = run_twin(tmp_path, monkeypatch, tree(body), max_duration=1.0, before=press)
    assert run.outcome == "failed", run.session.supervisor.reason
    assert run.named("energy.on") == []
    (refused,) = run.named("energy.refused")
    assert refused["verdict"] == "pedal_pressed"
    assert "single_energy_source" in refused["failed"]
    (alarm,) = run.named("energy.alarm")
    assert alarm["alarm"] == "pedal_pressed"
    assert "pedal is pressed" in alarm["detail"]
    end = node_failure(run, "zap")
    assert "energy refused (pedal_pressed) after 0 pulses" in end["detail"], end["detail"]
    assert host_intervals(run) == []  # the host never switched the twin ESU on
    assert run.hold_error["psm1"] < 1e-9
    assert run.drift["psm1"] < 1e-6


# --------------------------------------------------------------------- §8.12 jaw limits


def test_a_jaw_command_beyond_80_degrees_is_refused_and_the_twin_jaw_stays(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    body = {"skill": "release", "name": "open_wide", "params": {"arm": "psm2",
                                                                "open_angle": "90 deg"}}
    start: dict[str, float] = {}

    def remember(backend: SimRunBackend) -> None:
        start["jaw"] = backend.twin.psm("psm2").jaw.angle

    run = run_twin(tmp_path, monkeypatch, tree(with_timeout(body, "2 s")), max_duration=1.0,
                   before=remember)
    end = node_failure(run, "open_wide")
    assert ("TargetRefused: PSM2: jaw angle 90.0° is outside the tool's limits "
            "-40.0°..80.0°") in end["detail"], end["detail"]
    (refused,) = run.named("motion.refused")
    assert refused["kind"] == "jaw_servo"
    assert refused["jaw_goal"] == pytest.approx(math.radians(90.0))
    assert not [e for e in run.named("motion.command") if e["kind"] == "jaw_servo"]
    assert_safe_reaction(run, end, "failed")
    assert run.backend.twin.psm("psm2").jaw.angle == pytest.approx(start["jaw"], abs=1e-9)
