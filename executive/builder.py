"""Build a py_trees tree from a loaded, validated tree file.

Building does no I/O and touches no device (STYLE: ``__init__`` stores configuration only), so
a tree can be built, rendered and checked with no robot around; devices arrive later through
``setup(runtime=…)``.

Every node gets a unique ``node_id``, the slash-joined path of names from the root
(``cholecystectomy/dissect/follow_boundary``); the audit log, confirmations and the energy
controller identify nodes by it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import py_trees
from py_trees.behaviour import Behaviour
from pydantic import BaseModel

from executive import registry
from executive.conditions import Condition
from executive.nodes import (
    Guard,
    Parallel,
    Repeat,
    Retry,
    Selector,
    Sequence_,
    Timeout,
)
from executive.registry import Registry
from executive.tree import spec
from executive.tree.loader import LoadedTree


class BuildError(Exception):
    """A tree that validated but cannot be built (a registry changed in between, say)."""


@dataclass
class BuiltTree:
    """The py_trees tree plus the indexes the runtime needs."""

    tree: py_trees.trees.BehaviourTree
    nodes: dict[str, Behaviour] = field(default_factory=dict)
    source: LoadedTree | None = None

    @property
    def root(self) -> Behaviour:
        return self.tree.root


class _Builder:
    def __init__(self, skills: Registry[Any], conditions: Registry[Any]) -> None:
        self.skills = skills
        self.conditions = conditions
        self.nodes: dict[str, Behaviour] = {}
        self._used: set[str] = set()

    def unique_id(self, parent: str, name: str) -> str:
        """Reserve the path id ``parent/name`` (suffixed ``#2``, ``#3`` … when repeated)."""
        base = f"{parent}/{name}" if parent else name
        candidate, n = base, 2
        while candidate in self._used:
            candidate, n = f"{base}#{n}", n + 1
        self._used.add(candidate)
        return candidate

    def condition(self, ref: spec.ConditionRef | spec.ConditionNode) -> Condition[Any]:
        cls = self.conditions.get(ref.condition)
        params = ref.validated if isinstance(ref.validated, BaseModel) else None
        condition: Condition[Any] = cls(params if params is not None else cls.Params(**ref.params))
        return condition

    def build(self, node: Any, loaded: LoadedTree, parent: str) -> Behaviour:
        kind = spec.node_kind(node)
        if kind is None:
            raise BuildError(f"not a node: {node!r}")
        handler: Callable[..., Behaviour] = getattr(self, f"_{kind}")
        return handler(node, loaded, parent)

    def _register(self, node_id: str, behaviour: Behaviour) -> Behaviour:
        self.nodes[node_id] = behaviour
        return behaviour

    # ------------------------------------------------------------------------ leaves

    def _skill(self, node: spec.SkillNode, loaded: LoadedTree, parent: str) -> Behaviour:
        cls = self.skills.get(node.skill)
        name = node.name or node.skill
        node_id = self.unique_id(parent, name)
        params = node.validated if isinstance(node.validated, BaseModel) else cls.Params(
            **node.params
        )
        behaviour = cls(name, params, node_id=node_id, refs=getattr(node, "refs", None) or {},
                        confirm=node.confirm)
        return self._register(node_id, behaviour)

    def _condition(self, node: spec.ConditionNode, loaded: LoadedTree, parent: str) -> Behaviour:
        from executive.nodes import ConditionLeaf

        name = node.name or node.condition
        node_id = self.unique_id(parent, name)
        return self._register(node_id, ConditionLeaf(name, self.condition(node), node_id))

    def _subtree(self, node: spec.SubtreeNode, loaded: LoadedTree, parent: str) -> Behaviour:
        target = loaded.subtrees.get(node.subtree)
        if target is None:
            raise BuildError(f"unknown subtree {node.subtree!r}")
        # The included root keeps its own name; `name:` on the subtree node renames the wrapper.
        if node.name:
            node_id = self.unique_id(parent, node.name)
            child = self.build(target.spec.root, target, node_id)
            wrapper = Sequence_(node.name, True, [child], node_id)
            return self._register(node_id, wrapper)
        return self.build(target.spec.root, target, parent)

    # -------------------------------------------------------------------- composites

    def _children(self, body: Any, loaded: LoadedTree, node_id: str) -> list[Behaviour]:
        return [self.build(child, loaded, node_id) for child in body.children]

    def _sequence(self, node: spec.SequenceNode, loaded: LoadedTree, parent: str) -> Behaviour:
        body = node.sequence
        node_id = self.unique_id(parent, body.name or "sequence")
        children = self._children(body, loaded, node_id)
        return self._register(node_id, Sequence_(body.name or "sequence", body.memory, children,
                                                 node_id))

    def _selector_like(self, body: spec.SelectorBody, loaded: LoadedTree, parent: str,
                       default: str) -> Behaviour:
        node_id = self.unique_id(parent, body.name or default)
        children = self._children(body, loaded, node_id)
        return self._register(node_id, Selector(body.name or default, body.memory, children,
                                                node_id))

    def _selector(self, node: spec.SelectorNode, loaded: LoadedTree, parent: str) -> Behaviour:
        return self._selector_like(node.selector, loaded, parent, "selector")

    def _fallback(self, node: spec.FallbackNode, loaded: LoadedTree, parent: str) -> Behaviour:
        return self._selector_like(node.fallback, loaded, parent, "fallback")

    def _parallel(self, node: spec.ParallelNode, loaded: LoadedTree, parent: str) -> Behaviour:
        body = node.parallel
        node_id = self.unique_id(parent, body.name or "parallel")
        children = self._children(body, loaded, node_id)
        return self._register(
            node_id, Parallel(body.name or "parallel", body.policy, body.n, children, node_id)
        )

    # -------------------------------------------------------------------- decorators

    def _reserve(self, parent: str, name: str) -> str:
        return self.unique_id(parent, name)

    def _retry(self, node: spec.RetryNode, loaded: LoadedTree, parent: str) -> Behaviour:
        body = node.retry
        name = body.name or "retry"
        node_id = self._reserve(parent, name)
        child = self.build(body.child, loaded, node_id)
        recovery = None
        if body.recovery is not None:
            recovery = self.build(body.recovery, loaded, f"{node_id}/recovery")
        return self._register(
            node_id, Retry(name, body.attempts, child, node_id, recovery, body.backoff)
        )

    def _timeout(self, node: spec.TimeoutNode, loaded: LoadedTree, parent: str) -> Behaviour:
        body = node.timeout
        name = body.name or "timeout"
        node_id = self._reserve(parent, name)
        child = self.build(body.child, loaded, node_id)
        return self._register(node_id, Timeout(name, body.duration, child, node_id))

    def _repeat(self, node: spec.RepeatNode, loaded: LoadedTree, parent: str) -> Behaviour:
        body = node.repeat
        name = body.name or "repeat"
        node_id = self._reserve(parent, name)
        child = self.build(body.child, loaded, node_id)
        until = self.condition(body.until) if body.until is not None else None
        return self._register(
            node_id, Repeat(name, child, node_id, body.count, until, body.max_repetitions)
        )

    def _guard(self, node: spec.GuardNode, loaded: LoadedTree, parent: str) -> Behaviour:
        body = node.guard
        name = body.name or ("energy_guard" if body.energy else "guard")
        node_id = self._reserve(parent, name)
        child = self.build(body.child, loaded, node_id)
        conditions = [self.condition(c) for c in body.conditions]
        return self._register(node_id, Guard(name, conditions, child, node_id, body.energy))

    def _wrap(self, body: spec.ChildBody, loaded: LoadedTree, parent: str, default: str,
              factory: Callable[[str, Behaviour], Behaviour]) -> Behaviour:
        name = body.name or default
        node_id = self._reserve(parent, name)
        child = self.build(body.child, loaded, node_id)
        behaviour = factory(name, child)
        behaviour.node_id = node_id  # type: ignore[attr-defined]
        return self._register(node_id, behaviour)

    def _invert(self, node: spec.InvertNode, loaded: LoadedTree, parent: str) -> Behaviour:
        return self._wrap(node.invert, loaded, parent, "invert",
                          lambda n, c: py_trees.decorators.Inverter(name=n, child=c))

    def _force_success(self, node: spec.ForceSuccessNode, loaded: LoadedTree,
                       parent: str) -> Behaviour:
        return self._wrap(node.force_success, loaded, parent, "force_success",
                          lambda n, c: py_trees.decorators.FailureIsSuccess(name=n, child=c))

    def _force_failure(self, node: spec.ForceFailureNode, loaded: LoadedTree,
                       parent: str) -> Behaviour:
        return self._wrap(node.force_failure, loaded, parent, "force_failure",
                          lambda n, c: py_trees.decorators.SuccessIsFailure(name=n, child=c))


def build_tree(
    loaded: LoadedTree,
    *,
    skills: Registry[Any] | None = None,
    conditions: Registry[Any] | None = None,
) -> BuiltTree:
    """Build ``loaded`` into a py_trees tree (no devices touched)."""
    builder = _Builder(skills or registry.skills, conditions or registry.conditions)
    root = builder.build(loaded.spec.root, loaded, "")
    return BuiltTree(py_trees.trees.BehaviourTree(root), builder.nodes, loaded)
