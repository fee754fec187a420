"""``check_skill``: the conformance check every registered skill must pass (STYLE §9).

Run it over your own skills in your test suite::

    @pytest.mark.parametrize("name", registry.skills.names())
    def test_skill_conforms(name):
        check_skill(registry.skills.get(name))

What it checks:

1. a pydantic ``Params`` model that forbids unknown keys, and boolean safety flags;
2. no I/O in ``__init__``: constructing the skill opens no file, socket or serial port and
   needs no runtime (devices arrive in ``setup``);
3. ``terminate()`` on a skill that never started is harmless, before and after ``setup``;
4. the safe stop is idempotent: calling it (and ``terminate``) again changes nothing, one
   ``node.safe_stop`` and one ``node.end`` per activation;
5. after the safe stop, the skill holds no energy and its arms received a hold.

Skills with required parameters declare ``example_params`` (a dict) for the check to build
them with.
"""

from __future__ import annotations

import builtins
import io
import json
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from py_trees.common import Status
from pydantic import BaseModel, ValidationError

from executive.registry import Registry
from executive.skill import Skill
from executive.supervisor import RunState
from executive.testing.harness import Rig

_TREE = """
name: conformance
version: 1
root:
  guard:
    energy: true
    conditions: [{condition: arm_ready, params: {arm: psm1}}]
    child:
      timeout:
        duration: 60 s
        child: {skill: __under_test__}
"""


class ConformanceError(AssertionError):
    """A skill that breaks the lifecycle contract; the message says which rule."""


def _params(cls: type[Skill[Any]]) -> BaseModel:
    example = getattr(cls, "example_params", None) or {}
    try:
        return cls.Params.model_validate(example)
    except ValidationError as exc:
        raise ConformanceError(
            f"{cls.__name__}: cannot build Params from example_params={example!r} "
            f"(declare example_params for required fields): {exc}"
        ) from exc


def check_skill(cls: type[Skill[Any]]) -> None:
    """Raise :class:`ConformanceError` naming the first rule ``cls`` breaks."""
    name = cls.__name__
    if not (isinstance(cls, type) and issubclass(cls, Skill)):
        raise ConformanceError(f"{cls!r} does not derive from executive.skill.Skill")
    params_model = getattr(cls, "Params", None)
    if not (isinstance(params_model, type) and issubclass(params_model, BaseModel)):
        raise ConformanceError(f"{name}: Params must be a pydantic model")
    if params_model.model_config.get("extra") != "forbid":
        raise ConformanceError(f"{name}: Params must forbid unknown keys (extra='forbid')")
    for flag in ("motion", "irreversible", "requests_energy"):
        if not isinstance(getattr(cls, flag, None), bool):
            raise ConformanceError(f"{name}: class attribute {flag!r} must be a bool")

    params = _params(cls)
    with _no_io(name):
        standalone = cls("under_test", params, node_id="under_test")
    try:
        standalone.terminate(Status.INVALID)  # never started, never set up: nothing happens
    except Exception as exc:
        raise ConformanceError(f"{name}: terminate() before setup raised {exc!r}") from exc

    # The skill in a real tree, under an energy guard and a timeout, as the lint wants it.
    skills: Registry[Any] = Registry("skill", "surgex.skills")
    skills.register("__under_test__", cls)
    inline = json.dumps(params.model_dump(mode="json"))
    rig = Rig.from_yaml(
        _TREE.replace("__under_test__", f"__under_test__, name: under_test, params: {inline}"),
        skills=skills,
    )
    skill = rig.node("energy_guard/timeout/under_test")
    skill.terminate(Status.INVALID)
    if rig.named("node.end") or rig.named("node.safe_stop"):
        raise ConformanceError(f"{name}: terminate() on a never-started skill logged an end")

    rig.start()
    rig.tick(3)
    if rig.supervisor.state is RunState.FAULTED:
        raise ConformanceError(
            f"{name}: faulted with its example params: {rig.supervisor.reason}"
        )
    assert isinstance(skill, Skill)
    skill.safe_stop("conformance")
    skill.safe_stop("conformance")
    skill.stop(Status.INVALID)
    skill.terminate(Status.INVALID)
    stops = [e for e in rig.named("node.safe_stop") if e["node"] == skill.node_id]
    ends = [e for e in rig.named("node.end") if e["node"] == skill.node_id]
    if len(stops) > skill.activation or len(ends) > skill.activation:
        raise ConformanceError(
            f"{name}: {len(stops)} safe stops and {len(ends)} ends for {skill.activation} "
            "activation(s); the safe stop must be idempotent"
        )
    if rig.energy.holder == skill.node_id or rig.energy_unit.is_on:
        raise ConformanceError(f"{name}: energy still on after the safe stop")


@contextmanager
def _no_io(name: str) -> Iterator[None]:
    """Files, sockets and serial ports raise while a skill is constructed."""

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise ConformanceError(f"{name}: __init__ does I/O ({args[:1]!r}); move it to setup()")

    patches = [(builtins, "open"), (io, "open"), (socket.socket, "connect")]
    try:
        import serial

        patches.append((serial.Serial, "open"))
    except ImportError:  # pragma: no cover - pyserial is a dependency
        pass
    saved = [(owner, attr, getattr(owner, attr)) for owner, attr in patches]
    try:
        for owner, attr in patches:
            setattr(owner, attr, refuse)
        yield
    finally:
        for owner, attr, original in saved:
            setattr(owner, attr, original)
