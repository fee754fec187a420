"""Fixtures for the tree-language tests: small fake skills and conditions in private registries.

Private registries (an entry-point group nobody uses) rather than the global ones, so the tests
neither depend on nor collide with the real skills, whether or not the package is installed.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import pytest
from pydantic import BaseModel, ConfigDict, Field

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # the package may not be pip-installed yet
    sys.path.insert(0, str(REPO))

from executive.registry import Registry  # noqa: E402
from executive.tree.diagnostics import Diagnostic  # noqa: E402
from executive.tree.loader import LoadedTree, TreeLoadError, load_tree  # noqa: E402
from executive.tree.units import Angle, Duration, Length, Speed  # noqa: E402

DATA = Path(__file__).parent / "data"


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FakeSkill:
    motion = False
    irreversible = False
    requests_energy = False

    class Params(_Params):
        pass


class Approach(FakeSkill):
    motion = True

    class Params(_Params):
        arm: str
        offset: Length = 0.0
        speed: Speed = 0.005


class PullUntilLinear(FakeSkill):
    motion = True

    class Params(_Params):
        arm: str
        speed: Speed
        max_deviation: Length = Field(default=0.001, gt=0)


class FollowBoundary(FakeSkill):
    motion = True

    class Params(_Params):
        arm: str
        speed: Speed = Field(default=0.005, gt=0, le=0.02)


class Energize(FakeSkill):
    requests_energy = True
    irreversible = True

    class Params(_Params):
        duration: Duration = Field(default=0.5, gt=0, le=1.0)


class Grasp(FakeSkill):
    motion = True
    irreversible = True

    class Params(_Params):
        arm: str
        jaw_angle: Angle = 0.0


class Retract(FakeSkill):
    motion = True

    class Params(_Params):
        arm: str
        distance: Length = 0.005


class Hold(FakeSkill):
    class Params(_Params):
        label: str = ""


class SceneFresh:
    class Params(_Params):
        max_age: Duration = Field(default=0.3, gt=0)


class ArmReady:
    class Params(_Params):
        arm: Literal["psm1", "psm2"]


class BoundaryLinear:
    class Params(_Params):
        max_deviation: Length


SKILLS: dict[str, type] = {
    "approach": Approach,
    "pull_until_linear": PullUntilLinear,
    "follow_boundary": FollowBoundary,
    "energize": Energize,
    "grasp": Grasp,
    "retract": Retract,
    "hold": Hold,
}
CONDITIONS: dict[str, type] = {
    "scene_fresh": SceneFresh,
    "arm_ready": ArmReady,
    "boundary_linear": BoundaryLinear,
}


@pytest.fixture
def data_dir() -> Path:
    return DATA


@pytest.fixture
def skills() -> Registry[Any]:
    registry: Registry[Any] = Registry("skill", "surgex.tests.none")
    for name, cls in SKILLS.items():
        registry.register(name, cls)
    return registry


@pytest.fixture
def conditions() -> Registry[Any]:
    registry: Registry[Any] = Registry("condition", "surgex.tests.none")
    for name, cls in CONDITIONS.items():
        registry.register(name, cls)
    return registry


@pytest.fixture
def load(skills: Registry[Any], conditions: Registry[Any]) -> Callable[..., LoadedTree]:
    """Load a tree from ``tests/tree/data`` (or any path) with the fake registries."""

    def _load(path: str | Path, **kwargs: Any) -> LoadedTree:
        return load_tree(DATA / path, skills=skills, conditions=conditions, **kwargs)

    return _load


@pytest.fixture
def diagnose(load: Callable[..., LoadedTree]) -> Callable[..., list[Diagnostic]]:
    """The diagnostics of a tree that must fail to load."""

    def _diagnose(path: str | Path, **kwargs: Any) -> list[Diagnostic]:
        with pytest.raises(TreeLoadError) as caught:
            load(path, **kwargs)
        return caught.value.diagnostics

    return _diagnose
