"""A per-run blackboard with declared keys and an activity stream.

py_trees' blackboard is global and unlocked; ours is one object per run, owned by the runtime.
Every key is declared (with its default) before the run, every client declares what it reads
and writes (STYLE §3), and every write is kept in an activity stream for the audit log. Reading
an undeclared key, or writing a key a client did not declare, raises at once: a typo in a skill
must not become a silently empty value at the operating table.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from executive.registry import nearest

#: Written by the runner before every tick: the Scene all nodes of that tick see.
SCENE_KEY = "scene"


class BlackboardError(KeyError):
    """Undeclared key or undeclared access."""

    def __str__(self) -> str:  # KeyError quotes its argument; show the sentence instead
        return str(self.args[0])


@dataclass(frozen=True)
class Activity:
    """One write to the blackboard."""

    key: str
    client: str
    value: Any
    stamp: float


class Blackboard:
    """Declared keys with values; thread-safe."""

    def __init__(
        self,
        defaults: Mapping[str, Any] | None = None,
        clock: Callable[[], float] | None = None,
        on_write: Callable[[Activity], object] | None = None,
    ) -> None:
        self._values: dict[str, Any] = {SCENE_KEY: None}
        self._values.update(defaults or {})
        self._clock = clock or (lambda: 0.0)
        self._on_write = on_write
        self._activity: list[Activity] = []
        self._lock = threading.Lock()

    def declare(self, key: str, default: Any = None) -> None:
        with self._lock:
            self._values.setdefault(key, default)

    @property
    def keys(self) -> list[str]:
        with self._lock:
            return sorted(self._values)

    def read(self, key: str) -> Any:
        with self._lock:
            if key not in self._values:
                raise self._unknown(key)
            return self._values[key]

    def write(self, key: str, value: Any, client: str) -> None:
        with self._lock:
            if key not in self._values:
                raise self._unknown(key)
            self._values[key] = value
            activity = Activity(key, client, value, self._clock())
            # The scene is rewritten every tick; keeping each copy would hold every frame alive.
            if key != SCENE_KEY:
                self._activity.append(activity)
        if self._on_write is not None and key != SCENE_KEY:
            self._on_write(activity)

    @property
    def activity(self) -> list[Activity]:
        with self._lock:
            return list(self._activity)

    def client(self, name: str, reads: Iterable[str] = (), writes: Iterable[str] = ()) -> Client:
        return Client(self, name, frozenset(reads) | frozenset(writes) | {SCENE_KEY},
                      frozenset(writes))

    def _unknown(self, key: str) -> BlackboardError:
        hint = nearest(key, list(self._values))
        suffix = f"; did you mean {', '.join(repr(h) for h in hint)}?" if hint else ""
        return BlackboardError(f"blackboard key '{key}' is not declared{suffix}")


class Client:
    """A view of the blackboard limited to what its owner declared."""

    def __init__(
        self, board: Blackboard, name: str, reads: frozenset[str], writes: frozenset[str]
    ) -> None:
        self._board = board
        self.name = name
        self.reads = reads
        self.writes = writes

    def read(self, key: str) -> Any:
        if key not in self.reads:
            raise BlackboardError(f"'{self.name}' did not declare read access to '{key}'")
        return self._board.read(key)

    def write(self, key: str, value: Any) -> None:
        if key not in self.writes:
            raise BlackboardError(f"'{self.name}' did not declare write access to '{key}'")
        self._board.write(key, value, self.name)
