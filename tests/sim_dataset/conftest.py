"""Twin dataset tests: a 4-frame export of held-out seeds 0–3, shared by the module's tests."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import pytest

from sim.dataset_cli import ExportSummary, export_dataset

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer: the machines are shared
cv2.setNumThreads(1)


def pytest_configure(config: pytest.Config) -> None:
    # pycocotools 2.0.x's Cython decoder against numpy 2: harmless, and not ours to fix.
    config.addinivalue_line(
        "filterwarnings",
        "ignore:__array__ implementation doesn't accept a copy keyword:DeprecationWarning",
    )


@pytest.fixture(scope="session")
def mini_dataset(tmp_path_factory: pytest.TempPathFactory) -> ExportSummary:
    """Seeds 0–3, one frame each, at least one attachment released (liver bed in every frame)."""
    out: Path = tmp_path_factory.mktemp("twin_coco")
    return export_dataset(out, frames=4, seed=0, min_released=1)
