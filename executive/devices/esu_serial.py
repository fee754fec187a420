"""The real ESU switch: the Arduino firmware in ``firmware/esu`` behind a serial port.

The firmware is the last line of defence (DESIGN §8.8–8.10): it turns energy off by itself
200 ms after the last valid frame, caps every activation at the ``ON`` argument (≤ 1000 ms),
keeps a minimum off gap and refuses ``ON`` while the surgeon's pedal is pressed. This driver is
the host side of that contract, and adds what only the host can see:

* **Framing** (pure functions, property-tested): ``$<seq>,<CMD>[,arg]*<XX>\\n`` with a CRC-8
  (poly 0x07, "CRC-8/SMBUS") over the payload between ``$`` and ``*``; every reply echoes the
  request's sequence number and carries the whole firmware state. See ``firmware/README.md``.
* **Every reply is checked**: checksum, echoed sequence number, verdict, and the state against
  what was commanded. A bad, late or missing reply, an unsolicited line (a late reply, a
  ``BOOT`` after a reset), a firmware watchdog trip or a state mismatch is a *fault*: latched in
  ``state().value.fault`` until :meth:`EsuSerial.clear_fault`, reported once to ``on_fault``
  and to the recorder, and followed by an OFF attempt.
* **Keep-alive thread**: a ``STATUS`` exchange every ``keepalive_period`` (≤ 50 ms) while
  connected, so the firmware watchdog is fed and faults are seen while the executive sleeps.
  The thread feeds the firmware *only on behalf of a live executive*: while energy is on, the
  executive must call :meth:`EsuSerial.keep_alive` (the :class:`~executive.energy.EnergyController`
  does, every tick) at least every ``host_refresh_timeout``, or the thread switches energy off
  and raises a fault. A dead process stops the thread too, and the firmware cuts energy alone.
* **Off on every exit path**: OFF first on connect (before anything else is sent), OFF on
  :meth:`EsuSerial.close`, on context-manager exit with or without an exception, and from an
  ``atexit`` hook. ``SIGKILL`` skips all of them; the firmware watchdog covers that, and
  ``tests/firmware`` proves it.
* **Reconnect with backoff**: a lost port (unplugged cable) is a fault; the thread reopens it
  with exponential backoff and sends OFF as the first frame again. The fault stays latched: a
  link that came back does not by itself re-enable energy.

Threads: :meth:`EsuSerial.off` may be called from any thread, concurrently with everything else
(the controller's abort path). Serial exchanges are serialised by one lock, held for one
request/reply (≤ ``reply_timeout``), so an ``off`` waits at most one exchange. Callbacks run
after that lock is released, so ``on_fault`` may call :meth:`EsuSerial.off`.

Nothing here is imported by the executive's default path: a session creates this driver only
for a hardware backend (DESIGN §8.13).
"""

from __future__ import annotations

import atexit
import contextlib
import enum
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal, Protocol

import serial
from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.clock import Clock, WallClock
from executive.devices.interfaces import EnergyMode, EnergyState, Stamped
from executive.errors import EnergyRefused
from executive.events import EventSink
from executive.tree.units import Duration

# --------------------------------------------------------------------------- protocol (pure)

#: CRC-8 generator polynomial x^8 + x^2 + x + 1, init 0x00, no reflection, no final XOR.
CRC8_POLY = 0x07
#: Longest ON the firmware accepts (its ``ESU_MAX_ON_MS``).
MAX_ON_MS = 1000
#: Firmware link timeout: energy off this long after the last valid frame.
FIRMWARE_LINK_TIMEOUT = 0.2
#: Longest request payload the firmware buffers (``FRAME_MAX`` in proto.c, '$' and '\n' excluded).
MAX_REQUEST_PAYLOAD = 48
_MAX_SEQ = 2**32 - 1
_MAX_REPLY = 256

_CRC_TABLE: list[int] = []
for _byte in range(256):
    _crc = _byte
    for _ in range(8):
        _crc = ((_crc << 1) ^ CRC8_POLY) & 0xFF if _crc & 0x80 else (_crc << 1) & 0xFF
    _CRC_TABLE.append(_crc)
del _byte, _crc


def crc8(data: bytes) -> int:
    """CRC-8/SMBUS of ``data`` (``crc8(b"123456789") == 0xF4``)."""
    crc = 0
    for byte in data:
        crc = _CRC_TABLE[crc ^ byte]
    return crc


class FrameError(ValueError):
    """A line that is not a well-formed, correctly checksummed frame."""


class EsuCode(str, enum.Enum):
    """Verdicts and last-event codes of the firmware (``enum esu_code`` in esu.h)."""

    OK = "OK"
    BOOT = "BOOT"  # verdict of the unsolicited frame sent at every MCU start
    ECRC = "ECRC"
    EFRAME = "EFRAME"
    ESEQ = "ESEQ"
    ECMD = "ECMD"
    EARG = "EARG"
    EPEDAL = "EPEDAL"
    ENARM = "ENARM"
    EGAP = "EGAP"
    EBUSY = "EBUSY"
    EOVR = "EOVR"
    WDT = "WDT"  # the firmware's link watchdog expired
    CAP = "CAP"  # the on-time cap ended an activation


_TOKEN = re.compile(r"[A-Za-z0-9]+\Z")


def encode_frame(seq: int, command: str, *args: str) -> bytes:
    """One request frame: ``$<seq>,<command>[,<arg>]*<XX>\\n``.

    Raises:
        ValueError: a sequence number outside 1…2³²−1, a command or argument that is not a
            plain alphanumeric token (the grammar has no escaping), or a frame too long for
            the firmware's buffer.
    """
    if not 1 <= seq <= _MAX_SEQ:
        raise ValueError(f"sequence number must be in 1..{_MAX_SEQ}, got {seq}")
    for token in (command, *args):
        if not _TOKEN.match(token):
            raise ValueError(f"frame tokens must be alphanumeric, got {token!r}")
    payload = ",".join((str(seq), command, *args)).encode("ascii")
    if len(payload) + 3 > MAX_REQUEST_PAYLOAD:
        raise ValueError(f"frame too long for the firmware ({len(payload) + 3} > 48 bytes)")
    return b"$" + payload + b"*%02X\n" % crc8(payload)


def decode_frame(line: bytes) -> tuple[str, ...]:
    """Check a frame's framing and checksum and return its comma-separated fields.

    Raises:
        FrameError: not ``$…*XX\\n``, non-printable bytes, or a checksum mismatch.
    """
    if len(line) > _MAX_REPLY:
        raise FrameError(f"frame too long ({len(line)} bytes)")
    if not line.endswith(b"\n"):
        raise FrameError(f"truncated frame (no end of line): {line!r}")
    body = line[:-1]
    if len(body) < 4 or body[:1] != b"$" or body[-3:-2] != b"*":
        raise FrameError(f"not a frame: {line!r}")
    payload, check = body[1:-3], body[-2:]
    if any(b < 0x20 or b > 0x7E for b in payload) or b"*" in payload or b"$" in payload:
        raise FrameError(f"bad bytes in frame: {line!r}")
    if not re.fullmatch(rb"[0-9A-F]{2}", check):
        raise FrameError(f"bad checksum field: {line!r}")
    if crc8(payload) != int(check, 16):
        raise FrameError(
            f"checksum mismatch: got {check.decode()}, computed {crc8(payload):02X}: {line!r}"
        )
    return tuple(payload.decode("ascii").split(","))


_REPLY_KEYS = ("a", "o", "r", "g", "p", "e", "n", "b", "w", "l", "t", "x")
_OUTPUTS: dict[str, EnergyMode | None] = {
    "off": None, "cut": EnergyMode.CUT, "coag": EnergyMode.COAG,
}


@dataclass(frozen=True)
class EsuReply:
    """One reply of the firmware: the verdict on a request and the whole unit state."""

    seq: int  # the request's sequence number; 0 for a frame the unit could not attribute
    verdict: EsuCode
    armed: bool
    output: EnergyMode | None
    on_left_ms: int
    gap_left_ms: int
    pedal_level: int  # raw level of the pedal sense pin: 0 = pressed
    last_event: EsuCode
    frames_ok: int
    frames_bad: int
    wdt_trips: int
    last_seq: int
    uptime_ms: int
    reset_flags: int  # MCUSR at boot: 1 power-on, 2 external, 4 brown-out, 8 watchdog

    @property
    def ok(self) -> bool:
        return self.verdict is EsuCode.OK

    @property
    def pedal_pressed(self) -> bool:
        return self.pedal_level == 0


def _int_field(key: str, text: str, limit: int) -> int:
    if not text.isdigit() or (len(text) > 1 and text[0] == "0") or int(text) > limit:
        raise FrameError(f"field {key}={text!r} is not an integer in 0..{limit}")
    return int(text)


def parse_reply(line: bytes) -> EsuReply:
    """Parse and check one reply line of the framed protocol.

    Raises:
        FrameError: bad framing or checksum, unknown verdict, missing, extra, reordered or
            out-of-range fields.
    """
    fields = decode_frame(line)
    if len(fields) != 2 + len(_REPLY_KEYS):
        raise FrameError(f"reply has {len(fields)} fields, expected {2 + len(_REPLY_KEYS)}")
    seq = _int_field("seq", fields[0], _MAX_SEQ)
    try:
        verdict = EsuCode(fields[1])
    except ValueError:
        raise FrameError(f"unknown verdict {fields[1]!r}") from None
    values: dict[str, str] = {}
    for key, item in zip(_REPLY_KEYS, fields[2:], strict=True):
        name, sep, value = item.partition("=")
        if name != key or not sep:
            raise FrameError(f"expected field {key}=…, got {item!r}")
        values[key] = value
    if values["o"] not in _OUTPUTS:
        raise FrameError(f"unknown output {values['o']!r}")
    try:
        last_event = EsuCode(values["e"])
    except ValueError:
        raise FrameError(f"unknown last event {values['e']!r}") from None
    armed = _int_field("a", values["a"], 1)
    pedal = _int_field("p", values["p"], 1)
    u16 = 0xFFFF
    return EsuReply(
        seq=seq,
        verdict=verdict,
        armed=bool(armed),
        output=_OUTPUTS[values["o"]],
        on_left_ms=_int_field("r", values["r"], MAX_ON_MS),
        gap_left_ms=_int_field("g", values["g"], u16),
        pedal_level=pedal,
        last_event=last_event,
        frames_ok=_int_field("n", values["n"], u16),
        frames_bad=_int_field("b", values["b"], u16),
        wdt_trips=_int_field("w", values["w"], u16),
        last_seq=_int_field("l", values["l"], _MAX_SEQ),
        uptime_ms=_int_field("t", values["t"], _MAX_SEQ),
        reset_flags=_int_field("x", values["x"], 0xFF),
    )


def check_reply(reply: EsuReply, seq: int) -> str | None:
    """Why ``reply`` is not an acceptable answer to request ``seq``, or None if it is.

    Only the attribution is checked here; the verdict is the caller's to judge.
    """
    if reply.verdict is EsuCode.BOOT:
        return f"unit reset (reset flags {reply.reset_flags:#04x}) instead of a reply"
    if reply.seq == 0:
        return f"unit refused our frame {seq} as {reply.verdict.value}"
    if reply.seq != seq:
        return f"reply for frame {reply.seq}, expected {seq} (late or stale reply)"
    return None


# --------------------------------------------------------------------------- configuration


class EsuSerialConfig(BaseModel):
    """Serial ESU switch. Durations accept units: ``"50 ms"``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    type: Literal["esu_serial"] = "esu_serial"
    port: str = Field(
        ..., min_length=1,
        description="device path (/dev/ttyACM0) or pyserial URL (loop://, rfc2217://…)",
    )
    baud: int = Field(115200, gt=0, description="115200 for the framed firmware")
    reply_timeout: Duration = Field(
        0.06, gt=0, le=0.1,
        description="longest wait for one reply; a later reply is a fault",
    )
    keepalive_period: Duration = Field(
        0.04, gt=0, le=0.05, description="STATUS exchange period of the keep-alive thread",
    )
    host_refresh_timeout: Duration = Field(
        0.15, gt=0, lt=FIRMWARE_LINK_TIMEOUT,
        description="while energy is on, the executive must call keep_alive() this often, "
        "or the driver switches off and faults",
    )
    on_ms: int = Field(
        MAX_ON_MS, ge=1, le=MAX_ON_MS,
        description="on-time the firmware grants per ON (its own hard cap); the executive's "
        "max_continuous should not exceed it",
    )
    open_delay: Duration = Field(
        0.0, ge=0, le=5.0,
        description="wait after opening the port before the first frame (a UNO resets when "
        "the port opens; ~2 s lets its bootloader finish)",
    )
    connect_timeout: Duration = Field(
        1.0, gt=0, description="how long connect() retries the first OFF before giving up",
    )
    reconnect_backoff: Duration = Field(0.1, gt=0, description="first reconnect delay")
    reconnect_backoff_max: Duration = Field(2.0, gt=0, description="reconnect delay cap")

    @model_validator(mode="after")
    def _timing(self) -> EsuSerialConfig:
        if self.keepalive_period + self.reply_timeout >= FIRMWARE_LINK_TIMEOUT:
            raise ValueError(
                "keepalive_period + reply_timeout must stay under the firmware's 200 ms link "
                f"timeout, got {self.keepalive_period} s + {self.reply_timeout} s"
            )
        if self.reconnect_backoff > self.reconnect_backoff_max:
            raise ValueError("reconnect_backoff must not exceed reconnect_backoff_max")
        return self


# --------------------------------------------------------------------------- errors


class EsuError(RuntimeError):
    """The ESU switch could not do what was asked; energy state is what ``state()`` says."""


class EsuNotConnectedError(EsuError):
    """A command needs a connected unit."""


class EsuFaultError(EsuError):
    """The driver holds a latched fault: energy refused until :meth:`EsuSerial.clear_fault`."""


class EsuRefused(EnergyRefused):
    """The firmware refused ON for a safety reason (pedal, off gap, busy); energy is off."""

    def __init__(self, code: EsuCode, message: str) -> None:
        super().__init__(message)
        self.code = code


class SerialPort(Protocol):
    """The part of ``serial.Serial`` the driver uses (for fakes in tests)."""

    timeout: float | None

    @property
    def in_waiting(self) -> int: ...

    def write(self, data: bytes, /) -> int | None: ...

    def read(self, size: int = 1, /) -> bytes: ...

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes: ...

    def reset_input_buffer(self) -> None: ...

    def close(self) -> None: ...


def open_serial_port(config: EsuSerialConfig) -> SerialPort:
    """Open ``config.port`` (a path or a pyserial URL) in raw 8N1 at ``config.baud``."""
    port: SerialPort = serial.serial_for_url(
        config.port, baudrate=config.baud, timeout=config.reply_timeout,
        write_timeout=config.reply_timeout,
    )
    return port


#: Verdicts the caller judges: the command was understood and refused for a safety reason.
_REFUSALS = frozenset({EsuCode.EPEDAL, EsuCode.EGAP, EsuCode.EBUSY})
#: Verdicts that say our frame itself was wrong (or replayed): always a fault.
_PROTOCOL_ERRORS = frozenset({
    EsuCode.ECRC, EsuCode.EFRAME, EsuCode.ESEQ, EsuCode.ECMD, EsuCode.EARG, EsuCode.EOVR,
})


class _LinkDown(Exception):
    """Internal: the port failed; the keep-alive thread reconnects."""


# --------------------------------------------------------------------------- the driver


class EsuSerial:
    """:class:`~executive.devices.interfaces.EnergyUnit` on the ``firmware/esu`` switch.

    ``__init__`` does no I/O; :meth:`connect` opens the port, sends OFF and starts the
    keep-alive thread. Use it as a context manager, or call :meth:`close`.

    Args:
        config: port and timing.
        clock: stamps of :meth:`state` and the host refresh deadline; the wall clock by default.
        on_fault: called once per new fault with its reason, from the thread that found it,
            after the serial lock is released.
        recorder: receives ``esu.*`` events (connect, faults, reconnects, refusals).
        port_factory: opens the port (tests pass fakes); :func:`open_serial_port` by default.
    """

    def __init__(
        self,
        config: EsuSerialConfig,
        *,
        clock: Clock | None = None,
        on_fault: Callable[[str], None] | None = None,
        recorder: EventSink | None = None,
        port_factory: Callable[[EsuSerialConfig], SerialPort] = open_serial_port,
    ) -> None:
        self._config = config
        self._clock: Clock = clock if clock is not None else WallClock()
        self._on_fault = on_fault
        self._recorder = recorder
        self._port_factory = port_factory
        self._io_lock = threading.Lock()  # one request/reply at a time
        self._state_lock = threading.Lock()  # the fields below
        self._port: SerialPort | None = None
        self._seq = 0
        self._reply: EsuReply | None = None
        self._reply_stamp = 0.0
        self._fault: str | None = None
        self._faults: list[str] = []
        self._pending_callbacks: list[str] = []
        self._expect_on: EnergyMode | None = None
        self._host_refresh = 0.0
        self._want_connected = False
        self._link_lost = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._atexit_registered = False
        self._handshaking = False  # errors while (re)connecting are not unit faults
        self._handshake_error = ""

    # ------------------------------------------------------------------ lifecycle

    @property
    def config(self) -> EsuSerialConfig:
        return self._config

    @property
    def is_connected(self) -> bool:
        with self._state_lock:
            return self._port is not None

    @property
    def faults(self) -> Sequence[str]:
        """Every fault since :meth:`connect`, oldest first (the latched one is the first)."""
        with self._state_lock:
            return tuple(self._faults)

    @property
    def last_reply(self) -> EsuReply | None:
        with self._state_lock:
            return self._reply

    def connect(self) -> None:
        """Open the port, send OFF (resynchronising the sequence number) and start keep-alives.

        Raises:
            EsuNotConnectedError: no valid reply to OFF within ``connect_timeout``.
        """
        with self._state_lock:
            if self._want_connected:
                return
            self._want_connected = True
            self._stop.clear()
        try:
            with self._io_lock:
                self._open_and_handshake(self._config.connect_timeout)
        except BaseException:
            with self._state_lock:
                self._want_connected = False
            raise
        if not self._atexit_registered:
            atexit.register(self._close_at_exit)
            self._atexit_registered = True
        self._thread = threading.Thread(target=self._keepalive_loop, name="esu-keepalive",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Energy off, stop the keep-alive thread, close the port. Idempotent.

        Raises:
            EsuError: the final OFF could not be confirmed (the port is closed regardless;
                the firmware watchdog turns energy off within 200 ms).
        """
        with self._state_lock:
            self._want_connected = False
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join()
        if self._atexit_registered:
            atexit.unregister(self._close_at_exit)
            self._atexit_registered = False
        error: BaseException | None = None
        with self._io_lock:
            port = self._port
            if port is not None:
                try:
                    self._command_off_locked()
                except (EsuError, _LinkDown) as exc:
                    error = exc
                finally:
                    with self._state_lock:
                        self._port = None
                        self._expect_on = None
                    _close_quietly(port)
        self._dispatch_callbacks()
        self._event("esu.closed", confirmed_off=error is None)
        if error is not None:
            raise EsuError(f"energy OFF not confirmed on close: {error}") from error

    def __enter__(self) -> EsuSerial:
        self.connect()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _close_at_exit(self) -> None:
        try:
            self.close()
        except EsuError as exc:  # interpreter exit: nobody left to raise to
            self._event("esu.exit_off_failed", error=repr(exc))

    # ------------------------------------------------------------------ EnergyUnit

    def on(self, mode: EnergyMode) -> None:
        """ARM, then ON in ``mode`` for ``config.on_ms``; returns once the unit confirms.

        Calling it again in the same mode while on only refreshes. A mode change switches off
        first (the firmware's off gap then refuses the new mode: the caller retries later).

        Raises:
            EsuRefused: the firmware refused for a safety reason (pedal, gap); energy is off.
            EsuFaultError, EsuNotConnectedError, EsuError: the unit is faulted, absent, or did
                not confirm; an OFF was attempted.
        """
        mode = EnergyMode(mode)
        try:
            with self._io_lock:
                port = self._require_healthy_locked()
                if self._expect_on is mode:
                    self._host_refresh = self._clock.now()
                    return
                if self._expect_on is not None:
                    self._command_off_locked()
                self._host_refresh = self._clock.now()
                self._command_on_locked(port, mode)
        except _LinkDown as exc:
            self._off_after_failure(exc)
            self._dispatch_callbacks()
            raise EsuError(f"switch-on failed: {exc}") from exc
        except BaseException as exc:
            self._off_after_failure(exc)
            self._dispatch_callbacks()
            raise
        self._dispatch_callbacks()

    def off(self) -> None:
        """Energy off and confirmed. Any thread, any time, repeatedly.

        Without a port (never connected, or closed) there is nothing to switch and this
        returns. While the link is lost it raises: the OFF cannot be confirmed, and the
        firmware watchdog is what turns energy off (within 200 ms of the last frame).

        Raises:
            EsuError: the unit did not confirm OFF (a fault is latched).
        """
        try:
            with self._io_lock:
                if self._port is None:
                    if self._link_lost:
                        raise EsuNotConnectedError(
                            "ESU link lost: OFF cannot be confirmed; the firmware watchdog "
                            "switches off within 200 ms of the last frame"
                        )
                    return
                self._command_off_locked()
        except _LinkDown as exc:
            raise EsuError(f"OFF not confirmed: {exc}") from exc
        finally:
            self._dispatch_callbacks()

    def keep_alive(self) -> None:
        """The executive is alive and still wants the energy it holds.

        The wire keep-alive is the thread's; this refreshes the host dead-man that the thread
        checks while energy is on, and reports a latched fault at once.

        Raises:
            EsuFaultError: a fault is latched (the caller switches off and inhibits).
            EsuNotConnectedError: not connected.
        """
        with self._state_lock:
            if self._port is None:
                raise EsuNotConnectedError("ESU not connected")
            if self._fault is not None:
                raise EsuFaultError(f"ESU fault: {self._fault}")
            self._host_refresh = self._clock.now()

    def state(self) -> Stamped[EnergyState]:
        """The unit as its last reply described it, stamped when that reply arrived. No I/O."""
        with self._state_lock:
            reply, stamp, fault = self._reply, self._reply_stamp, self._fault
            if self._port is None and fault is None:
                fault = "not connected"
        if reply is None:
            return Stamped(EnergyState(False, None, False, fault), stamp)
        return Stamped(
            EnergyState(reply.output is not None, reply.output, reply.pedal_pressed, fault),
            stamp,
        )

    def clear_fault(self) -> None:
        """Operator reset: clear the latched fault once a fresh exchange shows a healthy unit.

        Raises:
            EsuError: still not healthy (not connected, bad reply, output on).
        """
        with self._io_lock:
            if self._port is None:
                raise EsuNotConnectedError("ESU not connected: cannot clear its fault")
            reply = self._exchange_locked("STATUS")
            if not reply.ok or reply.output is not None:
                raise EsuError(f"ESU not healthy: {reply}")
            with self._state_lock:
                previous, self._fault = self._fault, None
        self._event("esu.fault_cleared", was=previous)

    # ------------------------------------------------------------------ internals

    def _event(self, name: str, **fields: Any) -> None:
        if self._recorder is not None:
            self._recorder.event(name, **fields)

    def _raise_fault(self, reason: str) -> None:
        if self._handshaking:
            self._handshake_error = reason
            return
        with self._state_lock:
            self._faults.append(reason)
            new = self._fault is None
            if new:
                self._fault = reason
                self._pending_callbacks.append(reason)
        self._event("esu.fault", reason=reason, latched=new)

    def _dispatch_callbacks(self) -> None:
        with self._state_lock:
            pending, self._pending_callbacks = self._pending_callbacks, []
        for reason in pending:
            if self._on_fault is not None:
                self._on_fault(reason)

    def _require_healthy_locked(self) -> SerialPort:
        with self._state_lock:
            port, fault = self._port, self._fault
        if port is None:
            raise EsuNotConnectedError("ESU not connected")
        if fault is not None:
            raise EsuFaultError(f"ESU fault: {fault}")
        return port

    def _next_seq(self) -> int:
        self._seq = self._seq + 1 if self._seq < _MAX_SEQ else 1
        return self._seq

    def _io(self, action: Callable[[SerialPort], bytes | int | None]) -> bytes | int | None:
        port = self._port
        if port is None:
            raise _LinkDown("port closed")
        try:
            return action(port)
        except (serial.SerialException, OSError) as exc:
            self._lose_link(f"serial port failed: {exc}")
            raise _LinkDown(str(exc)) from exc

    def _lose_link(self, reason: str) -> None:
        with self._state_lock:
            port, self._port = self._port, None
            self._link_lost = True
        if port is not None:
            _close_quietly(port)
        self._raise_fault(reason)

    def _drain_unsolicited_locked(self, *, expected: bool) -> None:
        """Anything waiting before a request is a late reply or a BOOT: a fault, unless the
        caller expects leftovers (a fresh connection)."""
        waiting = self._io(lambda p: p.in_waiting)
        if not waiting:
            return
        data = self._io(lambda p: p.read(int(waiting or 0)))
        assert isinstance(data, bytes)
        if expected:
            self._event("esu.drained", data=data.decode("ascii", "replace"))
            return
        for line in data.splitlines(keepends=True):
            try:
                reply = parse_reply(line)
            except FrameError as exc:
                self._raise_fault(f"unsolicited bytes from the unit: {exc}")
                continue
            if reply.verdict is EsuCode.BOOT:
                self._raise_fault(
                    f"unit reset (reset flags {reply.reset_flags:#04x}); state lost"
                )
            else:
                self._raise_fault(f"late reply for frame {reply.seq}")
            self._store_reply(reply)

    def _exchange_locked(self, command: str, *args: str, drain_expected: bool = False
                         ) -> EsuReply:
        """One request and its checked reply. Raises EsuError (a fault is latched) or
        _LinkDown."""
        self._drain_unsolicited_locked(expected=drain_expected)
        seq = self._next_seq()
        frame = encode_frame(seq, command, *args)
        self._io(lambda p: p.write(frame))
        line = self._io(lambda p: p.read_until(b"\n", _MAX_REPLY))
        assert isinstance(line, bytes)
        if not line.endswith(b"\n"):
            reason = (f"no reply to {command} (frame {seq}) within "
                      f"{self._config.reply_timeout * 1e3:.0f} ms")
            if line:
                reason += f"; partial: {line!r}"
            self._raise_fault(reason)
            raise EsuError(reason)
        try:
            reply = parse_reply(line)
        except FrameError as exc:
            self._raise_fault(f"bad reply to {command}: {exc}")
            raise EsuError(f"bad reply to {command}: {exc}") from exc
        self._store_reply(reply)
        problem = check_reply(reply, seq)
        if problem is None and reply.verdict in _PROTOCOL_ERRORS:
            problem = f"unit refused our frame {seq} as {reply.verdict.value}"
        if problem is not None:
            self._raise_fault(f"{command}: {problem}")
            if reply.seq != seq:
                self._skip_stale_locked()
            raise EsuError(f"{command}: {problem}")
        return reply

    def _skip_stale_locked(self) -> None:
        """After a reply that was not ours, read until the line is quiet (bounded), so that
        the next exchange is not answered by this one's reply."""
        for _ in range(4):
            line = self._io(lambda p: p.read_until(b"\n", _MAX_REPLY))
            if not line:
                return

    def _store_reply(self, reply: EsuReply) -> None:
        with self._state_lock:
            previous = self._reply
            self._reply = reply
            self._reply_stamp = self._clock.now()
        if previous is None or reply.verdict is EsuCode.BOOT:
            return
        if reply.wdt_trips != previous.wdt_trips:
            self._raise_fault(
                f"firmware link watchdog tripped ({reply.wdt_trips - previous.wdt_trips} "
                "time(s)): keep-alives did not reach the unit"
            )
        if reply.uptime_ms < previous.uptime_ms:
            self._raise_fault("unit uptime went backwards: the MCU reset")

    def _command_off_locked(self) -> None:
        self._expect_on = None
        reply = self._exchange_locked("OFF")
        if not reply.ok or reply.output is not None:
            reason = f"OFF not confirmed: verdict {reply.verdict.value}, output {reply.output}"
            self._raise_fault(reason)
            raise EsuError(reason)

    def _command_on_locked(self, port: SerialPort, mode: EnergyMode) -> None:
        del port  # the exchange reads the current port; the argument proves a healthy check
        arm = self._exchange_locked("ARM")
        if arm.verdict in _REFUSALS:
            self._event("esu.refused", command="ARM", code=arm.verdict.value)
            raise EsuRefused(arm.verdict, f"ESU refused ARM: {arm.verdict.value}")
        if not arm.ok or not arm.armed:
            reason = f"ARM not confirmed: verdict {arm.verdict.value}"
            self._raise_fault(reason)
            raise EsuError(reason)
        self._expect_on = mode  # from here on, a lost reply may have left the output on
        reply = self._exchange_locked("ON", mode.value, str(self._config.on_ms))
        if reply.verdict in _REFUSALS:
            self._expect_on = None
            self._event("esu.refused", command="ON", code=reply.verdict.value)
            raise EsuRefused(reply.verdict, f"ESU refused ON {mode.value}: "
                             f"{reply.verdict.value}")
        if not reply.ok or reply.output is not mode:
            reason = (f"ON {mode.value} not confirmed: verdict {reply.verdict.value}, "
                      f"output {reply.output}")
            self._raise_fault(reason)
            raise EsuError(reason)

    def _off_after_failure(self, exc: BaseException) -> None:
        """After a failed switch-on: one OFF attempt, whatever happened."""
        self._expect_on = None
        with self._io_lock:
            if self._port is None:
                return
            try:
                self._command_off_locked()
            except (EsuError, _LinkDown) as off_exc:
                self._event("esu.off_after_failure_failed", error=repr(off_exc),
                            cause=repr(exc))

    def _open_and_handshake(self, timeout: float) -> None:
        """Open the port and get a confirmed OFF as the first command. Raises
        EsuNotConnectedError; a latched fault (from before a reconnect) stays latched."""
        try:
            port = self._port_factory(self._config)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise EsuNotConnectedError(f"cannot open {self._config.port}: {exc}") from exc
        if self._config.open_delay > 0:
            self._stop.wait(self._config.open_delay)
        with self._state_lock:
            self._port = port
            self._reply = None
        deadline = time.monotonic() + timeout
        self._handshaking = True
        try:
            while True:
                try:
                    reply = self._exchange_locked("OFF", drain_expected=True)
                except EsuError:
                    refusal = self._reply
                    if (refusal is not None and refusal.verdict is EsuCode.ESEQ
                            and refusal.seq == self._seq and refusal.last_seq >= self._seq):
                        # A previous host session used higher numbers: continue above them.
                        self._seq = refusal.last_seq
                        continue
                    # Otherwise no reply, or a bad one: retried until the deadline.
                except _LinkDown as exc:
                    raise EsuNotConnectedError(f"{self._config.port}: {exc}") from exc
                else:
                    if reply.ok and reply.output is None:
                        break
                    self._handshake_error = (
                        f"OFF answered {reply.verdict.value}, output {reply.output}"
                    )
                if time.monotonic() >= deadline:
                    with self._state_lock:
                        self._port = None
                    _close_quietly(port)
                    raise EsuNotConnectedError(
                        f"ESU on {self._config.port} did not confirm OFF within {timeout} s: "
                        f"{self._handshake_error}"
                    )
        finally:
            self._handshaking = False
        with self._state_lock:
            self._link_lost = False
        self._host_refresh = self._clock.now()
        self._event("esu.connected", port=self._config.port, seq=self._seq,
                    reset_flags=reply.reset_flags, uptime_ms=reply.uptime_ms)

    # ------------------------------------------------------------------ keep-alive thread

    def _keepalive_loop(self) -> None:
        backoff = self._config.reconnect_backoff
        period = self._config.keepalive_period
        while not self._stop.is_set():
            started = time.monotonic()
            if self.is_connected:
                self._keepalive_once()
                wait = period - (time.monotonic() - started)
            else:
                wait = self._try_reconnect(backoff)
                backoff = (self._config.reconnect_backoff if self.is_connected
                           else min(backoff * 2, self._config.reconnect_backoff_max))
            self._dispatch_callbacks()
            self._stop.wait(max(wait, 0.0))

    def _keepalive_once(self) -> None:
        with self._io_lock:
            if self._port is None or self._stop.is_set():
                return
            try:
                expected = self._expect_on
                if (expected is not None
                        and self._clock.now() - self._host_refresh
                        > self._config.host_refresh_timeout):
                    self._raise_fault(
                        "executive stopped refreshing energy for more than "
                        f"{self._config.host_refresh_timeout * 1e3:.0f} ms; switched off"
                    )
                    self._command_off_locked()
                    return
                reply = self._exchange_locked("STATUS")
                if expected is not None and reply.output is not expected:
                    self._expect_on = None
                    if reply.output is None and reply.last_event is EsuCode.CAP:
                        self._event("esu.cap", mode=expected.value)
                    elif reply.output is None and reply.last_event is EsuCode.EPEDAL:
                        self._event("esu.pedal_cut", mode=expected.value)
                    else:
                        self._raise_fault(
                            f"output {reply.output} while {expected.value} was commanded "
                            f"(last event {reply.last_event.value})"
                        )
                        self._command_off_locked()
                elif expected is None and reply.output is not None:
                    self._raise_fault(f"output {reply.output.value} while off was commanded")
                    self._command_off_locked()
            except EsuError:
                if self._port is not None and self._expect_on is not None:
                    # Already a fault; if this OFF fails too, the firmware watchdog finishes.
                    with contextlib.suppress(EsuError, _LinkDown):
                        self._command_off_locked()
            except _LinkDown:
                pass  # fault raised; the loop reconnects

    def _try_reconnect(self, backoff: float) -> float:
        with self._io_lock:
            if self._stop.is_set():
                return 0.0
            try:
                self._open_and_handshake(self._config.reply_timeout * 3)
            except EsuNotConnectedError as exc:
                self._event("esu.reconnect_failed", error=str(exc), retry_in=backoff)
                return backoff
        self._event("esu.reconnected", port=self._config.port)
        return self._config.keepalive_period


def _close_quietly(port: SerialPort) -> None:
    # Closing a port that already failed: the failure itself was reported as a fault.
    with contextlib.suppress(serial.SerialException, OSError):
        port.close()
