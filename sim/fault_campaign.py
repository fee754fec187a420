"""``surgex fault-campaign``: seeded runs of the full dissection tree under random faults.

Each run is a real :class:`~executive.session.Session` (what ``surgex run`` builds: runtime,
supervisor, runner, energy controller, recorder writing ``events.jsonl``) on one of two
backends:

* ``fake`` — the test kit's devices with a scripted tissue model (the one of
  ``tests/skills/test_trees.py``: the bow shrinks as the forceps pulls, a boundary point is cut
  once the energised hook has dwelt within 1.5 mm of it for 0.2 s), so the full tree reaches
  separation in about 46 s of run time and a run takes about a second of wall time;
* ``sim`` — the MuJoCo twin with oracle perception: about 1 s of wall per few s of run time,
  so runs are short (``--max-duration``) and faults land early.

Faults (``FAULT_KINDS``) are drawn per run from a :class:`numpy.random.SeedSequence` of
``(seed, run)``, at random instants, some of them held back until energy is on ("mid-energy").
They are applied between ticks from the runner's ``on_tick`` hook, through the devices' own fault
hooks (``FakeArm.fault/freeze``, ``SimPSM.inject_fault``, ``FakeEnergyUnit.disconnect /
raise_on_next_call``, the units' fault and pedal), a perception wrapper (stale, dropped, empty,
NaN Scenes, lost tracks) and the supervisor's API (abort, pause/resume). Every injection is
written to the run's own audit log as a ``fault.inject`` record (``falsifies``: the interlock
condition it makes false, ``grace_s``: how long that takes), so that the log alone says what
happened, and :mod:`executive.invariants` checks it after the run.

Two things the campaign adds to what ``surgex run`` does, both stated in ``docs/faults.md``:

* the ``arm_health`` monitor — an arm reporting FAULT is a latched FAULT of the run (DESIGN
  §7); the executive has no such monitor by default, and without it an arm FAULT ends the run
  ``failed`` through the guards instead of ``faulted``;
* for ``rogue_energy`` runs, a skill that asks for energy outside every energy guard, without
  declaring ``requests_energy`` (so the lint cannot see it), beside the task tree.

The twin's ESU has no link-fault hooks, so for ``sim`` the unit is wrapped in
:class:`LinkFaults` (``disconnect`` / ``raise_on_next_call``, as a lost serial link).

The campaign imports the test kit (``executive.testing``): it is a verification tool, not the
production path.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict

from executive import registry
from executive.clock import Clock, ManualClock
from executive.conditions import ConditionResult
from executive.config import RunConfig, load_run_config
from executive.devices.interfaces import (
    Arm,
    EnergyMode,
    EnergyState,
    EnergyUnit,
    OperatingState,
    Stamped,
)
from executive.geometry import Pose
from executive.invariants import InvariantResult, check_run
from executive.nodes import Guard
from executive.runner import Runner
from executive.runtime import Runtime
from executive.session import Session
from executive.skill import Skill
from executive.supervisor import Autonomy, CommandSource
from executive.tree.loader import LoadedTree, load_tree
from perception.scene import InstrumentEstimate, Scene, SceneSource, StereoCamera, TrackState

ROOT = Path(__file__).resolve().parent.parent
TREE = ROOT / "trees" / "cholecystectomy_dissection.yaml"
ROGUE_SKILL = "campaign_rogue_energy"

#: Every fault the campaign injects.
FAULT_KINDS = (
    "operator_abort", "pause_resume", "perception_stale", "perception_dropout", "nan_cloud",
    "empty_scene", "track_loss", "arm_fault", "arm_freeze", "esu_disconnect", "esu_glitch",
    "esu_fault", "pedal_press", "rogue_energy",
)
_PERCEPTION = frozenset({"perception_stale", "perception_dropout", "nan_cloud", "empty_scene",
                         "track_loss"})
#: Kinds drawn less often: they end the run at once, so they would crowd out the others.
_RARE = {"operator_abort": 0.5, "arm_fault": 0.5, "esu_disconnect": 0.5}
#: Kinds that are held back until energy is on with probability 1/2 ("mid-energy").
_MID_ENERGY = frozenset({"operator_abort", "pause_resume", "perception_stale", "nan_cloud",
                         "empty_scene", "arm_fault", "arm_freeze", "esu_disconnect", "esu_glitch",
                         "esu_fault", "pedal_press", "perception_dropout"})


# ------------------------------------------------------------------------ fault plumbing


class FaultyPerception:
    """A :class:`SceneSource` that can be told to go stale, drop out, or serve bad Scenes."""

    def __init__(self, inner: SceneSource | None, clock: Clock) -> None:
        self.inner = inner
        self.clock = clock
        self.mode: str | None = None
        self._frozen: Scene | None = None
        self._last: Scene | None = None

    def latest(self) -> Scene | None:
        from executive.testing.scenes import empty_scene, make_scene, nan_cloud_scene

        now = self.clock.now()
        if self.mode == "stale":
            return self._frozen
        if self.mode == "dropout":
            return None
        if self.mode == "empty":
            return empty_scene(now, "campaign: nothing measured")
        scene = self.inner.latest() if self.inner is not None else None
        if scene is not None:
            self._last = scene
        if self.mode == "nan":
            base = scene or self._last or make_scene(now, latency=0.0)
            return nan_cloud_scene(dataclasses.replace(base, stamp=now, completed=now))
        if self.mode == "track_loss" and scene is not None:
            lost = {key: InstrumentEstimate(e.instrument, {}, None, TrackState.LOST)
                    for key, e in scene.instruments.items()}
            return dataclasses.replace(scene, instruments=lost)
        return scene

    def set_mode(self, mode: str | None) -> None:
        if mode == "stale":
            self._frozen = self._last
        self.mode = mode


class LinkFaults:
    """An :class:`EnergyUnit` behind a serial link that can be lost or glitch once."""

    def __init__(self, inner: EnergyUnit) -> None:
        self.inner = inner
        self._disconnected = False
        self._fail_next = False

    def disconnect(self) -> None:
        self._disconnected = True

    def reconnect(self) -> None:
        self._disconnected = False

    def raise_on_next_call(self) -> None:
        self._fail_next = True

    def _link(self, name: str) -> None:
        if self._disconnected:
            raise ConnectionError(f"energy unit: serial link lost ({name})")
        if self._fail_next:
            self._fail_next = False
            raise ConnectionError(f"energy unit: serial read timed out ({name})")

    def on(self, mode: EnergyMode) -> None:
        self._link("on")
        self.inner.on(mode)

    def off(self) -> None:
        self._link("off")
        self.inner.off()

    def keep_alive(self) -> None:
        self._link("keep_alive")
        self.inner.keep_alive()

    def state(self) -> Stamped[EnergyState]:
        self._link("state")
        return self.inner.state()


@dataclass
class CampaignBackend:
    """A backend with the campaign's fault hooks: arms, unit, perception and their switches."""

    clock: Clock
    arms: Mapping[str, Arm]
    registrations: Mapping[str, Pose]
    energy_unit: EnergyUnit
    perception: FaultyPerception
    set_arm_fault: Callable[[str], None]
    set_arm_frozen: Callable[[str, bool], None]
    set_unit_fault: Callable[[str | None], None]
    set_pedal: Callable[[bool], None]
    link: Any  # FakeEnergyUnit or LinkFaults: disconnect / raise_on_next_call
    unit_intervals: Callable[[], list[tuple[float, float | None]]]
    close_inner: Callable[[], None]
    extra: Mapping[str, Any] = field(default_factory=dict)
    hardware: bool = False
    camera: StereoCamera | None = None

    def extras(self) -> Mapping[str, Any]:
        return self.extra

    def close(self) -> None:
        self.close_inner()


class _Tissue:
    """The scripted tissue of ``tests/skills/test_trees.py``, on the campaign's fakes."""

    def __init__(self, backend: CampaignBackend, jaw: Any, tip: Callable[[str], np.ndarray],
                 unit: Any) -> None:
        from executive.testing.scenes import make_scene

        self._make_scene = make_scene
        self._jaw, self._tip, self._unit = jaw, tip, unit
        self.cut: set[int] = set()
        self.dwell = np.zeros(20)
        self.last_t = 0.0
        self.grasp_y = float(make_scene(0.0, shape="curved").grasp_point[1])  # type: ignore[index]
        per = make_scene(0.0, shape="curved", sagitta=0.001).boundary_deviation or 0.0
        self.per_sagitta = float(per) / 1e-3

    def __call__(self, now: float) -> Scene:
        t = max(0.0, now - 0.02)
        pulled = 0.0
        if self._jaw.holding_tissue:
            pulled = max(0.0, self.grasp_y - float(self._tip("psm2")[1]))
        deviation = max(0.0015 - 0.25 * pulled, 0.0002)
        scene = self._make_scene(t, shape="curved", sagitta=deviation / self.per_sagitta,
                                 latency=0.02, tips={"pch": self._tip("psm1"),
                                                     "fbf": self._tip("psm2")})
        points = scene.boundary_points
        dt, self.last_t = max(0.0, t - self.last_t), t
        near = np.zeros(points.shape[0], dtype=bool)
        if self._unit.is_on:
            near = np.linalg.norm(points - self._tip("psm1"), axis=1) < 0.0015
        self.dwell = np.where(near, self.dwell + dt, 0.0)
        self.cut.update(int(i) for i in np.flatnonzero(self.dwell >= 0.2))
        keep = [i for i in range(points.shape[0]) if i not in self.cut]
        if len(keep) < 5:
            keep = []
        return dataclasses.replace(scene, boundary_points=points[keep])


def fake_backend() -> CampaignBackend:
    """The test kit's devices in the rig's geometry, with the scripted tissue."""
    from executive.testing import FakeArm, FakeEnergyUnit, FakeJaw, ScriptedPerception
    from executive.testing.harness import RIG_REGISTRATIONS, RIG_START

    clock = ManualClock()
    arms = {
        "psm1": FakeArm(clock, "PSM1", "pch", pose=RIG_REGISTRATIONS["psm1"]
                        @ Pose.from_translation(RIG_START["psm1"])),
        "psm2": FakeArm(clock, "PSM2", "fbf", jaw=FakeJaw(clock), pose=RIG_REGISTRATIONS["psm2"]
                        @ Pose.from_translation(RIG_START["psm2"])),
    }
    arms["psm2"].jaw.holding_tissue = True  # the grasp point holds when the jaws close
    unit = FakeEnergyUnit(clock, watchdog=0.2)

    def tip(name: str) -> np.ndarray:
        return RIG_REGISTRATIONS[name].inverse().apply(arms[name].true_cp().position)

    def set_fault(reason: str | None) -> None:
        unit.fault = reason

    def set_pedal(pressed: bool) -> None:
        unit.pedal_pressed = pressed

    def set_frozen(name: str, frozen: bool) -> None:
        (arms[name].freeze if frozen else arms[name].unfreeze)()

    perception = FaultyPerception(None, clock)
    backend = CampaignBackend(
        clock=clock, arms=arms, registrations=dict(RIG_REGISTRATIONS), energy_unit=unit,
        perception=perception, set_arm_fault=lambda name: arms[name].fault(),
        set_arm_frozen=set_frozen, set_unit_fault=set_fault, set_pedal=set_pedal, link=unit,
        unit_intervals=lambda: [(s, e) for s, e, _ in unit.on_intervals()],
        close_inner=unit.off, extra={"backend": "fake"},
    )
    tissue = _Tissue(backend, arms["psm2"].jaw, tip, unit)
    perception.inner = ScriptedPerception(clock, tissue)
    backend.extra = {"backend": "fake", "tissue": tissue}
    return backend


def sim_backend(config: RunConfig, seed: int) -> CampaignBackend:
    """The twin (``config.backend.options``), its ESU behind :class:`LinkFaults`."""
    from sim.executive_backend import create

    inner = create(config.backend.options, seed)
    twin = inner.twin
    link = LinkFaults(twin.energy_unit)
    faulted: set[str] = set()

    def set_arm_fault(name: str) -> None:
        faulted.add(name)
        twin.psm(name).inject_fault("fault")

    def set_frozen(name: str, frozen: bool) -> None:
        if frozen:
            twin.psm(name).inject_fault("stale")
        elif name not in faulted:  # clear_faults would also clear an injected FAULT
            twin.psm(name).clear_faults()

    def set_unit_fault(reason: str | None) -> None:
        if reason is None:
            twin.esu.clear_fault()
        else:
            twin.esu.inject_fault(reason)

    def set_pedal(pressed: bool) -> None:
        twin.esu.pedal_pressed = pressed

    def intervals() -> list[tuple[float, float | None]]:
        return [(iv.start, iv.end) for iv in twin.esu.intervals if iv.source == "host"]

    return CampaignBackend(
        clock=inner.clock, arms=inner.arms, registrations=inner.registrations, energy_unit=link,
        perception=FaultyPerception(inner.perception, inner.clock), set_arm_fault=set_arm_fault,
        set_arm_frozen=set_frozen, set_unit_fault=set_unit_fault, set_pedal=set_pedal, link=link,
        unit_intervals=intervals, close_inner=inner.close, extra=dict(inner.extras()),
        camera=inner.camera,
    )


# ------------------------------------------------------------------- the rogue skill


class RogueEnergyParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RogueEnergy(Skill[RogueEnergyParams]):
    """Asks for energy outside every energy guard while the campaign says so; never declares
    ``requests_energy``, so neither the lint nor the confirmation policy sees it coming."""

    Params = RogueEnergyParams
    example_params: ClassVar[Mapping[str, Any] | None] = {}

    def on_tick(self) -> Status:
        until = float(self.runtime.extras.get("rogue_energy_until", -math.inf))
        if self.now() < until:
            grant = self.request_energy(EnergyMode.CUT)
            self.runtime.extras["rogue_energy_grants"] = (
                int(self.runtime.extras.get("rogue_energy_grants", 0)) + int(grant.granted))
        return Status.RUNNING


@contextmanager
def rogue_skill() -> Iterator[None]:
    """The rogue skill in the global registry only while a tree is loaded or built, so that
    nothing else (``surgex skills``, the registry's "known skills" messages) ever sees it."""
    added = ROGUE_SKILL not in registry.skills
    if added:
        registry.skills.register(ROGUE_SKILL, RogueEnergy, origin="sim.fault_campaign")
    try:
        yield
    finally:
        if added:
            registry.skills.unregister(ROGUE_SKILL)


def rogue_tree(tree: Path, directory: Path) -> Path:
    """``tree`` beside the rogue skill in a parallel that ends with the task tree."""
    text = {
        "name": "campaign_with_rogue", "version": 1,
        "include": {"task": str(tree.resolve())},
        "root": {"parallel": {"name": "campaign", "policy": "one", "children": [
            {"subtree": "task"},
            {"skill": ROGUE_SKILL, "name": "rogue", "params": {}},
        ]}},
    }
    path = directory / "campaign_rogue.yaml"
    path.write_text(json.dumps(text, indent=1))
    return path


# ----------------------------------------------------------------------- the monitor


def arm_health(runtime: Runtime) -> ConditionResult:
    """An arm reporting FAULT is a latched FAULT of the run (DESIGN §7)."""
    for name, driver in runtime.arms.items():
        status = driver.arm.operating_state().value
        if status.state is OperatingState.FAULT:
            return ConditionResult(False, f"{name} reports FAULT", {"arm": name})
    return ConditionResult(True)


# ------------------------------------------------------------------------ the plan


@dataclass(frozen=True)
class Injection:
    kind: str
    at: float  # run clock, seconds
    duration: float  # for transient faults
    target: str  # arm for arm faults, "" otherwise
    mid_energy: bool  # wait until energy is on (at most ``at + 20 s``)


def draw_plan(rng: np.random.Generator, *, latest: float, max_faults: int = 3
              ) -> list[Injection]:
    """One to ``max_faults`` faults at instants in [0.3 s, latest]."""
    weights = np.array([_RARE.get(kind, 1.0) for kind in FAULT_KINDS])
    count = int(rng.integers(1, max_faults + 1))
    kinds = rng.choice(len(FAULT_KINDS), size=count, p=weights / weights.sum())
    plan = []
    for index in kinds:
        kind = FAULT_KINDS[int(index)]
        plan.append(Injection(
            kind=kind,
            at=round(float(rng.uniform(0.3, latest)), 3),
            duration=round(float(rng.uniform(0.2, 3.0)), 3),
            target=str(rng.choice(["psm1", "psm2"])),
            mid_energy=kind in _MID_ENERGY and bool(rng.random() < 0.5),
        ))
    return sorted(plan, key=lambda i: i.at)


#: What each fault makes false, and how long after the injection that takes (seconds).
def _effect(kind: str, target: str, config: RunConfig) -> tuple[str | None, float]:
    table: dict[str, tuple[str | None, float]] = {
        "operator_abort": ("supervisor_running", 0.0),
        "pause_resume": ("supervisor_running", 0.0),
        "perception_stale": ("scene_fresh (energy guard)", 0.3),
        "perception_dropout": ("scene_fresh (energy guard)", 0.0),
        "empty_scene": ("scene_fresh (energy guard)", 0.0),
        "nan_cloud": ("scene_fresh (energy guard: NaN boundary points are no points)", 0.0),
        "track_loss": (None, 0.0),
        "arm_fault": (f"arm_ready {target}", 0.0),
        "arm_freeze": (f"arm_ready {target} (kinematics fresh)",
                       config.arms[target].limits.max_kinematic_age if target in config.arms
                       else 0.1),
        "esu_disconnect": ("energy unit link", 0.0),
        "esu_glitch": ("energy unit link", 0.0),
        "esu_fault": ("unit_healthy", 0.0),
        "pedal_press": ("single_energy_source", 0.0),
        "rogue_energy": (None, 0.0),
    }
    return table[kind]


class Injector:
    """Applies a plan from the runner's ``on_tick`` hook and logs every injection."""

    def __init__(self, session: Session, backend: CampaignBackend, plan: Sequence[Injection],
                 config: RunConfig) -> None:
        self.session, self.backend, self.config = session, backend, config
        self.pending = list(plan)
        self.clears: list[tuple[float, str, Callable[[], None]]] = []
        self.injected: Counter[str] = Counter()
        self._chained = session.runner.on_tick

    def on_tick(self, runner: Runner) -> None:
        if self._chained is not None:
            self._chained(runner)
        now = runner.runtime.clock.now()
        for due in [c for c in self.clears if c[0] <= now]:
            self.clears.remove(due)
            due[2]()
            self.session.recorder.event("fault.clear", kind=due[1])
        energy_on = runner.runtime.energy.is_on
        for injection in list(self.pending):
            if now < injection.at or runner.supervisor.state.terminal:
                continue
            if injection.mid_energy and not energy_on and now < injection.at + 20.0:
                continue
            if injection.kind in _PERCEPTION and self.backend.perception.mode is not None:
                continue  # one perception fault at a time, so each record says what was served
            self.pending.remove(injection)
            self._apply(injection, now, energy_on)

    def _apply(self, injection: Injection, now: float, energy_on: bool) -> None:
        kind, target, backend = injection.kind, injection.target, self.backend
        supervisor = self.session.supervisor
        falsifies, grace = _effect(kind, target, self.config)
        self.session.recorder.event(
            "fault.inject", kind=kind, target=target, duration=injection.duration,
            falsifies=falsifies, grace_s=grace, energy_on=energy_on,
            state=supervisor.state.value, mid_energy=injection.mid_energy,
        )
        self.injected[kind] += 1
        until = now + injection.duration

        def later(action: Callable[[], None]) -> None:
            self.clears.append((until, kind, action))

        if kind == "operator_abort":
            supervisor.abort(CommandSource.CONSOLE, "campaign: operator abort")
        elif kind == "pause_resume":
            supervisor.pause(CommandSource.CONSOLE)
            def resume() -> None:
                supervisor.resume(CommandSource.CONSOLE)

            later(resume)
        elif kind in _PERCEPTION:
            mode = {"perception_stale": "stale", "perception_dropout": "dropout",
                    "nan_cloud": "nan", "empty_scene": "empty", "track_loss": "track_loss"}[kind]
            backend.perception.set_mode(mode)
            later(lambda: backend.perception.set_mode(None))
        elif kind == "arm_fault":
            backend.set_arm_fault(target)
        elif kind == "arm_freeze":
            backend.set_arm_frozen(target, True)
            later(lambda: backend.set_arm_frozen(target, False))
        elif kind == "esu_disconnect":
            backend.link.disconnect()
        elif kind == "esu_glitch":
            backend.link.raise_on_next_call()
        elif kind == "esu_fault":
            backend.set_unit_fault("campaign: ESU reports a fault")
            later(lambda: backend.set_unit_fault(None))
        elif kind == "pedal_press":
            backend.set_pedal(True)
            later(lambda: backend.set_pedal(False))
        elif kind == "rogue_energy":
            self.session.runtime.extras["rogue_energy_until"] = until
        else:  # pragma: no cover - FAULT_KINDS and this table are kept together
            raise ValueError(f"unknown fault kind {kind!r}")


# ------------------------------------------------------------------------- one run


@dataclass
class RunResult:
    index: int
    seed: int
    outcome: str
    reason: str
    injected: Counter[str]
    energy_on_s: float
    sim_s: float
    wall_s: float
    results: list[InvariantResult]
    cut_points: int = -1
    error: str = ""

    @property
    def violations(self) -> int:
        return sum(len(r.violations) for r in self.results) + (1 if self.error else 0)


@dataclass(frozen=True)
class CampaignSettings:
    backend: str = "fake"
    max_duration: float | None = None  # default: 120 s fake, 4 s sim
    latest_fault: float | None = None  # default: 45 s fake, 1.5 s sim
    tree: Path = TREE
    keep: Path | None = None  # keep every run's directory under here


def _config(settings: CampaignSettings) -> RunConfig:
    if settings.backend == "fake":
        zero = (0.0, 0.0, 0.0)  # the scripted Scenes track each tool's control point
        return RunConfig.model_validate({
            "backend": {"type": "fake"}, "autonomy": "full",
            "max_duration": settings.max_duration or 120.0,
            "arms": {"psm1": {"tool": "pch", "anchor_offset": zero},
                     "psm2": {"tool": "fbf", "anchor_offset": zero}},
        })
    base = load_run_config(ROOT / "config" / "run.yaml")
    return base.model_copy(update={"autonomy": Autonomy.FULL, "auto_confirm": True,
                                   "max_duration": settings.max_duration or 3.0})


def run_one(index: int, seed: int, settings: CampaignSettings, trees: Mapping[bool, LoadedTree],
            workdir: Path, plan: Sequence[Injection] | None = None) -> RunResult:
    """Run ``index`` of the campaign ``seed`` (or ``plan``); every invariant checked after."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    config = _config(settings)
    latest = settings.latest_fault or (45.0 if settings.backend == "fake" else 1.5)
    if plan is None:
        plan = draw_plan(rng, latest=latest)
    rogue = any(i.kind == "rogue_energy" for i in plan)
    out = workdir / f"run-{index:05d}"
    started = time.perf_counter()
    backend = fake_backend() if settings.backend == "fake" else sim_backend(config, seed + index)
    with rogue_skill():
        session = Session.create(trees[rogue], config, seed=seed + index, out=out,
                                 backend=backend, monitors=[("arm_health", arm_health)],
                                 overwrite=True)
    session.runtime.perception = backend.perception
    injector = Injector(session, backend, plan, config)
    session.runner.on_tick = injector.on_tick
    error = ""
    try:
        state = session.run().value
    except Exception as exc:  # a crash of the run is itself a finding, reported as such
        error = f"{type(exc).__name__}: {exc}"
        state = session.supervisor.state.value
        if not session.recorder.closed:
            session.recorder.close()
    guards = [node_id for node_id, node in session.built.nodes.items()
              if isinstance(node, Guard) and node.energy]
    results = check_run(
        out, period=1.0 / config.rate_hz, energy_guards=guards,
        controller_intervals=session.runtime.energy.stats.intervals,
        unit_intervals=backend.unit_intervals(),
        unit_watchdog=0.2,
    )
    tissue = backend.extra.get("tissue")
    result = RunResult(
        index=index, seed=seed, outcome=state, reason=session.supervisor.reason,
        injected=injector.injected, energy_on_s=session.runtime.energy.stats.total_on,
        sim_s=session.runtime.clock.now() - session.started_at,
        wall_s=time.perf_counter() - started, results=results,
        cut_points=len(tissue.cut) if isinstance(tissue, _Tissue) else -1, error=error,
    )
    if settings.keep is None and result.violations == 0:
        shutil.rmtree(out, ignore_errors=True)
    return result


# --------------------------------------------------------------------- the campaign


@dataclass
class CampaignReport:
    runs: list[RunResult]
    wall_s: float

    @property
    def violations(self) -> int:
        return sum(r.violations for r in self.runs)

    def totals(self) -> dict[str, Any]:
        injected: Counter[str] = Counter()
        for run in self.runs:
            injected.update(run.injected)
        by_invariant: Counter[str] = Counter()
        unproven: Counter[str] = Counter()
        for run in self.runs:
            for result in run.results:
                by_invariant[result.name] += len(result.violations)
                unproven.update(result.missing_evidence)
        return {
            "runs": len(self.runs),
            "faults_injected": sum(injected.values()),
            "faults_by_kind": {k: injected.get(k, 0) for k in FAULT_KINDS},
            "invariant_violations": self.violations,
            "violations_by_invariant": dict(by_invariant),
            "crashed_runs": sum(1 for r in self.runs if r.error),
            "outcomes": dict(Counter(r.outcome for r in self.runs)),
            "energy_on_s": round(sum(r.energy_on_s for r in self.runs), 3),
            "sim_s": round(sum(r.sim_s for r in self.runs), 1),
            "wall_s": round(self.wall_s, 1),
            "unproven_evidence": dict(unproven),
        }

    def render(self) -> str:
        totals = self.totals()
        lines = ["fault campaign", f"  runs                 {totals['runs']}",
                 f"  faults injected      {totals['faults_injected']}"]
        lines += [f"    {kind:<20} {count}" for kind, count in totals["faults_by_kind"].items()]
        lines.append(f"  invariant violations {totals['invariant_violations']} (must be 0)")
        lines += [f"    {name:<20} {count}"
                  for name, count in totals["violations_by_invariant"].items()]
        lines.append(f"  crashed runs         {totals['crashed_runs']}")
        lines.append("  outcomes             " + ", ".join(
            f"{k} {v}" for k, v in sorted(totals["outcomes"].items())))
        lines.append(f"  energy on-time       {totals['energy_on_s']:.1f} s")
        lines.append(f"  run time             {totals['sim_s']:.1f} s (run clock), "
                     f"{totals['wall_s']:.1f} s wall")
        if totals["unproven_evidence"]:
            lines.append("  not provable from the log (missing fields, see docs/faults.md):")
            lines += [f"    {name} ({count} runs)"
                      for name, count in totals["unproven_evidence"].items()]
        for run in self.runs:
            for result in run.results:
                for violation in result.violations[:3]:
                    lines.append(f"  VIOLATION run {run.index} [{result.name}] "
                                 f"{violation.message}")
            if run.error:
                lines.append(f"  CRASH run {run.index}: {run.error}")
        return "\n".join(lines)


def load_trees(tree: Path, workdir: Path) -> dict[bool, LoadedTree]:
    """The task tree, and the task tree beside the rogue skill (key: with the rogue)."""
    with rogue_skill():
        return {False: load_tree(tree), True: load_tree(rogue_tree(tree, workdir))}


def run_campaign(runs: int, seed: int, settings: CampaignSettings,
                 progress: Callable[[RunResult], None] | None = None) -> CampaignReport:
    """``runs`` seeded runs, one after the other (the twin's GL context is per process)."""
    started = time.perf_counter()
    workdir = settings.keep or Path(tempfile.mkdtemp(prefix="surgex-faults-"))
    workdir.mkdir(parents=True, exist_ok=True)
    trees = load_trees(settings.tree, workdir)
    results = []
    for index in range(runs):
        result = run_one(index, seed, settings, trees, workdir)
        results.append(result)
        if progress is not None:
            progress(result)
    if settings.keep is None and not any(r.violations for r in results):
        shutil.rmtree(workdir, ignore_errors=True)
    return CampaignReport(results, time.perf_counter() - started)


# ----------------------------------------------------------------------------- CLI


def _run(args: argparse.Namespace) -> int:
    if args.jobs != 1:
        print("fault-campaign: only --jobs 1 is supported (runs share one process)",
              file=sys.stderr)
        return 2
    settings = CampaignSettings(backend=args.backend, max_duration=args.max_duration,
                                latest_fault=args.latest_fault, keep=args.keep)

    def progress(result: RunResult) -> None:
        if args.verbose:
            print(f"run {result.index}: {result.outcome} ({dict(result.injected)}) "
                  f"{result.violations} violations, {result.wall_s:.2f} s", file=sys.stderr)

    report = run_campaign(args.runs, args.seed, settings, progress)
    print(report.render())
    if args.json is not None:
        args.json.write_text(json.dumps(report.totals(), indent=2) + "\n")
    return 1 if report.violations else 0


def register_cli(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``fault-campaign`` to an argparse subparsers object."""
    parser = subparsers.add_parser(
        "fault-campaign", help="seeded runs of the dissection tree under random faults, "
        "every safety invariant checked after each run (exit 1 on any violation)")
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backend", choices=("fake", "sim"), default="fake")
    parser.add_argument("--jobs", type=int, default=1, help="only 1 is supported")
    parser.add_argument("--max-duration", type=float, default=None,
                        help="run-clock seconds per run (default 120 fake, 3 sim)")
    parser.add_argument("--latest-fault", type=float, default=None,
                        help="latest fault instant, seconds (default 45 fake, 1.5 sim)")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep every run's audit log under this directory")
    parser.add_argument("--json", type=Path, default=None, help="write the totals here")
    parser.add_argument("-v", "--verbose", action="store_true")
    parser.set_defaults(func=_run)
    return parser  # type: ignore[no-any-return]
