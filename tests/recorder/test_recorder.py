"""Recorder: the audit log (DESIGN §8.14). JSON lines, flushed per event, thread-safe."""

from __future__ import annotations

import enum
import io
import json
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from pydantic import BaseModel

from executive.geometry import Pose
from executive.recorder import (
    EVENTS_FILE,
    Recorder,
    RecorderClosedError,
    config_hash,
    read_events,
    to_jsonable,
)
from executive.testing import ManualClock


class Colour(str, enum.Enum):
    RED = "red"


def strict_loads(line: str) -> Any:
    """json.loads that refuses NaN/Infinity literals, as jq or a browser would."""

    def refuse(token: str) -> Any:
        raise ValueError(f"non-standard JSON literal {token}")

    return json.loads(line, parse_constant=refuse)


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock(10.0)


@pytest.fixture
def recorder(tmp_path: Path, clock: ManualClock) -> Iterator[Recorder]:
    rec = Recorder(tmp_path / "run", clock)
    yield rec
    rec.close()


def lines_of(recorder: Recorder) -> list[str]:
    assert recorder.path is not None
    return recorder.path.read_text().splitlines()


def test_each_event_is_one_strict_json_line_with_t_wall_and_seq(
    recorder: Recorder, clock: ManualClock
) -> None:
    recorder.event("run.start", tree="dissect.yaml")
    clock.advance(0.5)
    recorder.event("energy.on", requester="follow_boundary")
    first, second = (strict_loads(line) for line in lines_of(recorder))
    assert first["event"] == "run.start"
    assert first["tree"] == "dissect.yaml"
    assert (first["t"], second["t"]) == (10.0, 10.5)
    assert (first["seq"], second["seq"]) == (0, 1)
    assert first["wall"].endswith("+00:00")  # ISO 8601, UTC


def test_events_are_on_disk_before_close(recorder: Recorder) -> None:
    recorder.event("motion.command", device="PSM1")
    assert recorder.path is not None
    log = read_events(recorder.path)  # read while the recorder is still open
    assert [e["event"] for e in log.events] == ["motion.command"]
    assert not recorder.closed


def test_numpy_enums_paths_poses_and_non_finite_values_serialise(recorder: Recorder) -> None:
    record = recorder.event(
        "guard.trip",
        point=np.array([0.001, 0.002, np.nan]),
        count=np.int64(3),
        distance=np.float32(0.25),
        flag=np.bool_(True),
        colour=Colour.RED,
        where=Path("/tmp/x"),
        pose=Pose.from_translation([0.0, 0.0, 0.1]),
        limits={"inf": float("inf")},
        names=("a", "b"),
    )
    (line,) = lines_of(recorder)
    written = strict_loads(line)
    assert written == record
    assert written["point"] == [0.001, 0.002, "NaN"]
    assert written["count"] == 3
    assert written["flag"] is True
    assert written["distance"] == 0.25
    assert written["colour"] == "red"
    assert written["where"] == "/tmp/x"
    assert written["pose"] == {"position": [0.0, 0.0, 0.1], "quaternion_xyzw": [0.0, 0.0, 0.0, 1.0]}
    assert written["limits"] == {"inf": "Infinity"}
    assert written["names"] == ["a", "b"]


def test_reserved_keys_are_refused(recorder: Recorder) -> None:
    with pytest.raises(ValueError, match="reserved"):
        recorder.event("x", seq=3)


def test_logging_after_close_raises(recorder: Recorder) -> None:
    recorder.close()
    recorder.close()  # idempotent
    with pytest.raises(RecorderClosedError):
        recorder.event("late")


def test_one_run_per_file(tmp_path: Path, clock: ManualClock) -> None:
    with Recorder(tmp_path, clock):
        pass
    with pytest.raises(FileExistsError):
        Recorder(tmp_path, clock)


def test_truncated_last_line_is_reported_not_dropped(tmp_path: Path, clock: ManualClock) -> None:
    with Recorder(tmp_path, clock) as rec:
        rec.event("a")
        rec.event("b")
    path = tmp_path / EVENTS_FILE
    with path.open("a") as f:
        f.write('{"event":"energy.off","t":1')  # killed mid-write
    log = read_events(path)
    assert [e["event"] for e in log.events] == ["a", "b"]
    assert log.truncated
    assert log.truncated_tail.startswith('{"event":"energy.off"')


def test_complete_file_is_not_truncated_and_a_lost_final_newline_is_tolerated(
    tmp_path: Path,
) -> None:
    path = tmp_path / EVENTS_FILE
    path.write_text('{"event":"a"}\n{"event":"b"}')
    log = read_events(tmp_path)
    assert [e["event"] for e in log.events] == ["a", "b"]
    assert not log.truncated


def test_a_bad_line_before_the_end_is_corruption_and_raises(tmp_path: Path) -> None:
    path = tmp_path / EVENTS_FILE
    path.write_text('{"event":"a"}\n{"event":\n{"event":"c"}\n')
    with pytest.raises(ValueError, match=":2:"):
        read_events(path)


def test_concurrent_writers_produce_whole_lines_in_seq_order(
    recorder: Recorder,
) -> None:
    n_threads, per_thread = 4, 250
    barrier = threading.Barrier(n_threads)

    def write(worker: int) -> None:
        barrier.wait()
        for i in range(per_thread):
            recorder.event("load", worker=worker, i=i, payload="x" * 200)

    threads = [threading.Thread(target=write, args=(w,)) for w in range(n_threads)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    records = [strict_loads(line) for line in lines_of(recorder)]
    assert [r["seq"] for r in records] == list(range(n_threads * per_thread))
    for worker in range(n_threads):
        assert [r["i"] for r in records if r["worker"] == worker] == list(range(per_thread))


def test_console_stream_gets_a_readable_line(clock: ManualClock) -> None:
    console = io.StringIO()
    rec = Recorder(None, clock, console)
    rec.event("energy.on", requester="follow_boundary", mode=Colour.RED)
    line = console.getvalue()
    assert "energy.on" in line
    assert "requester=follow_boundary" in line
    assert "mode=red" in line
    assert rec.path is None


def test_in_memory_copy_is_opt_in(clock: ManualClock) -> None:
    with pytest.raises(RuntimeError, match="keep_in_memory"):
        _ = Recorder(None, clock).events
    rec = Recorder(None, clock, keep_in_memory=True)
    rec.event("a", x=1)
    assert rec.events == [{"event": "a", "t": 10.0, "wall": rec.events[0]["wall"], "seq": 0,
                           "x": 1}]


def test_structlog_global_configuration_is_left_alone(tmp_path: Path, clock: ManualClock) -> None:
    before = structlog.get_config()
    with Recorder(tmp_path, clock, io.StringIO()) as rec:
        rec.event("a")
    assert structlog.get_config() == before


class _Cfg(BaseModel):
    rate: float = 10.0
    arms: dict[str, str] = {"psm1": "pch", "psm2": "fbf"}


def test_config_hash_is_canonical() -> None:
    assert config_hash({"a": 1, "b": [1, 2]}) == config_hash({"b": [1, 2], "a": 1})
    assert config_hash({"a": 1}) != config_hash({"a": 2})
    assert config_hash(_Cfg()) == config_hash({"arms": {"psm2": "fbf", "psm1": "pch"},
                                               "rate": 10.0})
    assert len(config_hash(_Cfg())) == 64


def test_unknown_objects_are_written_as_their_repr() -> None:
    class Odd:
        def __repr__(self) -> str:
            return "<Odd>"

    assert to_jsonable({"x": Odd()}) == {"x": "<Odd>"}
