"""The real host driver against the real firmware, in simavr, through a pty (DESIGN §8.8–8.10).

Every timing claim is measured on the harness's simulated clock (cycles / 16 MHz), which the
harness paces to the wall clock; the figures are printed at the end of the run. Bounds:

* link watchdog: output low ≤ 200 ms + 2 ms (tick phase and one frame at 115200 baud) after
  the '\\n' of the last valid frame entered the UART;
* on-time cap: the output lasts the ON argument, within the 1 ms tick;
* off gap: no ON edge sooner than 200 ms after the previous off edge.
"""

from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import serial

from executive.devices.esu_serial import (
    EsuCode,
    EsuError,
    EsuRefused,
    EsuReply,
    EsuSerial,
    EsuSerialConfig,
    SerialPort,
    encode_frame,
    open_serial_port,
    parse_reply,
)
from executive.devices.interfaces import EnergyMode, EnergyUnit
from tests.firmware.conftest import Builds
from tests.firmware.emulator import ROOT, Emulator

WATCHDOG_US = 200_000
TICK_US = 1_000  # the firmware's safety tick
#: simavr's UART moves a byte every ~195 µs at this setting (it models the line at half the
#: U2X rate), so "one frame" on the emulated wire is up to 49 bytes of that.
BYTE_US = 200
FRAME_US = 49 * BYTE_US
SLACK_US = TICK_US + FRAME_US


class RecordingEsu(EsuSerial):
    """The real driver, with the faults its ``on_fault`` callback received."""

    def __init__(self, config: EsuSerialConfig) -> None:
        self.reported_faults: list[str] = []
        super().__init__(config, on_fault=self.reported_faults.append)


@pytest.fixture
def driver_factory(emulator: Emulator) -> Iterator[Callable[..., RecordingEsu]]:
    made: list[RecordingEsu] = []

    def make(**overrides: Any) -> RecordingEsu:
        esu = RecordingEsu(EsuSerialConfig(port=emulator.pty, **overrides))
        made.append(esu)
        return esu

    yield make
    for esu in made:
        esu.close()


class RawLink:
    """The wire protocol by hand (the driver's pure framing functions, no driver logic)."""

    def __init__(self, emulator: Emulator, baud: int = 115200) -> None:
        self.port = _open_quiet(emulator, baud)

    def send_bytes(self, data: bytes) -> EsuReply:
        self.port.write(data)
        return self.read_reply()

    def send(self, seq: int, command: str, *args: str) -> EsuReply:
        return self.send_bytes(encode_frame(seq, command, *args))

    def read_reply(self) -> EsuReply:
        while True:
            line = self.port.read_until(b"\n", 256)
            assert line.endswith(b"\n"), f"no reply (got {line!r})"
            reply = parse_reply(line)
            if reply.verdict is not EsuCode.BOOT:
                return reply

    def close(self) -> None:
        self.port.close()


@pytest.fixture
def raw(emulator: Emulator) -> Iterator[RawLink]:
    link = RawLink(emulator)
    yield link
    link.close()


def _open_quiet(emulator: Emulator, baud: int) -> serial.Serial:
    """A raw port on the emulator once the firmware's boot line is out and read (opening a port
    mid-line loses the start of that line, as on real hardware)."""
    emulator.wait_line("TX", "BOOT")
    port = serial.Serial(emulator.pty, baud, timeout=0.05)
    while port.read_until(b"\n"):
        pass  # poll until the line is quiet: each read ends at its 50 ms timeout
    port.timeout = 0.5
    return port


def _watchdog_delay(emulator: Emulator, on_after: int) -> tuple[int, int]:
    """(delay from the last frame to the off edge, off edge time), both µs of sim time."""
    off = emulator.wait_pin(after=on_after, cut=False, coag=False, timeout=2.0)
    last = emulator.last_rx_before(off.t_us)
    return off.t_us - last.t_us, off.t_us


# ------------------------------------------------------------------------------ driver basics


def test_driver_sends_off_first_and_switches_both_modes_round_trip(
    emulator: Emulator, driver_factory: Callable[..., RecordingEsu]
) -> None:
    esu = driver_factory()
    assert isinstance(esu, EnergyUnit)
    esu.connect()
    first = emulator.wait_line("RX", r"\$", timeout=1.0)
    assert ",OFF*" in first.text, f"first frame was {first.text!r}, not OFF"

    for mode, pin in ((EnergyMode.CUT, "cut"), (EnergyMode.COAG, "coag")):
        _, lines = emulator.snapshot()
        start = lines[-1].t_us
        esu.on(mode)
        on = emulator.wait_pin(after=start, **{pin: True})
        state = esu.state().value
        assert (state.on, state.mode, state.fault) == (True, mode, None)
        esu.keep_alive()
        esu.off()
        off = emulator.wait_pin(after=on.t_us, cut=False, coag=False)
        assert not esu.state().value.on
        assert off.t_us > on.t_us
        assert not (on.cut and on.coag), "never both outputs at once"
        # The off gap (200 ms) must pass before the next ON: poll the unit's own report.
        emulator.wait_for(lambda: True if (r := esu.last_reply) is not None
                          and r.gap_left_ms == 0 else None, timeout=1.0)
    assert esu.faults == ()
    esu.close()
    assert not esu.is_connected


def test_keepalive_thread_holds_the_link_and_close_switches_off(
    emulator: Emulator, driver_factory: Callable[..., RecordingEsu]
) -> None:
    esu = driver_factory()
    esu.connect()
    esu.on(EnergyMode.CUT)
    on = emulator.wait_pin(cut=True)
    # Refresh as the controller does; the link stays up past several watchdog periods
    # only because the thread's STATUS frames keep arriving at ≤ 50 ms.
    def enough_statuses() -> int | None:
        esu.keep_alive()
        n = sum(1 for e in emulator.lines
                if e.direction == "RX" and "STATUS" in e.text and e.t_us > on.t_us)
        return n if n >= 8 else None

    statuses = emulator.wait_for(enough_statuses, timeout=2.0)
    assert statuses >= 8
    rx = [e.t_us for e in emulator.snapshot()[1] if e.direction == "RX" and e.t_us > on.t_us]
    gaps = [b - a for a, b in itertools.pairwise(rx)]
    assert max(gaps) <= 50_000 + SLACK_US, f"keep-alive gap {max(gaps)} µs"
    assert emulator.snapshot()[0][-1].cut, "energy must still be on: the link was alive"
    esu.close()  # the context of an orderly exit: OFF, then the port closes
    off = emulator.wait_pin(after=on.t_us, cut=False)
    assert off.t_us - on.t_us < 1_000_000, "close switched off before the cap did"


# ------------------------------------------------------------------------------ safeguards


def test_watchdog_cuts_energy_when_the_host_process_hangs(
    emulator: Emulator, measured: dict[str, str]
) -> None:
    host = _start_host(emulator, "cut")
    try:
        on = emulator.wait_pin(cut=True, timeout=10.0)
        os.kill(host.pid, signal.SIGSTOP)  # a hung executive: no frame leaves it any more
        delay, _ = _watchdog_delay(emulator, on.t_us)
    finally:
        host.kill()
        host.wait()
    measured["watchdog (host SIGSTOP)"] = f"{delay / 1000:.3f} ms after the last frame"
    assert WATCHDOG_US - TICK_US <= delay <= WATCHDOG_US + SLACK_US


def test_sigkill_of_the_host_mid_on_ends_with_the_pin_low_within_the_watchdog_time(
    emulator: Emulator, driver_factory: Callable[..., RecordingEsu], measured: dict[str, str]
) -> None:
    host = _start_host(emulator, "coag")
    on = emulator.wait_pin(coag=True, timeout=10.0)
    host.send_signal(signal.SIGKILL)
    host.wait()
    delay, off_t = _watchdog_delay(emulator, on.t_us)
    measured["watchdog (host SIGKILL)"] = f"{delay / 1000:.3f} ms after the last frame"
    assert delay <= WATCHDOG_US + SLACK_US
    assert off_t - on.t_us < 1_000_000, "the watchdog, not the on-time cap, cut the energy"

    # The next host session resynchronises its sequence numbers and sees what happened.
    esu = driver_factory()
    esu.connect()
    reply = esu.last_reply
    assert reply is not None
    assert reply.output is None
    assert reply.wdt_trips >= 1  # (its last event is the ESEQ of the resynchronisation)
    assert esu.state().value.fault is None, "history before connect is not a fault"


def test_an_unhandled_exception_in_the_host_switches_off_at_exit_before_the_watchdog(
    emulator: Emulator, measured: dict[str, str]
) -> None:
    host = _start_host(emulator, "cut", "crash")
    on = emulator.wait_pin(cut=True, timeout=10.0)
    _, err = host.communicate("\n", timeout=10)
    assert host.returncode != 0
    assert "HostCrash" in err
    off = emulator.wait_pin(after=on.t_us, cut=False)
    last = emulator.last_rx_before(off.t_us)
    assert ",OFF*" in last.text, f"the atexit hook's OFF switched off, not {last.text!r}"
    measured["off after an unhandled host exception (atexit)"] = (
        f"{(off.t_us - last.t_us) / 1000:.3f} ms after the OFF frame")
    assert off.t_us - last.t_us < 20_000


def test_on_time_cap_ends_an_activation_the_host_keeps_refreshing(
    emulator: Emulator, driver_factory: Callable[..., RecordingEsu], measured: dict[str, str]
) -> None:
    esu = driver_factory()  # on_ms defaults to the firmware's maximum, 1000 ms
    esu.connect()
    esu.on(EnergyMode.CUT)
    on = emulator.wait_pin(cut=True)

    def refreshed_until_off() -> object | None:
        esu.keep_alive()  # the executive is alive and still asking
        pins = [p for p in emulator.pins if p.t_us > on.t_us and not p.cut]
        return pins[0] if pins else None

    off = emulator.wait_for(refreshed_until_off, timeout=3.0)
    assert isinstance(off, type(on))
    duration = off.t_us - on.t_us
    measured["on-time cap (ON,cut,1000)"] = f"{duration / 1000:.3f} ms"
    assert 999_000 <= duration <= 1_001_000
    emulator.wait_for(lambda: esu.last_reply if esu.last_reply and
                      esu.last_reply.output is None else None, timeout=1.0)
    assert not esu.state().value.on
    assert esu.faults == (), "the cap is an expected end, not a fault"
    assert esu.last_reply is not None
    assert esu.last_reply.last_event is EsuCode.CAP


def test_on_argument_above_the_cap_is_refused(emulator: Emulator, raw: RawLink) -> None:
    assert raw.send(1, "ARM").ok
    reply = raw.send(2, "ON", "cut", "1001")
    assert reply.verdict is EsuCode.EARG
    assert reply.output is None
    assert raw.send(3, "ON", "cut", "0").verdict is EsuCode.EARG
    assert all(not p.energised for p in emulator.snapshot()[0])


def test_minimum_off_gap_is_enforced_by_the_firmware(
    emulator: Emulator, driver_factory: Callable[..., RecordingEsu], measured: dict[str, str]
) -> None:
    esu = driver_factory()
    esu.connect()
    esu.on(EnergyMode.CUT)
    on = emulator.wait_pin(cut=True)
    esu.off()
    off = emulator.wait_pin(after=on.t_us, cut=False)
    after_off = esu.last_reply
    assert after_off is not None
    assert 195 <= after_off.gap_left_ms <= 200, "the OFF reply starts the firmware's gap"
    with pytest.raises(EsuRefused) as refused:
        esu.on(EnergyMode.CUT)
    assert refused.value.code is EsuCode.EGAP
    assert esu.faults == (), "a refusal for the gap is not a fault"

    codes: list[EsuCode] = []

    def retry() -> bool | None:
        try:
            esu.on(EnergyMode.CUT)
        except EsuRefused as exc:
            codes.append(exc.code)
            return None
        return True

    emulator.wait_for(retry, timeout=1.0)
    assert set(codes) <= {EsuCode.EGAP}
    again = emulator.wait_pin(after=off.t_us, cut=True)
    gap = again.t_us - off.t_us
    measured["off gap (earliest ON after OFF)"] = f"{gap / 1000:.3f} ms"
    assert gap >= 200_000
    esu.off()


def test_pedal_interlock_refuses_on_and_cuts_an_activation(
    emulator: Emulator, driver_factory: Callable[..., RecordingEsu]
) -> None:
    esu = driver_factory()
    esu.connect()
    emulator.pedal(True)
    emulator.wait_for(lambda: True if esu.state().value.pedal_pressed else None, timeout=1.0)
    with pytest.raises(EsuRefused) as refused:
        esu.on(EnergyMode.CUT)
    assert refused.value.code is EsuCode.EPEDAL
    assert not any(p.energised for p in emulator.snapshot()[0])
    assert esu.state().value.fault is None

    released = emulator.pedal(False)
    emulator.wait_for(lambda: True if not esu.state().value.pedal_pressed else None, 1.0)
    esu.on(EnergyMode.COAG)
    on = emulator.wait_pin(after=released.t_us, coag=True)
    pressed = emulator.pedal(True)  # the surgeon takes over mid-activation
    off = emulator.wait_pin(after=on.t_us, coag=False)
    assert off.t_us - pressed.t_us <= 1_100, "pedal cut within one tick"
    emulator.wait_for(lambda: True if esu.state().value.pedal_pressed and
                      not esu.state().value.on else None, timeout=1.0)
    assert esu.faults == ()


def test_garbage_truncated_bad_checksum_and_replayed_frames_are_refused_and_change_nothing(
    emulator: Emulator, raw: RawLink
) -> None:
    assert raw.send(10, "ARM").ok
    on = raw.send(11, "ON", "cut", "1000")
    assert on.ok
    assert on.output is EnergyMode.CUT
    emulator.wait_pin(cut=True)

    off_frame = encode_frame(12, "OFF")
    lower_hex = next(f[:-3] + f[-3:].lower() for n in range(12, 100)
                     if (f := encode_frame(n, "OFF"))[-3:] != f[-3:].lower())
    corrupt = off_frame.replace(b"OFF", b"OFG")  # checksum no longer matches
    cases = {
        "garbage": (b"\x00\xffhello world\n", EsuCode.EFRAME),
        "no checksum": (b"$12,OFF\n", EsuCode.EFRAME),
        "bad checksum": (corrupt, EsuCode.ECRC),
        "truncated, then a new frame": (off_frame[:6], EsuCode.EFRAME),
        "replayed seq": (None, EsuCode.ESEQ),  # the last accepted sequence number again
        "old seq": (encode_frame(3, "OFF"), EsuCode.ESEQ),
        "lower-case checksum": (lower_hex, EsuCode.EFRAME),
    }
    bad_before = on.frames_bad
    last = 11  # the last sequence number the firmware accepted
    for name, (frame, code) in cases.items():
        data = frame if frame is not None else encode_frame(last, "OFF")
        reply = raw.send_bytes(data) if not name.startswith("truncated") else None
        if reply is None:
            raw.port.write(data)
            reply = raw.read_reply()  # the next '$' ends the partial frame
        assert reply.verdict is code, name
        assert reply.last_event is code, name
        assert reply.output is EnergyMode.CUT, f"{name} changed the output"
        assert reply.last_seq == last, f"{name} consumed a sequence number"
        if code is not EsuCode.ESEQ:
            assert reply.seq == 0, "an unattributable frame is answered with seq 0"
        else:
            assert reply.seq == int(data[1:].split(b",")[0])
        # A valid frame after each refused one feeds the 200 ms watchdog (only valid frames
        # do, below): on a loaded machine the wall-paced firmware saw the seven cases take
        # longer than that, and the watchdog, rightly, turned the output off.
        last += 1
        keep_alive = raw.send(last, "STATUS")
        assert keep_alive.ok, name
        assert keep_alive.output is EnergyMode.CUT, f"{name} changed the output"
    # The truncated frame's partner: "$" + rest, itself a broken frame, refused too.
    assert raw.send_bytes(off_frame[6:]).verdict is EsuCode.EFRAME
    last += 1
    status = raw.send(last, "STATUS")
    assert status.ok
    assert status.output is EnergyMode.CUT
    assert status.frames_bad == bad_before + len(cases) + 1

    # A truncated frame followed by silence is refused by the frame timeout (20 ms).
    raw.port.write(f"${last + 1},OF".encode())
    timed_out = raw.read_reply()
    assert timed_out.verdict is EsuCode.EFRAME
    assert timed_out.output is EnergyMode.CUT

    # Only valid frames feed the watchdog: garbage every 50 ms does not keep energy on.
    last += 2
    assert raw.send(last, "PING").ok
    pins = emulator.snapshot()[0]
    stop = threading.Event()

    def spam() -> None:
        while not stop.wait(0.05):
            raw.port.write(corrupt)

    spammer = threading.Thread(target=spam)
    spammer.start()
    try:
        off = emulator.wait_pin(after=pins[-1].t_us, cut=False, timeout=2.0)
    finally:
        stop.set()
        spammer.join()
    last_valid = emulator.wait_line("RX", rf"\${last},PING")
    assert off.t_us - last_valid.t_us <= WATCHDOG_US + SLACK_US


def test_a_refused_frame_is_a_fault_the_driver_reports(
    emulator: Emulator, driver_factory: Callable[..., RecordingEsu]
) -> None:
    esu = driver_factory()
    esu.connect()
    # Another writer on the line (a wiring fault, a second host) replays the driver's numbers.
    with serial.Serial(emulator.pty, 115200) as intruder:
        reply = esu.last_reply
        assert reply is not None
        intruder.write(encode_frame(reply.last_seq + 5, "PING"))
        reported = esu.reported_faults
        emulator.wait_for(lambda: reported[:1] or None, timeout=2.0)
    assert esu.state().value.fault == reported[0]
    with pytest.raises(EsuError):
        esu.on(EnergyMode.CUT)
    assert not any(p.energised for p in emulator.snapshot()[0])
    # Out of step with the unit, the driver cannot confirm an OFF, and says so; the firmware
    # watchdog has the output off (it was never on here).
    with pytest.raises(EsuError, match="OFF not confirmed"):
        esu.close()


class _Unpluggable:
    """A real port that a test can 'unplug': every call then fails as a vanished USB device."""

    def __init__(self, port: SerialPort) -> None:
        self._port = port
        self.unplugged = False

    def close(self) -> None:
        self._port.close()

    def __getattr__(self, name: str) -> object:
        if self.unplugged:
            raise serial.SerialException("device disconnected")
        return getattr(self._port, name)


def test_lost_port_is_a_fault_then_the_driver_reconnects_with_off_first(
    emulator: Emulator,
) -> None:
    ports: list[_Unpluggable] = []
    attempts: list[int] = []

    def factory(config: EsuSerialConfig) -> SerialPort:
        attempts.append(len(attempts))
        if len(attempts) == 2:  # the first retry finds the device still gone: back off
            raise serial.SerialException("could not open port: no such device")
        ports.append(_Unpluggable(open_serial_port(config)))
        return ports[-1]  # type: ignore[return-value]

    faults: list[str] = []
    esu = EsuSerial(EsuSerialConfig(port=emulator.pty, reconnect_backoff=0.05),
                    on_fault=faults.append, port_factory=factory)
    try:
        esu.connect()
        esu.on(EnergyMode.CUT)
        on = emulator.wait_pin(cut=True)
        ports[-1].unplugged = True
        off = emulator.wait_pin(after=on.t_us, cut=False)  # the firmware watchdog
        assert off.t_us - emulator.last_rx_before(off.t_us).t_us <= WATCHDOG_US + SLACK_US
        emulator.wait_for(lambda: True if esu.is_connected and len(attempts) >= 3 else None, 3.0)
        assert faults
        assert "serial port failed" in faults[0]
        assert esu.state().value.fault == faults[0], "a reconnect does not clear the fault"
        reconnect = emulator.wait_line("RX", r",OFF\*", after=off.t_us)
        assert reconnect.t_us > off.t_us
        esu.clear_fault()
        assert esu.state().value.fault is None
        emulator.wait_for(lambda: True if (r := esu.last_reply) is not None
                          and r.gap_left_ms == 0 else None, timeout=1.0)
        esu.on(EnergyMode.CUT)
        emulator.wait_pin(after=off.t_us, cut=True)
    finally:
        esu.close()


def test_compat_build_keeps_the_watchdog_and_the_cap(
    builds: Builds, start_emulator: Callable[[Path], Emulator], measured: dict[str, str]
) -> None:
    emulator = start_emulator(builds.compat)
    with _open_quiet(emulator, 57600) as link:
        link.write(b"H\n")
        assert link.read_until(b"\n").startswith(b"H ENARM"), "H needs R first"
        link.write(b"RH\n")  # '\n' is ignored by the firmware; it stamps the RX time
        assert link.read_until(b"\n").startswith(b"R OK")
        assert link.read_until(b"\n").startswith(b"H OK o=1")
        on = emulator.wait_pin(cut=True)
        delay, off_t = _watchdog_delay(emulator, on.t_us)  # the host went silent
        measured["compat watchdog"] = f"{delay / 1000:.3f} ms after the last letter"
        assert delay <= WATCHDOG_US + SLACK_US

        stop = threading.Event()

        def hold() -> None:
            while not stop.wait(0.05):
                link.write(b"RH\n")  # a host that never says L: only the cap ends it
                link.reset_input_buffer()

        holder = threading.Thread(target=hold)
        holder.start()
        try:
            start = emulator.wait_pin(after=off_t, cut=True, timeout=2.0)
            end = emulator.wait_pin(after=start.t_us, cut=False, timeout=2.0)
        finally:
            stop.set()
            holder.join()
        duration = end.t_us - start.t_us
        measured["compat on-time cap"] = f"{duration / 1000:.3f} ms"
        assert 999_000 <= duration <= 1_001_000


def test_hardware_watchdog_resets_a_hung_firmware_with_outputs_low(
    builds: Builds, start_emulator: Callable[[Path], Emulator], measured: dict[str, str]
) -> None:
    emulator = start_emulator(builds.test_hooks)
    link = RawLink(emulator)
    try:
        assert link.send(1, "ARM").ok
        assert link.send(2, "ON", "coag", "1000").ok
        on = emulator.wait_pin(coag=True)
        link.port.write(encode_frame(3, "HANG"))  # interrupts off, endless loop
        off = emulator.wait_pin(after=on.t_us, coag=False)
        hang = emulator.wait_line("RX", r"HANG")
        boot = emulator.wait_line("TX", r"^\$0,BOOT", after=hang.t_us)
        assert parse_reply((boot.text + "\n").encode()).reset_flags & 0x08, "a watchdog reset"
    finally:
        link.close()
    measured["hardware WDT reset after a hang"] = f"{(off.t_us - hang.t_us) / 1000:.3f} ms"
    assert off.t_us - hang.t_us <= 100_000  # WDTO_60MS: 4096 cycles of the 128 kHz oscillator


def _start_host(emulator: Emulator, mode: str, *extra: str) -> subprocess.Popen[str]:
    host = subprocess.Popen(
        [sys.executable, "-m", "tests.firmware.esu_host", emulator.pty, mode, *extra],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True,
    )
    assert host.stdout is not None
    line = host.stdout.readline()
    assert line == "ON\n", f"host process failed to switch on: {line!r}"
    return host
