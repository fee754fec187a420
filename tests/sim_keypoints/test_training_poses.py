"""The keypoint network's training renders bend the tools' wrists (sim/train_kpt_cli.py).

``align``'s ``view_tilt`` turns the hook up to 40° off the line from the arm's remote centre;
renders with the tool axis on that line taught the network a hook it never sees turned.
"""

from __future__ import annotations

import math

import numpy as np

from executive.geometry import Pose
from sim.backend import create
from sim.psm import SimPSM
from sim.train_kpt_cli import MAX_WRIST_BEND, WRIST_BEND_PROBABILITY, _bend_wrists


def _off_rcm_line(arm: SimPSM) -> float:
    """Angle (rad) between the tool's z axis and the line from the RCM to the tool point."""
    pose = arm.true_pose_world
    line = pose.position - arm.base_in_world.position
    cosine = float(pose.rotation[:, 2] @ line) / float(np.linalg.norm(line))
    return math.acos(min(1.0, max(-1.0, cosine)))


def test_wrists_are_bent_in_about_half_the_frames_by_up_to_the_largest_bend() -> None:
    rng = np.random.default_rng(7)
    bends: list[float] = []
    with create(seed=0) as twin:
        world = twin.world
        for _ in range(40):
            for tool, arm in (("fbf", world.fbf), ("pch", world.pch)):
                tip = world.anatomy.centre + [0.0, 0.0, 0.01]
                axis = tip - arm.base_in_world.position
                z = axis / np.linalg.norm(axis)
                x = np.cross([0.0, 1.0, 0.0], z)
                x /= np.linalg.norm(x)
                world.set_tool_pose_world(tool, Pose(tip, np.column_stack([x, np.cross(z, x), z])))
            _bend_wrists(twin, rng)
            for arm in (world.fbf, world.pch):
                # the tip stays where it was; only the wrist turns
                assert np.allclose(arm.true_pose_world.position, tip, atol=1e-9)
                bends.append(_off_rcm_line(arm))
    bent = np.asarray(bends) > math.radians(0.5)
    assert abs(bent.mean() - WRIST_BEND_PROBABILITY) <= 0.2, bent.mean()
    assert max(bends) <= MAX_WRIST_BEND + 1e-6
    assert max(bends) >= math.radians(30.0)  # view_tilt's range is covered
