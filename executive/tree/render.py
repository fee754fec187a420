"""Offline pictures of a loaded tree: indented ASCII for terminals, Graphviz ``dot`` for docs.

Both expand ``subtree:`` nodes in place (marked with the file they come from), because what a
reviewer needs to see is the tree that will run. Parameters are those written in the file
(defaults are left out to keep lines short), quantities in the units the paper reports in
(mm, mm/s, deg, s), and blackboard references with the default they start from.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel

from executive.tree.spec import (
    ConditionNode,
    ConditionRef,
    GuardNode,
    ParallelNode,
    RepeatNode,
    RetryNode,
    SelectorBody,
    SequenceBody,
    SkillNode,
    SubtreeNode,
    TimeoutNode,
    children_of,
    node_kind,
)
from executive.tree.units import dimension_of, format_quantity

if TYPE_CHECKING:
    from executive.tree.loader import LoadedTree

_DECORATORS = frozenset(
    {"retry", "timeout", "repeat", "invert", "guard", "force_success", "force_failure"}
)


@dataclass(frozen=True)
class _Line:
    """One node as both renderers show it."""

    kind: str
    title: str  # the node's name or the skill/condition it runs
    details: str  # parameters and settings, already formatted
    role: str  # "" or "recovery": how the node hangs under its parent
    origin: str  # the file a subtree node expands, else ""


@dataclass(frozen=True)
class _Drawn:
    line: _Line
    children: tuple[_Drawn, ...]


def render_ascii(loaded: LoadedTree) -> str:
    """The tree as indented text, one node per line."""
    header = f"{loaded.spec.name} v{loaded.spec.version} ({loaded.path})"
    out = [header]

    def draw(item: _Drawn, prefix: str, last: bool) -> None:
        branch = "└── " if last else "├── "
        line = item.line
        role = f"{line.role}: " if line.role else ""
        text = " ".join(part for part in (line.kind, line.title, line.details) if part)
        origin = f"  [{line.origin}]" if line.origin else ""
        out.append(f"{prefix}{branch}{role}{text}{origin}")
        inner = prefix + ("    " if last else "│   ")
        for i, child in enumerate(item.children):
            draw(child, inner, i == len(item.children) - 1)

    draw(_drawn(loaded, loaded.spec.root), "", True)
    return "\n".join(out) + "\n"


def render_dot(loaded: LoadedTree) -> str:
    """The tree as a Graphviz digraph (``dot -Tsvg``), top to bottom."""
    lines = [
        f"digraph {_quote(loaded.spec.name)} {{",
        "  rankdir=TB;",
        '  node [fontname="Helvetica", fontsize=10];',
        '  edge [arrowsize=0.6];',
    ]
    counter = iter(range(1_000_000))

    def emit(item: _Drawn) -> str:
        ident = f"n{next(counter)}"
        line = item.line
        label = "\\n".join(
            _escape(part)
            for part in (line.kind, line.title, line.details, line.origin and f"[{line.origin}]")
            if part
        )
        lines.append(f'  {ident} [label="{label}", {_dot_style(line.kind)}];')
        for child in item.children:
            child_id = emit(child)
            style = ' [style=dashed, label="recovery"]' if child.line.role else ""
            lines.append(f"  {ident} -> {child_id}{style};")
        return ident

    emit(_drawn(loaded, loaded.spec.root))
    lines.append("}")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------ internals


def _drawn(tree: LoadedTree, node: BaseModel, role: str = "") -> _Drawn:
    if isinstance(node, SubtreeNode):
        included = tree.subtree(node)
        line = _Line("subtree", node.subtree, node.name or "", role, str(included.path))
        return _Drawn(line, (_drawn(included, included.spec.root),))
    line = _describe(node, role)
    children = tuple(
        _drawn(tree, child, role="recovery" if suffix[-1] == "recovery" else "")
        for suffix, child in children_of(node)
    )
    return _Drawn(line, children)


def _describe(node: BaseModel, role: str) -> _Line:
    if isinstance(node, SkillNode):
        details = _params(node.params, node.validated, node.refs)
        if node.name:
            details = f"'{node.name}' {details}".strip()
        if node.confirm:
            details += f" confirm: {node.confirm!r}"
        return _Line("skill", node.skill, details.strip(), role, "")
    if isinstance(node, ConditionNode):
        details = _params(node.params, node.validated, node.refs)
        if node.name:
            details = f"'{node.name}' {details}".strip()
        return _Line("condition", node.condition, details, role, "")
    kind = node_kind(node) or type(node).__name__
    body = getattr(node, kind)
    settings: list[str] = []
    if isinstance(body, SequenceBody | SelectorBody) and body.memory:
        settings.append("memory")
    if isinstance(node, ParallelNode):
        settings.append(f"policy={node.parallel.policy}")
        if node.parallel.n is not None:
            settings.append(f"n={node.parallel.n}")
    elif isinstance(node, RetryNode):
        settings.append(f"attempts={node.retry.attempts}")
        if node.retry.backoff:
            settings.append(f"backoff={format_quantity(node.retry.backoff, 'duration')}")
    elif isinstance(node, TimeoutNode):
        settings.append(format_quantity(node.timeout.duration, "duration"))
    elif isinstance(node, RepeatNode):
        if node.repeat.count is not None:
            settings.append(f"count={node.repeat.count}")
        else:
            assert node.repeat.until is not None  # the spec requires count or until
            settings.append(f"until {_condition(node.repeat.until)}")
            settings.append(f"max={node.repeat.max_repetitions}")
    elif isinstance(node, GuardNode):
        if node.guard.energy:
            settings.append("ENERGY")
        settings.append("[" + ", ".join(_condition(ref) for ref in node.guard.conditions) + "]")
    title = getattr(body, "name", None) or ""
    return _Line(kind, title, " ".join(settings), role, "")


def _condition(ref: ConditionRef) -> str:
    params = _params(ref.params, ref.validated, ref.refs)
    return f"{ref.condition}({params})" if params else ref.condition


def _params(raw: dict[str, Any], validated: Any, refs: Any) -> str:
    return " ".join(f"{name}={value}" for name, value in _param_values(raw, validated, refs))


def _param_values(raw: dict[str, Any], validated: Any, refs: Any) -> Iterator[tuple[str, str]]:
    fields = type(validated).model_fields if isinstance(validated, BaseModel) else {}
    for name in raw:
        value = getattr(validated, name, raw[name]) if validated is not None else raw[name]
        info = fields.get(name)
        dimension = dimension_of(info) if info is not None else None
        shown = (
            format_quantity(value, dimension)
            if dimension is not None and isinstance(value, int | float)
            else str(value)
        )
        if name in refs:
            shown = f"${refs[name]}({shown})"
        yield name, shown


def _dot_style(kind: str) -> str:
    if kind == "skill":
        return 'shape=box, style="rounded,filled", fillcolor="#dbe9f6"'
    if kind == "condition":
        return 'shape=ellipse, style=filled, fillcolor="#f3f3d0"'
    if kind == "subtree":
        return "shape=folder"
    if kind in _DECORATORS:
        return "shape=octagon"
    return "shape=box"


def _escape(text: str) -> str:
    return text.replace("\\", "\\\\").replace('"', '\\"')


def _quote(text: str) -> str:
    return f'"{_escape(text)}"'
