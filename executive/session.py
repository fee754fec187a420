"""One run, assembled: tree + config + backend → runtime, supervisor, runner, audit log.

This is what ``surgex run`` does, as a library call, so that tests and notebooks run trees the
same way the command line does::

    session = Session.create("trees/demo.yaml", RunConfig(...), seed=3, out=Path("runs/x"))
    outcome = session.run()

The audit log (``events.jsonl``) starts with a ``run.start`` record holding the tree's and the
config's hashes and the versions of everything that shapes behaviour (DESIGN §8.14), and ends
with a ``run.end`` record with the outcome; ``summary.json`` repeats the figures.
"""

from __future__ import annotations

import json
import platform
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, TextIO

from executive.backend import Backend, create_backend
from executive.blackboard import Blackboard
from executive.builder import BuiltTree, build_tree
from executive.config import ArmConfig, RunConfig
from executive.deadman import DEADMAN_INTERLOCK, Deadman
from executive.energy import EnergyController
from executive.metrics import GroundTruthSource, MetricsCollector
from executive.monitors import default_monitors
from executive.motion import ArmDriver
from executive.recorder import Recorder, config_hash
from executive.runner import Monitor, Runner
from executive.runtime import Runtime
from executive.supervisor import Autonomy, RunState, Supervisor
from executive.tree.loader import LoadedTree, load_tree
from executive.visual import (
    DEFAULT_ANCHOR_OFFSETS,
    DEFAULT_KEYPOINT_OFFSETS,
    DEFAULT_TRACK_ONLY,
    VisualCorrection,
)

#: Per-tick chatter that stays in events.jsonl but would drown the console.
_CONSOLE_QUIET = frozenset(
    {"motion.command", "blackboard.write", "node.status", "node.safe_stop", "energy.keepalive"}
)


def console_worthy(event: str) -> bool:
    """Progress per node and round, energy edges, guard trips, operator commands."""
    return event not in _CONSOLE_QUIET


def _keypoint_offsets(arm: ArmConfig) -> dict[str, tuple[float, float, float]]:
    """The arm's rigid keypoints: configured, else the tool's defaults -- unless the anchor's
    offset is configured alone (another tool geometry: the defaults would not fit it)."""
    if arm.keypoint_offsets is not None:
        return {k: (v[0], v[1], v[2]) for k, v in arm.keypoint_offsets.items()}
    if arm.anchor_offset is not None:
        return {}
    return dict(DEFAULT_KEYPOINT_OFFSETS.get(arm.tool, {}))


class ArmingError(RuntimeError):
    """Real hardware requested without the explicit arming flag (DESIGN §8.13)."""


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("surgical-executive", "py_trees", "mujoco", "numpy", "pydantic"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "absent"
    return out


@dataclass
class Session:
    loaded: LoadedTree
    config: RunConfig
    backend: Backend
    runtime: Runtime
    supervisor: Supervisor
    runner: Runner
    recorder: Recorder
    out: Path | None
    seed: int
    built: BuiltTree
    metrics: MetricsCollector
    summary: dict[str, Any] = field(default_factory=dict)
    started_at: float = 0.0

    @classmethod
    def create(
        cls,
        tree: str | Path | LoadedTree,
        config: RunConfig,
        *,
        seed: int = 0,
        out: Path | None = None,
        console: TextIO | None = None,
        backend: Backend | None = None,
        monitors: Sequence[tuple[str, Monitor]] = (),
        confirm_hardware: bool = False,
        overwrite: bool = False,
    ) -> Session:
        loaded = tree if isinstance(tree, LoadedTree) else load_tree(Path(tree))
        if backend is None:
            backend = create_backend(config.backend.type, config.backend.options, seed)
        if backend.hardware and not (config.hardware_armed and confirm_hardware):
            backend.close()
            raise ArmingError(
                f"backend {config.backend.type!r} drives real hardware: set hardware_armed: true "
                "in the run config and confirm at run time (--arm-hardware)"
            )
        clock = backend.clock
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            previous = [out / n for n in ("events.jsonl", "summary.json") if (out / n).exists()]
            if previous and not overwrite:
                backend.close()
                raise FileExistsError(
                    f"{out} already holds a run's audit log; choose a new --out or --overwrite"
                )
            for path in previous:
                path.unlink()
        recorder = Recorder(out, clock, console=console, console_filter=console_worthy)
        recorder.set_context(tick=None)  # records before the first tick say so
        missing = sorted(set(config.arms) - set(backend.arms))
        if missing:
            raise ValueError(f"config names arms the backend lacks: {', '.join(missing)}")
        energy = EnergyController(backend.energy_unit, clock, config.energy, recorder)
        board = Blackboard(
            loaded.blackboard,
            clock=clock.now,
            on_write=lambda a: recorder.event("blackboard.write", key=a.key, client=a.client,
                                              value=repr(a.value)[:200]),
        )
        runtime = Runtime(clock=clock, arms={}, energy=energy, blackboard=board,
                          events=recorder, perception=backend.perception,
                          extras=dict(backend.extras()))
        drivers = {
            name: ArmDriver(
                backend.arms[name],
                backend.registrations[name],
                clock,
                limits=arm_config.limits,
                expected_tool=arm_config.tool,
                gate=runtime.gate,
                recorder=recorder,
            )
            for name, arm_config in config.arms.items()
        }
        runtime.arms = drivers
        # The switch exists in every run (the console shows it, its presses are logged); it
        # gates energy only when the config requires it (DESIGN §8.7).
        dm = config.safety.deadman
        runtime.deadman = Deadman(clock.now, dm.timeout, recorder)
        if dm.required:
            energy.add_interlock(DEADMAN_INTERLOCK, runtime.deadman.interlock)
        runtime.visual = {
            name: VisualCorrection(
                drivers[name],
                arm_config.instrument or arm_config.tool,
                arm_config.anchor_offset or DEFAULT_ANCHOR_OFFSETS.get(arm_config.tool,
                                                                       (0.0, 0.0, 0.0)),
                keypoint_offsets=_keypoint_offsets(arm_config),
                # the defaults' track-only keypoints, unless the config gives its own table
                track_only=(DEFAULT_TRACK_ONLY.get(arm_config.tool, frozenset())
                            if arm_config.keypoint_offsets is None else ()),
                enabled=config.visual_correction,
                bias_frame=arm_config.bias_frame,
            )
            for name, arm_config in config.arms.items()
        }
        supervisor = Supervisor(
            runtime.make_safe,
            runtime.release,
            autonomy=Autonomy(config.autonomy),
            auto_confirm=config.auto_confirm,
            events=recorder,
        )
        built = build_tree(loaded)
        # The default monitors (DESIGN §7, §8.11; config.safety), then the caller's; a caller's
        # monitor of the same name replaces the default one.
        own = {name for name, _ in monitors}
        installed = [m for m in default_monitors(config.safety) if m[0] not in own]
        installed += list(monitors)
        runner = Runner(built, runtime, supervisor, rate_hz=config.rate_hz, monitors=installed)
        truth = runtime.extras.get("ground_truth")
        metrics = MetricsCollector(
            runtime,
            instruments={name: a.instrument or a.tool for name, a in config.arms.items()},
            ground_truth=truth if isinstance(truth, GroundTruthSource) else None,
        )
        runner.on_tick = lambda _runner: metrics.on_tick()
        recorder.event(
            "run.start",
            tree=str(loaded.path),
            tree_sha256=loaded.sha256,
            config_sha256=config_hash(config),
            seed=seed,
            backend=config.backend.type,
            autonomy=supervisor.autonomy.value,
            monitors=[name for name, _ in installed],
            deadman_required=config.safety.deadman.required,
            versions=_versions(),
            argv=sys.argv,
        )
        return cls(loaded, config, backend, runtime, supervisor, runner, recorder, out, seed,
                   built, metrics, started_at=clock.now())

    def run(self) -> RunState:
        """Run to a terminal state; the audit log always gets its ``run.end``.

        Each closing step is independent: a unit that fails while switching off (a lost ESU
        link) is a fault of the run, recorded, and the log, the summary and the backend are
        still closed — the firmware's own watchdog has the energy off by then regardless.
        """
        try:
            return self.runner.run(max_duration=self.config.max_duration)
        finally:
            self._close()

    def _close(self) -> None:
        try:
            self.runtime.energy.close("session end")
        except Exception as exc:  # recorded as a fault; closing goes on
            self.recorder.event("safety.fault", node="session", reason=f"energy close: {exc!r}")
            self.supervisor.fault(f"energy unit failed while switching off: {exc}")
        try:
            self.backend.close()
        except Exception as exc:  # a device failing to close is logged, not fatal
            self.recorder.event("backend.close_error", error=repr(exc))
        self.summary = self._summary()
        self.recorder.event("run.end", **self.summary)
        if self.out is not None:
            metrics = self.summary["metrics"]
            (self.out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
            (self.out / "summary.json").write_text(json.dumps(self.summary, indent=2) + "\n")
        self.recorder.close()

    def _summary(self) -> dict[str, Any]:
        stats = self.runtime.energy.stats
        metrics = self.metrics.summary(self.supervisor.state.value,
                                       self.supervisor.operator_interventions)
        return {
            "metrics": metrics,
            "outcome": self.supervisor.state.value,
            "reason": self.supervisor.reason,
            "duration_s": round(self.runtime.clock.now() - self.started_at, 4),
            "rounds": self.runtime.round,
            "energy_on_s": round(stats.total_on, 4),
            "operator_interventions": self.supervisor.operator_interventions,
            "ticks": self.runner.stats.summary(),
        }
