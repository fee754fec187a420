"""The audit log (DESIGN §8.14): every command, energy edge, node transition and guard trip.

A :class:`Recorder` writes one JSON object per line to ``<out_dir>/events.jsonl`` and, if asked,
a human-readable line per event to a console stream. Each record carries:

* ``event``: a dotted name (``energy.on``, ``motion.command``, ``node.transition``…);
* ``t``: the run clock (the injected :class:`~executive.clock.Clock`), which is what every
  other timestamp in a run is measured on, so the log lines up with stamps in Scenes and
  device replies;
* ``wall``: UTC wall time, ISO 8601, for matching the log against video or a lab notebook;
* ``seq``: a per-recorder counter that increases by one per record and gives the order in
  which records were written, whatever thread wrote them;
* the caller's fields, made JSON-safe by :func:`to_jsonable` (numpy arrays and scalars,
  enums, paths, poses, dataclasses, pydantic models).

Design decisions:

* **Flushed per event.** A record is written and flushed before :meth:`Recorder.event` returns,
  so a crash (or a kill) loses nothing already logged; at worst the very last line is cut
  short, and :func:`read_events` reports that instead of hiding it. We do not ``fsync`` per
  event: the log must survive a process crash, and an ``fsync`` per servo command would cost
  more than the command itself; power loss on the robot PC is out of scope.
* **structlog, per instance.** Each recorder owns loggers made with
  :func:`structlog.wrap_logger` and its own processor chain; structlog's global configuration is
  never touched, so other users of structlog in the same process are unaffected.
* **Thread-safe and ordered.** One lock covers numbering and writing, so ``seq`` order is file
  order. The operator's abort thread and the tick loop both log.
* **No NaN in the file.** JSON has no NaN or infinity; a non-finite float is written as the
  string ``"NaN"``, ``"Infinity"`` or ``"-Infinity"`` so that strict JSON readers (``jq``,
  browsers) can read every line and a NaN that tripped a guard is still visible.
* **One run, one file.** ``events.jsonl`` is opened exclusively: a second recorder on the same
  directory is an error rather than two runs interleaved in one audit log.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import enum
import hashlib
import json
import math
import threading
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import structlog
from pydantic import BaseModel
from structlog.typing import EventDict

from executive.clock import Clock
from executive.geometry import Pose

EVENTS_FILE = "events.jsonl"

#: Keys the recorder fills in itself; a caller's field with one of these names is an error.
RESERVED_KEYS = frozenset({"event", "t", "wall", "seq"})


class RecorderClosedError(RuntimeError):
    """An event was logged after :meth:`Recorder.close`."""


def to_jsonable(value: Any) -> Any:
    """Convert ``value`` into plain JSON types (dict, list, str, int, float, bool, None).

    Poses become ``{"position": [x, y, z], "quaternion_xyzw": [x, y, z, w]}``; non-finite
    floats become the strings ``"NaN"``, ``"Infinity"``, ``"-Infinity"``. Anything without a
    known conversion is written as its ``repr`` — the audit log must never be the reason a run
    stops, and a repr still says what the value was.
    """
    # Enums first: a str- or int-valued enum is also a str or int, but must be written as
    # its plain value so that a reader compares it with ordinary strings.
    if isinstance(value, enum.Enum):
        return to_jsonable(value.value)
    if value is None or isinstance(value, bool | str | int):
        return value
    if isinstance(value, float):
        return _finite_or_name(float(value))
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return to_jsonable(value.item())
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Pose):
        return {
            "position": to_jsonable(value.position),
            "quaternion_xyzw": to_jsonable(value.quaternion()),
        }
    if isinstance(value, BaseModel):
        return to_jsonable(value.model_dump(mode="json"))
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(to_jsonable(k)): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        items = sorted(value, key=repr) if isinstance(value, set | frozenset) else value
        return [to_jsonable(v) for v in items]
    if isinstance(value, dt.datetime):
        return value.isoformat()
    return repr(value)


def _finite_or_name(x: float) -> float | str:
    if math.isfinite(x):
        return x
    if math.isnan(x):
        return "NaN"
    return "Infinity" if x > 0 else "-Infinity"


def _canonical_json(value: Any) -> str:
    return json.dumps(
        to_jsonable(value), sort_keys=True, separators=(",", ":"), ensure_ascii=False,
        allow_nan=False,
    )


def config_hash(config: BaseModel | Mapping[str, Any]) -> str:
    """SHA-256 (hex) of the canonical JSON of a pydantic model or a mapping.

    Canonical: keys sorted, no whitespace, models dumped in JSON mode, so two equal
    configurations hash equally whatever order their keys were written in. Recorded at run
    start so that a log can be matched to the exact configuration that produced it.
    """
    return hashlib.sha256(_canonical_json(config).encode("utf-8")).hexdigest()


# --------------------------------------------------------------------------------------------
# structlog processors (instance-local chains; structlog's global config is never touched)
# --------------------------------------------------------------------------------------------


def _jsonable_processor(_: Any, __: str, event_dict: EventDict) -> dict[str, Any]:
    return {key: to_jsonable(value) for key, value in event_dict.items()}


def _render_json(_: Any, __: str, event_dict: EventDict) -> str:
    # allow_nan=False: to_jsonable already named every non-finite float, so a NaN reaching
    # here would be a bug in to_jsonable and must not silently produce a non-JSON line.
    return json.dumps(event_dict, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def _render_console(_: Any, __: str, event_dict: EventDict) -> str:
    fields = dict(event_dict)
    t = fields.pop("t", None)
    name = fields.pop("event", "")
    fields.pop("wall", None)
    fields.pop("seq", None)
    when = f"{t:10.3f}" if isinstance(t, float | int) else f"{'?':>10}"
    rest = " ".join(f"{key}={_short(value)}" for key, value in fields.items())
    return f"{when}  {name:<24} {rest}".rstrip()


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "[" + ", ".join(_short(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_short(v)}" for k, v in value.items()) + "}"
    return str(value)


class Recorder:
    """Structured audit log of a run.

    Args:
        out_dir: directory for ``events.jsonl`` (created if missing); ``None`` writes no file
            (console only, or nothing — handy in tests and notebooks).
        clock: the run clock; every record's ``t`` comes from it.
        console: optional text stream for a human-readable line per event (e.g. ``sys.stderr``).
        keep_in_memory: also keep every record in :attr:`events` (tests; off for long runs).

    Raises:
        FileExistsError: ``out_dir`` already holds an ``events.jsonl``.
    """

    def __init__(
        self,
        out_dir: Path | None,
        clock: Clock,
        console: TextIO | None = None,
        *,
        keep_in_memory: bool = False,
        console_filter: Callable[[str], bool] | None = None,
    ) -> None:
        self._clock = clock
        self._console_filter = console_filter
        self._context: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._seq = 0
        self._closed = False
        self._memory: list[dict[str, Any]] | None = [] if keep_in_memory else None
        self.path: Path | None = None
        self._file: TextIO | None = None
        self._json_log: Any = None
        self._console_log: Any = None
        if out_dir is not None:
            out_dir = Path(out_dir)
            out_dir.mkdir(parents=True, exist_ok=True)
            self.path = out_dir / EVENTS_FILE
            # "x": one run per audit file; line-buffered so even a bare write reaches the OS.
            self._file = open(self.path, "x", encoding="utf-8", buffering=1)  # noqa: SIM115
            self._json_log = structlog.wrap_logger(
                structlog.WriteLogger(self._file),
                processors=[_jsonable_processor, _render_json],
                wrapper_class=structlog.BoundLogger,
            )
        if console is not None:
            self._console_log = structlog.wrap_logger(
                structlog.WriteLogger(console),
                processors=[_jsonable_processor, _render_console],
                wrapper_class=structlog.BoundLogger,
            )

    @property
    def closed(self) -> bool:
        return self._closed

    def set_context(self, **fields: Any) -> None:
        """Fields added to every later record (the runner sets ``tick``), until changed."""
        clash = RESERVED_KEYS.intersection(fields)
        if clash:
            raise ValueError(f"fields {sorted(clash)} are reserved by the recorder")
        with self._lock:
            self._context.update(fields)

    @property
    def events(self) -> list[dict[str, Any]]:
        """Copies of the records written so far (only with ``keep_in_memory=True``)."""
        if self._memory is None:
            raise RuntimeError("this Recorder was made without keep_in_memory=True")
        with self._lock:
            return [dict(record) for record in self._memory]

    def event(self, event: str, **fields: Any) -> dict[str, Any]:
        """Record one event and flush it; returns the JSON-safe record as written.

        Raises:
            ValueError: a field uses a reserved key (``event``, ``t``, ``wall``, ``seq``).
            RecorderClosedError: the recorder was closed.
        """
        clash = RESERVED_KEYS.intersection(fields)
        if clash:
            raise ValueError(f"fields {sorted(clash)} are reserved by the recorder")
        with self._lock:
            if self._closed:
                raise RecorderClosedError(f"event {event!r} logged after the recorder was closed")
            record: dict[str, Any] = {
                "event": event,
                "t": self._clock.now(),
                "wall": dt.datetime.now(dt.timezone.utc).isoformat(),
                "seq": self._seq,
                **self._context,
                **fields,
            }
            self._seq += 1
            # The keyword `event` is structlog's positional message; the rest travel as
            # key/values through each instance's own processor chain.
            body = {k: v for k, v in record.items() if k != "event"}
            if self._json_log is not None:
                self._json_log.msg(event, **body)
            if self._console_log is not None and (
                self._console_filter is None or self._console_filter(event)
            ):
                self._console_log.msg(event, **body)
            written: dict[str, Any] = to_jsonable(record)
            if self._memory is not None:
                self._memory.append(written)
            return written

    def close(self) -> None:
        """Close the file. Idempotent; a later :meth:`event` raises :class:`RecorderClosedError`."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            if self._file is not None:
                self._file.close()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclasses.dataclass(frozen=True)
class EventLog:
    """What :func:`read_events` found.

    Attributes:
        events: every complete record, in file order.
        truncated: the last line was cut short (the writer was killed mid-write).
        truncated_tail: the text of that cut line, for the report; empty if not truncated.
    """

    events: list[dict[str, Any]]
    truncated: bool = False
    truncated_tail: str = ""


def read_events(path: Path) -> EventLog:
    """Read an ``events.jsonl`` (or the directory holding one).

    Only the *last* line may be incomplete — that is what a kill mid-write leaves — and it is
    reported through :attr:`EventLog.truncated`. A bad line anywhere else is corruption, not a
    crash artefact, and raises.

    Raises:
        ValueError: a line other than the last is not a JSON object.
    """
    path = Path(path)
    if path.is_dir():
        path = path / EVENTS_FILE
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = text.split("\n")
    # A complete file ends with "\n", leaving one empty string after the split.
    last_complete = text.endswith("\n") or text == ""
    tail = "" if last_complete else lines[-1]
    body = lines[:-1]
    events: list[dict[str, Any]] = []
    for number, line in enumerate(body, start=1):
        if not line.strip():
            continue
        events.append(_parse_line(line, path, number))
    if tail:
        try:
            # A prefix of a JSON object is never itself a complete object, so a tail that
            # parses is a whole record that merely lost its newline.
            events.append(_parse_line(tail, path, len(lines)))
        except ValueError:
            return EventLog(events=events, truncated=True, truncated_tail=tail)
    return EventLog(events=events)


def _parse_line(line: str, path: Path, number: int) -> dict[str, Any]:
    try:
        record = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}:{number}: not a JSON line ({exc.msg})") from exc
    if not isinstance(record, dict):
        raise ValueError(f"{path}:{number}: expected a JSON object, got {type(record).__name__}")
    return record
