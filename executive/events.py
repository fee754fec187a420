"""The one interface every component logs through: an event sink.

:class:`executive.recorder.Recorder` is the real sink (structlog, JSON lines). Components take
any :class:`EventSink`, so that they can be unit-tested with :class:`MemorySink`.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class EventSink(Protocol):
    def event(self, event: str, **fields: Any) -> object:
        """Record one event with key/value fields (the return value is the sink's own)."""
        ...


class NullSink:
    """Discards events (for components used without an audit log)."""

    def event(self, event: str, **fields: Any) -> None:
        return None


class MemorySink:
    """Keeps events in memory, in order; thread-safe. With a clock, stamps each with ``t``."""

    def __init__(self, clock: Callable[[], float] | None = None) -> None:
        self.events: list[dict[str, Any]] = []
        self._clock = clock
        self._context: dict[str, Any] = {}
        self._lock = threading.Lock()

    def set_context(self, **fields: Any) -> None:
        """Fields added to every later record (the runner sets ``tick``)."""
        with self._lock:
            self._context.update(fields)

    def event(self, event: str, **fields: Any) -> None:
        with self._lock:
            record = {"event": event, **self._context, **fields}
            if self._clock is not None:
                record.setdefault("t", self._clock())
            self.events.append(record)

    def named(self, event: str) -> list[dict[str, Any]]:
        with self._lock:
            return [e for e in self.events if e["event"] == event]
