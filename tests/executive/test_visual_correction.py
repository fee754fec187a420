"""Visual correction: a tracked tip corrects the kinematic bias (the paper's ablation)."""

from __future__ import annotations

import numpy as np
import pytest
from py_trees.common import Status
from pydantic import BaseModel, ConfigDict

from executive import registry
from executive.geometry import Pose
from executive.skill import Skill
from executive.supervisor import RunState
from executive.testing import Rig

BIAS = np.array([0.003, -0.001, 0.0])  # 3.2 mm, in the (translation-only) registration's axes
TARGET = np.array([0.015, 0.004, 0.095])


class ServoToParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    arm: str = "psm1"


class ServoTo(Skill[ServoToParams]):
    """Servo the true tool point to TARGET, with whatever correction the run has."""

    Params = ServoToParams
    motion = True

    def on_tick(self) -> Status:
        arm = self.arm(self.params.arm)
        if arm.correction is not None and not arm.correction.state.converged:
            return Status.RUNNING  # wait for the estimate before moving
        target = arm.measured_cp().with_position(TARGET)
        if np.linalg.norm(arm.true_pose().position - TARGET) < 1e-4:
            return self.succeed()
        arm.servo_to(target, max_speed=0.01)
        return Status.RUNNING


TREE = """
name: t
version: 1
root:
  timeout:
    duration: 20 s
    child: {skill: servo_to}
"""


def reach(visual_correction: bool) -> float:
    with registry.skills.temporarily("servo_to", ServoTo):
        rig = Rig.from_yaml(TREE, bias={"psm1": Pose.from_translation(BIAS)},
                            visual_correction=visual_correction)
        rig.start().tick_until(lambda r: r.state.terminal, max_ticks=400)
    true_tip = rig.drivers["psm1"].to_camera(rig.arms["psm1"].true_cp()).position
    assert rig.state in (RunState.SUCCEEDED, RunState.FAILED)
    return float(np.linalg.norm(true_tip - TARGET))


def test_the_bias_estimate_converges_to_the_arm_bias() -> None:
    with registry.skills.temporarily("servo_to", ServoTo):
        rig = Rig.from_yaml(TREE, bias={"psm1": Pose.from_translation(BIAS)})
        rig.start().tick(30)
    state = rig.runtime.visual["psm1"].state
    assert state.converged
    # vision sees the tool at true = measured - bias, so the estimate (tracked - kinematic) is -bias
    np.testing.assert_allclose(state.bias, -BIAS, atol=2e-4)


def test_with_correction_the_true_tip_reaches_the_target() -> None:
    assert reach(visual_correction=True) < 3e-4


def test_without_correction_the_true_tip_misses_by_the_bias() -> None:
    assert reach(visual_correction=False) == pytest.approx(np.linalg.norm(BIAS), abs=3e-4)
