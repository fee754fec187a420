"""JSON Schema (draft 2020-12) of tree files, for editors' completion and CI checks.

The structural part comes from the spec models themselves (one source of truth); what pydantic
cannot know is added here: the registered skills and conditions, each with its own ``Params``
schema selected by an ``if``/``then`` on the ``skill`` (or ``condition``) name, blackboard
references (``"$key"``) accepted wherever a parameter is, the shorthand ``- scene_fresh`` for a
condition without parameters, and the cross-field rules of ``parallel`` and ``repeat``.

The loader remains the authority: the schema helps an editor, it does not replace validation
(it cannot check, say, that a ``"$key"`` exists or that its default fits).
"""

from __future__ import annotations

import copy
from typing import Any

from executive import registry
from executive.registry import Registry
from executive.tree.spec import BLACKBOARD_KEY_PATTERN, TreeFile

SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

_REF_DEF = "BlackboardRef"


def tree_json_schema(
    skills: Registry[Any] = registry.skills, conditions: Registry[Any] = registry.conditions
) -> dict[str, Any]:
    """The JSON Schema of a tree file, with the parameters of every registered skill/condition."""
    schema = TreeFile.model_json_schema(ref_template="#/$defs/{model}")
    defs: dict[str, Any] = schema["$defs"]
    defs[_REF_DEF] = {
        "type": "string",
        "pattern": "^\\$" + BLACKBOARD_KEY_PATTERN[1:],
        "description": "a blackboard reference: '$' and a key declared under 'blackboard:'",
    }
    skill_params = _params_defs(skills, defs)
    condition_params = _params_defs(conditions, defs)

    defs["SkillNode"] = _leaf_with_params(defs["SkillNode"], "skill", skill_params)
    defs["ConditionNode"] = _leaf_with_params(defs["ConditionNode"], "condition", condition_params)
    with_params = _leaf_with_params(defs["ConditionRef"], "condition", condition_params)
    names = sorted(condition_params)
    defs["ConditionRef"] = {
        "anyOf": [
            {"type": "string", **({"enum": names} if names else {})},
            with_params,
        ],
        "description": "a condition: its name alone, or {condition: <name>, params: {...}}",
    }
    defs["ParallelBody"]["allOf"] = [
        {
            "if": {"properties": {"policy": {"const": "n"}}, "required": ["policy"]},
            "then": {"required": ["n"]},
            "else": {"not": {"required": ["n"]}},
        }
    ]
    defs["RepeatBody"]["oneOf"] = [{"required": ["count"]}, {"required": ["until"]}]
    schema["properties"]["blackboard"]["propertyNames"] = {"pattern": BLACKBOARD_KEY_PATTERN}
    return {
        "$schema": SCHEMA_DIALECT,
        "title": "surgex tree file",
        **{key: value for key, value in schema.items() if key != "title"},
    }


def _params_defs(names: Registry[Any], defs: dict[str, Any]) -> dict[str, str]:
    """Add each class's Params schema to ``defs``; returns name -> the ``$ref`` to it."""
    refs: dict[str, str] = {}
    for name, cls in names.items():
        prefix = f"{names.kind}.{name}."
        params = cls.Params.model_json_schema(ref_template=f"#/$defs/{prefix}{{model}}")
        for model_name, definition in params.pop("$defs", {}).items():
            defs[prefix + model_name] = definition
        key = f"{names.kind}.{name}"
        defs[key] = _accept_refs(params)
        refs[name] = f"#/$defs/{key}"
    return refs


def _accept_refs(params: dict[str, Any]) -> dict[str, Any]:
    """Let every parameter also be a blackboard reference, keeping its docs on top."""
    params = copy.deepcopy(params)
    for name, prop in params.get("properties", {}).items():
        shown = {k: prop.pop(k) for k in ("title", "description", "default") if k in prop}
        params["properties"][name] = {
            **shown,
            "anyOf": [prop, {"$ref": f"#/$defs/{_REF_DEF}"}],
        }
    return params


def _leaf_with_params(base: dict[str, Any], field: str, params: dict[str, str]) -> dict[str, Any]:
    leaf = copy.deepcopy(base)
    names = sorted(params)
    if names:
        leaf["properties"][field] = {**leaf["properties"][field], "enum": names}
    leaf["allOf"] = [
        {
            "if": {"properties": {field: {"const": name}}, "required": [field]},
            "then": {"properties": {"params": {"$ref": ref}}},
        }
        for name, ref in sorted(params.items())
    ]
    return leaf
