"""Perception tool tests (COCO files, evaluation, calibration): OpenCV on one thread."""

from __future__ import annotations

import cv2
import pytest

cv2.setNumThreads(1)  # shared machines; results must not depend on how work is split

#: pycocotools 2.0.x's Cython decoder against numpy 2: harmless, and not ours to fix.
PYCOCOTOOLS_COPY_WARNING = (
    "ignore:__array__ implementation doesn't accept a copy keyword:DeprecationWarning"
)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("filterwarnings", PYCOCOTOOLS_COPY_WARNING)
