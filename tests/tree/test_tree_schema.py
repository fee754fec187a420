"""The JSON Schema of tree files accepts the valid trees and rejects common mistakes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jsonschema
import pytest
import yaml

from executive.registry import Registry
from executive.tree.schema import SCHEMA_DIALECT, tree_json_schema


@pytest.fixture
def validator(skills: Registry[Any], conditions: Registry[Any]) -> jsonschema.Draft202012Validator:
    schema = tree_json_schema(skills, conditions)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def _tree(root: Any, **extra: Any) -> dict[str, Any]:
    return {"name": "t", "version": 1, **extra, "root": root}


def test_schema_is_draft_2020_12(skills: Registry[Any], conditions: Registry[Any]) -> None:
    assert tree_json_schema(skills, conditions)["$schema"] == SCHEMA_DIALECT


def test_schema_names_every_registered_skill_and_condition_with_its_params(
    skills: Registry[Any], conditions: Registry[Any]
) -> None:
    defs = tree_json_schema(skills, conditions)["$defs"]
    assert defs["SkillNode"]["properties"]["skill"]["enum"] == sorted(skills.names())
    assert defs["ConditionNode"]["properties"]["condition"]["enum"] == sorted(conditions.names())
    approach = defs["skill.approach"]
    assert set(approach["properties"]) == {"arm", "offset", "speed"}
    assert approach["required"] == ["arm"]
    assert approach["additionalProperties"] is False
    offset = approach["properties"]["offset"]["anyOf"]
    assert {"type": "number"} in offset[0]["anyOf"]  # a unit field: number or "3 mm"
    assert offset[1] == {"$ref": "#/$defs/BlackboardRef"}


@pytest.mark.parametrize(
    "name", ["grasp_and_pull.yaml", "dissect_round.yaml", "all_kinds.yaml", "anchors.yaml"]
)
def test_valid_trees_validate(
    validator: jsonschema.Draft202012Validator, data_dir: Path, name: str
) -> None:
    document = yaml.safe_load((data_dir / "valid" / name).read_text())
    assert list(validator.iter_errors(document)) == []


BAD = {
    "unknown skill": _tree({"skill": "aproach"}),
    "unknown parameter": _tree({"skill": "approach", "params": {"arm": "psm2", "sped": 1}}),
    "missing parameter": _tree({"skill": "approach", "params": {}}),
    "bad unit": _tree({"skill": "approach", "params": {"arm": "psm2", "offset": "3 mmm"}}),
    "misspelt policy": _tree({"parallel": {"policy": "al", "children": [{"skill": "hold"}]}}),
    "policy n without n": _tree({"parallel": {"policy": "n", "children": [{"skill": "hold"}]}}),
    "n without policy n": _tree(
        {"parallel": {"policy": "all", "n": 1, "children": [{"skill": "hold"}]}}
    ),
    "repeat with count and until": _tree(
        {"repeat": {"count": 2, "until": "scene_fresh", "child": {"skill": "hold"}}}
    ),
    "unknown condition": _tree({"guard": {"conditions": ["nope"], "child": {"skill": "hold"}}}),
    "condition param": _tree(
        {"guard": {"conditions": [{"condition": "arm_ready", "params": {"arm": "psm3"}}],
                   "child": {"skill": "hold"}}}
    ),
    "two kinds": _tree({"skill": "hold", "condition": "scene_fresh"}),
    "unknown top-level key": {**_tree({"skill": "hold"}), "blackbaord": {}},
    "empty children": _tree({"sequence": {"children": []}}),
    "blackboard key with a space": _tree({"skill": "hold"}, blackboard={"a b": 1}),
    "malformed blackboard ref": _tree(
        {"skill": "approach", "params": {"arm": "psm2", "offset": "$not a key"}}
    ),
}


@pytest.mark.parametrize("document", list(BAD.values()), ids=list(BAD))
def test_common_mistakes_are_rejected(
    validator: jsonschema.Draft202012Validator, document: dict[str, Any]
) -> None:
    assert list(validator.iter_errors(document)) != []


def test_blackboard_refs_and_condition_shorthand_are_accepted(
    validator: jsonschema.Draft202012Validator,
) -> None:
    document = _tree(
        {"guard": {"conditions": ["scene_fresh"], "child": {
            "skill": "approach", "params": {"arm": "$which_arm", "offset": "$offset"}}}},
        blackboard={"which_arm": "psm2", "offset": "3 mm"},
    )
    assert list(validator.iter_errors(document)) == []


def test_schema_without_registered_names_still_describes_the_structure() -> None:
    schema = tree_json_schema(Registry("skill", "none.none"), Registry("condition", "none.none"))
    validator = jsonschema.Draft202012Validator(schema)
    assert list(validator.iter_errors(_tree({"skill": "anything"}))) == []
    assert list(validator.iter_errors(_tree({"skil": "anything"}))) != []
