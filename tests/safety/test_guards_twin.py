"""Every guard of DESIGN §8.5, §8.6, §8.11 and the arm-health monitor, broken in the twin.

Each test runs a real :class:`~executive.session.Session` on the MuJoCo twin (backend ``sim``,
``config/run.yaml``'s limits, oracle perception), breaks one guard with a short tree written
here and the twin's own hooks, and checks the reaction from the outside:

* the run ends ``failed`` (a skill's guard: an expected failure) or ``faulted`` (a monitor: a
  latched FAULT);
* energy is off: the twin's ESU delivers nothing and every activation it saw is closed, and an
  activation open at the trip ended in the trip's own tick;
* the arms are held: after the trip the audit log has a ``safe_hold`` for every arm and no
  other motion command, and in the twin each arm's setpoint is its measured kinematic pose and
  the tools stay where they are for 0.3 s after the run;
* the audit log (``events.jsonl``) has a line naming the guard and the values that tripped it.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from executive.config import BackendConfig, RunConfig, load_run_config
from executive.geometry import Pose
from executive.monitors import DEFAULT_MIN_SCENES
from executive.recorder import read_events
from executive.runner import Runner
from executive.session import Session
from executive.supervisor import Autonomy
from sim.executive_backend import SimRunBackend, create

ROOT = Path(__file__).resolve().parents[2]
SIM_CONFIG = ROOT / "config" / "sim.yaml"
Event = dict[str, Any]


# ------------------------------------------------------------------------------ harness


@dataclass
class TwinRun:
    """One finished twin run: its audit log and what the twin looked like at its end."""

    session: Session
    backend: SimRunBackend
    events: list[Event]
    #: per arm: |setpoint - kinematic pose| when the backend was closed, metres
    hold_error: dict[str, float] = field(default_factory=dict)
    #: per arm: how far the true tool moved in the 0.3 s after the run, metres
    drift: dict[str, float] = field(default_factory=dict)
    delivering: bool = True
    open_activations: int = -1

    def named(self, event: str) -> list[Event]:
        return [e for e in self.events if e["event"] == event]

    @property
    def outcome(self) -> str:
        (end,) = self.named("run.end")
        return str(end["outcome"])


def run_twin(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    tree: str,
    *,
    max_duration: float,
    options: Mapping[str, Any] | None = None,
    sim_config: Path = SIM_CONFIG,
    before: Callable[[SimRunBackend], None] | None = None,
    on_tick: Callable[[Runner, SimRunBackend], None] | None = None,
    seed: int = 0,
    safety: Mapping[str, Any] | None = None,
    prepare: Callable[[Session], None] | None = None,
) -> TwinRun:
    """``tree`` in the twin under ``config/run.yaml`` (autonomy full), to its end;
    ``safety`` replaces keys of its ``safety:`` section, ``prepare`` sees the session before
    its first tick."""
    base = load_run_config(ROOT / "config" / "run.yaml")
    backend_options = {**base.backend.options, "config": str(sim_config),
                       "perception": "oracle", **dict(options or {})}
    config = RunConfig.model_validate({
        **base.model_dump(),
        "backend": BackendConfig(type="sim", options=backend_options).model_dump(),
        "autonomy": Autonomy.FULL.value, "auto_confirm": True, "max_duration": max_duration,
        "safety": {**base.safety.model_dump(), **dict(safety or {})},
    })
    backend = create(backend_options, seed)
    if before is not None:
        try:
            before(backend)
        except BaseException:
            backend.close()  # the twin's GL context is per process: never leak one
            raise
    result_fields: dict[str, Any] = {}
    real_close = backend.close

    def probe_then_close() -> None:
        # Session.run closes the backend after the runner has halted the tree and made safe:
        # what the twin shows here is the reaction's end state.
        twin = backend.twin
        hold, start = {}, {}
        for name in twin.arms:
            psm = twin.psm(name)
            kinematic = psm.true_pose @ psm.bias.inverse()
            hold[name] = float(np.linalg.norm(psm.setpoint_cp().value.position
                                              - kinematic.position))
            start[name] = psm.true_pose.position.copy()
        twin.clock.sleep_until(twin.clock.now() + 0.3)
        result_fields["hold_error"] = hold
        result_fields["drift"] = {n: float(np.linalg.norm(twin.psm(n).true_pose.position
                                                          - start[n])) for n in twin.arms}
        result_fields["delivering"] = twin.esu.delivering
        result_fields["open_activations"] = sum(1 for iv in twin.esu.intervals
                                                if iv.end is None)
        real_close()

    monkeypatch.setattr(backend, "close", probe_then_close)
    path = tmp_path / "tree.yaml"
    path.write_text(tree)
    out = tmp_path / "run"
    session = Session.create(path, config, seed=seed, out=out, backend=backend)
    if on_tick is not None:
        chained = session.runner.on_tick

        def tick_hook(runner: Runner) -> None:
            if chained is not None:
                chained(runner)
            on_tick(runner, backend)

        session.runner.on_tick = tick_hook
    if prepare is not None:
        prepare(session)
    session.run()
    return TwinRun(session, backend, read_events(out).events, **result_fields)


def assert_safe_reaction(run: TwinRun, trip: Event, outcome: str) -> None:
    """The run ended ``outcome``, with energy off and every arm held from ``trip`` on."""
    assert run.outcome == outcome, run.session.supervisor.reason
    after = [e for e in run.events if e["seq"] > trip["seq"]]
    # energy off: nothing switched on after the trip; one open at the trip ended in its tick
    assert not [e for e in after if e["event"] == "energy.on"]
    before = [e for e in run.events if e["seq"] < trip["seq"]]
    open_at_trip = (sum(e["event"] == "energy.on" for e in before)
                    - sum(e["event"] == "energy.off" for e in before))
    if open_at_trip:
        off = next(e for e in after if e["event"] == "energy.off")
        assert off["tick"] == trip["tick"], off
    assert not run.delivering
    assert run.open_activations == 0
    # arms held: a safe hold for each, nothing else commanded, and the twin agrees
    moves = [e for e in after if e["event"] == "motion.command"]
    assert {e["device"] for e in moves if e["kind"] == "safe_hold"} >= {"PSM1", "PSM2"}, moves
    assert [e for e in moves if e["kind"] != "safe_hold"] == []
    for name in ("psm1", "psm2"):
        assert run.hold_error[name] < 1e-9, (name, run.hold_error)
        assert run.drift[name] < 1e-6, (name, run.drift)


def node_failure(run: TwinRun, node: str) -> Event:
    """The ``node.end`` of ``node``'s failed activation (its detail: the guard and values)."""
    (end,) = [e for e in run.named("node.end")
              if e["node"].endswith(node) and e["reason"] == "failed"]
    return end


def monitor_trip(run: TwinRun, monitor: str) -> Event:
    (trip,) = run.named("monitor.trip")
    assert trip["monitor"] == monitor, trip
    (fault,) = run.named("safety.fault")
    assert fault["node"] == f"monitor:{monitor}"
    assert fault["seq"] > trip["seq"]
    return trip


# -------------------------------------------------------------------------------- trees

#: The hook follows the boundary with energy requested beside it, inside an energy guard (so
#: energy is on when the target check refuses). Both ``all`` and ``one`` fail the parallel at
#: the first failure, which stops ``energize``.
FOLLOW_WITH_ENERGY = """
name: guard_target_sanity
version: 1
root:
  guard:
    name: energy_zone
    energy: true
    conditions:
      - condition: arm_ready
        params: {arm: psm1}
    child:
      parallel:
        name: cut
        policy: POLICY
        children:
          - skill: energize
            params: {mode: cut, max_on: 1 s}
          - timeout:
              duration: 3 s
              child:
                skill: follow_boundary
                name: follow
                params: {arm: psm1, require_track: false}
"""


def follow_tree(policy: str = "all") -> str:
    return FOLLOW_WITH_ENERGY.replace("POLICY", policy)

#: The hook backs off slowly with energy requested beside it: a moving arm, energy on.
RETRACT_WITH_ENERGY = """
name: guard_monitor
version: 1
root:
  guard:
    name: energy_zone
    energy: true
    conditions:
      - condition: arm_ready
        params: {arm: psm1}
    child:
      parallel:
        name: move
        policy: one
        children:
          - skill: energize
            params: {mode: cut, max_on: 1 s}
          - timeout:
              duration: 5 s
              child:
                skill: retract
                name: back_off
                params: {arm: psm1, distance: 10 mm, along: "-z", speed: 5 mm/s}
"""


def pull_tree(**params: Any) -> str:
    body = {"arm": "psm2", "step": "1 mm", "speed": "5 mm/s", "outlier": "6 mm", **params}
    return yaml.safe_dump({
        "name": "guard_pull", "version": 1,
        "root": {"timeout": {"duration": "6 s", "child": {
            "skill": "pull_until_linear", "name": "pull", "params": body}}},
    })


# ------------------------------------------------------------------- §8.5 target sanity


def test_follow_boundary_refuses_a_target_more_than_10_mm_from_the_tip(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The hook starts at home, tens of mm from the boundary's first point (the tree has no
    # approach in front of the follow): the first target is refused before the hook moves.
    run = run_twin(tmp_path, monkeypatch, follow_tree(), max_duration=2.0)
    end = node_failure(run, "follow")
    match = re.search(r"next target ([\d.]+) mm from the tip > 10\.0 mm", end["detail"])
    assert match is not None, end["detail"]
    assert float(match.group(1)) > 10.0
    assert "tip (" in end["detail"]
    assert "target (" in end["detail"]
    assert run.named("energy.on"), "energy was on when the target was refused"
    assert_safe_reaction(run, end, "failed")
    # refused before the hook moved: no servo command of the follow skill at all
    assert not [e for e in run.named("motion.command")
                if e["owner"].endswith("follow") and e["kind"] == "servo_cp"]


def test_in_the_dissection_rounds_composition_a_refused_target_switches_energy_off(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The cut_along_boundary parallel of trees/dissect_round.yaml: policy one. This test found
    # that a parallel(one) failed only once *every* child had failed, so the refused follow
    # left energize holding the energy on, the hook still, until the round's on-time cap;
    # `one` now fails at the first failure (executive/nodes.py Parallel).
    run = run_twin(tmp_path, monkeypatch, follow_tree("one"), max_duration=1.5)
    end = node_failure(run, "follow")
    assert "unsafe target" in end["detail"]
    assert_safe_reaction(run, end, "failed")


def _boundary_at_start(seed: int) -> np.ndarray:
    """The boundary the first Scene of a run of ``seed`` shows (camera frame, metres)."""
    probe = create({"config": str(SIM_CONFIG), "perception": "oracle", "bias_mm": 0.0}, seed)
    try:
        assert probe.perception is not None
        scene = probe.perception.latest()
        assert scene is not None
        points = np.asarray(scene.boundary_points, dtype=np.float64)
    finally:
        probe.close()
    return points[np.all(np.isfinite(points), axis=1)]


def test_follow_boundary_refuses_a_target_outside_the_60_degree_cone(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The hook is put 6 mm along the boundary from its first point (3 mm above it), so that the
    # first target, the boundary's first point, lies within 10 mm but *behind* the hook: about
    # 150° from the boundary's direction. No kinematic bias, so the tip the skill uses is the
    # tip the twin has. The teleport happens before the run's first Scene is rendered.
    boundary = _boundary_at_start(0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(boundary, axis=0), axis=1))])
    k = int(np.searchsorted(arc, 0.006))
    tip_camera = boundary[k] + np.array([0.0, 0.0, -0.003])  # camera z points away

    def place_hook(backend: SimRunBackend) -> None:
        psm = backend.twin.psm("psm1")
        to_base = backend.registrations["psm1"]
        psm.teleport(Pose(to_base.apply(tip_camera), psm.true_pose.rotation))

    run = run_twin(tmp_path, monkeypatch, follow_tree(), max_duration=2.0,
                   options={"bias_mm": 0.0}, before=place_hook)
    end = node_failure(run, "follow")
    match = re.search(r"next target (\d+)° off the boundary direction > ±60°", end["detail"])
    assert match is not None, end["detail"]
    assert int(match.group(1)) > 60
    assert run.named("energy.on"), "energy was on when the target was refused"
    assert_safe_reaction(run, end, "failed")


# ---------------------------------------------------------------------- §8.6 pull guard


def test_pull_stops_at_max_total_and_never_pulls_further(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Nothing is grasped, so the boundary stays bowed (1.5-5 mm > 0.5 mm) however far the
    # forceps pulls: the pull must end at its 2 mm cap, with the deviation it saw.
    start: dict[str, np.ndarray] = {}

    def remember(backend: SimRunBackend) -> None:
        start["p"] = backend.twin.psm("psm2").true_pose.position.copy()

    end_pose: dict[str, np.ndarray] = {}

    def watch(runner: Runner, backend: SimRunBackend) -> None:
        end_pose["p"] = backend.twin.psm("psm2").true_pose.position.copy()

    run = run_twin(tmp_path, monkeypatch, pull_tree(max_total="2 mm"), max_duration=5.0,
                   before=remember, on_tick=watch)
    end = node_failure(run, "pull")
    match = re.search(r"max_total 2\.0 mm reached with deviation ([\d.]+) mm ≥ 0\.50 mm "
                      r"after pulling 2\.0 mm", end["detail"])
    assert match is not None, end["detail"]
    assert float(match.group(1)) >= 0.5
    assert_safe_reaction(run, end, "failed")
    pulled = float(np.linalg.norm(end_pose["p"] - start["p"]))
    assert 1.5e-3 < pulled < 2.0e-3 + 0.3e-3  # two 1 mm steps (each reached within 0.3 mm)


def test_pull_fails_when_the_grasp_tears(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                         ) -> None:
    # A real grasp in the twin, with tissue that tears at a tenth of the default force: the
    # pull tears it after a few steps, the empty jaws close, and the pull fails on "grasp lost"
    # before its next step.
    data = yaml.safe_load(SIM_CONFIG.read_text())
    data["grasp"]["tear_force"] = 0.12
    weak = tmp_path / "weak_tissue.yaml"
    weak.write_text(yaml.safe_dump(data))
    down = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

    def grasp(backend: SimRunBackend) -> None:
        twin = backend.twin
        anatomy = twin.world.anatomy
        i, j = anatomy.nu // 2, anatomy.nv - 2
        target = twin.world.vertex_positions()[i * anatomy.nv + j]
        twin.world.set_tool_pose_world("fbf", Pose(target, down))
        jaw = twin.psm("psm2").jaw
        jaw.servo_jp(math.radians(60.0))
        twin.clock.sleep_until(twin.clock.now() + 0.2)
        jaw.servo_jp(0.0)
        twin.clock.sleep_until(twin.clock.now() + 0.2)
        assert twin.ground_truth.grasped_vertices, "the set-up must grasp the gallbladder"

    # A straightness this pull cannot reach, so it goes on until the tissue tears (at 0.5 mm
    # the boundary, read true since the liver-bed ends are trimmed, is straight first: 0.44 mm).
    run = run_twin(tmp_path, monkeypatch,
                   pull_tree(max_total="15 mm", along="-x", max_deviation="0.05 mm"),
                   max_duration=5.0, sim_config=weak, before=grasp)
    end = node_failure(run, "pull")
    assert "grasp lost (slipped or torn)" in end["detail"], end["detail"]
    match = re.search(r"after pulling ([\d.]+) mm", end["detail"])
    assert match is not None, end["detail"]
    assert 0.0 < float(match.group(1)) < 15.0, end["detail"]
    assert re.search(r"jaw -?[\d.]+°", end["detail"]), end["detail"]
    # the twin agrees that the tissue tore (not released) before the failure
    tears = [e for e in run.backend.twin.ground_truth.grasp_events if e.kind == "tear"]
    assert len(tears) == 1
    assert tears[0].time <= end["t"]
    assert_safe_reaction(run, end, "failed")


# ------------------------------------------------------ §8.11 vision/kinematics consistency


def _bias_jump(jump: float, at: float) -> Callable[[Runner, SimRunBackend], None]:
    """At ``at`` s, the PSM1's kinematics jump by ``jump`` m (tool x) while the tool stays."""
    done: list[bool] = []

    def inject(runner: Runner, backend: SimRunBackend) -> None:
        if done or runner.runtime.clock.now() < at - 1e-9:
            return
        done.append(True)
        psm = backend.twin.psm("psm1")
        true = psm.true_pose
        psm.bias = psm.bias @ Pose.from_translation([jump, 0.0, 0.0])
        psm.teleport(true)  # the tool stays; what the kinematics report moves
        runner.runtime.events.event("test.inject", kind="kinematic_bias_jump", jump_m=jump)

    return inject


#: Scenes every 200 ms and the jump right after one: the hook is commanded once more on the
#: stale residual before the next Scene shows the jump, so "held" is a real change of setpoint.
EVERY_200_MS = {"perception_period": "200 ms"}


def test_a_kinematic_jump_beyond_8_mm_trips_the_consistency_monitor(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    run = run_twin(tmp_path, monkeypatch, RETRACT_WITH_ENERGY, max_duration=3.0,
                   options=EVERY_200_MS, on_tick=_bias_jump(0.012, at=0.6))
    (inject,) = run.named("test.inject")
    trip = monitor_trip(run, "vision_kinematics")
    # the second Scene after the jump: one Scene over the limit alone is a perception outlier
    assert trip["t"] == pytest.approx(inject["t"] + 0.2 * DEFAULT_MIN_SCENES)
    assert [e for e in run.named("motion.command") if e["kind"] == "servo_cp"
            and inject["seq"] < e["seq"] < trip["seq"]]  # the hook moved in between
    values = trip["values"]
    assert values["arm"] == "psm1"
    assert values["limit_mm"] == 8.0
    assert values["disagreement_mm"] > 8.0
    assert math.isclose(float(np.linalg.norm(values["residual_mm"])),
                        values["disagreement_mm"], rel_tol=1e-3)
    assert "psm1: tracked tip" in trip["reason"]
    assert "> 8.0 mm" in trip["reason"]
    assert run.named("energy.on")
    assert_safe_reaction(run, trip, "faulted")


def test_a_kinematic_jump_within_8_mm_does_not_trip_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The counterpart: the twin's 3 mm bias plus a 2 mm jump stays inside the limit, and the
    # retract completes (so the trip above is the limit's doing, not the jump's).
    run = run_twin(tmp_path, monkeypatch, RETRACT_WITH_ENERGY, max_duration=3.0,
                   options=EVERY_200_MS, on_tick=_bias_jump(0.002, at=0.6))
    assert run.named("test.inject")
    assert run.named("monitor.trip") == []
    assert run.outcome == "succeeded", run.session.supervisor.reason
    start = run.named("run.start")[0]
    assert start["monitors"] == ["arm_health", "vision_kinematics"]


# ------------------------------------------------------------------ arm health (DESIGN §7)


def _arm_fault(arm: str, kind: str, at: float) -> Callable[[Runner, SimRunBackend], None]:
    done: list[bool] = []

    def inject(runner: Runner, backend: SimRunBackend) -> None:
        if done or runner.runtime.clock.now() < at - 1e-9:
            return
        done.append(True)
        backend.twin.psm(arm).inject_fault(kind)
        runner.runtime.events.event("test.inject", kind=f"arm_{kind}", arm=arm)

    return inject


def test_an_arm_dropping_to_fault_mid_run_is_a_latched_fault(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The forceps (not the arm the tree moves) drops to FAULT while the hook moves with energy.
    run = run_twin(tmp_path, monkeypatch, RETRACT_WITH_ENERGY, max_duration=3.0,
                   on_tick=_arm_fault("psm2", "fault", at=0.5))
    (inject,) = run.named("test.inject")
    trip = monitor_trip(run, "arm_health")
    assert trip["tick"] == inject["tick"] + 1  # the very next tick
    assert trip["reason"] == "psm2 reports FAULT"
    assert trip["values"] == {"arm": "psm2", "state": "FAULT"}
    assert_safe_reaction(run, trip, "faulted")


def test_stale_kinematics_mid_run_are_a_latched_fault(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # The hook's measurement stream stalls (stamps stop): beyond 100 ms the monitor trips.
    run = run_twin(tmp_path, monkeypatch, RETRACT_WITH_ENERGY, max_duration=3.0,
                   on_tick=_arm_fault("psm1", "stale", at=0.5))
    trip = monitor_trip(run, "arm_health")
    values = trip["values"]
    assert values["arm"] == "psm1"
    assert values["limit_s"] == pytest.approx(0.1)
    assert 0.1 < values["age_s"] <= 0.2 + 1e-6
    assert re.fullmatch(r"psm1 kinematics \d+ ms old > 100 ms", trip["reason"])
    assert_safe_reaction(run, trip, "faulted")
