"""Perception tests: make the repository importable without installing it, on one thread.

OpenCV's own thread pool is limited to one thread: the machines these tests run on are shared,
and results must not depend on how work is split.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:  # the package may not be pip-installed yet
    sys.path.insert(0, str(REPO))

cv2.setNumThreads(1)
