"""Entry point of the twin: ``create(config, seed) -> SimBackend``.

The executive finds this through the ``sim.backend:create`` entry point; nothing in
``executive``, ``skills`` or ``perception`` imports ``sim``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from executive.devices.interfaces import Arm, EnergyUnit
from executive.geometry import Pose
from sim.camera import SimStereoCamera
from sim.clock import SimClock
from sim.config import SimConfig, load_config
from sim.esu import SimEnergyUnit
from sim.ground_truth import GroundTruth
from sim.psm import SimPSM
from sim.world import SimWorld

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "config" / "sim.yaml"


@dataclass
class SimBackend:
    """Everything a run in the twin needs, wired to one world."""

    world: SimWorld
    clock: SimClock
    arms: dict[str, Arm]
    registrations: dict[str, Pose]  # per arm: T_base_camera (ecm_left points → base frame)
    energy_unit: EnergyUnit
    camera: SimStereoCamera
    ground_truth: GroundTruth

    @property
    def esu(self) -> SimEnergyUnit:
        """The concrete ESU (test hooks: ``pedal_pressed``, ``inject_fault``)."""
        return self.world.energy_unit

    def psm(self, name: str) -> SimPSM:
        """The concrete PSM (test hooks: ``inject_fault``, ``teleport``)."""
        return self.world.arms[name]

    def close(self) -> None:
        self.camera.close()
        self.world.close()

    def __enter__(self) -> SimBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def create(config: SimConfig | None = None, seed: int = 0) -> SimBackend:
    """Build the twin for ``seed``; without a config, ``config/sim.yaml`` (or the defaults)."""
    if config is None:
        config = load_config(DEFAULT_CONFIG) if DEFAULT_CONFIG.exists() else SimConfig()
    world = SimWorld(config, seed)
    camera = SimStereoCamera(world)
    registrations = {
        name: arm.base_in_world.inverse() @ camera.pose_world for name, arm in world.arms.items()
    }
    arms: dict[str, Arm] = dict(world.arms)
    return SimBackend(
        world=world,
        clock=SimClock(world),
        arms=arms,
        registrations=registrations,
        energy_unit=world.energy_unit,
        camera=camera,
        ground_truth=GroundTruth(world, camera),
    )
