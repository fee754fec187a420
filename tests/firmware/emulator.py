"""Test-side handle on ``firmware/test/esu-harness``: the firmware in simavr behind a pty.

The harness prints one event per line (see its header comment); a reader thread collects them
so tests can wait for an event with a deadline instead of sleeping. Times in events are the
simulated microseconds the harness stamps, which is what the firmware's timing claims are
measured against.
"""

from __future__ import annotations

import re
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

ROOT = Path(__file__).resolve().parents[2]
FIRMWARE = ROOT / "firmware"
HARNESS = FIRMWARE / "test" / "esu-harness"
#: The user property under which a test reports its timing figures (``conftest.py``'s
#: ``measured`` fixture) to the end-of-run summary (``tests/conftest.py``): test reports carry
#: user properties from pytest-xdist's workers to the process that writes the summary.
FIRMWARE_TIMING = "esu_firmware_timing"

E = TypeVar("E")

_PIN = re.compile(r"PIN t_us=(\d+) cut=([01]) coag=([01]) pedal=([01])\Z")
_LINE = re.compile(r"(RX|TX) t_us=(\d+) ?(.*)\Z")


@dataclass(frozen=True)
class PinEvent:
    t_us: int
    cut: bool
    coag: bool
    pedal: bool  # pressed

    @property
    def energised(self) -> bool:
        return self.cut or self.coag


@dataclass(frozen=True)
class LineEvent:
    direction: str  # "RX": host to firmware; "TX": firmware to host
    t_us: int
    text: str


class Emulator:
    """One harness process on one firmware ELF."""

    def __init__(self, elf: Path) -> None:
        self.elf = elf
        self.pins: list[PinEvent] = []
        self.lines: list[LineEvent] = []
        self.other: list[str] = []
        self._cond = threading.Condition()
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self.pty = ""

    def start(self, timeout: float = 5.0) -> Emulator:
        self._proc = subprocess.Popen(
            [str(HARNESS), str(self.elf)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL, text=True, bufsize=1,
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.pty = self.wait_for(lambda: next(
            (o.split()[1] for o in self.other if o.startswith("PTY ")), None), timeout)
        return self

    def stop(self) -> None:
        proc = self._proc
        if proc is None:
            return
        try:
            if proc.stdin is not None:
                proc.stdin.close()
            proc.wait(timeout=2)
        except (subprocess.TimeoutExpired, BrokenPipeError):
            proc.kill()
            proc.wait()
        self._proc = None

    def _read(self) -> None:
        assert self._proc is not None
        assert self._proc.stdout is not None
        for raw in self._proc.stdout:
            line = raw.rstrip("\n")
            with self._cond:
                pin, text = _PIN.match(line), _LINE.match(line)
                if pin:
                    self.pins.append(PinEvent(int(pin[1]), pin[2] == "1", pin[3] == "1",
                                              pin[4] == "1"))
                elif text:
                    self.lines.append(LineEvent(text[1], int(text[2]), text[3]))
                else:
                    self.other.append(line)
                self._cond.notify_all()
        with self._cond:
            self.other.append("<harness exited>")
            self._cond.notify_all()

    # ---------------------------------------------------------------- waiting with deadlines

    def wait_for(self, probe: Callable[[], E | None], timeout: float) -> E:
        """Poll ``probe`` (under the event lock) until it returns non-None, or fail."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                found = probe()
                if found is not None:
                    return found
                left = deadline - time.monotonic()
                if left <= 0:
                    tail = "\n".join(
                        [str(p) for p in self.pins[-5:]] + [str(x) for x in self.lines[-8:]]
                    )
                    raise AssertionError(f"timed out after {timeout} s; last events:\n{tail}")
                self._cond.wait(left)

    def wait_pin(self, timeout: float = 2.0, *, after: int = -1, **levels: bool) -> PinEvent:
        """The first pin event after ``after`` (µs) with the given levels."""
        def probe() -> PinEvent | None:
            for event in self.pins:
                if event.t_us > after and all(getattr(event, k) == v for k, v in levels.items()):
                    return event
            return None
        return self.wait_for(probe, timeout)

    def wait_line(self, direction: str, pattern: str, timeout: float = 2.0, *,
                  after: int = -1) -> LineEvent:
        regex = re.compile(pattern)
        def probe() -> LineEvent | None:
            for event in self.lines:
                if event.direction == direction and event.t_us > after and regex.search(
                        event.text):
                    return event
            return None
        return self.wait_for(probe, timeout)

    def snapshot(self) -> tuple[list[PinEvent], list[LineEvent]]:
        with self._cond:
            return list(self.pins), list(self.lines)

    def last_rx_before(self, t_us: int) -> LineEvent:
        with self._cond:
            return [e for e in self.lines if e.direction == "RX" and e.t_us < t_us][-1]

    # ---------------------------------------------------------------- control channel

    def pedal(self, pressed: bool) -> PinEvent:
        assert self._proc is not None
        assert self._proc.stdin is not None
        with self._cond:
            after = self.pins[-1].t_us if self.pins else -1
        self._proc.stdin.write(f"pedal {int(pressed)}\n")
        self._proc.stdin.flush()
        return self.wait_pin(after=after - 1, pedal=pressed)
