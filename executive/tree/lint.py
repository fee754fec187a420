"""The safety lint of a tree (DESIGN §5): structure that is valid but unsafe.

Rules, each a warning (an error when loading with ``strict=True``):

``energy-outside-guard``
    a skill that requests energy (``requests_energy = True``) with no ancestor ``guard`` that
    has ``energy: true``. The EnergyController grants energy only beneath an active energy
    guard, so such a skill would be refused at run time; the lint says so before the run.
``motion-without-timeout``
    a skill that commands arm motion (``motion = True``) with no ``timeout`` ancestor: a motion
    that never converges would hold the robot for ever.
``retry-irreversible``
    a ``retry`` without ``recovery`` around a skill with ``irreversible = True``: the next
    attempt would start from a state the failed attempt cannot undo.

The lint sees through ``subtree:`` nodes: the ancestors in the including tree count, so a
subtree file of energy skills is clean when it is included under an energy guard. Warnings
about a node of an included file are positioned in that file and say through which subtree
reference they were reached.

The flags are read from the skill classes (the skill base declares them, default ``False``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from executive import registry
from executive.registry import Registry
from executive.tree.diagnostics import Diagnostic
from executive.tree.spec import (
    GuardNode,
    RetryNode,
    SkillNode,
    SubtreeNode,
    TimeoutNode,
    children_of,
)
from executive.tree.yamlpos import YamlPath

if TYPE_CHECKING:
    from executive.tree.loader import LoadedTree

ENERGY_OUTSIDE_GUARD = "energy-outside-guard"
MOTION_WITHOUT_TIMEOUT = "motion-without-timeout"
RETRY_IRREVERSIBLE = "retry-irreversible"


@dataclass(frozen=True)
class _Where:
    tree: LoadedTree
    path: YamlPath


@dataclass(frozen=True)
class _Context:
    energy_guard: bool = False
    timeout: bool = False
    retries_without_recovery: tuple[_Where, ...] = ()
    via: tuple[str, ...] = ()  # "subtree 'dissect_round' at main.yaml:12:9", outermost first


def lint_tree(loaded: LoadedTree, *, skills: Registry[Any] = registry.skills) -> list[Diagnostic]:
    """Every safety-lint finding of ``loaded`` and its includes, as warnings."""
    findings: list[Diagnostic] = []
    irreversible_under: dict[tuple[int, YamlPath], tuple[_Where, list[str]]] = {}
    for where, node, context in _skills(loaded, ("root",), loaded.spec.root, _Context()):
        cls = skills.get(node.skill)
        via = _via(context)
        if getattr(cls, "requests_energy", False) and not context.energy_guard:
            findings.append(
                where.tree.diagnostic(
                    where.path,
                    f"skill '{node.skill}' requests energy but has no 'guard' with "
                    f"'energy: true' above it; the energy interlock would refuse it{via}",
                    severity="warning",
                    code=ENERGY_OUTSIDE_GUARD,
                )
            )
        if getattr(cls, "motion", False) and not context.timeout:
            findings.append(
                where.tree.diagnostic(
                    where.path,
                    f"skill '{node.skill}' moves an arm but has no 'timeout' above it; a motion "
                    f"that never finishes would hold the robot{via}",
                    severity="warning",
                    code=MOTION_WITHOUT_TIMEOUT,
                )
            )
        if getattr(cls, "irreversible", False):
            for retry in context.retries_without_recovery:
                key = (id(retry.tree), retry.path)
                entry = irreversible_under.setdefault(key, (retry, []))
                entry[1].append(f"'{node.skill}' ({where.tree.location(where.path)})")
    for retry, names in irreversible_under.values():
        findings.append(
            retry.tree.diagnostic(
                retry.path,
                f"retry without 'recovery' around irreversible skill {', '.join(names)}; "
                "a new attempt would start from a state the failed one cannot undo",
                severity="warning",
                code=RETRY_IRREVERSIBLE,
            )
        )
    files = {str(loaded.path): 0}
    for item in findings:
        files.setdefault(item.file, len(files))
    return sorted(findings, key=lambda d: (files[d.file], d.line, d.column, d.code))


def _skills(
    tree: LoadedTree, path: YamlPath, node: BaseModel, context: _Context
) -> Iterator[tuple[_Where, SkillNode, _Context]]:
    if isinstance(node, SkillNode):
        yield _Where(tree, path), node, context
        return
    if isinstance(node, SubtreeNode):
        included = tree.subtree(node)
        step = f"subtree '{node.subtree}' at {tree.location(path)}"
        inner = _Context(
            context.energy_guard,
            context.timeout,
            context.retries_without_recovery,
            (*context.via, step),
        )
        yield from _skills(included, ("root",), included.spec.root, inner)
        return
    if isinstance(node, GuardNode) and node.guard.energy:
        context = _Context(True, context.timeout, context.retries_without_recovery, context.via)
    elif isinstance(node, TimeoutNode):
        context = _Context(context.energy_guard, True, context.retries_without_recovery,
                           context.via)
    for suffix, child in children_of(node):
        child_context = context
        if (
            isinstance(node, RetryNode)
            and node.retry.recovery is None
            and suffix == ("retry", "child")
        ):
            child_context = _Context(
                context.energy_guard,
                context.timeout,
                (*context.retries_without_recovery, _Where(tree, path)),
                context.via,
            )
        yield from _skills(tree, (*path, *suffix), child, child_context)


def _via(context: _Context) -> str:
    if not context.via:
        return ""
    return " (reached through " + " -> ".join(context.via) + ")"
