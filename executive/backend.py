"""Backends: where the devices of a run come from (the digital twin, a real dVRK, fakes).

A backend is chosen in the run config by its ``type`` tag and found through the
``surgex.backends`` entry-point group, so the executive never imports ``sim`` (DESIGN §2): the
twin is one backend among others. A backend factory takes the ``options`` mapping of the config
(which it validates with its own pydantic model) and a seed, and returns a :class:`Backend`.

Real hardware must be armed explicitly (DESIGN §8.13): a backend whose ``hardware`` flag is set
is refused unless the run config says ``hardware_armed: true`` *and* the operator confirms at
run time. ``Session.create`` learns the flag from the backend it was given or had the factory
build, so a hardware factory may connect but must not enable an arm or switch anything on: a
refused backend is closed at once (``tests/safety/test_hardware_arming.py``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from executive.clock import Clock
from executive.devices.interfaces import Arm, EnergyUnit
from executive.geometry import Pose
from executive.registry import Registry
from perception.scene import SceneSource, StereoCamera


@runtime_checkable
class Backend(Protocol):
    """The devices of one run."""

    @property
    def hardware(self) -> bool:
        """True for real devices: arming rules apply."""
        ...

    @property
    def clock(self) -> Clock:
        ...

    @property
    def arms(self) -> Mapping[str, Arm]:
        ...

    @property
    def registrations(self) -> Mapping[str, Pose]:
        """Per arm, ``T_base_camera``: maps camera-frame points into the arm's base frame."""
        ...

    @property
    def energy_unit(self) -> EnergyUnit:
        ...

    @property
    def camera(self) -> StereoCamera | None:
        ...

    @property
    def perception(self) -> SceneSource | None:
        """A ready Scene source, for backends that bring one (fakes, oracle); else None."""
        ...

    def extras(self) -> Mapping[str, Any]:
        """Backend-specific objects for metrics and tests (e.g. the twin's ground truth)."""
        ...

    def close(self) -> None:
        ...


class BackendFactory(Protocol):
    def __call__(self, options: Mapping[str, Any], seed: int) -> Backend:
        ...


backends: Registry[Any] = Registry("backend", "surgex.backends")


def create_backend(kind: str, options: Mapping[str, Any], seed: int) -> Backend:
    factory: BackendFactory = backends.get(kind)
    backend = factory(options, seed)
    if not isinstance(backend, Backend):
        raise TypeError(f"backend {kind!r} returned {type(backend).__name__}, not a Backend")
    return backend
