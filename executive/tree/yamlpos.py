"""YAML with positions: plain Python values plus where each one was written.

PyYAML's ``safe_load`` forgets positions and silently keeps the last of two equal keys. A tree
file needs both: every error must say ``line:col``, and a duplicated key is an author's mistake
(the first ``name:`` of a node quietly vanishing is exactly the silent default DESIGN §5 forbids).
So we compose the node graph with the ``SafeLoader`` (same resolver, same scalar constructors,
hence the same values as ``safe_load``), and walk it ourselves, recording a :class:`Mark` for
every key and value under its YAML path.

A path is a tuple of mapping keys and sequence indices, e.g.
``("root", "sequence", "children", 2, "params", "speed")``; :func:`format_key` spells it
``root.sequence.children[2].params.speed``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import yaml
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

YamlPath = tuple[str | int, ...]

_MERGE_TAG = "tag:yaml.org,2002:merge"

#: Aliases let a small file expand into a huge document ("billion laughs"); no tree needs this.
MAX_NODES = 200_000


@dataclass(frozen=True, order=True)
class Mark:
    """A position in a source file, 1-based as editors and compilers show it."""

    line: int
    column: int


@dataclass(frozen=True)
class YamlProblem:
    """A mistake found while reading YAML that does not stop the walk (e.g. a duplicate key)."""

    message: str
    mark: Mark
    path: YamlPath


class YamlSyntaxError(Exception):
    """The file is not readable YAML (or not text); nothing else can be checked."""

    def __init__(self, message: str, mark: Mark) -> None:
        super().__init__(message)
        self.message = message
        self.mark = mark


@dataclass
class PositionMap:
    """Where each value (and each mapping key) of a document was written."""

    values: dict[YamlPath, Mark] = field(default_factory=dict)
    keys: dict[YamlPath, Mark] = field(default_factory=dict)

    def value(self, path: YamlPath) -> Mark:
        """The start of the value at ``path``, or of its nearest recorded ancestor.

        Falling back to an ancestor keeps every diagnostic positioned even for paths that a
        validator invents (a field that is missing has no position of its own).
        """
        for i in range(len(path), -1, -1):
            mark = self.values.get(path[:i])
            if mark is not None:
                return mark
        return Mark(1, 1)

    def key(self, path: YamlPath) -> Mark:
        """The start of the key that introduces ``path``; its value's start for list items."""
        mark = self.keys.get(path)
        return mark if mark is not None else self.value(path)


@dataclass
class ParsedYaml:
    data: Any
    positions: PositionMap
    problems: list[YamlProblem]


def format_key(path: Iterable[str | int]) -> str:
    """``("root", "sequence", "children", 2)`` -> ``"root.sequence.children[2]"``."""
    text = ""
    for part in path:
        if isinstance(part, int):
            text += f"[{part}]"
        else:
            text += f".{part}" if text else str(part)
    return text


def decode_source(raw: bytes) -> str:
    """Bytes of a tree file as text, or :class:`YamlSyntaxError` for anything not UTF-8 text."""
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line, column = _line_col(raw, exc.start)
        raise YamlSyntaxError(
            f"not a UTF-8 text file: byte 0x{raw[exc.start]:02x} cannot be decoded "
            "(is this a binary file?)",
            Mark(line, column),
        ) from None
    return text


def parse_yaml(text: str) -> ParsedYaml:
    """Compose one YAML document and convert it, keeping positions.

    Raises:
        YamlSyntaxError: for a syntax error (with the mark PyYAML reports), a character YAML
            refuses, several documents in one file, or a recursive alias.
    """
    try:
        # The reader checks every character as it is constructed, so construction is inside.
        loader = yaml.SafeLoader(text)
        root = loader.get_single_node()
    except yaml.MarkedYAMLError as exc:
        raise _syntax_error(exc, text) from None
    except yaml.reader.ReaderError as exc:
        line, column = _line_col(text, exc.position)
        raise YamlSyntaxError(
            f"character #x{exc.character:04x} is not allowed in a YAML file "
            "(is this a binary file?)"
            if isinstance(exc.character, int)
            else f"unreadable character: {exc.reason}",
            Mark(line, column),
        ) from None
    try:
        walker = _Walker(loader)
        data = None if root is None else walker.convert(root, ())
        return ParsedYaml(data, walker.positions, walker.problems)
    finally:
        loader.dispose()


def _mark(yaml_mark: yaml.Mark) -> Mark:
    return Mark(yaml_mark.line + 1, yaml_mark.column + 1)


def _line_col(text: str | bytes, index: int) -> tuple[int, int]:
    newline: Any = "\n" if isinstance(text, str) else b"\n"
    before = text[:index]
    line = before.count(newline) + 1
    column = index - (before.rfind(newline) + 1) + 1
    return line, column


def _syntax_error(exc: yaml.MarkedYAMLError, text: str) -> YamlSyntaxError:
    yaml_mark = exc.problem_mark or exc.context_mark
    mark = _mark(yaml_mark) if yaml_mark is not None else Mark(1, 1)
    problem = exc.problem or "invalid YAML"
    if problem == "but found another document":
        return YamlSyntaxError(
            "a tree file holds one YAML document, but a second one starts here", mark
        )
    message = f"YAML syntax error: {problem}"
    if exc.context and exc.context_mark is not None:
        where = _mark(exc.context_mark)
        message += f" ({exc.context} at line {where.line}, column {where.column})"
    at = _char_at(text, mark)
    if at == "\t" or "'\\t'" in problem:
        message += "; tabs cannot indent YAML, use spaces"
    elif any(hint in problem for hint in _INDENTATION_SYMPTOMS):
        message += "; check the indentation"
    return YamlSyntaxError(message, mark)


# What PyYAML says when a line is indented one step too far or too little.
_INDENTATION_SYMPTOMS = (
    "expected <block end>",
    "mapping values are not allowed here",
    "could not find expected ':'",
    "did not find expected key",
    "did not find expected '-' indicator",
)


def _char_at(text: str, mark: Mark) -> str:
    lines = text.splitlines()
    if 0 < mark.line <= len(lines) and 0 < mark.column <= len(lines[mark.line - 1]):
        return lines[mark.line - 1][mark.column - 1]
    return ""


class _Walker:
    def __init__(self, loader: yaml.SafeLoader) -> None:
        self._loader = loader
        self.positions = PositionMap()
        self.problems: list[YamlProblem] = []
        self._count = 0
        self._active: set[int] = set()

    def convert(self, node: Node, path: YamlPath) -> Any:
        self._count += 1
        if self._count > MAX_NODES:
            raise YamlSyntaxError(
                f"document too large: more than {MAX_NODES} values after expanding aliases",
                _mark(node.start_mark),
            )
        self.positions.values[path] = _mark(node.start_mark)
        if isinstance(node, ScalarNode):
            return self._scalar(node)
        if id(node) in self._active:
            raise YamlSyntaxError("recursive YAML alias", _mark(node.start_mark))
        self._active.add(id(node))
        try:
            if isinstance(node, SequenceNode):
                return [self.convert(item, (*path, i)) for i, item in enumerate(node.value)]
            if isinstance(node, MappingNode):
                return self._mapping(node, path)
        finally:
            self._active.discard(id(node))
        raise YamlSyntaxError(f"unsupported YAML node {node.tag}", _mark(node.start_mark))

    def _scalar(self, node: ScalarNode) -> Any:
        try:
            return self._loader.construct_object(node)
        except yaml.MarkedYAMLError as exc:  # e.g. an invalid !!timestamp or a custom tag
            mark = exc.problem_mark or node.start_mark
            raise YamlSyntaxError(f"YAML error: {exc.problem}", _mark(mark)) from None

    def _mapping(self, node: MappingNode, path: YamlPath) -> dict[str, Any]:
        result: dict[str, Any] = {}
        # Merge keys (``<<: *defaults``) first, so that keys written here override them, as
        # YAML specifies; a key merged in is not a duplicate of one written here.
        for key_node, value_node in node.value:
            if key_node.tag == _MERGE_TAG:
                result.update(self._merge_sources(value_node, path))
        first_seen: dict[str, Mark] = {}
        for key_node, value_node in node.value:
            if key_node.tag == _MERGE_TAG:
                continue
            key_mark = _mark(key_node.start_mark)
            key = self._key(key_node, path)
            if key is None:
                continue
            if key in first_seen:
                first = first_seen[key]
                self.problems.append(
                    YamlProblem(
                        f"duplicate key '{key}' (first at line {first.line}, column "
                        f"{first.column}); YAML would silently keep only the last one",
                        key_mark,
                        (*path, key),
                    )
                )
            first_seen[key] = key_mark
            here = (*path, key)
            self.positions.keys[here] = key_mark
            result[key] = self.convert(value_node, here)
        return result

    def _merge_sources(self, value_node: Node, path: YamlPath) -> dict[str, Any]:
        sources = value_node.value if isinstance(value_node, SequenceNode) else [value_node]
        merged: dict[str, Any] = {}
        own_mark = self.positions.values[path]
        # In ``<<: [*a, *b]`` the first source wins, so apply them last to first.
        for source in reversed(sources):
            if not isinstance(source, MappingNode):
                self.problems.append(
                    YamlProblem(
                        "a merge key '<<' needs a mapping or a list of mappings",
                        _mark(source.start_mark),
                        path,
                    )
                )
                continue
            value = self.convert(source, path)
            merged.update(value)
            for key in value:
                self.positions.keys.setdefault((*path, key), self.positions.value((*path, key)))
        # Converting a source recorded its own start under ``path``; the mapping starts here.
        self.positions.values[path] = own_mark
        return merged

    def _key(self, key_node: Node, path: YamlPath) -> str | None:
        key_mark = _mark(key_node.start_mark)
        if not isinstance(key_node, ScalarNode):
            self.problems.append(
                YamlProblem("a mapping key must be a plain name, not a collection", key_mark, path)
            )
            return None
        key = self._scalar(key_node)
        if not isinstance(key, str):
            shown = key_node.value or "(empty)"
            self.problems.append(
                YamlProblem(
                    f"key '{shown}' is read by YAML as {type(key).__name__}, not a name; "
                    "quote it if a name is meant",
                    key_mark,
                    path,
                )
            )
            return None
        return key
