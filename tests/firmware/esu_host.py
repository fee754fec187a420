"""A host process for the crash tests: the real driver, energy on, refreshing until killed.

    python -m tests.firmware.esu_host <pty> <cut|coag> [crash]

Prints ``ON`` once the unit confirmed the activation, then keeps calling ``keep_alive`` the way
the energy controller does, until it is stopped or killed from outside; with ``crash``, it
reads a line from stdin and then dies of an unhandled exception without closing the driver
(the atexit hook is what switches off).
"""

from __future__ import annotations

import sys
import threading

from executive.devices.esu_serial import EsuSerial, EsuSerialConfig
from executive.devices.interfaces import EnergyMode


class HostCrash(RuntimeError):
    """The executive failing with energy on."""


def main(port: str, mode: str, crash: bool) -> None:
    esu = EsuSerial(EsuSerialConfig(port=port))
    esu.connect()
    esu.on(EnergyMode(mode))
    print("ON", flush=True)
    if crash:
        sys.stdin.readline()
        raise HostCrash("an executive bug with energy on")
    tick = threading.Event()
    while True:
        esu.keep_alive()
        tick.wait(0.02)  # the executive's tick period


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:] == ["crash"])
