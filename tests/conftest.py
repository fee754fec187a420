"""Hooks for the whole suite.

A folder's own ``conftest.py`` is read only by the processes that collect its tests; under
pytest-xdist those are the workers, not the process that writes the summary. So hooks that
report across the run live here, at the top of ``testpaths``.
"""

from __future__ import annotations

from typing import Any

from tests.firmware.emulator import FIRMWARE_TIMING


def pytest_terminal_summary(terminalreporter: Any) -> None:
    figures = [value for reports in terminalreporter.stats.values() for report in reports
               for key, value in getattr(report, "user_properties", ())
               if key == FIRMWARE_TIMING]
    if figures:
        terminalreporter.section("ESU firmware timing (simulated time, from the harness)")
        for name, value in dict(figures).items():
            terminalreporter.write_line(f"{name}: {value}")
