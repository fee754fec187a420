"""Load a tree file: YAML with positions -> validated :class:`~executive.tree.spec.TreeFile`.

The loader owes the author (DESIGN §5) an error for every mistake, each with ``file:line:col``
and the offending key, and nothing runs while there is one. It therefore never stops at the
first problem: the structure is validated by pydantic (which reports every structural error of
a file at once), and independently of that, every skill, condition and subtree reference found
in the raw YAML is looked up and every node's parameters are validated on their own. A wrong
parameter in one node thus does not hide an unknown skill in another.

Passes, per file:

1. read and decode (binary or non-UTF-8 files get a clean error), parse YAML with positions
   (syntax errors carry PyYAML's mark, duplicate keys are errors);
2. load includes first (relative to the including file; cycles and missing files are errors at
   the include entry), because their blackboard defaults are needed to check ``"$key"`` refs;
3. structure: ``TreeFile.model_validate``; each pydantic error ``loc`` becomes a YAML path
   (discriminator tags stripped) and then a position;
4. references: skills and conditions against the registries (with "did you mean"), parameters
   against each class's ``Params`` (blackboard defaults substituted for refs), subtrees against
   ``include``;
5. when the whole tree (includes too) is clean: attach validated parameters to the nodes, then
   run the safety lint (:mod:`executive.tree.lint`) over the tree and its includes.
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ValidationError
from pydantic_core import ErrorDetails

from executive import registry
from executive.registry import Registry, RegistryError, UnknownNameError, nearest
from executive.tree.diagnostics import Diagnostic, Severity, TreeLoadError, format_diagnostics
from executive.tree.spec import (
    BLACKBOARD_KEY_PATTERN,
    LEAF_KINDS,
    NODE_KINDS,
    ConditionNode,
    ConditionRef,
    SkillNode,
    SubtreeNode,
    TreeFile,
    children_of,
    condition_refs_of,
    node_kind,
)
from executive.tree.yamlpos import (
    Mark,
    PositionMap,
    YamlPath,
    YamlSyntaxError,
    decode_source,
    format_key,
    parse_yaml,
)

__all__ = [
    "Diagnostic",
    "LoadedTree",
    "TreeLoadError",
    "format_diagnostics",
    "load_tree",
    "resolve_params",
]

_REF = re.compile(BLACKBOARD_KEY_PATTERN)

ParamsNode = SkillNode | ConditionNode | ConditionRef


@dataclass(eq=False)
class LoadedTree:
    """A validated tree file and everything the builder and the runtime need from it.

    Attributes:
        path: the file, as the caller (or the including file) named it.
        spec: the validated model; every skill, condition node and condition reference has
            ``validated`` (its ``Params``) and ``refs`` (parameter -> blackboard key) bound.
        blackboard: defaults of this file merged with those of its includes (raw YAML values;
            they are typed by the parameters that use them).
        blackboard_origins: where each default was written, ``file:line:col``.
        subtrees: included trees by include name.
        sha256: over this file's bytes and, in include order, each include's name and hash; the
            audit log records it so a run can be tied to the exact files.
        warnings: lint findings, for the top-level tree only (includes are linted through it,
            since an ancestor in the including tree may provide the guard or timeout).
        positions: where each YAML path of this file was written.
    """

    path: Path
    spec: TreeFile
    blackboard: dict[str, Any]
    blackboard_origins: dict[str, str]
    subtrees: dict[str, LoadedTree]
    sha256: str
    positions: PositionMap
    source_lines: list[str] = field(repr=False)
    warnings: list[Diagnostic] = field(default_factory=list)

    def subtree(self, node: SubtreeNode | str) -> LoadedTree:
        """The included tree a ``subtree:`` node (or include name) refers to."""
        name = node.subtree if isinstance(node, SubtreeNode) else node
        try:
            return self.subtrees[name]
        except KeyError:
            raise UnknownNameError("subtree", name, list(self.subtrees)) from None

    def location(self, path: YamlPath) -> str:
        """``file:line:col`` of the YAML path ``path`` in this file."""
        mark = self.positions.value(path)
        return f"{self.path}:{mark.line}:{mark.column}"

    def diagnostic(
        self,
        path: YamlPath,
        message: str,
        *,
        severity: Severity = "error",
        code: str = "",
        at: Literal["value", "key"] = "value",
    ) -> Diagnostic:
        """A diagnostic positioned at ``path`` of this file (used by the lint)."""
        mark = self.positions.key(path) if at == "key" else self.positions.value(path)
        return _diagnostic(str(self.path), self.source_lines, mark, path, message, severity, code)


def load_tree(
    path: str | os.PathLike[str],
    *,
    skills: Registry[Any] = registry.skills,
    conditions: Registry[Any] = registry.conditions,
    strict: bool = False,
) -> LoadedTree:
    """Load, validate and lint a tree file and its includes.

    Args:
        path: the tree file.
        skills: where skill names are looked up (tests pass their own or register fakes).
        conditions: where condition names are looked up.
        strict: lint findings are errors, not warnings.

    Raises:
        TreeLoadError: with every error found, each positioned; never another exception for a
            bad file.
    """
    from executive.tree.lint import lint_tree  # the lint reads LoadedTree; import late

    loader = _Loader(skills, conditions)
    display = Path(os.path.normpath(os.fspath(path)))
    loaded = loader.load(display, ())
    if loaded is None or loader.errors():
        raise TreeLoadError(_sorted(loader.diagnostics))
    findings = lint_tree(loaded, skills=skills)
    if strict:
        errors = [
            Diagnostic(d.file, d.line, d.column, d.key, d.message, "error", d.code, d.source_line)
            for d in findings
        ]
        if errors:
            raise TreeLoadError(errors)
    loaded.warnings = findings
    return loaded


def resolve_params(node: ParamsNode, blackboard: Mapping[str, Any]) -> Any:
    """A node's ``Params`` again, with live blackboard values for its ``"$key"`` parameters.

    The runtime calls this at each activation, so a value written to the blackboard by an
    earlier skill (or an operator) is used, and validated with the same model as at load.

    Raises:
        KeyError: a referenced key is not on ``blackboard``.
        pydantic.ValidationError: a live value does not fit its parameter.
    """
    if node.validated is None:
        raise ValueError("node parameters were not validated; load the tree with load_tree")
    model: type[BaseModel] = type(node.validated)
    values = {
        name: blackboard[node.refs[name]] if name in node.refs else _unescape(value)
        for name, value in node.params.items()
    }
    return model.model_validate(values)


# -------------------------------------------------------------------------- the loader


def _sorted(diagnostics: list[Diagnostic]) -> list[Diagnostic]:
    files: dict[str, int] = {}
    for item in diagnostics:
        files.setdefault(item.file, len(files))
    return sorted(diagnostics, key=lambda d: (files[d.file], d.line, d.column))


def _diagnostic(
    file: str,
    lines: list[str],
    mark: Mark,
    path: YamlPath,
    message: str,
    severity: Severity = "error",
    code: str = "",
) -> Diagnostic:
    source = lines[mark.line - 1] if 0 < mark.line <= len(lines) else ""
    return Diagnostic(file, mark.line, mark.column, format_key(path), message, severity, code,
                      source)


class _File:
    """One file being loaded: where its diagnostics go and how they are positioned."""

    def __init__(self, display: Path, sink: list[Diagnostic]) -> None:
        self.display = display
        self.name = str(display)
        self.positions = PositionMap()
        self.lines: list[str] = []
        self._sink = sink
        self.error_count = 0

    def error(self, path: YamlPath, message: str, *, at: Literal["value", "key"] = "value") -> None:
        mark = self.positions.key(path) if at == "key" else self.positions.value(path)
        self.error_mark(mark, path, message)

    def error_mark(self, mark: Mark, path: YamlPath, message: str) -> None:
        self._sink.append(_diagnostic(self.name, self.lines, mark, path, message))
        self.error_count += 1


class _Loader:
    def __init__(self, skills: Registry[Any], conditions: Registry[Any]) -> None:
        self.skills = skills
        self.conditions = conditions
        self.diagnostics: list[Diagnostic] = []
        # None records a file that failed, so a file included twice is reported once.
        self._cache: dict[Path, LoadedTree | None] = {}

    def errors(self) -> list[Diagnostic]:
        return [d for d in self.diagnostics if d.severity == "error"]

    def load(self, display: Path, stack: tuple[tuple[Path, Path], ...]) -> LoadedTree | None:
        resolved = display.resolve()
        if resolved in self._cache:
            return self._cache[resolved]
        file = _File(display, self.diagnostics)
        loaded = self._load(file, resolved, stack)
        self._cache[resolved] = loaded
        return loaded

    def _load(
        self, file: _File, resolved: Path, stack: tuple[tuple[Path, Path], ...]
    ) -> LoadedTree | None:
        try:
            raw = resolved.read_bytes()
        except OSError as exc:
            file.error_mark(Mark(1, 1), (), f"cannot read tree file: {exc.strerror or exc}")
            return None
        try:
            text = decode_source(raw)
            file.lines = text.splitlines()
            parsed = parse_yaml(text)
        except YamlSyntaxError as exc:
            file.error_mark(exc.mark, (), exc.message)
            return None
        file.positions = parsed.positions
        for problem in parsed.problems:
            file.error_mark(problem.mark, problem.path, problem.message)
        data = parsed.data
        if data is None:
            file.error_mark(
                Mark(1, 1), (), "the file is empty; a tree file needs 'name', 'version' and 'root'"
            )
            return None
        if not isinstance(data, dict):
            file.error(
                (),
                "a tree file must be a mapping with 'name', 'version' and 'root', not "
                f"{_kind_of(data)}",
            )
            return None

        subtrees, includes_complete = self._load_includes(file, resolved, data, stack)
        spec = self._validate_structure(file, data)
        blackboard, origins = self._merge_blackboard(file, data, subtrees)
        bound = _References(self, file, data, blackboard, origins, includes_complete).check()

        if spec is None or file.error_count or not includes_complete:
            return None
        _bind(spec, bound)
        digest = hashlib.sha256(raw)
        for name, child in subtrees.items():
            digest.update(f"\0{name}\0{child.sha256}".encode())
        return LoadedTree(
            path=file.display,
            spec=spec,
            blackboard=blackboard,
            blackboard_origins=origins,
            subtrees=subtrees,
            sha256=digest.hexdigest(),
            positions=file.positions,
            source_lines=file.lines,
        )

    # ------------------------------------------------------------------------- includes

    def _load_includes(
        self,
        file: _File,
        resolved: Path,
        data: dict[str, Any],
        stack: tuple[tuple[Path, Path], ...],
    ) -> tuple[dict[str, LoadedTree], bool]:
        includes = data.get("include")
        subtrees: dict[str, LoadedTree] = {}
        complete = True
        if not isinstance(includes, dict):
            return subtrees, complete  # absent, or a structural error reported later
        here = (*stack, (resolved, file.display))
        for name, target in includes.items():
            if not isinstance(target, str) or not target:
                complete = False
                continue
            entry = ("include", name)
            child_display = Path(os.path.normpath(file.display.parent / target))
            child_resolved = child_display.resolve()
            if any(seen == child_resolved for seen, _ in here):
                start = next(i for i, (seen, _) in enumerate(here) if seen == child_resolved)
                chain = " -> ".join(str(shown) for _, shown in here[start:])
                file.error(entry, f"include cycle: {chain} -> {child_display}")
                complete = False
                continue
            if not child_resolved.is_file():
                file.error(
                    entry, f"included file '{target}' not found (looked for {child_resolved})"
                )
                complete = False
                continue
            child = self.load(child_display, here)
            if child is None:
                complete = False
            else:
                subtrees[name] = child
        return subtrees, complete

    # -------------------------------------------------------------------------- structure

    def _validate_structure(self, file: _File, data: dict[str, Any]) -> TreeFile | None:
        try:
            return TreeFile.model_validate(data)
        except ValidationError as exc:
            for error in exc.errors():
                _report_structural(file, data, error)
            return None

    # ------------------------------------------------------------------------- blackboard

    def _merge_blackboard(
        self, file: _File, data: dict[str, Any], subtrees: dict[str, LoadedTree]
    ) -> tuple[dict[str, Any], dict[str, str]]:
        own = data.get("blackboard")
        own = own if isinstance(own, dict) else {}
        merged: dict[str, Any] = {}
        origins: dict[str, str] = {}
        for key, value in own.items():
            merged[key] = value
            mark = file.positions.key(("blackboard", key))
            origins[key] = f"{file.name}:{mark.line}:{mark.column}"
        for name, child in subtrees.items():
            for key, value in child.blackboard.items():
                if key not in merged:
                    merged[key] = value
                    origins[key] = child.blackboard_origins[key]
                elif not _same(merged[key], value):
                    theirs = f"{_show(value)} ({child.blackboard_origins[key]})"
                    if key in own:
                        file.error(
                            ("blackboard", key),
                            f"blackboard default '{key}' = {_show(merged[key])} conflicts with "
                            f"{theirs} from include '{name}'; defaults of one key must agree",
                            at="key",
                        )
                    else:
                        file.error(
                            ("include", name),
                            f"include '{name}' sets blackboard default '{key}' = {theirs}, "
                            f"but {origins[key]} sets {_show(merged[key])}; defaults of one "
                            "key must agree",
                        )
        return merged, origins


def _same(a: Any, b: Any) -> bool:
    # `1 == 1.0 == True` in Python; for defaults that will be typed later, they differ.
    return type(a) is type(b) and bool(a == b)


# --------------------------------------------------------------------- reference checks


_Bound = dict[YamlPath, tuple[Any, dict[str, str]]]


class _References:
    """Skills, conditions, parameters and subtrees of one file, checked on the raw YAML.

    Working on the raw data (not the pydantic model) is what lets these checks run even when
    the structure has errors elsewhere in the file.
    """

    def __init__(
        self,
        loader: _Loader,
        file: _File,
        data: dict[str, Any],
        blackboard: dict[str, Any],
        origins: dict[str, str],
        blackboard_complete: bool,
    ) -> None:
        self.loader = loader
        self.file = file
        self.data = data
        self.blackboard = blackboard
        self.origins = origins
        # With an include that failed to load, its defaults are unknown: do not call a
        # reference to them unknown as well.
        self.blackboard_complete = blackboard_complete
        self.bound: _Bound = {}

    def check(self) -> _Bound:
        for path, what, raw in _raw_nodes(self.data):
            if what == "condition_ref":
                self._condition_ref(path, raw)
                continue
            kind = node_kind(raw)
            if kind == "skill":
                self._leaf(path, raw, "skill", self.loader.skills)
            elif kind == "condition":
                self._leaf(path, raw, "condition", self.loader.conditions)
            elif kind == "subtree":
                self._subtree(path, raw)
        return self.bound

    def _condition_ref(self, path: YamlPath, raw: Any) -> None:
        if isinstance(raw, str):
            self._leaf(path, {"condition": raw}, "condition", self.loader.conditions, short=True)
        elif isinstance(raw, dict):
            self._leaf(path, raw, "condition", self.loader.conditions)

    def _leaf(
        self,
        path: YamlPath,
        raw: dict[str, Any],
        kind: Literal["skill", "condition"],
        names: Registry[Any],
        short: bool = False,
    ) -> None:
        name = raw.get(kind)
        if not isinstance(name, str):
            return  # reported by the structural pass
        name_path = path if short else (*path, kind)
        cls = self._lookup(names, name, name_path)
        params = raw.get("params", {})
        if cls is None or not isinstance(params, dict):
            return
        result = self._params(cls.Params, params, path, f"{kind} '{name}'")
        if result is not None:
            self.bound[path] = result

    def _lookup(self, names: Registry[Any], name: str, path: YamlPath) -> Any:
        try:
            return names.get(name)
        except UnknownNameError as exc:
            self.file.error(
                path,
                _unknown(
                    f"unknown {names.kind} '{name}'",
                    name,
                    exc.known,
                    f"Known {names.kind}s: {', '.join(exc.known) or '(none registered)'}",
                ),
            )
        except RegistryError as exc:
            self.file.error(path, str(exc))
        except Exception as exc:  # a user's skill module failing at import: a finding, not a crash
            self.file.error(
                path, f"{names.kind} '{name}' could not be loaded: {type(exc).__name__}: {exc}"
            )
        return None

    def _subtree(self, path: YamlPath, raw: dict[str, Any]) -> None:
        name = raw.get("subtree")
        includes = self.data.get("include")
        known = [k for k in includes if isinstance(k, str)] if isinstance(includes, dict) else []
        if not isinstance(name, str) or name in known:
            return
        if not known:
            hint = "this file includes nothing; add 'include: {" + name + ": <file>.yaml}'"
            self.file.error((*path, "subtree"), f"unknown subtree '{name}'; {hint}")
            return
        self.file.error(
            (*path, "subtree"),
            _unknown(f"unknown subtree '{name}'", name, known, f"Included: {', '.join(known)}"),
        )

    def _params(
        self, model: type[BaseModel], params: dict[str, Any], node_path: YamlPath, owner: str
    ) -> tuple[Any, dict[str, str]] | None:
        params_path: YamlPath = (*node_path, "params")
        known = _param_names(model)
        values: dict[str, Any] = {}
        refs: dict[str, str] = {}
        dropped: set[str] = set()
        for name, value in params.items():
            here = (*params_path, name)
            if name not in known:
                listing = ", ".join(known) if known else "(none)"
                self.file.error(
                    here,
                    _unknown(
                        f"unknown parameter '{name}' for {owner}",
                        name,
                        known,
                        f"Parameters: {listing}",
                    ),
                    at="key",
                )
                dropped.add(name)
                continue
            if isinstance(value, str) and value.startswith("$") and not value.startswith("$$"):
                key = value[1:]
                problem = self._check_ref(key)
                if problem is not None:
                    self.file.error(here, f"parameter '{name}': {problem}")
                    dropped.add(name)
                    continue
                if key not in self.blackboard:  # behind an include that failed to load
                    dropped.add(name)
                    continue
                values[name] = self.blackboard[key]
                refs[name] = key
            else:
                values[name] = _unescape(value)
        try:
            validated = model.model_validate(values)
        except ValidationError as exc:
            for error in exc.errors():
                self._param_error(error, params, params_path, node_path, owner, refs, dropped)
            return None
        except Exception as exc:  # a user's validator raising TypeError etc.: still a finding
            self.file.error(
                params_path, f"parameters of {owner} could not be validated: "
                f"{type(exc).__name__}: {exc}"
            )
            return None
        return None if dropped else (validated, refs)

    def _check_ref(self, key: str) -> str | None:
        if not _REF.match(key):
            return (
                f"'${key}' is not a blackboard reference (a '$' and one word); "
                f"write '$${key}' for a literal '${key}'"
            )
        if key in self.blackboard or not self.blackboard_complete:
            return None
        known = sorted(self.blackboard)
        if not known:
            return f"unknown blackboard key '{key}'; this file declares no 'blackboard:' defaults"
        return _unknown(
            f"unknown blackboard key '{key}'", key, known, f"Blackboard keys: {', '.join(known)}"
        )

    def _param_error(
        self,
        error: ErrorDetails,
        params: dict[str, Any],
        params_path: YamlPath,
        node_path: YamlPath,
        owner: str,
        refs: dict[str, str],
        dropped: set[str],
    ) -> None:
        loc = tuple(error["loc"])
        first = loc[0] if loc else None
        if error["type"] == "missing" and len(loc) == 1:
            if first in dropped:
                return  # its real mistake is already reported
            where = params_path if "params" in _get(self.data, node_path) else node_path
            self.file.error(where, f"{owner} needs parameter '{first}'", at="key")
            return
        path: YamlPath = (*params_path, *loc)
        if not loc:
            self.file.error(params_path, f"{owner}: {_clean(error['msg'])}", at="key")
            return
        message = _explain(error, path, f"parameter '{first}' of {owner}")
        if isinstance(first, str) and first in refs:
            key = refs[first]
            message = (
                f"parameter '{first}' of {owner} takes blackboard default '{key}' = "
                f"{_show(self.blackboard[key])} ({self.origins[key]}), which does not fit: "
                f"{_clean(error['msg'])}"
            )
            path = (*params_path, first)
        self.file.error(path, message)


def _raw_nodes(data: dict[str, Any]) -> Iterator[tuple[YamlPath, str, Any]]:
    """Every plausible node and condition reference of the raw YAML, depth first."""

    def visit(path: YamlPath, raw: Any) -> Iterator[tuple[YamlPath, str, Any]]:
        kind = node_kind(raw)
        if kind is None:
            return
        yield path, "node", raw
        if kind in LEAF_KINDS:
            return
        body = raw[kind]
        if not isinstance(body, dict):
            return
        here: YamlPath = (*path, kind)
        if kind == "guard" and isinstance(body.get("conditions"), list):
            for i, ref in enumerate(body["conditions"]):
                yield (*here, "conditions", i), "condition_ref", ref
        if kind == "repeat" and body.get("until") is not None:
            yield (*here, "until"), "condition_ref", body["until"]
        if isinstance(body.get("children"), list):
            for i, child in enumerate(body["children"]):
                yield from visit((*here, "children", i), child)
        for field_name in ("child", "recovery"):
            if field_name in body:
                yield from visit((*here, field_name), body[field_name])

    yield from visit(("root",), data.get("root"))


def _bind(spec: TreeFile, bound: _Bound) -> None:
    def visit(path: YamlPath, node: BaseModel) -> None:
        if isinstance(node, SkillNode | ConditionNode):
            node.bind(*bound[path])
        for suffix, ref in condition_refs_of(node):
            ref_path = (*path, *suffix)
            ref.bind(*bound[ref_path])
        for suffix, child in children_of(node):
            visit((*path, *suffix), child)

    visit(("root",), spec.root)


def _param_names(model: type[BaseModel]) -> list[str]:
    names: list[str] = []
    for name, info in model.model_fields.items():
        alias = info.validation_alias if isinstance(info.validation_alias, str) else info.alias
        names.append(alias or name)
        if alias and alias != name and model.model_config.get("populate_by_name"):
            names.append(name)
    return names


def _unescape(value: Any) -> Any:
    return value[1:] if isinstance(value, str) and value.startswith("$$") else value


# ------------------------------------------------------------ pydantic errors -> positions


def _is_node_position(path: YamlPath) -> bool:
    if path == ("root",):
        return True
    if len(path) >= 3 and path[-1] in ("child", "recovery") and path[-2] in NODE_KINDS:
        return True
    return (
        len(path) >= 4
        and isinstance(path[-1], int)
        and path[-2] == "children"
        and path[-3] in NODE_KINDS
    )


def _is_condition_ref_position(path: YamlPath) -> bool:
    if len(path) >= 2 and path[-1] == "until" and path[-2] == "repeat":
        return True
    return (
        len(path) >= 3
        and isinstance(path[-1], int)
        and path[-2] == "conditions"
        and path[-3] == "guard"
    )


def _get(data: Any, path: YamlPath) -> Any:
    for part in path:
        in_mapping = isinstance(data, dict) and part in data
        in_list = isinstance(data, list) and isinstance(part, int) and 0 <= part < len(data)
        if not (in_mapping or in_list):
            return None
        data = data[part]
    return data


def _yaml_path(loc: tuple[int | str, ...], data: Any) -> tuple[YamlPath, bool]:
    """A pydantic ``loc`` as a YAML path, and whether it points at a mapping key itself.

    A discriminated union puts its tag into ``loc`` right after the node
    (``root.sequence.sequence.children``); it is not in the YAML, so it is dropped.
    """
    path: list[str | int] = []
    current = data
    at_key = False
    stripped: YamlPath | None = None
    for part in loc:
        if part == "[key]":  # pydantic's marker for an error in a dict key, not its value
            at_key = True
            continue
        here = tuple(path)
        # Only once per node: for a composite the tag is followed by the same word again,
        # which is the real YAML key (``sequence: {...}``).
        if (
            stripped != here
            and _is_node_position(here)
            and isinstance(current, dict)
            and part == node_kind(current)
        ):
            stripped = here
            continue
        path.append(part)
        current = _get(current, (part,))
    return tuple(path), at_key


def _model_at(path: YamlPath, data: Any) -> tuple[type[BaseModel] | None, str]:
    """The spec model that validates the mapping at ``path``, and how to name it to a person."""
    if path == ():
        return TreeFile, "the tree file"
    if _is_node_position(path):
        kind = node_kind(_get(data, path))
        if kind is None:
            return None, "node"
        return NODE_KINDS[kind], f"{kind} node" if kind in LEAF_KINDS else "node"
    last = path[-1]
    if isinstance(last, str) and last in NODE_KINDS and _is_node_position(path[:-1]):
        body = NODE_KINDS[last].model_fields[last].annotation
        if isinstance(body, type) and issubclass(body, BaseModel):
            return body, f"'{last}'"
    if _is_condition_ref_position(path):
        return ConditionRef, "condition"
    return None, f"'{format_key(path)}'"


def _report_structural(file: _File, data: dict[str, Any], error: ErrorDetails) -> None:
    path, at_key = _yaml_path(tuple(error["loc"]), data)
    kind = error["type"]
    value = _get(data, path)

    if at_key:
        file.error(path, _key_message(path, error), at="key")
    elif kind in ("union_tag_not_found", "union_tag_invalid"):
        _report_bad_node(file, path, value)
    elif kind == "missing":
        owner = path[:-1]
        _, label = _model_at(owner, data)
        field_name = path[-1]
        extra = " (the tree's top node)" if path == ("root",) else ""
        file.error(owner, f"{label} needs '{field_name}'{extra}", at="key")
    elif kind == "extra_forbidden":
        file.error(path, _unknown_field_message(path, data), at="key")
    elif kind == "model_type" and _is_condition_ref_position(path):
        file.error(
            path,
            "expected a condition: a name, or {condition: <name>, params: {...}}, not "
            + _kind_of(value),
        )
    elif kind in ("model_type", "model_attributes_type", "dict_type"):
        _, label = _model_at(path, data)
        file.error(path, f"{label} should be a mapping, not {_kind_of(value)}")
    elif kind in ("value_error", "assertion_error") and _model_at(path, data)[0] is not None:
        # The spec's own validators already name what they check ("repeat needs ...").
        file.error(path, _clean(error["msg"]), at="key")
    elif kind == "too_short":
        _, label = _model_at(path[:-1], data)
        what = {"children": "at least one child", "conditions": "at least one condition"}.get(
            str(path[-1]), f"a non-empty '{path[-1]}'"
        )
        file.error(path, f"{label} needs {what}")
    else:
        file.error(path, _explain(error, path, f"'{_field_label(path)}'"))


def _report_bad_node(file: _File, path: YamlPath, value: Any) -> None:
    kinds = ", ".join(NODE_KINDS)
    if not isinstance(value, dict):
        shorthand = f" (write '{{skill: {value}}}' for a skill)" if isinstance(value, str) else ""
        noun = "empty" if value is None else _kind_of(value)
        file.error(
            path,
            f"expected a node (a mapping such as 'skill: <name>' or 'sequence: {{...}}'), "
            f"not {noun}{shorthand}",
        )
        return
    present = [k for k in value if k in NODE_KINDS]
    if len(present) > 1:
        listed = " and ".join(f"'{k}'" for k in present)
        file.error(
            (*path, present[1]),
            f"a node has exactly one kind, this one has {listed}; "
            "wrap them in a 'sequence' or split them into separate nodes",
            at="key",
        )
        return
    if not value:
        file.error(path, f"empty node; a node starts with its kind, one of: {kinds}")
        return
    for key in value:
        suggestions = nearest(str(key), list(NODE_KINDS))
        if suggestions:
            file.error(
                (*path, key),
                _unknown(f"unknown node kind '{key}'", str(key), list(NODE_KINDS),
                         f"Node kinds: {kinds}"),
                at="key",
            )
            return
    first = next(iter(value))
    found = ", ".join(f"'{k}'" for k in value)
    file.error(
        (*path, first),
        f"unknown node kind '{first}'; a node starts with one of: {kinds} (found {found})",
        at="key",
    )


def _unknown_field_message(path: YamlPath, data: Any) -> str:
    owner, key = path[:-1], str(path[-1])
    model, label = _model_at(owner, data)
    if model is None:
        return f"unknown field '{key}'"
    kind = node_kind(_get(data, owner)) if _is_node_position(owner) else None
    if kind is not None and kind not in LEAF_KINDS:
        # `name:` beside `sequence:` rather than under it: the classic indentation slip.
        body = NODE_KINDS[kind].model_fields[kind].annotation
        if isinstance(body, type) and issubclass(body, BaseModel) and key in body.model_fields:
            return f"'{key}' belongs inside '{kind}:' (indent it one level further)"
        return (
            f"unknown key '{key}' beside '{kind}:'; a node has its kind as its only key, "
            f"and its fields indented under it"
        )
    fields = [name for name in model.model_fields if not name.startswith("_")]
    listing = f"Fields: {', '.join(fields)}"
    return _unknown(f"unknown field '{key}' in {label}", key, fields, listing)


def _key_message(path: YamlPath, error: ErrorDetails) -> str:
    if path[:1] == ("blackboard",):
        return (
            f"blackboard key '{path[-1]}' must be one word (letters, digits, '_', not starting "
            f"with a digit), so that parameters can refer to it as '${path[-1]}'"
        )
    return f"key '{path[-1]}': {_clean(error['msg'])}"


def _explain(error: ErrorDetails, path: YamlPath, label: str) -> str:
    """A pydantic error in the words of a tree author."""
    kind = error["type"]
    value = error.get("input")
    if kind == "literal_error":
        choices = _literal_choices(error)
        owner = path[-2] if len(path) >= 2 and isinstance(path[-2], str) else ""
        if owner in NODE_KINDS:
            head = f"unknown {owner} {_field_label(path)} {_show(value)}"
        else:
            head = f"unknown value {_show(value)} for {label}"
        return _unknown(head, str(value), choices, f"Use one of: {', '.join(choices)}")
    if kind == "string_too_short" and (error.get("ctx") or {}).get("min_length") == 1:
        return f"{label} must not be empty"
    message = _clean(error["msg"])
    if kind in ("value_error", "assertion_error"):
        return f"{label}: {message}"  # our validators already say what they got
    if message.startswith("Input should be "):
        message = f"{label} must be {message[len('Input should be '):]}"
    else:
        message = f"{label}: {message[:1].lower()}{message[1:]}"
    if not isinstance(value, dict | list):
        message += f" (got {_show(value)})"
    return message


def _literal_choices(error: ErrorDetails) -> list[str]:
    expected = (error.get("ctx") or {}).get("expected", "")
    return re.findall(r"'([^']*)'", str(expected))


def _field_label(path: YamlPath) -> str:
    for part in reversed(path):
        if isinstance(part, str):
            return part
    return format_key(path)


def _clean(message: str) -> str:
    for prefix in ("Value error, ", "Assertion failed, "):
        if message.startswith(prefix):
            return message[len(prefix):]
    return message


def _unknown(head: str, name: str, known: list[str], listing: str) -> str:
    """``unknown x 'y'; did you mean 'z'? Known xs: …`` (the hint only when there is one)."""
    hint = _did_you_mean(name, known)
    return f"{head}; {hint} {listing}" if hint else f"{head}. {listing}"


def _did_you_mean(name: str, known: list[str]) -> str:
    suggestions = nearest(name, known)
    if not suggestions:
        return ""
    return f"did you mean {' or '.join(repr(s) for s in suggestions)}?"


def _show(value: Any) -> str:
    """A value as it would be written in YAML, short."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _kind_of(value: Any) -> str:
    if value is None:
        return "an empty value"
    if isinstance(value, dict):
        return "a mapping"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, bool):
        return f"the boolean {_show(value)}"
    if isinstance(value, str):
        return f"the string {_show(value)}"
    if isinstance(value, int | float):
        return f"the number {value}"
    return f"a {type(value).__name__}"

