"""Fixtures for the firmware tests: build once per session, one emulator per test.

The firmware and the harness are built with their own Makefiles (``make`` is a no-op when they
are up to date). Without the toolchain (avr-gcc, Debian's simavr libraries: see
``scripts/system-deps.sh``) the folder is skipped with the reason; a build that fails with the
toolchain present is an error, never a skip.
"""

from __future__ import annotations

import fcntl
import shutil
import subprocess
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.firmware.emulator import FIRMWARE, FIRMWARE_TIMING, HARNESS, Emulator


def _missing_toolchain() -> str | None:
    missing = [tool for tool in ("make", "avr-gcc", "cc") if shutil.which(tool) is None]
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        missing.append("simavr headers (libsimavr-dev)")
    if not any(Path(d, "libelf.so").exists()
               for d in ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib")):
        missing.append("libelf-dev")
    if missing:
        return ("firmware toolchain not installed: " + ", ".join(missing)
                + " (run `sudo bash scripts/system-deps.sh`)")
    return None


@dataclass(frozen=True)
class Builds:
    default: Path
    compat: Path
    test_hooks: Path
    harness: Path


def _make(*args: str) -> None:
    result = subprocess.run(["make", "-s", *args], capture_output=True, text=True, check=False)
    if result.returncode != 0:
        pytest.fail(f"make {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}")


@pytest.fixture(scope="session")
def builds() -> Builds:
    reason = _missing_toolchain()
    if reason is not None:
        pytest.skip(reason)
    esu = FIRMWARE / "esu"
    # One build at a time: pytest-xdist workers each run this session fixture, and two makes
    # writing the same objects at once would link a torn image.
    (esu / "build").mkdir(exist_ok=True)
    with (esu / "build" / ".lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        _make("-C", str(esu))
        _make("-C", str(esu), "COMPAT=1")
        _make("-C", str(esu), "TEST_HOOKS=1")
        _make("-C", str(FIRMWARE / "test"))
    return Builds(esu / "esu.elf", esu / "esu-compat.elf", esu / "esu-testhooks.elf", HARNESS)


@pytest.fixture
def start_emulator(builds: Builds) -> Iterator[Callable[[Path], Emulator]]:
    started: list[Emulator] = []

    def start(elf: Path) -> Emulator:
        emulator = Emulator(elf).start()
        started.append(emulator)
        return emulator

    yield start
    for emulator in started:
        emulator.stop()


@pytest.fixture
def emulator(builds: Builds, start_emulator: Callable[[Path], Emulator]) -> Emulator:
    """The default (framed protocol) firmware, running."""
    return start_emulator(builds.default)


@pytest.fixture
def measured(request: pytest.FixtureRequest) -> Iterator[dict[str, str]]:
    """Figures a test measured, for the run's summary (printed by ``tests/conftest.py``). They
    travel on the test's report (``user_properties``), which pytest-xdist carries from its
    workers to the summary."""
    figures: dict[str, str] = {}
    yield figures
    request.node.user_properties.extend((FIRMWARE_TIMING, item) for item in figures.items())

