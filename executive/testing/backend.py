"""The ``fake`` backend: the test kit's devices behind the backend interface.

``surgex run TREE --backend fake`` runs a tree on :class:`FakeArm`\\ s, a
:class:`FakeEnergyUnit` with a 200 ms watchdog and a :class:`ScriptedPerception` that serves a
fresh synthetic Scene (a gently curved boundary about 100 mm in front of the camera) on a
:class:`ManualClock`. Nothing here is a simulation of tissue: it exists to exercise trees, the
supervisor and the safety machinery end to end without the digital twin, and says so.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from executive.clock import ManualClock
from executive.geometry import Pose
from executive.testing.fakes import FakeArm, FakeEnergyUnit, FakeJaw
from executive.testing.scenes import ScriptedPerception, make_scene
from executive.tree.units import Duration, Length
from perception.scene import Scene


class FakeBackendOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    lag: Duration | None = Field(default=0.05, description="first-order arm lag; None: instant")
    bias: Length = Field(default=0.0, ge=0, description="kinematic bias along camera x")
    scene_latency: Duration = Field(default=0.05, ge=0)
    watchdog: Duration = Field(default=0.2, gt=0)


#: Where each arm's base sits relative to the camera (T_base_camera), and where its tip starts
#: in the camera frame: the hook to the right of the view, the forceps to the left.
_BASES = {
    "psm1": (Pose.from_rotvec([0.10, -0.02, 0.05], [0.0, 0.0, 0.3]), [0.02, -0.01, 0.09], "pch"),
    "psm2": (Pose.from_rotvec([-0.10, -0.02, 0.05], [0.0, 0.0, -0.3]), [-0.02, -0.01, 0.09],
             "fbf"),
}


class FakeBackend:
    hardware = False
    notice = ("fake devices from executive.testing (kinematic arms, a recording energy unit, "
              "a synthetic Scene): no tissue, no physics; the digital twin is the 'sim' backend")

    def __init__(self, options: FakeBackendOptions, seed: int) -> None:
        self.options = options
        self.seed = seed
        self._clock = ManualClock()
        self._arms: dict[str, FakeArm] = {}
        self._registrations: dict[str, Pose] = {}
        for name, (t_base_camera, tip_camera, tool) in _BASES.items():
            start_camera = Pose.from_translation(tip_camera)
            bias = Pose.from_translation([options.bias, 0.0, 0.0]) if options.bias else None
            self._arms[name] = FakeArm(
                self._clock, name.upper(), tool, pose=t_base_camera @ start_camera,
                jaw=FakeJaw(self._clock), lag=options.lag, bias=bias,
            )
            self._registrations[name] = t_base_camera
        self._energy = FakeEnergyUnit(self._clock, watchdog=options.watchdog)
        rng = np.random.default_rng(seed)
        self._centre = (0.005 + 0.002 * rng.standard_normal(), 0.0, 0.098)
        self._perception = ScriptedPerception(self._clock, self._scene_at)

    def _scene_at(self, t: float) -> Scene:
        latency = self.options.scene_latency
        tips = {"pch": self._tip("psm1"), "fbf": self._tip("psm2")}
        return make_scene(max(0.0, t - latency), shape="curved", centre=self._centre,
                          latency=latency, tips=tips)

    def _tip(self, arm: str) -> np.ndarray:
        true_base = self._arms[arm].true_cp()
        return self._registrations[arm].inverse().apply(true_base.position)

    @property
    def clock(self) -> ManualClock:
        return self._clock

    @property
    def arms(self) -> Mapping[str, FakeArm]:
        return self._arms

    @property
    def registrations(self) -> Mapping[str, Pose]:
        return self._registrations

    @property
    def energy_unit(self) -> FakeEnergyUnit:
        return self._energy

    @property
    def camera(self) -> None:
        return None

    @property
    def perception(self) -> ScriptedPerception:
        return self._perception

    def extras(self) -> Mapping[str, Any]:
        return {"backend": "fake"}

    def close(self) -> None:
        self._energy.off()


def create(options: Mapping[str, Any], seed: int) -> FakeBackend:
    return FakeBackend(FakeBackendOptions.model_validate(dict(options)), seed)
