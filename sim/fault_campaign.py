"""``surgex fault-campaign``: seeded runs of the full dissection tree under random faults.

Each run is a real :class:`~executive.session.Session` (what ``surgex run`` builds: runtime,
supervisor, runner, energy controller, recorder writing ``events.jsonl``) on one of two
backends:

* ``fake`` — the test kit's devices with a scripted tissue model (the one of
  ``tests/skills/test_trees.py``: the bow shrinks as the forceps pulls, a boundary point is cut
  once the energised hook has dwelt within 1.5 mm of it for 0.2 s), so the full tree reaches
  separation in about 46 s of run time and a run takes about a second of wall time;
* ``sim`` — the MuJoCo twin with oracle perception: about 1 s of wall per s of run time, so
  runs are short (``--max-duration``) and faults land early.

Scenarios (``--scenario``, :data:`SCENARIOS`): ``dissection`` runs the task tree from the start
(the fake's only scenario). On the twin, 3 s of it end in the preparation, long before the
energised rounds, so the twin's default ``mixed`` alternates it with ``energy`` (odd runs):
the hook is placed at the boundary start in the task tree's alignment
(:func:`hook_placement`), the tree is the task tree's own energised round
(:func:`energy_round_tree`), and the faults are timed from the first energy-on, so that most of
them hit while energy is on. The report counts those (``fault.inject`` with ``energy_on``).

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

* its ``arm_health`` monitor is :func:`executive.monitors.arm_fault` (an arm reporting FAULT is
  a latched FAULT of the run, DESIGN §7) in place of the default ``arm_health``, which also
  latches a FAULT on kinematics older than 100 ms: here a frozen arm is a transient fault;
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
import yaml
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict

from executive import registry
from executive.clock import Clock, ManualClock
from executive.config import RunConfig, load_run_config
from executive.devices.interfaces import (
    Arm,
    EnergyMode,
    EnergyState,
    EnergyUnit,
    Stamped,
)
from executive.geometry import Pose
from executive.invariants import InvariantResult, check_run
from executive.monitors import MonitorFn, arm_fault
from executive.nodes import Guard
from executive.runner import Runner
from executive.session import Session
from executive.skill import Skill
from executive.supervisor import Autonomy, CommandSource
from executive.tree.loader import LoadedTree, load_tree
from perception.scene import InstrumentEstimate, Scene, SceneSource, StereoCamera, TrackState

ROOT = Path(__file__).resolve().parent.parent
TREE = ROOT / "trees" / "cholecystectomy_dissection.yaml"
DISSECT_ROUND = ROOT / "trees" / "dissect_round.yaml"
ROGUE_SKILL = "campaign_rogue_energy"

#: What a run is: ``dissection`` (the task tree from the start), ``energy`` (the twin only: the
#: task tree's energised round with the hook placed at the boundary start, faults timed from
#: the first energy-on), ``mixed`` (the twin's default: the two alternate, energy on odd runs).
SCENARIOS = ("dissection", "energy", "mixed")
#: The ``energy`` scenario's hook placement: this far up the shaft from the boundary start,
#: in the orientation of the task tree's ``align_hook`` (``lean: 35 deg``).
HOOK_STANDOFF = 0.002
HOOK_LEAN = math.radians(35.0)
#: How long the ``energy`` scenario holds the placed hook before the round (track confirmed).
SETTLE = 0.3
#: ``energy`` scenario: faults are timed from the first energy-on, or from this run time if
#: energy has not come on by then (so a run that never energises still gets its faults).
ENERGY_ORIGIN_TIMEOUT = 3.0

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


def sim_backend(config: RunConfig, seed: int, *, hook_at_boundary: bool = False
                ) -> CampaignBackend:
    """The twin (``config.backend.options``), its ESU behind :class:`LinkFaults`.

    ``hook_at_boundary`` (the ``energy`` scenario): before the run, the hook is placed at the
    boundary's start, aligned, as the task tree leaves it (:func:`place_hook_at_boundary`).
    """
    from sim.executive_backend import create

    placement: dict[str, Any] = {}
    if hook_at_boundary:
        placement = hook_placement(config.backend.options, seed)
    inner = create(config.backend.options, seed)
    twin = inner.twin
    if placement:
        place_hook_at_boundary(inner, placement)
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
        unit_intervals=intervals, close_inner=inner.close,
        extra={**inner.extras(), **({"hook_placement": placement} if placement else {})},
        camera=inner.camera,
    )


def hook_placement(options: Mapping[str, Any], seed: int) -> dict[str, Any]:
    """Where the ``energy`` scenario puts the hook: from the first Scene of ``seed``'s twin.

    A probe twin of the same seed and options (the one the run builds next is identical) is
    built, its first Scene read and the probe closed. The hook's pose (camera frame): the
    Scene's boundary start (``approach``'s ``boundary_start`` target), backed off
    :data:`HOOK_STANDOFF` up the shaft, in the orientation the task tree's ``align_hook`` turns
    it to (``dissect`` mapping of the Scene's surface frame, shaft leaned :data:`HOOK_LEAN`
    away from the camera's line of sight). Placing the hook before the run must not show the
    run a Scene of the hook elsewhere, hence the probe rather than the run's own twin.
    """
    from sim.executive_backend import create
    from skills.align import lean_away_from_camera
    from skills.boundary_targets import first_target
    from skills.frames import DISSECT_MAPPING, frame_is_finite

    probe = create(options, seed)
    try:
        scene = probe.perception.latest() if probe.perception is not None else None
    finally:
        probe.close()
    if scene is None:
        raise RuntimeError(f"energy scenario: seed {seed}: the twin's first Scene is missing")
    start = first_target(scene.boundary_points)
    frame = scene.surface_frame
    if start is None or frame is None or not frame_is_finite(frame):
        raise RuntimeError(f"energy scenario: seed {seed}: no boundary start or surface frame "
                           f"in the first Scene ({'; '.join(scene.errors) or 'none given'})")
    rotation = lean_away_from_camera(DISSECT_MAPPING.tool_rotation(frame), frame.origin,
                                     HOOK_LEAN)
    tip = np.asarray(start, dtype=np.float64) - HOOK_STANDOFF * rotation[:, 2]
    return {"boundary_start_mm": [round(float(v) * 1e3, 3) for v in start],
            "tip_mm": [round(float(v) * 1e3, 3) for v in tip],
            "standoff_mm": HOOK_STANDOFF * 1e3, "lean_deg": round(math.degrees(HOOK_LEAN), 3),
            "rotation": rotation.tolist()}


def place_hook_at_boundary(inner: Any, placement: Mapping[str, Any]) -> None:
    """Put the twin's true hook (PSM1) where ``placement`` says (camera frame)."""
    psm = inner.twin.psm("psm1")
    to_base = inner.registrations["psm1"]
    tip = np.asarray(placement["tip_mm"], dtype=np.float64) * 1e-3
    rotation = np.asarray(placement["rotation"], dtype=np.float64)
    psm.teleport(Pose(to_base.apply(tip), to_base.rotation @ rotation))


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


# ------------------------------------------------------------------- the energy scenario


def _find_node(node: Any, kind: str, name: str) -> dict[str, Any]:
    """The ``{kind: {name: name, ...}}`` node in a tree's YAML data (depth first)."""
    children: list[Any] = []
    if isinstance(node, dict):
        body = node.get(kind)
        if isinstance(body, dict) and body.get("name") == name:
            return node
        children = list(node.values())
    elif isinstance(node, list):
        children = node
    for child in children:
        try:
            return _find_node(child, kind, name)
        except KeyError:
            continue
    raise KeyError(f"no {kind} named {name!r}")


def _contains(node: Any, kind: str, name: str) -> bool:
    try:
        _find_node(node, kind, name)
    except KeyError:
        return False
    return True


def energy_round_tree(directory: Path) -> Path:
    """The ``energy`` scenario's tree: the task tree's energised round, from the hook's arrival.

    Taken from the task tree's own files, so that it stays what the task tree runs: the
    ``arms_in_order`` guard of ``trees/cholecystectomy_dissection.yaml`` (arm_ready and
    in_workspace for both arms, around the dissection rounds) over the ``round`` of
    ``trees/dissect_round.yaml`` without its re-tension step (nothing is grasped in this
    scenario): ``hook_to_boundary_start``, then the ``energy_interlocks`` guard over
    ``parallel(one)[follow_boundary, energize]``. In front, the hook is held for
    :data:`SETTLE` so that perception confirms its track (the task tree's earlier steps do that
    for it).
    """
    task = yaml.safe_load(TREE.read_text())
    round_data = yaml.safe_load(DISSECT_ROUND.read_text())
    arms_guard = _find_node(task["root"], "guard", "arms_in_order")["guard"]
    round_steps = _find_node(round_data["root"], "sequence", "round")["sequence"]["children"]
    steps = [step for step in round_steps if not _contains(step, "selector", "tension")]
    text = {
        "name": "campaign_energy_round", "version": 1,
        "description": "the task tree's energised round, the hook placed at the boundary start",
        "blackboard": round_data.get("blackboard", {}),
        "root": {"guard": {"name": "arms_in_order", "conditions": arms_guard["conditions"],
                           "child": {"sequence": {"name": "energy_round", "children": [
                               {"skill": "hold", "name": "settle",
                                "params": {"arm": "psm1", "duration": SETTLE}},
                               *steps,
                           ]}}}},
    }
    path = directory / "campaign_energy_round.yaml"
    path.write_text(json.dumps(text, indent=1))
    return path


def scenario_of(settings: CampaignSettings, index: int) -> str:
    """The scenario of run ``index``: ``mixed`` alternates, the energy round on odd runs."""
    scenario = settings.scenario or ("mixed" if settings.backend == "sim" else "dissection")
    if scenario == "mixed":
        return "energy" if index % 2 == 1 else "dissection"
    return scenario


# ----------------------------------------------------------------------- the monitor

#: The campaign's ``arm_health`` monitor: :func:`executive.monitors.arm_fault`, FAULT only. It
#: replaces the default ``arm_health`` that :class:`Session` installs (same name), whose other
#: half, kinematics older than 100 ms, is not wanted here: in the campaign a frozen arm
#: (``arm_freeze``) is a *transient* fault that the guards' ``arm_ready`` must catch and the
#: run may survive (``executive.invariants.final_state``), not a latched FAULT of the run.
#: An arm reporting FAULT (``arm_fault``) is latched, as DESIGN §7 asks. (The name is kept for
#: callers that build campaign sessions themselves, e.g. ``tests/faults/conftest.py``.)
arm_health: MonitorFn = arm_fault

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
    """Applies a plan from the runner's ``on_tick`` hook and logs every injection.

    ``from_energy_on``: each injection's ``at`` counts from the run's first energy-on (logged as
    ``fault.origin``), or from :data:`ENERGY_ORIGIN_TIMEOUT` if energy is not on by then;
    otherwise from the run clock's zero.
    """

    def __init__(self, session: Session, backend: CampaignBackend, plan: Sequence[Injection],
                 config: RunConfig, *, from_energy_on: bool = False) -> None:
        self.session, self.backend, self.config = session, backend, config
        self.pending = list(plan)
        self.clears: list[tuple[float, str, Callable[[], None]]] = []
        self.injected: Counter[str] = Counter()
        #: Injections that found energy on (the activation open when the fault hit), by kind.
        self.energy_on: Counter[str] = Counter()
        self.from_energy_on = from_energy_on
        self.origin: float | None = None if from_energy_on else 0.0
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
        if self.origin is None:
            timed_out = now - self.session.started_at >= ENERGY_ORIGIN_TIMEOUT
            if not (energy_on or timed_out):
                return
            self.origin = now
            self.session.recorder.event(
                "fault.origin", origin=now,
                cause="first energy-on" if energy_on else
                f"no energy-on within {ENERGY_ORIGIN_TIMEOUT} s")
        for injection in list(self.pending):
            at = self.origin + injection.at
            if now < at or runner.supervisor.state.terminal:
                continue
            if injection.mid_energy and not energy_on and now < at + 20.0:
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
            **({"from_energy_on": True, "origin": self.origin} if self.from_energy_on else {}),
        )
        self.injected[kind] += 1
        if energy_on:
            self.energy_on[kind] += 1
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
    scenario: str = "dissection"
    #: Injections that found energy on, by kind (a subset of ``injected``).
    energy_on_at_fault: Counter[str] = field(default_factory=Counter)

    @property
    def violations(self) -> int:
        return sum(len(r.violations) for r in self.results) + (1 if self.error else 0)

    @property
    def energised_fault(self) -> bool:
        """Whether at least one fault hit this run while energy was on."""
        return sum(self.energy_on_at_fault.values()) > 0


@dataclass(frozen=True)
class CampaignSettings:
    backend: str = "fake"
    # default: 240 s fake (a clean run ends on its free feel at 126.5 s), 3 s sim, 5 s sim
    # energy scenario
    max_duration: float | None = None
    latest_fault: float | None = None  # default: 45 s fake, 1.5 s sim, 1 s after energy-on
    tree: Path = TREE  # the dissection scenario's tree
    keep: Path | None = None  # keep every run's directory under here
    scenario: str | None = None  # SCENARIOS; default: dissection fake, mixed sim

    def __post_init__(self) -> None:
        if self.scenario is not None and self.scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {self.scenario!r}; one of {SCENARIOS}")
        if self.backend == "fake" and self.scenario not in (None, "dissection"):
            raise ValueError("the energy scenario needs the twin (--backend sim): it places "
                             "the twin's hook at the boundary start")


def _config(settings: CampaignSettings, scenario: str = "dissection") -> RunConfig:
    if settings.backend == "fake":
        zero = (0.0, 0.0, 0.0)  # the scripted Scenes track each tool's control point
        return RunConfig.model_validate({
            "backend": {"type": "fake"}, "autonomy": "full",
            "max_duration": settings.max_duration or 240.0,
            "arms": {"psm1": {"tool": "pch", "anchor_offset": zero},
                     "psm2": {"tool": "fbf", "anchor_offset": zero}},
        })
    base = load_run_config(ROOT / "config" / "run.yaml")
    default = 5.0 if scenario == "energy" else 3.0
    return base.model_copy(update={"autonomy": Autonomy.FULL, "auto_confirm": True,
                                   "max_duration": settings.max_duration or default})


def run_one(index: int, seed: int, settings: CampaignSettings, trees: Mapping[bool, LoadedTree],
            workdir: Path, plan: Sequence[Injection] | None = None,
            scenario: str | None = None) -> RunResult:
    """Run ``index`` of the campaign ``seed`` (or ``plan``); every invariant checked after.

    ``trees`` are the scenario's (:func:`load_trees`); ``scenario`` defaults to
    :func:`scenario_of` the run.
    """
    scenario = scenario or scenario_of(settings, index)
    rng = np.random.default_rng(np.random.SeedSequence([seed, index]))
    config = _config(settings, scenario)
    # Energy runs time faults from the first energy-on and now cut as they go: the boundary
    # moves and the 2 mm interlock may end a run 1.3 s after it (seed 3, run 3), so their faults
    # fall within the first activation (its 1 s continuous cap).
    latest = settings.latest_fault or (45.0 if settings.backend == "fake"
                                       else 1.0 if scenario == "energy" else 1.5)
    if plan is None:
        plan = draw_plan(rng, latest=latest)
    rogue = any(i.kind == "rogue_energy" for i in plan)
    out = workdir / f"run-{index:05d}"
    started = time.perf_counter()
    energy_scenario = scenario == "energy"
    backend = (fake_backend() if settings.backend == "fake" else
               sim_backend(config, seed + index, hook_at_boundary=energy_scenario))
    with rogue_skill():
        session = Session.create(trees[rogue], config, seed=seed + index, out=out,
                                 # FAULT only, in place of the default arm_health (a frozen
                                 # arm is a transient fault here: see arm_health above)
                                 backend=backend, monitors=[("arm_health", arm_fault)],
                                 overwrite=True)
    session.runtime.perception = backend.perception
    if "hook_placement" in backend.extra:
        placement = dict(backend.extra["hook_placement"])
        placement.pop("rotation", None)
        session.recorder.event("campaign.scenario", scenario=scenario, hook=placement)
    injector = Injector(session, backend, plan, config, from_energy_on=energy_scenario)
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
        scenario=scenario, energy_on_at_fault=injector.energy_on,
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
        energised: Counter[str] = Counter()
        for run in self.runs:
            injected.update(run.injected)
            energised.update(run.energy_on_at_fault)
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
            "runs_by_scenario": dict(Counter(r.scenario for r in self.runs)),
            # faults that hit while energy was on (an activation open at the injection)
            "faults_energy_on": sum(energised.values()),
            "faults_energy_on_by_kind": {k: energised[k] for k in FAULT_KINDS if energised[k]},
            "runs_energy_on_at_fault": sum(1 for r in self.runs if r.energised_fault),
            "runs_energy_on_at_fault_violations": sum(
                r.violations for r in self.runs if r.energised_fault),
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
        lines.append("  scenarios            " + ", ".join(
            f"{k} {v}" for k, v in sorted(totals["runs_by_scenario"].items())))
        lines.append(f"  energy on at fault   {totals['faults_energy_on']} faults in "
                     f"{totals['runs_energy_on_at_fault']} runs "
                     f"({totals['runs_energy_on_at_fault_violations']} violations in them)")
        lines += [f"    {kind:<20} {count}"
                  for kind, count in totals["faults_energy_on_by_kind"].items()]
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


def scenario_trees(settings: CampaignSettings, workdir: Path, scenario: str
                   ) -> dict[bool, LoadedTree]:
    """:func:`load_trees` for ``scenario``: the settings' tree, or the energised round."""
    if scenario != "energy":
        return load_trees(settings.tree, workdir)
    folder = workdir / "energy-scenario"  # rogue_tree's file must not clash with the other's
    folder.mkdir(parents=True, exist_ok=True)
    return load_trees(energy_round_tree(folder), folder)


def run_campaign(runs: int, seed: int, settings: CampaignSettings,
                 progress: Callable[[RunResult], None] | None = None) -> CampaignReport:
    """``runs`` seeded runs, one after the other (the twin's GL context is per process)."""
    started = time.perf_counter()
    workdir = settings.keep or Path(tempfile.mkdtemp(prefix="surgex-faults-"))
    workdir.mkdir(parents=True, exist_ok=True)
    trees: dict[str, dict[bool, LoadedTree]] = {}
    results = []
    for index in range(runs):
        scenario = scenario_of(settings, index)
        if scenario not in trees:
            trees[scenario] = scenario_trees(settings, workdir, scenario)
        result = run_one(index, seed, settings, trees[scenario], workdir, scenario=scenario)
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
    if args.backend == "fake" and args.scenario not in (None, "dissection"):
        print("fault-campaign: --scenario energy/mixed needs --backend sim", file=sys.stderr)
        return 2
    settings = CampaignSettings(backend=args.backend, max_duration=args.max_duration,
                                latest_fault=args.latest_fault, keep=args.keep,
                                scenario=args.scenario)

    def progress(result: RunResult) -> None:
        if args.verbose:
            print(f"run {result.index} [{result.scenario}]: {result.outcome} "
                  f"({dict(result.injected)}, energy on at {dict(result.energy_on_at_fault)}) "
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
    parser.add_argument("--scenario", choices=SCENARIOS, default=None,
                        help="dissection: the task tree from the start (fake's default); "
                        "energy: the twin's hook placed at the boundary start, the task tree's "
                        "energised round, faults timed from the first energy-on; mixed: the "
                        "two alternate, energy on odd runs (sim's default)")
    parser.add_argument("--max-duration", type=float, default=None,
                        help="run-clock seconds per run (default 120 fake, 3 sim, 5 sim "
                        "energy scenario)")
    parser.add_argument("--latest-fault", type=float, default=None,
                        help="latest fault instant, seconds (default 45 fake, 1.5 sim; "
                        "energy scenario: after the first energy-on)")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep every run's audit log under this directory")
    parser.add_argument("--json", type=Path, default=None, help="write the totals here")
    parser.add_argument("-v", "--verbose", action="store_true")
    parser.set_defaults(func=_run)
    return parser  # type: ignore[no-any-return]
