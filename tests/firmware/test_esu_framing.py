"""The driver's pure parts: CRC-8, request framing, reply parsing and checking; and the driver's
reaction to replies that are wrong, over a scripted port (no firmware needed)."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable

import pytest
from hypothesis import given
from hypothesis import strategies as st
from pydantic import ValidationError

from executive.devices.esu_serial import (
    MAX_ON_MS,
    EsuCode,
    EsuError,
    EsuNotConnectedError,
    EsuReply,
    EsuSerial,
    EsuSerialConfig,
    FrameError,
    SerialPort,
    check_reply,
    crc8,
    decode_frame,
    encode_frame,
    parse_reply,
)
from executive.devices.interfaces import EnergyMode

seqs = st.integers(1, 2**32 - 1)
tokens = st.text(alphabet="ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789",
                 min_size=1, max_size=6)


def reply_line(seq: int = 1, verdict: str = "OK", **fields: object) -> bytes:
    """A reply as the firmware formats it (proto.c ``reply``)."""
    values: dict[str, object] = {"a": 0, "o": "off", "r": 0, "g": 0, "p": 1, "e": "OK",
                                 "n": 1, "b": 0, "w": 0, "l": seq, "t": 100, "x": 1}
    values.update(fields)
    payload = ",".join([str(seq), verdict, *(f"{k}={v}" for k, v in values.items())]).encode()
    return b"$" + payload + b"*%02X\n" % crc8(payload)


# ------------------------------------------------------------------------------ CRC-8


def test_crc8_check_value() -> None:
    assert crc8(b"123456789") == 0xF4  # CRC-8/SMBUS catalogue check value
    assert crc8(b"") == 0


@given(st.binary(min_size=1, max_size=64), st.data())
def test_crc8_detects_every_single_byte_error(payload: bytes, data: st.DataObject) -> None:
    # A CRC of degree 8 detects every error burst of length ≤ 8, so every one-byte change.
    i = data.draw(st.integers(0, len(payload) - 1))
    flip = data.draw(st.integers(1, 255))
    corrupted = payload[:i] + bytes([payload[i] ^ flip]) + payload[i + 1:]
    assert crc8(corrupted) != crc8(payload)


# ------------------------------------------------------------------------------ requests


@given(seqs, tokens, st.lists(tokens, max_size=2))
def test_encode_decode_round_trip(seq: int, command: str, args: list[str]) -> None:
    frame = encode_frame(seq, command, *args)
    assert frame.startswith(b"$")
    assert frame.endswith(b"\n")
    assert decode_frame(frame) == (str(seq), command, *args)


@given(seqs, tokens, st.data())
def test_every_single_byte_substitution_of_a_frame_is_rejected(
    seq: int, command: str, data: st.DataObject
) -> None:
    frame = encode_frame(seq, command)
    i = data.draw(st.integers(0, len(frame) - 1))
    byte = data.draw(st.integers(0, 255).filter(lambda b: b != frame[i]))
    mutated = frame[:i] + bytes([byte]) + frame[i + 1:]
    with pytest.raises(FrameError):
        decode_frame(mutated)


@given(seqs, tokens, st.data())
def test_every_truncation_of_a_frame_is_rejected(
    seq: int, command: str, data: st.DataObject
) -> None:
    frame = encode_frame(seq, command, "cut", "1000")
    cut = data.draw(st.integers(0, len(frame) - 1))
    with pytest.raises(FrameError):
        decode_frame(frame[:cut])


@pytest.mark.parametrize(
    ("seq", "command", "args"),
    [(0, "PING", ()), (2**32, "PING", ()), (1, "ON,cut", ()), (1, "ON", ("cut*1",)),
     (1, "", ()), (1, "ON", ("x" * 41,))],
)
def test_encode_refuses_what_the_grammar_cannot_carry(
    seq: int, command: str, args: tuple[str, ...]
) -> None:
    with pytest.raises(ValueError):  # noqa: PT011 - each case has its own message
        encode_frame(seq, command, *args)


# ------------------------------------------------------------------------------ replies

reply_fields = st.fixed_dictionaries({
    "a": st.integers(0, 1),
    "o": st.sampled_from(["off", "cut", "coag"]),
    "r": st.integers(0, MAX_ON_MS),
    "g": st.integers(0, 0xFFFF),
    "p": st.integers(0, 1),
    "e": st.sampled_from([c.value for c in EsuCode]),
    "n": st.integers(0, 0xFFFF),
    "b": st.integers(0, 0xFFFF),
    "w": st.integers(0, 0xFFFF),
    "l": st.integers(0, 2**32 - 1),
    "t": st.integers(0, 2**32 - 1),
    "x": st.integers(0, 0xFF),
})


@given(st.integers(0, 2**32 - 1), st.sampled_from(list(EsuCode)), reply_fields)
def test_parse_reply_reads_back_every_field(
    seq: int, verdict: EsuCode, fields: dict[str, object]
) -> None:
    reply = parse_reply(reply_line(seq, verdict.value, **fields))
    assert reply.seq == seq
    assert reply.verdict is verdict
    assert reply.armed == bool(fields["a"])
    assert (reply.output.value if reply.output else "off") == fields["o"]
    assert (reply.on_left_ms, reply.gap_left_ms, reply.pedal_level) == (
        fields["r"], fields["g"], fields["p"])
    assert reply.pedal_pressed == (fields["p"] == 0)
    assert reply.last_event.value == fields["e"]
    assert (reply.frames_ok, reply.frames_bad, reply.wdt_trips, reply.last_seq,
            reply.uptime_ms, reply.reset_flags) == tuple(fields[k] for k in "nbwltx")


@pytest.mark.parametrize(
    "line",
    [
        reply_line(verdict="MAYBE"),
        reply_line(o="both"),
        reply_line(r=MAX_ON_MS + 1),  # more on-time left than the cap allows
        reply_line(a=2),
        reply_line(e="HUH"),
        reply_line(n="01"),
        reply_line(n=-1),
        reply_line()[:-4] + b"00\n",  # checksum
        reply_line().replace(b",x=1", b""),  # missing field
        reply_line().replace(b"a=0,o=off", b"o=off,a=0"),  # reordered
        encode_frame(1, "OFF"),  # our own request echoed back (a loop-back wiring)
        b"",
    ],
)
def test_parse_reply_rejects_malformed_replies(line: bytes) -> None:
    with pytest.raises(FrameError):
        parse_reply(line)


def test_check_reply_attribution() -> None:
    ok = parse_reply(reply_line(7))
    assert check_reply(ok, 7) is None
    assert "expected 8" in (check_reply(ok, 8) or "")
    refused = parse_reply(reply_line(0, "ECRC"))
    assert "refused our frame 7 as ECRC" in (check_reply(refused, 7) or "")
    boot = parse_reply(reply_line(0, "BOOT", x=8))
    assert "unit reset" in (check_reply(boot, 7) or "")


# ------------------------------------------------------------------------------ config


def test_config_forbids_unknown_keys_and_unsafe_timing() -> None:
    assert EsuSerialConfig(port="/dev/ttyACM0", reply_timeout="60 ms").reply_timeout == 0.06
    with pytest.raises(ValidationError, match="extra"):
        EsuSerialConfig(port="x", baudrate=9600)  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="keepalive_period"):
        EsuSerialConfig(port="x", keepalive_period="80 ms")
    with pytest.raises(ValidationError, match="on_ms"):
        EsuSerialConfig(port="x", on_ms=MAX_ON_MS + 1)
    with pytest.raises(ValidationError, match="host_refresh_timeout"):
        EsuSerialConfig(port="x", host_refresh_timeout="250 ms")


# ------------------------------------------------------------------------------ the driver


def test_driver_on_a_loopback_port_refuses_to_connect() -> None:
    """``loop://`` echoes our own frames: the driver must not take them for replies."""
    esu = EsuSerial(EsuSerialConfig(port="loop://", connect_timeout=0.2))
    with pytest.raises(EsuNotConnectedError, match="did not confirm OFF"):
        esu.connect()
    assert not esu.is_connected
    assert esu.state().value.fault == "not connected"


Responder = Callable[[int, tuple[str, ...]], bytes]


class ScriptedPort:
    """Answers each request frame with ``responder(seq, fields)`` (bytes, possibly none)."""

    def __init__(self, responder: Responder) -> None:
        self.timeout: float | None = 0.01
        self.responder = responder
        self.frames: list[tuple[str, ...]] = []
        self._pending = b""
        self._lock = threading.Lock()

    @property
    def in_waiting(self) -> int:
        return 0

    def write(self, data: bytes, /) -> int:
        fields = decode_frame(data)
        with self._lock:
            self.frames.append(fields[1:])
            self._pending += self.responder(int(fields[0]), fields[1:])
        return len(data)

    def read(self, size: int = 1, /) -> bytes:
        with self._lock:
            out, self._pending = self._pending[:size], self._pending[size:]
        return out

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        with self._lock:
            line, sep, rest = self._pending.partition(expected)
            if not sep:
                out, self._pending = self._pending, b""
                return out
            self._pending = rest
            return line + sep

    def reset_input_buffer(self) -> None:
        self._pending = b""

    def close(self) -> None:
        pass


def _obedient(seq: int, fields: tuple[str, ...]) -> bytes:
    command = fields[0]
    output = fields[1] if command == "ON" else "off"
    return reply_line(seq, a=int(command == "ARM"), o=output)


def _driver(responder: Responder) -> tuple[EsuSerial, ScriptedPort, list[str]]:
    port = ScriptedPort(responder)
    faults: list[str] = []

    def factory(config: EsuSerialConfig) -> SerialPort:
        return port

    esu = EsuSerial(EsuSerialConfig(port="scripted://", keepalive_period="50 ms",
                                    reply_timeout="10 ms"),
                    on_fault=faults.append, port_factory=factory)
    return esu, port, faults


def test_driver_sends_off_first_then_arm_and_on() -> None:
    esu, port, faults = _driver(_obedient)
    with esu:
        esu.on(EnergyMode.COAG)
        assert esu.state().value.on
        assert esu.state().value.mode is EnergyMode.COAG
        esu.keep_alive()
    assert port.frames[0] == ("OFF",)
    assert ("ARM",) in port.frames
    assert ("ON", "coag", "1000") in port.frames
    assert port.frames[-1] == ("OFF",), "close() switches off"
    assert faults == []


@pytest.mark.parametrize(
    ("name", "misbehaviour", "fault"),
    [
        ("silent", lambda seq, f: b"", "no reply to ON"),
        ("wrong seq", lambda seq, f: reply_line(seq + 1, o="cut"), "expected"),
        ("garbled", lambda seq, f: reply_line(seq, o="cut")[:-3] + b"ZZ\n", "bad reply"),
        ("stays off", lambda seq, f: reply_line(seq, o="off"), "not confirmed"),
        ("refuses our frame", lambda seq, f: reply_line(0, "ECRC"), "refused our frame"),
    ],
)
def test_a_bad_reply_to_on_is_a_fault_that_reaches_the_supervisor_and_forces_off(
    name: str, misbehaviour: Responder, fault: str
) -> None:
    def responder(seq: int, fields: tuple[str, ...]) -> bytes:
        return misbehaviour(seq, fields) if fields[0] == "ON" else _obedient(seq, fields)

    esu, port, faults = _driver(responder)
    esu.connect()
    try:
        with pytest.raises(EsuError, match=fault):
            esu.on(EnergyMode.CUT)
        assert len(faults) == 1, name
        assert fault in faults[0], name
        assert esu.state().value.fault == faults[0]
        on_at = port.frames.index(("ON", "cut", "1000"))
        after = [f for f in port.frames[on_at + 1:] if f != ("STATUS",)]
        assert after[:1] == [("OFF",)], "an OFF follows the failed switch-on"
        with pytest.raises(EsuError, match="fault"):
            esu.keep_alive()
        with pytest.raises(EsuError, match="fault"):
            esu.on(EnergyMode.CUT)
    finally:
        esu.close()


def test_a_unit_reset_seen_by_the_driver_is_a_fault() -> None:
    boots = [reply_line(0, "BOOT", x=8)]

    def responder(seq: int, fields: tuple[str, ...]) -> bytes:
        return boots.pop() if fields[0] == "STATUS" and boots else _obedient(seq, fields)

    esu, _, faults = _driver(responder)
    esu.connect()
    try:
        # The first STATUS (the keep-alive thread's or this one) is answered by a BOOT.
        with contextlib.suppress(EsuError):
            esu.clear_fault()
        assert faults
        assert "unit reset" in faults[0]
    finally:
        esu.close()


def test_reply_dataclass_flags() -> None:
    reply = EsuReply(1, EsuCode.OK, False, None, 0, 0, 0, EsuCode.OK, 0, 0, 0, 1, 0, 1)
    assert reply.ok
    assert reply.pedal_pressed
