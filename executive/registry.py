"""Registries of skills and conditions.

One explicit registry per kind, as Gymnasium keeps its environments: entries are either classes
registered in code (the :func:`register_skill` decorator, handy in tests and notebooks) or lazy
``"module:Class"`` references from the ``surgex.skills`` / ``surgex.conditions`` entry-point
groups, imported only when first asked for. Loading a tree therefore imports only the skills it
names, and never torch or rclpy.

Rules (STYLE §7): registering a name twice raises; an unknown name raises with the nearest
matches and the list of what exists; tests can register and unregister.
"""

from __future__ import annotations

import difflib
import importlib
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from importlib import metadata
from typing import Any, Generic, TypeVar

T = TypeVar("T")


class RegistryError(Exception):
    """Base of registry errors."""


class DuplicateNameError(RegistryError):
    def __init__(self, kind: str, name: str, existing: str) -> None:
        super().__init__(f"{kind} '{name}' is already registered (by {existing})")
        self.name = name


class UnknownNameError(RegistryError, LookupError):
    """An unknown name, with the nearest known names."""

    def __init__(self, kind: str, name: str, known: list[str]) -> None:
        self.kind = kind
        self.name = name
        self.known = sorted(known)
        self.suggestions = nearest(name, known)
        hint = f"; did you mean {' or '.join(repr(s) for s in self.suggestions)}?" if (
            self.suggestions
        ) else ""
        listing = ", ".join(self.known) if self.known else "(none registered)"
        super().__init__(f"unknown {kind} '{name}'{hint} Known {kind}s: {listing}")


class EntryLoadError(RegistryError):
    def __init__(self, kind: str, name: str, target: str, cause: BaseException) -> None:
        super().__init__(f"{kind} '{name}' could not be loaded from '{target}': {cause}")


def nearest(name: str, known: list[str], n: int = 3) -> list[str]:
    """The closest known names, for "did you mean …" messages."""
    return difflib.get_close_matches(name, known, n=n, cutoff=0.6)


class Registry(Generic[T]):
    """Names to classes, with lazy entry-point loading.

    Args:
        kind: what is registered, for messages ("skill", "condition").
        group: the entry-point group read on first use.
        check: validates a class when it is registered or first loaded.
    """

    def __init__(self, kind: str, group: str, check: Callable[[str, Any], None] | None = None):
        self.kind = kind
        self.group = group
        self._check = check
        self._entries: dict[str, T | str] = {}
        self._origin: dict[str, str] = {}
        self._entry_points_read = False
        self._lock = threading.RLock()

    # ----------------------------------------------------------------------------- writing

    def register(self, name: str, target: T | str, *, origin: str = "code") -> None:
        """Register ``target`` (a class, or a lazy ``"module:attr"`` string) as ``name``."""
        with self._lock:
            self._read_entry_points()
            self._add(name, target, origin)

    def unregister(self, name: str) -> None:
        with self._lock:
            self._read_entry_points()
            if name not in self._entries:
                raise UnknownNameError(self.kind, name, list(self._entries))
            del self._entries[name]
            del self._origin[name]

    @contextmanager
    def temporarily(self, name: str, target: T) -> Iterator[T]:
        """Register for the duration of a ``with`` block (tests)."""
        self.register(name, target, origin="test")
        try:
            yield target
        finally:
            self.unregister(name)

    def decorator(self, name: str) -> Callable[[T], T]:
        def register(target: T) -> T:
            self.register(name, target, origin=getattr(target, "__module__", "code"))
            return target

        return register

    # ----------------------------------------------------------------------------- reading

    def names(self) -> list[str]:
        with self._lock:
            self._read_entry_points()
            return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        with self._lock:
            self._read_entry_points()
            return name in self._entries

    def get(self, name: str) -> T:
        """The class registered as ``name``, importing it on first use."""
        with self._lock:
            self._read_entry_points()
            if name not in self._entries:
                raise UnknownNameError(self.kind, name, list(self._entries))
            entry = self._entries[name]
            if isinstance(entry, str):
                loaded: T = self._import(name, entry)
                if self._check is not None:
                    self._check(name, loaded)
                self._entries[name] = loaded
                return loaded
            return entry

    def items(self) -> list[tuple[str, T]]:
        return [(name, self.get(name)) for name in self.names()]

    # ---------------------------------------------------------------------------- internals

    def _add(self, name: str, target: T | str, origin: str) -> None:
        if name in self._entries:
            raise DuplicateNameError(self.kind, name, self._origin[name])
        if not isinstance(target, str) and self._check is not None:
            self._check(name, target)
        self._entries[name] = target
        self._origin[name] = origin

    def _import(self, name: str, target: str) -> T:
        module_name, _, attr = target.partition(":")
        try:
            obj: Any = importlib.import_module(module_name)
            for part in attr.split(".") if attr else []:
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            raise EntryLoadError(self.kind, name, target, exc) from exc
        loaded: T = obj
        return loaded

    def _read_entry_points(self) -> None:
        if self._entry_points_read:
            return
        self._entry_points_read = True
        for ep in metadata.entry_points(group=self.group):
            self._add(ep.name, ep.value, origin=f"entry point {ep.value}")


def _check_params_model(kind: str) -> Callable[[str, Any], None]:
    from pydantic import BaseModel

    def check(name: str, cls: Any) -> None:
        params = getattr(cls, "Params", None)
        if not (isinstance(params, type) and issubclass(params, BaseModel)):
            raise RegistryError(f"{kind} '{name}' ({cls!r}) has no pydantic 'Params' model")

    return check


skills: Registry[Any] = Registry("skill", "surgex.skills", _check_params_model("skill"))
conditions: Registry[Any] = Registry(
    "condition", "surgex.conditions", _check_params_model("condition")
)


def register_skill(name: str) -> Callable[[T], T]:
    """Class decorator: ``@register_skill("my_skill")``."""
    return skills.decorator(name)


def register_condition(name: str) -> Callable[[T], T]:
    """Class decorator: ``@register_condition("my_condition")``."""
    return conditions.decorator(name)
