"""The twin as an executive backend (``backend: {type: sim}`` in a run config).

``create(options, seed)`` is the ``surgex.backends`` entry point. Options:

* ``config``: path of the twin's settings (default ``config/sim.yaml``);
* ``bias_mm``: overrides the PSMs' kinematic bias (the paper's ablation, ``--bias-mm``);
* ``perception``: ``oracle`` (default: ground-truth masks and keypoints through the oracle
  backends), ``builtin`` (the project's learned networks for both: segmentation
  :class:`perception.segmentation.BuiltinSegmentation` and keypoints
  :class:`perception.keypoints_builtin.BuiltinKeypoints`; no ground truth reaches perception)
  or ``none`` (no Scene source: guards that need a Scene fail). A ``perception_config`` whose
  segmentation or keypoint backend is of the chosen type keeps its options; one of another
  type is replaced by the chosen type (with ``oracle`` the file's keypoint backend is kept, as
  before);
* ``cloud``: ``depth`` (default: the twin's rendered depth, exact and cheap) or ``stereo``
  (SGBM on the rendered pair, as on the robot);
* ``perception_period``: time between Scenes, default ``0.1 s`` (``"100 ms"`` accepted);
* ``perception_config``: optional YAML of a full :class:`perception.service.PerceptionConfig`
  (noise, SGBM, boundary and tracking settings); the options above override its fields.

The perception service runs in **lock step** on the twin's clock: the runner's
``refresh_scene`` calls ``latest()``, which renders and processes a new frame when one is due,
on the runner's thread (the one the GL context belongs to). Runs stay deterministic per seed.

Twin-specific perception defaults, and why:

* ``boundary.side = right``: the twin's gallbladder is a membrane resting flat on the liver, so
  its free edge is as close to the liver (in 3D) as the attached one and the side cannot be
  told from geometry; the twin puts the interface on the side the camera sees on the right
  (``docs/sim.md``), as in the paper's set-up, so the side is configured as the paper does.
* ``stereo.min_texture_std = 0``: the twin's gallbladder material is a plain colour, so SGBM's
  texture test rejects 94 % of it and no boundary can be lifted; without the test SGBM fills
  it from its smoothness term (median error 1.4–1.7 mm there, 0.5–0.8 mm on the textured
  liver). Real tissue has texture; keep the perception default (1.0) on the robot.
* oracle noise seeds are the run's seed, so two runs of one seed see the same noise.
* ``anchor_offsets`` come from the twin's instrument geometry (``sim/instruments.py``): the
  tracked anchor of each instrument (:data:`perception.scene.TIP_ANCHOR`) in its tool frame.
  FBF ``Center`` is the tool origin; the PCH's ``CentralScrew`` sits 6.5 mm behind the hook's
  bend (the tool origin, the electrode). The executive's visual correction must compare the
  tracked anchor with ``measured_cp ∘ anchor_offset`` (through the registration), never with
  the tool origin itself, or the PCH shows a 6.5 mm "bias" that is only geometry. They are
  offered as :attr:`SimRunBackend.anchor_offsets` and in ``extras()["anchor_offsets"]``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import BaseModel, ConfigDict

from executive.clock import Clock
from executive.devices.interfaces import Arm, EnergyUnit
from executive.geometry import Pose
from executive.tree.units import Duration
from perception.scene import TIP_ANCHOR, Instrument, SceneSource, StereoCamera
from perception.service import PerceptionConfig, PerceptionService, build_service
from sim.backend import DEFAULT_CONFIG, SimBackend
from sim.backend import create as create_twin
from sim.config import SimConfig, load_config
from sim.instruments import FBF_KEYPOINTS, PCH_KEYPOINTS


class SimBackendOptions(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    config: Path = DEFAULT_CONFIG
    bias_mm: float | None = None
    perception: Literal["oracle", "builtin", "none"] = "oracle"
    cloud: Literal["depth", "stereo"] = "depth"
    perception_period: Duration = 0.1
    perception_config: Path | None = None


def twin_anchor_offsets() -> dict[str, tuple[float, float, float]]:
    """Per instrument, the tracked anchor's position in the twin's tool frame, metres."""
    tables = {Instrument.FBF: FBF_KEYPOINTS, Instrument.PCH: PCH_KEYPOINTS}
    return {i.value: tuple(float(x) for x in tables[i][TIP_ANCHOR[i]])  # type: ignore[misc]
            for i in Instrument}


def perception_config(options: SimBackendOptions, seed: int) -> PerceptionConfig | None:
    """The perception settings of a twin run, or ``None`` for ``perception: none``."""
    if options.perception == "none":
        return None
    data: dict[str, Any] = {}
    if options.perception_config is not None:
        path = Path(options.perception_config)
        loaded = yaml.safe_load(path.read_text()) or {}
        if not isinstance(loaded, dict):
            raise ValueError(f"{path}: expected a mapping at the top level")
        data = loaded
    segmentation = dict(data.get("segmentation") or {})
    if segmentation.get("type") != options.perception:
        segmentation = {"type": options.perception, "options": {}}
    keypoints = dict(data.get("keypoints") or {"type": "oracle"})
    if options.perception == "builtin" and keypoints.get("type") != "builtin":
        # builtin means no ground truth in perception: the learned keypoints too
        keypoints = {"type": "builtin", "options": {}}
    for backend in (segmentation, keypoints):
        if backend.get("type") == "oracle":
            backend["options"] = {"seed": seed, **dict(backend.get("options") or {})}
    # The twin's last attachments: between cut neighbours, the edge lies beside liver for
    # only 0.5-1 mm, the rest beside their bed, and the 3 mm default run dropped the last one
    # from the boundary (seed 28: the Scene ended 28 mm short of it, and no round reached it).
    # The shorter run admits free edge wrapping a tip as well; the task tree's dissection map
    # (skills/dissection_map.py) keeps rounds off free edge that moved or was cut over.
    boundary = {"side": "right", "min_attached_run": 0.0005, **dict(data.get("boundary") or {})}
    stereo = {"min_texture_std": 0.0, **dict(data.get("stereo") or {})}
    data.update(
        segmentation=segmentation,
        keypoints=keypoints,
        boundary=boundary,
        stereo=stereo,
        cloud=options.cloud,
        period=options.perception_period,
        mode="lockstep",
        anchor_offsets={**twin_anchor_offsets(), **dict(data.get("anchor_offsets") or {})},
    )
    try:
        return PerceptionConfig.model_validate(data)
    except ValueError as exc:
        source = options.perception_config or "sim backend options"
        raise ValueError(f"{source}: perception settings: {exc}") from exc


class SimRunBackend:
    """Adapts :class:`SimBackend` to :class:`executive.backend.Backend`."""

    hardware = False
    notice = ""

    def __init__(
        self,
        twin: SimBackend,
        perception: SceneSource | None = None,
        anchor_offsets: Mapping[str, npt.ArrayLike] | None = None,
    ) -> None:
        self.twin = twin
        self._perception = perception
        offsets = anchor_offsets if anchor_offsets is not None else twin_anchor_offsets()
        self._anchor_offsets = {k: np.array(v, dtype=np.float64) for k, v in offsets.items()}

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

    @property
    def anchor_offsets(self) -> Mapping[str, npt.NDArray[np.float64]]:
        """Per instrument value, the tracked anchor in the tool frame (metres)."""
        return {k: v.copy() for k, v in self._anchor_offsets.items()}

    def extras(self) -> Mapping[str, Any]:
        return {
            "ground_truth": self.twin.ground_truth,
            "world": self.twin.world,
            "anchor_offsets": self.anchor_offsets,
            "perception_service": self._perception,
        }

    def close(self) -> None:
        if isinstance(self._perception, PerceptionService):
            self._perception.stop()
        self.twin.close()


def load_sim_config(options: SimBackendOptions) -> SimConfig:
    config = load_config(options.config) if Path(options.config).exists() else SimConfig()
    if options.bias_mm is not None:
        data = config.model_dump()
        for arm in data["arms"].values():
            arm["bias_translation"] = options.bias_mm * 1e-3
        config = SimConfig.model_validate(data)
    return config


def check_segmentation_weights(settings: PerceptionConfig, twin: SimConfig,
                               source: str | Path = "sim backend options") -> None:
    """Refuse builtin segmentation weights trained on another kind of liver bed.

    The twin's two bed models (``cut.liver_bed``) look different where the gallbladder has been
    freed, and weights trained on one read the other's bed as liver beside a freed edge, that
    is as boundary still to cut (the strand weights found 0.63 of the fossa bed on seed 5,
    docs/status.md fourteenth session). A run on mismatched weights would be measured on
    perception's mistakes, so it does not start. Weights whose metadata names no twin
    (``training.twin.liver_bed``: a user's own, or ones trained elsewhere) are not checked.
    """
    if settings.segmentation.type != "builtin":
        return
    from perception.segmentation import BUILTIN_WEIGHTS

    named = settings.segmentation.options.get("weights")
    weights = Path(named) if named is not None else BUILTIN_WEIGHTS
    meta = weights.with_suffix(".json")
    if not meta.exists():
        return  # the segmentation backend's own load reports missing files
    raw = json.loads(meta.read_text())
    trained_on = ((raw.get("training") or {}).get("twin") or {}).get("liver_bed")
    if trained_on is not None and trained_on != twin.cut.liver_bed:
        raise ValueError(
            f"{source}: segmentation.options.weights: {weights} was trained on the twin with "
            f"cut.liver_bed: {trained_on}, and this twin's is {twin.cut.liver_bed} ({meta}); "
            f"select weights trained on it (perception/weights/seg_unet.pt for fossa, "
            f"config/perception_strand.yaml for strand) or train them (surgex train seg)")


def create(options: Mapping[str, Any], seed: int) -> SimRunBackend:
    parsed = SimBackendOptions.model_validate(dict(options))
    settings = perception_config(parsed, seed)  # validated before the twin is built
    sim_config = load_sim_config(parsed)
    if settings is not None:
        check_segmentation_weights(settings, sim_config,
                                   parsed.perception_config or "sim backend options")
    twin = create_twin(sim_config, seed)
    service = None
    if settings is not None:
        try:
            service = build_service(settings, twin.camera, twin.clock)
        except BaseException:
            twin.close()
            raise
    offsets = settings.anchor_offsets if settings is not None else twin_anchor_offsets()
    return SimRunBackend(twin, service, offsets)
