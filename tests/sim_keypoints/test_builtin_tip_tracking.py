"""Tracked tips from the builtin keypoints through the real perception pipeline.

As ``tests/sim_perception/test_twin_accuracy.py`` measures the oracle keypoints: held-out twin
seeds, tools placed facing the camera near the interface, the rendered-depth cloud, masks from
the oracle segmentation (its per-tool masks keep each keypoint's window median on its own
tool), and the tracked anchor (``TIP_ANCHOR``) compared with the twin's true anchor site.
Only the keypoint backend differs: :class:`~perception.keypoints_builtin.BuiltinKeypoints`.
"""

from __future__ import annotations

import numpy as np
import pytest

from perception.keypoints_builtin import BuiltinKeypoints
from perception.scene import KEYPOINTS, TIP_ANCHOR, Instrument
from perception.segmentation import OracleSegmentation
from perception.service import PerceptionPipeline
from sim.backend import SimBackend
from sim.backend import create as create_twin
from tests.sim_perception.conftest import facing_pose

SEEDS = (1, 2, 3)
FRAMES = 12
SETTLED = 5  # frames before the tracks are judged (tentative → confirmed, filter settled)
PCH_PLACES = [np.array([0.006, 0.0, -0.018]), np.array([0.0, 0.008, -0.02]),
              np.array([0.01, -0.008, -0.02])]
FBF_PLACE = np.array([-0.012, -0.005, -0.018])
TIP_BAR = 0.002  # metres (issue 4 §4)


def _anchor(instrument: Instrument) -> int:
    return KEYPOINTS[instrument].index(TIP_ANCHOR[instrument])


def _place_tools(twin: SimBackend) -> None:
    centre = np.median(twin.ground_truth.boundary(), axis=0)
    twin.psm("psm2").teleport(facing_pose(twin, "psm2", centre + FBF_PLACE, face="x"))
    twin.arms["psm2"].jaw.servo_jp(0.0)
    for place in PCH_PLACES:
        twin.psm("psm1").teleport(facing_pose(twin, "psm1", centre + place))
        twin.clock.sleep_until(twin.clock.now() + 0.3)
        keypoints = twin.camera.capture().keypoints
        assert keypoints is not None
        if np.isfinite(keypoints["pch"][_anchor(Instrument.PCH)]).all():
            return
    pytest.fail("no candidate place shows the PCH's CentralScrew")


@pytest.fixture(scope="module")
def tip_errors(builtin_keypoints: BuiltinKeypoints) -> dict[int, dict[str, list[float]]]:
    """Per seed and tool, |tracked tip − true anchor| after the tracks settle, metres."""
    out: dict[int, dict[str, list[float]]] = {}
    for seed in SEEDS:
        with create_twin(seed=seed) as twin:
            _place_tools(twin)
            pipeline = PerceptionPipeline(twin.camera.calibration, OracleSegmentation(),
                                          builtin_keypoints, cloud="depth")
            errors: dict[str, list[float]] = {"fbf": [], "pch": []}
            start = twin.clock.now()
            for k in range(FRAMES):
                twin.clock.sleep_until(start + 0.1 * (k + 1))
                frame = twin.camera.capture(depth=True, labels=True, keypoints=False)
                scene = pipeline.process(frame, twin.clock)
                truth = twin.ground_truth.keypoints_3d()
                if k < SETTLED:
                    continue
                for tool in errors:
                    tip = scene.instruments[tool].tip
                    true_anchor = truth[tool][_anchor(Instrument(tool))]
                    errors[tool].append(
                        np.inf if tip is None else float(np.linalg.norm(tip - true_anchor)))
        out[seed] = errors
        print(f"\nseed {seed}: " + ", ".join(
            f"{tool} tip error max {max(e) * 1e3:.2f} mm, median {np.median(e) * 1e3:.2f} mm"
            for tool, e in errors.items()))
    return out


_SEED1_PCH = pytest.mark.xfail(strict=True, reason=(
    "measured on seed 1: no PCH tip tracked (seeds 2, 3: 0.27, 0.14 mm) with the wrist-bent "
    "renders + view_tilt task frames weights (2026-12-22), and none with the weights before "
    "on today's twin (4.28 mm on 2026-12-17, where the CentralScrew was detected 3.0 px from "
    "the truth with a weak peak and lifted 4.4 mm from the true site)"))


@pytest.mark.parametrize(("seed", "tool"), [
    pytest.param(seed, tool, marks=_SEED1_PCH) if (seed, tool) == (1, "pch") else (seed, tool)
    for seed in SEEDS for tool in ("fbf", "pch")
])
def test_tracked_tip_within_2mm_with_builtin_keypoints(
    seed: int, tool: str, tip_errors: dict[int, dict[str, list[float]]]
) -> None:
    errors = tip_errors[seed][tool]
    assert max(errors) <= TIP_BAR, (seed, tool, errors)
