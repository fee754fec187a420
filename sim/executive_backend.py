"""The twin as an executive backend (``backend: {type: sim}`` in a run config).

``create(options, seed)`` is the ``surgex.backends`` entry point. Options:

* ``config``: path of the twin's settings (default ``config/sim.yaml``);
* ``bias_mm``: overrides the PSMs' kinematic bias (the paper's ablation, ``--bias-mm``).

The Scene source is not part of the twin: the perception service runs on the twin's camera.
Until it lands, runs on this backend have no perception (``perception`` is ``None``), and
guards that need a Scene fail, loudly.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict

from executive.clock import Clock
from executive.devices.interfaces import Arm, EnergyUnit
from executive.geometry import Pose
from perception.scene import SceneSource, StereoCamera
from sim.backend import DEFAULT_CONFIG, SimBackend
from sim.backend import create as create_twin
from sim.config import SimConfig, load_config


class SimBackendOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    config: Path = DEFAULT_CONFIG
    bias_mm: float | None = None


class SimRunBackend:
    """Adapts :class:`SimBackend` to :class:`executive.backend.Backend`."""

    hardware = False
    notice = ""

    def __init__(self, twin: SimBackend, perception: SceneSource | None = None) -> None:
        self.twin = twin
        self._perception = perception

    @property
    def clock(self) -> Clock:
        return self.twin.clock

    @property
    def arms(self) -> Mapping[str, Arm]:
        return self.twin.arms

    @property
    def registrations(self) -> Mapping[str, Pose]:
        return self.twin.registrations

    @property
    def energy_unit(self) -> EnergyUnit:
        return self.twin.energy_unit

    @property
    def camera(self) -> StereoCamera:
        return self.twin.camera

    @property
    def perception(self) -> SceneSource | None:
        return self._perception

    def extras(self) -> Mapping[str, Any]:
        return {"ground_truth": self.twin.ground_truth, "world": self.twin.world}

    def close(self) -> None:
        self.twin.close()


def load_sim_config(options: SimBackendOptions) -> SimConfig:
    config = load_config(options.config) if Path(options.config).exists() else SimConfig()
    if options.bias_mm is not None:
        data = config.model_dump()
        data["psm"]["bias_translation"] = options.bias_mm * 1e-3
        config = SimConfig.model_validate(data)
    return config


def create(options: Mapping[str, Any], seed: int) -> SimRunBackend:
    parsed = SimBackendOptions.model_validate(dict(options))
    return SimRunBackend(create_twin(load_sim_config(parsed), seed))
