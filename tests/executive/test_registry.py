"""Registries of skills and conditions (STYLE §7) and lazy loading (STYLE: Gymnasium)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import BaseModel

from executive import registry
from executive.registry import DuplicateNameError, Registry, RegistryError, UnknownNameError
from executive.skill import Skill

ROOT = Path(__file__).resolve().parents[2]


class P(BaseModel):
    model_config = {"extra": "forbid"}


class Dummy(Skill[P]):
    Params = P


def test_built_in_skills_and_conditions_come_from_entry_points() -> None:
    assert {"energize", "move_to", "wait", "hold", "confirm"} <= set(registry.skills.names())
    assert {"arm_ready", "scene_fresh", "blackboard_true"} <= set(registry.conditions.names())


def test_registering_a_name_twice_raises() -> None:
    with registry.skills.temporarily("dummy", Dummy), pytest.raises(DuplicateNameError,
                                                                    match="already registered"):
        registry.skills.register("dummy", Dummy)
    assert "dummy" not in registry.skills


def test_an_unknown_name_gets_the_nearest_names_and_the_list() -> None:
    with pytest.raises(UnknownNameError) as info:
        registry.skills.get("energise")
    assert info.value.suggestions[0] == "energize"
    assert "did you mean 'energize'" in str(info.value)
    assert "Known skills: " in str(info.value)
    assert "confirm, energize" in str(info.value)


def test_a_class_without_a_params_model_is_refused() -> None:
    class NoParams:
        pass

    with pytest.raises(RegistryError, match="no pydantic 'Params' model"):
        registry.skills.register("no_params", NoParams)


def test_the_decorator_registers_and_tests_can_unregister() -> None:
    local: Registry[type] = Registry("skill", "surgex.none")

    @local.decorator("dummy")
    class Local(Dummy):
        pass

    assert local.get("dummy") is Local
    local.unregister("dummy")
    assert "dummy" not in local


def test_a_lazy_entry_that_cannot_be_imported_says_so() -> None:
    local: Registry[type] = Registry("skill", "surgex.none")
    local.register("ghost", "nowhere.at_all:Ghost")
    message = re.escape("could not be loaded from 'nowhere.at_all:Ghost'")
    with pytest.raises(RegistryError, match=message):
        local.get("ghost")


def test_loading_and_building_a_tree_imports_neither_torch_nor_rclpy() -> None:
    code = (
        "import sys\n"
        "from executive.tree.loader import load_tree\n"
        "from executive.builder import build_tree\n"
        f"build_tree(load_tree(r'{ROOT / 'trees' / 'demo.yaml'}'))\n"
        "heavy = sorted(m for m in ('torch', 'rclpy', 'mujoco', 'cv2') if m in sys.modules)\n"
        "print(','.join(heavy))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True, cwd=ROOT)
    assert result.stdout.strip() == ""
