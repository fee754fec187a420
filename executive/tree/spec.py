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

Defaults are explicit and documented here, never guessed: a ``sequence`` remembers its running
child (``memory: true``, the behaviour a task sequence needs: a finished alignment is not
re-run), a ``selector`` does not (``memory: false``: higher-priority branches are re-checked
every tick). A ``parallel`` has no default policy at all.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag, model_validator

from executive.tree.units import Duration


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ConditionRef(_Strict):
    """A condition with parameters, e.g. ``{condition: scene_fresh, params: {max_age: 300 ms}}``."""

    condition: str
    params: dict[str, Any] = Field(default_factory=dict)
    #: Parameters after validation against the condition's Params model (set by the loader).
    validated: Any = Field(default=None, exclude=True)


# ---------------------------------------------------------------------------------- leaves


class SkillNode(_Strict):
    """Run a registered skill. ``confirm`` marks a supervised checkpoint (DESIGN §7)."""

    skill: str
    name: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    confirm: str | None = None
    validated: Any = Field(default=None, exclude=True)


class ConditionNode(_Strict):
    """A condition as a leaf: SUCCESS while it holds, FAILURE otherwise."""

    condition: str
    name: str | None = None
    params: dict[str, Any] = Field(default_factory=dict)
    validated: Any = Field(default=None, exclude=True)


class SubtreeNode(_Strict):
    """The root of an included tree file, by its ``include`` name."""

    subtree: str
    name: str | None = None


# ----------------------------------------------------------------------- composite bodies


class SequenceBody(_Strict):
    name: str | None = None
    memory: bool = True
    children: list[Node] = Field(min_length=1)


class SelectorBody(_Strict):
    name: str | None = None
    memory: bool = False
    children: list[Node] = Field(min_length=1)


class ParallelBody(_Strict):
    """Ticks all children each tick. ``policy`` is required: all, one, or n (with ``n``)."""

    name: str | None = None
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

    name: str | None = None
    attempts: int = Field(ge=1, le=100)
    backoff: Duration = 0.0
    recovery: Node | None = None
    child: Node


class TimeoutBody(_Strict):
    """Fail ``child`` (safely stopped) when it runs longer than ``duration`` on the run clock."""

    name: str | None = None
    duration: Duration = Field(gt=0)
    child: Node


class RepeatBody(_Strict):
    """Repeat ``child`` ``count`` times, or until a condition holds (checked after each pass).

    ``max_repetitions`` bounds an ``until`` loop so a condition that never comes true cannot
    keep the robot cycling for ever; exceeding it is a FAILURE.
    """

    name: str | None = None
    count: int | None = Field(default=None, ge=1)
    until: ConditionRef | None = None
    max_repetitions: int = Field(default=20, ge=1)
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

    name: str | None = None
    conditions: list[ConditionRef] = Field(min_length=1)
    energy: bool = False
    child: Node


class ChildBody(_Strict):
    name: str | None = None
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

    name: str
    version: int | str
    description: str | None = None
    blackboard: dict[str, Any] = Field(default_factory=dict)
    include: dict[str, str] = Field(default_factory=dict)
    root: Node


for _model in (SequenceBody, SelectorBody, ParallelBody, RetryBody, TimeoutBody, RepeatBody,
               GuardBody, ChildBody, TreeFile):
    _model.model_rebuild()
