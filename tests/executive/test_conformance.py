"""Every registered skill passes check_skill; check_skill catches the breaches it names."""

from __future__ import annotations

from typing import Any

import pytest
from py_trees.common import Status
from pydantic import BaseModel

from executive import registry
from executive.skill import Skill
from executive.testing.conformance import ConformanceError, check_skill


@pytest.mark.parametrize("name", registry.skills.names())
def test_every_registered_skill_conforms(name: str) -> None:
    check_skill(registry.skills.get(name))


class LaxParams(BaseModel):
    arm: str = "psm1"  # no extra="forbid": a misspelt parameter would pass silently


class Lax(Skill[LaxParams]):  # type: ignore[type-var]
    Params = LaxParams


class OpensAPortInInit(Skill[Any]):
    def __init__(self, name: str, params: Any = None, **kwargs: Any) -> None:
        super().__init__(name, params, **kwargs)
        self.port = open("/dev/ttyACM0", "rb")  # noqa: SIM115 - the breach under test


class RaisesOnStart(Skill[Any]):
    def on_start(self) -> None:
        raise RuntimeError("starts by crashing")

    def on_tick(self) -> Status:
        return Status.RUNNING


def test_check_skill_rejects_params_that_accept_unknown_keys() -> None:
    with pytest.raises(ConformanceError, match="forbid unknown keys"):
        check_skill(Lax)


def test_check_skill_rejects_io_in_init() -> None:
    with pytest.raises(ConformanceError, match="__init__ does I/O"):
        check_skill(OpensAPortInInit)


def test_check_skill_rejects_a_skill_that_faults_with_its_example_params() -> None:
    with pytest.raises(ConformanceError, match="faulted"):
        check_skill(RaisesOnStart)


def test_check_skill_needs_example_params_for_required_fields() -> None:
    from skills.utility import MoveTo

    class NoExample(MoveTo):
        example_params = None

    with pytest.raises(ConformanceError, match="example_params"):
        check_skill(NoExample)
