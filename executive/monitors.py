"""The runner monitors every :class:`~executive.session.Session` installs by default.

A monitor (:data:`executive.runner.Monitor`) is checked before every tick while the run is
running; a failing result is a latched FAULT: the runner logs ``monitor.trip`` (``monitor``,
``reason``, ``values``) and ``safety.fault``, the supervisor latches ``faulted`` and makes safe
(energy forced off, every arm held) before it returns, and the tree is halted in the same tick.

* ``vision_kinematics`` (DESIGN §8.11): for every arm with a visual correction
  (``runtime.visual``), the newest measured residual ``tracked - kinematic`` of its anchor
  (:attr:`executive.visual.VisualCorrection.last_residual`, camera frame) must be at most
  ``max_disagreement`` (8 mm) long. Only residuals of Scenes at most ``max_age`` (300 ms, the
  perception freshness of §8.2) old count: a residual that is no longer measured (the tool
  left the view, perception stopped) is no evidence either way, and the guards that need a
  tracked tool fail on their own. The residual is against the *raw* kinematics, so it contains
  the arm's calibration bias (2-5 mm on an uncalibrated dVRK, 3 mm in the twin); 8 mm is well
  above that and below the size of the structures the hook works next to. It trips on
  ``min_scenes`` (2) consecutive measured Scenes over the limit: one keypoint lifted onto
  something else in one frame (twin seed 10: 16 mm, while the forceps was lifted beside the
  hook) is a perception outlier the bias estimator already rejects, not a disagreement of
  vision and kinematics; a real one persists, and is caught one frame (0.1 s) later.
* ``arm_health`` (DESIGN §7, §8.1-8.2): an arm reporting FAULT, or whose kinematics are older
  than ``max_kinematic_age`` (100 ms), while the run is running. The guards' ``arm_ready``
  conditions would only fail the node they guard (and only where the tree author put one);
  this makes either a FAULT of the whole run whatever the tree.

Both read their settings from the run config's ``safety:`` section (:class:`SafetySettings`),
whose defaults ``config/safety.yaml`` states (``tests/safety`` keeps the two equal).
``safety.monitors: false`` installs neither; it exists for tests that need an arm FAULT or a
stale arm to reach a tree's own guards. A monitor passed to :meth:`Session.create` under the
same name replaces the default one (the fault campaign passes its own ``arm_health``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from executive.conditions import ConditionResult
from executive.deadman import DeadmanSettings
from executive.devices.interfaces import OperatingState
from executive.runtime import Runtime
from executive.tree.units import Duration, Length

#: DESIGN §8.11: the tracked and the kinematic tip may disagree by at most this, metres.
DEFAULT_MAX_DISAGREEMENT = 0.008
#: Only residuals of Scenes at most this old count (DESIGN §8.2 perception freshness), s.
DEFAULT_RESIDUAL_MAX_AGE = 0.3
#: Consecutive measured Scenes over the limit that trip ``vision_kinematics``.
DEFAULT_MIN_SCENES = 2
#: DESIGN §8.2 kinematic freshness, s.
DEFAULT_MAX_KINEMATIC_AGE = 0.1

#: A monitor, as :class:`executive.runner.Runner` takes it (the same type; not imported from
#: there so that the config can import this module without the runner).
MonitorFn = Callable[[Runtime], ConditionResult]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VisionKinematicsSettings(_Strict):
    enabled: bool = True
    max_disagreement: Length = Field(
        default=DEFAULT_MAX_DISAGREEMENT, gt=0,
        description="longest tracked - kinematic anchor residual (DESIGN §8.11)")
    max_age: Duration = Field(
        default=DEFAULT_RESIDUAL_MAX_AGE, gt=0,
        description="only residuals of Scenes at most this old count")
    min_scenes: int = Field(
        default=DEFAULT_MIN_SCENES, ge=1, le=5,
        description="consecutive measured Scenes over the limit that trip it")


class ArmHealthSettings(_Strict):
    enabled: bool = True
    max_kinematic_age: Duration | None = Field(
        default=DEFAULT_MAX_KINEMATIC_AGE, gt=0,
        description="kinematics older than this trip the monitor (null: FAULT only)")


class SafetySettings(_Strict):
    """The run config's ``safety:`` section: the default runner monitors, and whether energy
    needs the operator's dead-man switch held."""

    monitors: bool = Field(
        default=True,
        description="install the default monitors (vision_kinematics, arm_health); false only "
        "in tests that need an arm fault to reach the tree's own guards")
    vision_kinematics: VisionKinematicsSettings = Field(default_factory=VisionKinematicsSettings)
    arm_health: ArmHealthSettings = Field(default_factory=ArmHealthSettings)
    deadman: DeadmanSettings = Field(
        default_factory=DeadmanSettings,
        description="the operator's dead-man switch as an energy interlock (DESIGN §8.7; "
        "executive.deadman)")


def _mm(value: float) -> float:
    return round(value * 1e3, 3)


def vision_kinematics(
    max_disagreement: float = DEFAULT_MAX_DISAGREEMENT,
    max_age: float = DEFAULT_RESIDUAL_MAX_AGE,
    min_scenes: int = DEFAULT_MIN_SCENES,
) -> MonitorFn:
    """DESIGN §8.11: trips when an arm's fresh tracked - kinematic residual is too long in
    ``min_scenes`` consecutive measured Scenes."""
    over: dict[str, tuple[float, int]] = {}  # arm -> (stamp of its last residual, run over)

    def check(runtime: Runtime) -> ConditionResult:
        now = runtime.clock.now()
        worst: tuple[float, str, np.ndarray, float] | None = None
        for name, correction in runtime.visual.items():
            # getattr: a correction without the attribute measures nothing (older interface).
            residual = getattr(correction, "last_residual", None)
            stamp = getattr(correction, "last_residual_stamp", None)
            if residual is None or stamp is None:
                continue
            age = now - float(stamp)
            if not math.isfinite(age) or age > max_age:
                continue  # no longer measured: no evidence either way
            vector = np.asarray(residual, dtype=np.float64).reshape(3)
            norm = float(np.linalg.norm(vector))
            if not math.isfinite(norm):
                continue  # VisualCorrection keeps only finite residuals; be safe regardless
            last_stamp, run = over.get(name, (math.nan, 0))
            if float(stamp) != last_stamp:  # a newly measured Scene
                run = run + 1 if norm > max_disagreement else 0
                over[name] = (float(stamp), run)
            if run < min_scenes:
                continue
            if worst is None or norm > worst[0]:
                worst = (norm, name, vector, age)
        if worst is None or worst[0] <= max_disagreement:
            values = {} if worst is None else {"arm": worst[1], "disagreement_mm": _mm(worst[0])}
            return ConditionResult(True, values=values)
        norm, name, vector, age = worst
        return ConditionResult(
            False,
            f"{name}: tracked tip {norm * 1e3:.1f} mm from the kinematic tip > "
            f"{max_disagreement * 1e3:.1f} mm in {min_scenes} consecutive Scenes (newest "
            f"{age * 1e3:.0f} ms old)",
            {"arm": name, "disagreement_mm": _mm(norm), "limit_mm": _mm(max_disagreement),
             "residual_mm": [_mm(float(v)) for v in vector], "scene_age_s": round(age, 4)},
        )

    return check


def arm_fault(runtime: Runtime) -> ConditionResult:
    """An arm reporting FAULT is a latched FAULT of the run (DESIGN §7)."""
    for name, driver in runtime.arms.items():
        status = driver.arm.operating_state().value
        if status.state is OperatingState.FAULT:
            return ConditionResult(False, f"{name} reports FAULT",
                                   {"arm": name, "state": status.state.value})
    return ConditionResult(True)


def arm_health(max_kinematic_age: float | None = DEFAULT_MAX_KINEMATIC_AGE) -> MonitorFn:
    """:func:`arm_fault`, and kinematics older than ``max_kinematic_age`` (None: not checked)."""

    def check(runtime: Runtime) -> ConditionResult:
        fault = arm_fault(runtime)
        if not fault.ok or max_kinematic_age is None:
            return fault
        now = runtime.clock.now()
        for name, driver in runtime.arms.items():
            age = driver.kinematic_age(now)
            if not age <= max_kinematic_age:  # NaN is stale too
                return ConditionResult(
                    False,
                    f"{name} kinematics {age * 1e3:.0f} ms old > "
                    f"{max_kinematic_age * 1e3:.0f} ms",
                    {"arm": name, "age_s": round(age, 4), "limit_s": max_kinematic_age},
                )
        return ConditionResult(True)

    return check


def default_monitors(settings: SafetySettings) -> list[tuple[str, MonitorFn]]:
    """The monitors ``settings`` asks for, in the order they are checked."""
    if not settings.monitors:
        return []
    out: list[tuple[str, MonitorFn]] = []
    if settings.arm_health.enabled:
        out.append(("arm_health", arm_health(settings.arm_health.max_kinematic_age)))
    vk = settings.vision_kinematics
    if vk.enabled:
        out.append(("vision_kinematics",
                    vision_kinematics(vk.max_disagreement, vk.max_age, vk.min_scenes)))
    return out
