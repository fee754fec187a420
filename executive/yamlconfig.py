"""Config files as pydantic models, with the tree loader's positioned errors.

``config/*.yaml`` files get the same treatment as tree files: every mistake is reported as
``file:line:col: error: message [key]``, unknown keys with the nearest valid names, all errors
of a file in one pass, and nothing is used from a file that has any.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from executive.registry import nearest
from executive.tree.diagnostics import Diagnostic, TreeLoadError
from executive.tree.yamlpos import YamlSyntaxError, decode_source, format_key, parse_yaml

M = TypeVar("M", bound=BaseModel)


class ConfigError(TreeLoadError):
    """A config file with errors; ``diagnostics`` lists them all."""


def _field_names(model: type[BaseModel], seen: set[type[BaseModel]] | None = None) -> set[str]:
    """Every field name in ``model`` and the models nested in it (for suggestions)."""
    seen = seen or set()
    if model in seen:
        return set()
    seen.add(model)
    names = set(model.model_fields)
    for info in model.model_fields.values():
        for candidate in _nested_models(info.annotation):
            names |= _field_names(candidate, seen)
    return names


def _nested_models(annotation: Any) -> list[type[BaseModel]]:
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    out: list[type[BaseModel]] = []
    for arg in getattr(annotation, "__args__", ()) or ():
        out.extend(_nested_models(arg))
    return out


def load_model(path: Path, model: type[M]) -> M:
    """Read ``path`` (YAML) and validate it as ``model``.

    Raises:
        ConfigError: with every problem found, each positioned.
    """
    name = str(path)
    try:
        text = decode_source(path.read_bytes())
        parsed = parse_yaml(text)
    except OSError as exc:
        raise ConfigError([Diagnostic(name, 1, 1, "", f"cannot read config: {exc.strerror}",
                                      "error")]) from None
    except YamlSyntaxError as exc:
        raise ConfigError([Diagnostic(name, exc.mark.line, exc.mark.column, "", exc.message,
                                      "error")]) from None
    diagnostics = [
        Diagnostic(name, p.mark.line, p.mark.column, format_key(p.path), p.message, "error")
        for p in parsed.problems
    ]
    data = parsed.data if parsed.data is not None else {}
    if not isinstance(data, dict):
        diagnostics.append(Diagnostic(name, 1, 1, "", "a config file must be a mapping", "error"))
        raise ConfigError(diagnostics)
    try:
        result = model.model_validate(data)
    except ValidationError as exc:
        known = sorted(_field_names(model))
        for error in exc.errors():
            loc = tuple(p for p in error["loc"] if isinstance(p, str | int))
            at_key = error["type"] == "extra_forbidden"
            mark = parsed.positions.key(loc) if at_key else parsed.positions.value(loc)
            message = error["msg"]
            if at_key and loc:
                hint = nearest(str(loc[-1]), known)
                message = f"unknown key '{loc[-1]}'" + (
                    f"; did you mean {' or '.join(repr(h) for h in hint)}?" if hint else ""
                )
            diagnostics.append(
                Diagnostic(name, mark.line, mark.column, format_key(loc), message, "error")
            )
        raise ConfigError(diagnostics) from None
    if diagnostics:
        raise ConfigError(diagnostics)
    return result
