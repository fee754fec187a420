"""The tree language: pydantic models that mirror a tree file's YAML one to one.

A tree file::

    name: grasp_and_pull
    version: 1
    blackboard:                      # typed defaults; parameters refer to them as "$key"
      grasp_offset: 3 mm
    include:                         # subtrees by name -> relative path
      dissect_round: dissect_round.yaml
    root:
      sequence:                      # composites and decorators: {kind: {fields}}
        name: main
        children:
          - guard:
              conditions:
                - scene_fresh                        # shorthand: no parameters
                - condition: arm_ready
                  params: {arm: psm2}
              child:
                timeout:
                  duration: 10 s
                  child:
                    skill: approach                  # leaves: {skill|condition|subtree: ref, ...}
                    name: approach_grasp_point
                    params: {arm: psm2, offset: $grasp_offset}
          - subtree: dissect_round

Because the models mirror the YAML, a pydantic error location is also a YAML path, which is how
the loader turns every error into ``file:line:col``. Skill and condition parameters are kept raw
here (``params``) and validated against each skill's own ``Params`` model by the loader, which
knows the registry; the validated result is stored on the node (``validated``).

Blackboard references: a parameter whose value is a string ``"$key"`` takes its value from the
blackboard entry ``key``. The key must have a default under ``blackboard:`` in the same file or
in one of its includes, and that default must be valid for the parameter; the loader validates
with the default and records the reference on the node (``refs``: parameter -> key) so the
runtime can re-read the live value at each activation. ``"$$text"`` is the literal string
``"$text"``. Only whole parameter values are references, not parts of lists or strings.

Defaults are explicit and documented here, never guessed: a ``sequence`` remembers its running
child (``memory: true``, the behaviour a task sequence needs: a finished alignment is not
re-run), a ``selector`` does not (``memory: false``: higher-priority branches are re-checked
every tick). A ``parallel`` has no default policy at all.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    PrivateAttr,
    StringConstraints,
    Tag,
    model_validator,
)

from executive.tree.units import Duration

#: Node and tree names appear in logs and the audit trail; an empty one would be unreadable.
NodeName = Annotated[str, StringConstraints(min_length=1)]

#: Blackboard keys are referred to as ``"$key"``, so they must read as one word.
BLACKBOARD_KEY_PATTERN = r"^[A-Za-z_][A-Za-z0-9_]*$"
BlackboardKey = Annotated[str, StringConstraints(pattern=BLACKBOARD_KEY_PATTERN)]

#: A timeout longer than a day is a typo, not a timeout.
MAX_TIMEOUT_S = 86_400.0

#: Upper bound on repetition counts: a tree that loops more is almost certainly mistyped.
MAX_REPETITIONS = 1000


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _HasParams(_Strict):
    """What the loader attaches to a node with parameters, once it has validated them.

    Private attributes rather than fields, so a tree file cannot set them, they never appear
    in a dump or the JSON Schema, and they can be attached to a frozen model after validation.
    """

    _validated: Any = PrivateAttr(default=None)
    _refs: Mapping[str, str] = PrivateAttr(default_factory=dict)

    @property
    def validated(self) -> Any:
        """The ``Params`` instance, built with blackboard defaults for ``"$key"`` parameters."""
        return self._validated

    @property
    def refs(self) -> Mapping[str, str]:
        """Parameter name -> blackboard key, for parameters written as ``"$key"``."""
        return self._refs

    def bind(self, validated: Any, refs: Mapping[str, str]) -> None:
        """Attach validated parameters; called by the loader, once per node."""
        self._validated = validated
        self._refs = MappingProxyType(dict(refs))


class ConditionRef(_HasParams):
    """A condition with parameters, e.g. ``{condition: scene_fresh, params: {max_age: 300 ms}}``.

    A bare name (``- scene_fresh``) is shorthand for a condition without parameters.
    """

    condition: str
    params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _shorthand(cls, value: Any) -> Any:
        return {"condition": value} if isinstance(value, str) else value


# ---------------------------------------------------------------------------------- leaves


class SkillNode(_HasParams):
    """Run a registered skill. ``confirm`` marks a supervised checkpoint (DESIGN §7)."""

    skill: str
    name: NodeName | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    confirm: str | None = None


class ConditionNode(_HasParams):
    """A condition as a leaf: SUCCESS while it holds, FAILURE otherwise."""

    condition: str
    name: NodeName | None = None
    params: dict[str, Any] = Field(default_factory=dict)


class SubtreeNode(_Strict):
    """The root of an included tree file, by its ``include`` name."""

    subtree: str
    name: NodeName | None = None


# ----------------------------------------------------------------------- composite bodies


class SequenceBody(_Strict):
    name: NodeName | None = None
    memory: bool = True
    children: list[Node] = Field(min_length=1)


class SelectorBody(_Strict):
    name: NodeName | None = None
    memory: bool = False
    children: list[Node] = Field(min_length=1)


class ParallelBody(_Strict):
    """Ticks all children each tick. ``policy`` is required: all, one, or n (with ``n``)."""

    name: NodeName | None = None
    policy: Literal["all", "one", "n"]
    n: int | None = Field(default=None, ge=1)
    children: list[Node] = Field(min_length=1)

    @model_validator(mode="after")
    def _n_matches_policy(self) -> ParallelBody:
        if self.policy == "n" and self.n is None:
            raise ValueError("policy 'n' needs 'n: <number of children that must succeed>'")
        if self.policy != "n" and self.n is not None:
            raise ValueError(f"'n' is only meaningful with policy 'n', not '{self.policy}'")
        if self.n is not None and self.n > len(self.children):
            raise ValueError(f"n={self.n} but the parallel has only {len(self.children)} children")
        return self


# ----------------------------------------------------------------------- decorator bodies


class RetryBody(_Strict):
    """Re-run ``child`` up to ``attempts`` times; ``recovery`` runs between attempts."""

    name: NodeName | None = None
    attempts: int = Field(ge=1, le=100)
    backoff: Annotated[Duration, Field(ge=0, le=MAX_TIMEOUT_S)] = 0.0
    recovery: Node | None = None
    child: Node


class TimeoutBody(_Strict):
    """Fail ``child`` (safely stopped) when it runs longer than ``duration`` on the run clock."""

    name: NodeName | None = None
    duration: Annotated[Duration, Field(gt=0, le=MAX_TIMEOUT_S)]
    child: Node


class RepeatBody(_Strict):
    """Repeat ``child`` ``count`` times, or until a condition holds (checked after each pass).

    ``max_repetitions`` bounds an ``until`` loop so a condition that never comes true cannot
    keep the robot cycling for ever; exceeding it is a FAILURE.
    """

    name: NodeName | None = None
    count: int | None = Field(default=None, ge=1, le=MAX_REPETITIONS)
    until: ConditionRef | None = None
    max_repetitions: int = Field(default=20, ge=1, le=MAX_REPETITIONS)
    child: Node

    @model_validator(mode="after")
    def _count_or_until(self) -> RepeatBody:
        if (self.count is None) == (self.until is None):
            raise ValueError("repeat needs exactly one of 'count' or 'until'")
        return self


class GuardBody(_Strict):
    """Re-check ``conditions`` on every tick before ticking ``child``.

    When any condition fails, the child is halted (safe stop) and the guard FAILS, naming the
    condition. ``energy: true`` makes this an energy guard: only skills beneath an active energy
    guard may be granted energy by the EnergyController (DESIGN §8.7, "inside the dissection
    branch").
    """

    name: NodeName | None = None
    conditions: list[ConditionRef] = Field(min_length=1)
    energy: bool = False
    child: Node


class ChildBody(_Strict):
    name: NodeName | None = None
    child: Node


# ------------------------------------------------------------------ kind-keyed wrappers


class SequenceNode(_Strict):
    sequence: SequenceBody


class SelectorNode(_Strict):
    selector: SelectorBody


class FallbackNode(_Strict):
    """``fallback`` is an alias of ``selector``."""

    fallback: SelectorBody


class ParallelNode(_Strict):
    parallel: ParallelBody


class RetryNode(_Strict):
    retry: RetryBody


class TimeoutNode(_Strict):
    timeout: TimeoutBody


class RepeatNode(_Strict):
    repeat: RepeatBody


class InvertNode(_Strict):
    invert: ChildBody


class GuardNode(_Strict):
    guard: GuardBody


class ForceSuccessNode(_Strict):
    force_success: ChildBody


class ForceFailureNode(_Strict):
    force_failure: ChildBody


#: Every node kind, by the key that introduces it in YAML.
NODE_KINDS: dict[str, type[BaseModel]] = {
    "sequence": SequenceNode,
    "selector": SelectorNode,
    "fallback": FallbackNode,
    "parallel": ParallelNode,
    "retry": RetryNode,
    "timeout": TimeoutNode,
    "repeat": RepeatNode,
    "invert": InvertNode,
    "guard": GuardNode,
    "force_success": ForceSuccessNode,
    "force_failure": ForceFailureNode,
    "skill": SkillNode,
    "condition": ConditionNode,
    "subtree": SubtreeNode,
}


#: Kinds that have no child nodes.
LEAF_KINDS = frozenset({"skill", "condition", "subtree"})


def node_kind(value: Any) -> str | None:
    """The kind key of a raw or parsed node; ``None`` when there is not exactly one."""
    if isinstance(value, BaseModel):
        keys = [k for k in type(value).model_fields if k in NODE_KINDS]
    elif isinstance(value, dict):
        keys = [k for k in value if k in NODE_KINDS]
    else:
        return None
    return keys[0] if len(keys) == 1 else None


Node = Annotated[
    Annotated[SequenceNode, Tag("sequence")]
    | Annotated[SelectorNode, Tag("selector")]
    | Annotated[FallbackNode, Tag("fallback")]
    | Annotated[ParallelNode, Tag("parallel")]
    | Annotated[RetryNode, Tag("retry")]
    | Annotated[TimeoutNode, Tag("timeout")]
    | Annotated[RepeatNode, Tag("repeat")]
    | Annotated[InvertNode, Tag("invert")]
    | Annotated[GuardNode, Tag("guard")]
    | Annotated[ForceSuccessNode, Tag("force_success")]
    | Annotated[ForceFailureNode, Tag("force_failure")]
    | Annotated[SkillNode, Tag("skill")]
    | Annotated[ConditionNode, Tag("condition")]
    | Annotated[SubtreeNode, Tag("subtree")],
    Discriminator(node_kind),
]


class TreeFile(_Strict):
    """A whole tree file."""

    name: NodeName
    version: int | str
    description: str | None = None
    blackboard: dict[BlackboardKey, Any] = Field(default_factory=dict)
    include: dict[str, Annotated[str, StringConstraints(min_length=1)]] = Field(
        default_factory=dict
    )
    root: Node


for _model in (SequenceBody, SelectorBody, ParallelBody, RetryBody, TimeoutBody, RepeatBody,
               GuardBody, ChildBody, TreeFile):
    _model.model_rebuild()


def children_of(node: BaseModel) -> list[tuple[tuple[str | int, ...], BaseModel]]:
    """The child nodes of a parsed node, each with its YAML path relative to ``node``.

    Order: ``children`` in order, then ``child``, then ``recovery``, so that a retry's main
    branch reads before the branch that runs only between attempts.
    """
    kind = node_kind(node)
    if kind is None or kind in LEAF_KINDS:
        return []
    body = getattr(node, kind)
    found: list[tuple[tuple[str | int, ...], BaseModel]] = []
    for index, child in enumerate(getattr(body, "children", None) or ()):
        found.append(((kind, "children", index), child))
    for field in ("child", "recovery"):
        child = getattr(body, field, None)
        if child is not None:
            found.append(((kind, field), child))
    return found


def condition_refs_of(node: BaseModel) -> list[tuple[tuple[str | int, ...], ConditionRef]]:
    """A guard's conditions and a repeat's ``until``, with their paths relative to ``node``."""
    if isinstance(node, GuardNode):
        return [(("guard", "conditions", i), ref) for i, ref in enumerate(node.guard.conditions)]
    if isinstance(node, RepeatNode) and node.repeat.until is not None:
        return [(("repeat", "until"), node.repeat.until)]
    return []
