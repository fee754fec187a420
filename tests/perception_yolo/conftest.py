"""YOLO ONNX backend tests: both engines, one OpenCV thread (the machines are shared)."""

from __future__ import annotations

import importlib.util
from typing import cast

import cv2
import pytest

from perception.yolo_onnx import EngineName

cv2.setNumThreads(1)

HAVE_ORT = importlib.util.find_spec("onnxruntime") is not None
ENGINES = [
    "opencv",
    pytest.param("onnxruntime", marks=pytest.mark.skipif(
        not HAVE_ORT, reason="onnxruntime is not installed (optional engine)")),
]


@pytest.fixture(params=ENGINES)
def engine(request: pytest.FixtureRequest) -> EngineName:
    """Each inference engine the backends support (onnxruntime only when installed)."""
    return cast(EngineName, request.param)
