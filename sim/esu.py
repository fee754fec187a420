"""Simulated electrosurgical unit behind its switch, implementing ``EnergyUnit``.

It behaves as the firmware is required to (DESIGN §8.9): energy turns itself off when
keep-alives stop for longer than the timeout, measured in simulated time. Every on-interval is
recorded with who closed it and why. ``pedal_pressed`` is the surgeon's own monopolar pedal; it
is reported in the state and, as on the real ESU, delivers energy too (``on`` reports only the
host's switch, ``delivering`` reports whether current flows).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from executive.devices.interfaces import EnergyMode, EnergyState, Stamped


@dataclass(frozen=True)
class EnergyInterval:
    """One period of delivered energy, sim seconds."""

    start: float
    end: float | None
    mode: EnergyMode
    source: str  # "host" or "pedal"
    end_reason: str | None = None  # "off", "keep-alive timeout", "fault", "pedal released"


class SimEnergyUnit:
    """The twin's ESU. ``update`` is called by the world every control period."""

    def __init__(self, now: Callable[[], float], keep_alive_timeout: float) -> None:
        self._now = now
        self._timeout = keep_alive_timeout
        self._on = False
        self._mode: EnergyMode | None = None
        self._last_keep_alive = -1.0
        self._pedal = False
        self._fault: str | None = None
        self._intervals: list[EnergyInterval] = []
        self._open: dict[str, int] = {}

    # ------------------------------------------------------------------ EnergyUnit protocol
    def on(self, mode: EnergyMode) -> None:
        if self._fault is not None:
            return  # a faulted unit delivers nothing, whatever the host asks
        now = self._now()
        self._last_keep_alive = now  # switching on counts as a refresh
        if self._on and self._mode == mode:
            return
        if self._on:
            self._close("host", now, "mode change")
        self._on, self._mode = True, EnergyMode(mode)
        self._begin("host", now, self._mode)

    def off(self) -> None:
        if self._on:
            self._close("host", self._now(), "off")
        self._on = False

    def keep_alive(self) -> None:
        self._last_keep_alive = self._now()

    def state(self) -> Stamped[EnergyState]:
        return Stamped(
            EnergyState(
                on=self._on,
                mode=self._mode if self._on else None,
                pedal_pressed=self._pedal,
                fault=self._fault,
            ),
            self._now(),
        )

    # ------------------------------------------------------------------ test hooks and world
    @property
    def pedal_pressed(self) -> bool:
        return self._pedal

    @pedal_pressed.setter
    def pedal_pressed(self, pressed: bool) -> None:
        now = self._now()
        if pressed and not self._pedal:
            self._begin("pedal", now, EnergyMode.CUT)
        elif not pressed and self._pedal:
            self._close("pedal", now, "pedal released")
        self._pedal = bool(pressed)

    def inject_fault(self, reason: str = "injected fault") -> None:
        """Latch a unit fault: energy off, further ``on`` calls ignored until cleared."""
        if self._on:
            self._close("host", self._now(), "fault")
        self._on = False
        self._fault = reason

    def clear_fault(self) -> None:
        self._fault = None

    @property
    def delivering(self) -> bool:
        """Whether current flows (host switch or pedal)."""
        return self._on or self._pedal

    @property
    def mode(self) -> EnergyMode:
        return self._mode if (self._on and self._mode is not None) else EnergyMode.CUT

    @property
    def intervals(self) -> tuple[EnergyInterval, ...]:
        """Every on-interval so far (an open one has ``end=None``)."""
        return tuple(self._intervals)

    def update(self, now: float) -> None:
        """Watchdog: switch off when keep-alives stopped for longer than the timeout."""
        if self._on and now - self._last_keep_alive > self._timeout:
            self._close("host", now, "keep-alive timeout")
            self._on = False

    def _begin(self, source: str, now: float, mode: EnergyMode) -> None:
        self._open[source] = len(self._intervals)
        self._intervals.append(EnergyInterval(now, None, mode, source))

    def _close(self, source: str, now: float, reason: str) -> None:
        i = self._open.pop(source, None)
        if i is not None:
            iv = self._intervals[i]
            self._intervals[i] = EnergyInterval(iv.start, now, iv.mode, iv.source, reason)
