"""The skill base: py_trees' lifecycle with the guarantees a surgical executive needs.

py_trees (checked on 2.6) lets an exception in ``update()`` escape ``tree.tick()`` with no
``terminate()``; calls ``terminate()`` more than once and on nodes that never started; and has
no tree-level abort (DESIGN §6). :class:`Skill` owns py_trees' four hooks and gives a skill
author four of its own instead:

============================  =================================================================
py_trees hook (ours, final)   what the author writes
============================  =================================================================
``setup(runtime=…)``          :meth:`Skill.on_setup` — receive drivers; still no motion
``initialise()``              :meth:`Skill.on_start` — once per activation, after confirmation
``update()``                  :meth:`Skill.on_tick` — poll, command one small step, never block
``terminate(status)``         :meth:`Skill.on_end` — after the safe stop, with the end reason
============================  =================================================================

Guarantees, per activation:

* exactly one ``node.start`` and one ``node.end`` event with a reason (succeeded, failed,
  faulted, preempted, halted), however many times py_trees calls ``terminate()``;
* an idempotent safe stop on *every* exit path — success, failure, preemption, halt,
  exception: the skill's energy request is withdrawn and every arm it commanded is held, then
  :meth:`Skill.on_safe_stop` runs;
* an exception from the author's code is a FAULT, not a FAILURE: it is latched in the
  supervisor (which makes all devices safe before anything else), and the tree is stopped;
* a :class:`~executive.errors.SafetyRefusal` (target outside the workspace, motion inhibited,
  energy refused) is an expected FAILURE with the refusal as its reason — except a command the
  gate refused because the operator paused or aborted from their thread during this very tick:
  the skill stays RUNNING, so a pause that lands mid-tick never fails the task;
* ``__init__`` stores configuration only, so a tree can be built and rendered with no robot.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from typing import Any, ClassVar, Generic, TypeVar

import numpy as np
import numpy.typing as npt
import py_trees
from py_trees.common import Status
from pydantic import BaseModel, ValidationError

from executive.devices.interfaces import EnergyMode
from executive.errors import CommandInhibited, SafetyRefusal, TargetRefused
from executive.geometry import Pose
from executive.runtime import Runtime
from perception.scene import Scene

P = TypeVar("P", bound=BaseModel)


class EndReason(str, enum.Enum):
    SUCCEEDED = "succeeded"
    FAILED = "failed"
    FAULTED = "faulted"
    PREEMPTED = "preempted"  # stopped by its parent (a higher-priority branch, a guard, …)
    HALTED = "halted"  # the whole tree was stopped (abort, fault, shutdown)


class NoParams(BaseModel):
    model_config = {"extra": "forbid"}


class SkillNotSetUp(RuntimeError):
    """A skill ticked before ``setup(runtime=…)``."""


def _mm(xyz: npt.ArrayLike) -> str:
    return "(" + ", ".join(f"{v * 1e3:.1f}" for v in np.asarray(xyz, dtype=np.float64)) + ")"


class ArmHandle:
    """A skill's view of one arm: every command carries the skill as its owner."""

    def __init__(self, skill: Skill[Any], name: str) -> None:
        self._skill = skill
        self._name = name
        self._driver = skill.runtime.arms[name]

    @property
    def name(self) -> str:
        return self._name

    @property
    def driver(self) -> Any:
        return self._driver

    def servo_cp(self, goal: Pose, max_speed: float | None = None) -> Pose:
        self._skill._commanded.add(self._name)
        sent: Pose = self._driver.servo_cp(goal, self._skill.node_id, max_speed=max_speed)
        return sent

    def jaw_servo(self, angle: float) -> float:
        self._skill._commanded.add(self._name)
        sent: float = self._driver.jaw_servo(angle, self._skill.node_id)
        return sent

    def hold(self) -> None:
        self._driver.hold(self._skill.node_id)

    @property
    def correction(self) -> Any:
        """The arm's visual correction, or None when the run has none for it."""
        return self._skill.runtime.visual.get(self._name)

    def true_pose(self) -> Pose:
        """Best estimate of the tool's true camera-frame pose: kinematics + estimated bias."""
        correction = self.correction
        return self.measured_cp() if correction is None else correction.true_tip()

    def servo_to(self, target: Pose, max_speed: float | None = None) -> Pose:
        """Servo so that the *true* tool point goes to ``target`` (visually corrected)."""
        correction = self.correction
        goal = target if correction is None else correction.command_for(target)
        return self.servo_cp(goal, max_speed=max_speed)

    def check_target(self, goal: Pose) -> None:
        """Refuse a kinematic ``goal`` (camera frame) outside the workspace envelope, or one
        that puts the *true* tool point outside it.

        The driver checks the kinematic goal (DESIGN §8.4); the workspace guard
        (``in_workspace``) checks the visually corrected tip, which lies a bias (3 mm in the
        twin) away. A relative move commanded in kinematics alone (``retract``, the pulls and
        tugs) was admitted by the first and tripped the second on the way: builtin twin seed
        198 (eighteenth session), a 10 mm lift of the forceps ended the run at the envelope's
        near plane. Raises :class:`~executive.errors.TargetRefused`.
        """
        self._driver.check_target(goal)
        correction = self.correction
        if correction is None:
            return
        true = np.asarray(correction.true_at(goal).position, dtype=np.float64)
        envelope = self._driver.limits.workspace
        if not envelope.contains(true):
            raise TargetRefused(
                f"{self._name}: target {_mm(goal.position)} mm puts the tool point at "
                f"{_mm(true)} mm (kinematics + estimated bias), outside the workspace envelope "
                f"{_mm(envelope.min_xyz)}..{_mm(envelope.max_xyz)} mm (camera frame)")

    def measured_cp(self) -> Pose:
        """Kinematic tool pose in the camera frame."""
        pose: Pose = self._driver.measured_cp_camera().value
        return pose

    def __getattr__(self, item: str) -> Any:
        # Read-only queries (readiness, jaw state, kinematic age) go straight to the driver.
        return getattr(self._driver, item)


class Skill(py_trees.behaviour.Behaviour, Generic[P]):
    """Base of every skill. Subclasses set ``Params`` and override the ``on_*`` hooks.

    Class attributes read by the loader's safety lint and the registry:

    * ``Params``: the pydantic model of the skill's parameters (required);
    * ``motion``: the skill commands arm motion (must sit under a ``timeout``);
    * ``irreversible``: what it does cannot be undone (a retry around it needs a recovery);
    * ``requests_energy``: it asks the EnergyController for energy (needs an energy guard);
    * ``reads`` / ``writes``: the blackboard keys it uses;
    * ``example_params``: valid parameters, for docs and ``check_skill``.
    """

    Params: ClassVar[type[BaseModel]] = NoParams
    motion: ClassVar[bool] = False
    irreversible: ClassVar[bool] = False
    requests_energy: ClassVar[bool] = False
    reads: ClassVar[tuple[str, ...]] = ()
    writes: ClassVar[tuple[str, ...]] = ()
    #: Parameters for documentation and the conformance check, when some are required.
    example_params: ClassVar[Mapping[str, Any] | None] = None

    def __init__(
        self,
        name: str,
        params: P | None = None,
        *,
        node_id: str | None = None,
        refs: Mapping[str, str] | None = None,
        confirm: str | None = None,
    ) -> None:
        super().__init__(name)
        self.params: P = params if params is not None else self.Params()  # type: ignore[assignment]
        self.node_id = node_id or name
        self.refs = dict(refs or {})
        self.confirm_message = confirm
        self._runtime: Runtime | None = None
        self._blackboard: Any = None
        self.activation = 0
        self._active = False
        self._started = False
        self._safe_stopped = True
        self._commanded: set[str] = set()
        self._faulted = False
        self._reason = ""
        self._confirmation: Any = None

    # ----------------------------------------------------------------- author's helpers

    @property
    def runtime(self) -> Runtime:
        if self._runtime is None:
            raise SkillNotSetUp(f"skill {self.node_id!r} used before setup(runtime=...)")
        return self._runtime

    @property
    def blackboard(self) -> Any:
        """A client limited to the declared ``reads``/``writes``."""
        return self._blackboard

    @property
    def scene(self) -> Scene | None:
        """The Scene of this tick (the same object for every node of the tick)."""
        return self.runtime.scene

    def now(self) -> float:
        return self.runtime.clock.now()

    def arm(self, name: str) -> ArmHandle:
        return ArmHandle(self, name)

    def request_energy(self, mode: EnergyMode) -> Any:
        """Ask for energy for this tick; returns the controller's grant (``.granted``)."""
        self.runtime.gate("energy", self.node_id)
        return self.runtime.energy.request(self.node_id, mode)

    def fail(self, reason: str) -> Status:
        self._reason = reason
        return Status.FAILURE

    def succeed(self, reason: str = "") -> Status:
        self._reason = reason
        return Status.SUCCESS

    @property
    def end_reason(self) -> str:
        return self._reason

    # ------------------------------------------------------------------ author's hooks

    def on_setup(self) -> None:
        """Receive drivers; validate that the configured arms exist. No motion."""

    def on_start(self) -> None:
        """Once per activation, after any confirmation. May return nothing; never blocks."""

    def on_tick(self) -> Status:
        """Poll and command one small step. Return RUNNING, SUCCESS or FAILURE."""
        return Status.SUCCESS

    def on_safe_stop(self) -> None:
        """Skill-specific safe stop, after the base has withdrawn energy and held the arms."""

    def on_end(self, reason: EndReason) -> None:
        """After the safe stop, once per activation."""

    def followed_boundary(self) -> tuple[float, npt.NDArray[np.float64]] | None:
        """For a skill that follows the boundary: the points it chose its targets among on its
        latest tick, with the stamp of the Scene they came from; ``None`` for other skills.

        The metrics' ``followed_rmse_mm`` pools them: the boundary the hook actually followed,
        which may be less than the Scene's (``follow_boundary`` with ``dissected`` leaves out
        stretches the dissection map knows are cut or moved off the liver).
        """
        return None

    def arms_used(self) -> tuple[str, ...]:
        """Arms this skill may command; checked at setup against the configured arms."""
        arm = getattr(self.params, "arm", None)
        return (arm,) if isinstance(arm, str) else ()

    # --------------------------------------------------- py_trees hooks (do not override)

    def setup(self, **kwargs: Any) -> None:
        runtime = kwargs.get("runtime")
        if not isinstance(runtime, Runtime):
            raise SkillNotSetUp(f"skill {self.node_id!r}: setup needs runtime=Runtime(...)")
        self._runtime = runtime
        for key in self.writes:  # a skill's outputs exist from setup on, None until written
            runtime.blackboard.declare(key)
        self._blackboard = runtime.blackboard.client(self.node_id, self.reads, self.writes)
        for arm in self.arms_used():
            if arm not in runtime.arms:
                known = ", ".join(sorted(runtime.arms)) or "(none)"
                raise SkillNotSetUp(
                    f"skill {self.node_id!r} uses arm {arm!r}, not configured; arms: {known}"
                )
        self.on_setup()

    def initialise(self) -> None:
        self.activation += 1
        self._active = True
        self._started = False
        self._safe_stopped = False
        self._faulted = False
        self._commanded = set()
        self._reason = ""
        self._confirmation = None
        self.runtime.events.event(
            "node.start", node=self.node_id, skill=type(self).__name__,
            activation=self.activation,
        )
        try:
            self._resolve_refs()
        except Exception as exc:
            self._faulted = True
            self._reason = f"parameters: {exc}"
            return
        supervisor = self.runtime.supervisor
        if supervisor is not None and supervisor.needs_confirmation(
            marked=self.confirm_message is not None, energy=self.requests_energy
        ):
            message = self.confirm_message or f"start {self.name}"
            self._confirmation = supervisor.request_confirmation(self.node_id, message)

    def update(self) -> Status:
        if self._faulted:
            self._raise_fault(self._reason)
            return Status.FAILURE
        supervisor = self.runtime.supervisor
        if supervisor is not None and supervisor.state.terminal:
            # Faulted or aborted earlier in this very tick: do nothing more; the runner halts
            # the tree at the end of the tick and this activation ends as "halted".
            return Status.RUNNING
        try:
            if self._confirmation is not None and not self._confirmation.granted:
                return Status.RUNNING
            if not self._started:
                self._started = True
                self.on_start()
            status = self.on_tick()
            if status not in (Status.RUNNING, Status.SUCCESS, Status.FAILURE):
                raise TypeError(f"on_tick returned {status!r}, not RUNNING/SUCCESS/FAILURE")
            return status
        except CommandInhibited as refusal:
            if supervisor is not None and not supervisor.motion_allowed:
                # The operator paused (or aborted) from their thread while this tick ran, and
                # the gate refused the command. That is the operator's stop, not the skill's
                # failure: stay active. A pause holds everything and this activation goes on
                # after resume; an abort halts the tree at the end of this tick.
                self.runtime.events.event(
                    "skill.command_inhibited", node=self.node_id, reason=str(refusal)
                )
                return Status.RUNNING
            return self.fail(f"{type(refusal).__name__}: {refusal}")
        except SafetyRefusal as refusal:
            return self.fail(f"{type(refusal).__name__}: {refusal}")
        except Exception as exc:
            self._raise_fault(f"{type(exc).__name__}: {exc}")
            return Status.FAILURE

    def terminate(self, new_status: Status) -> None:
        if not self._active:
            return  # never started, or this activation already ended: nothing to stop
        self._active = False
        if self._faulted:
            reason = EndReason.FAULTED
        elif new_status is Status.SUCCESS:
            reason = EndReason.SUCCEEDED
        elif new_status is Status.FAILURE:
            reason = EndReason.FAILED
        elif self._runtime is not None and (
            self._runtime.extras.get("halting")
            or (self._runtime.supervisor is not None and self._runtime.supervisor.state.terminal)
        ):
            reason = EndReason.HALTED
        else:
            reason = EndReason.PREEMPTED
        if self._confirmation is not None and self.runtime.supervisor is not None:
            self.runtime.supervisor.withdraw_confirmation(self._confirmation)
        self.safe_stop(reason.value)
        try:
            self.on_end(reason)
        except Exception as exc:
            self._raise_fault(f"on_end: {type(exc).__name__}: {exc}")
            reason = EndReason.FAULTED
        self.runtime.events.event(
            "node.end", node=self.node_id, activation=self.activation, reason=reason.value,
            detail=self._reason,
        )

    def safe_stop(self, reason: str = "safe stop") -> None:
        """Withdraw energy, hold the arms commanded, then ``on_safe_stop``. Idempotent."""
        if self._safe_stopped or self._runtime is None:
            return
        self._safe_stopped = True
        runtime = self._runtime
        problems: list[str] = []
        if self.requests_energy:
            try:
                runtime.energy.withdraw(self.node_id, reason)
            except Exception as exc:
                problems.append(f"energy withdraw: {exc!r}")
        for arm in sorted(self._commanded):
            try:
                # Ungated: a safe stop runs in paused/aborted/faulted states too.
                runtime.arms[arm].safe_hold(f"{self.node_id}: {reason}")
            except Exception as exc:
                problems.append(f"hold {arm}: {exc!r}")
        try:
            self.on_safe_stop()
        except Exception as exc:
            problems.append(f"on_safe_stop: {exc!r}")
        runtime.events.event("node.safe_stop", node=self.node_id, reason=reason,
                             arms=sorted(self._commanded), problems=problems)
        if problems:
            # The skill could not make itself safe: make everything safe and latch a fault.
            self._raise_fault("safe stop failed: " + "; ".join(problems))

    # ---------------------------------------------------------------------- internals

    def _raise_fault(self, reason: str) -> None:
        self._faulted = True
        self._reason = reason
        if self._runtime is not None:
            self._runtime.fault(self.node_id, reason)

    def _resolve_refs(self) -> None:
        """Re-validate parameters with the live blackboard values of ``$key`` references."""
        if not self.refs:
            return
        data = self.params.model_dump()
        for field_name, key in self.refs.items():
            data[field_name] = self.runtime.blackboard.read(key)
        try:
            self.params = type(self.params).model_validate(data)
        except ValidationError as exc:
            raise ValueError(f"blackboard value does not fit {self.refs}: {exc}") from exc
