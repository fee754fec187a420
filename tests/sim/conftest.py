"""Shared helpers for the twin's tests: every test advances simulated time, none sleeps."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from executive.geometry import Pose
from sim.backend import SimBackend, create

#: Tool pointing straight down (tool z = -world z), jaws opening across world x.
DOWN = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@pytest.fixture(scope="module")
def scene() -> Iterator[SimBackend]:
    """One untouched default scene per module, for read-only checks (renders, geometry)."""
    backend = create(seed=0)
    yield backend
    backend.close()


@pytest.fixture
def fresh() -> Iterator[SimBackend]:
    """A scene of its own, for tests that change the world."""
    backend = create(seed=0)
    yield backend
    backend.close()


def advance(backend: SimBackend, duration: float) -> None:
    backend.clock.sleep_until(backend.clock.now() + duration)


def grasp_at(backend: SimBackend, target_world: np.ndarray) -> None:
    """Put the FBF's jaws around ``target_world``, open them, then close them."""
    backend.world.set_tool_pose_world("fbf", Pose(target_world, DOWN))
    jaw = backend.arms["psm2"].jaw
    jaw.servo_jp(np.radians(60.0))
    advance(backend, 0.2)
    jaw.servo_jp(np.radians(-10.0))
    advance(backend, 0.2)


def grasp_target(backend: SimBackend) -> np.ndarray:
    """A gallbladder vertex between the centre line and the boundary, mid-length."""
    a = backend.world.anatomy
    i, j = a.nu // 2, a.nv - 2
    return backend.world.vertex_positions()[i * a.nv + j]


def pull(backend: SimBackend, direction_world: np.ndarray, distance: float) -> None:
    """Pull the FBF by ``distance`` along a world direction, through the Arm API (move_cp)."""
    arm = backend.arms["psm2"]
    start = arm.measured_cp().value
    base = backend.world.fbf.base_in_world.rotation
    d = base.T @ (direction_world / np.linalg.norm(direction_world))
    arm.move_cp(start.with_position(start.position + d * distance))
    advance(backend, distance / 0.02 + 0.5)


def energise(backend: SimBackend, duration: float, period: float = 0.05) -> None:
    """Deliver energy for ``duration`` with keep-alives, as the EnergyController would."""
    from executive.devices.interfaces import EnergyMode

    esu = backend.energy_unit
    esu.on(EnergyMode.CUT)
    t_end = backend.clock.now() + duration
    while backend.clock.now() < t_end - 1e-9:
        esu.keep_alive()
        advance(backend, min(period, t_end - backend.clock.now()))
    esu.off()
