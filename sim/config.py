"""Settings of the digital twin (``config/sim.yaml``), validated by pydantic.

Every model forbids unknown keys (STYLE §6) so a misspelt setting is an error, not a silent
default. Quantities are SI; the YAML may write them with units (``"3 mm"``, ``"2 deg"``) through
the executive's unit types.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, model_validator

from executive.tree.units import Angle, AngularSpeed, Duration, Length, Speed


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Range(_Model):
    """A closed interval the seed draws from uniformly."""

    low: float
    high: float

    @model_validator(mode="after")
    def _ordered(self) -> Range:
        if self.high < self.low:
            raise ValueError(f"range high {self.high} is below low {self.low}")
        return self


class LengthRange(_Model):
    low: Length
    high: Length

    @model_validator(mode="after")
    def _ordered(self) -> LengthRange:
        if self.high < self.low:
            raise ValueError(f"range high {self.high} is below low {self.low}")
        return self


class AngleRange(_Model):
    low: Angle
    high: Angle


class AnatomyConfig(_Model):
    """What the seed varies, and the fixed parts of the anatomy."""

    gallbladder_length: LengthRange = LengthRange(low=0.050, high=0.080)
    gallbladder_width: LengthRange = LengthRange(low=0.020, high=0.035)
    gallbladder_height: LengthRange = LengthRange(low=0.004, high=0.007)
    #: mean deviation of the interface from its best-fit line, before any pull
    boundary_deviation: LengthRange = LengthRange(low=0.0015, high=0.005)
    liver_radius: LengthRange = LengthRange(low=0.7, high=1.0)  # gently curved
    liver_extent: Length = 0.150  # side of the visible liver patch
    grid_length: int = Field(11, ge=5, le=30)  # flex vertices along the gallbladder
    grid_width: int = Field(5, ge=3, le=15)  # flex vertices across it
    texture_size: int = Field(256, ge=32, le=1024)
    #: attachments at the fundus end already cut when the scene starts (a previous round), so
    #: the default scene shows liver bed as well as every other class
    precut_attachments: int = Field(1, ge=0)


class TissueConfig(_Model):
    """Material of the gallbladder and its connective attachments."""

    gallbladder_mass: float = Field(0.03, gt=0, description="kg")
    young: float = Field(3.0e4, gt=0, description="Pa, gallbladder wall")
    poisson: float = Field(0.3, ge=0, lt=0.5)
    thickness: Length = 0.002
    damping: float = Field(0.002, ge=0, description="Rayleigh damping, s")
    vertex_radius: Length = 0.0008
    friction: float = Field(0.3, ge=0)
    #: connective (areolar) tissue: slack, tension-only links from the gallbladder's edge to
    #: the liver bed; at most this much slack (a vertex bulging farther rests on a taut link)
    attachment_slack: Length = 0.020
    #: rest length of a connective link (longer where the interface bulges more)
    attachment_length: Length = 0.003
    #: a taut link's compliance: MuJoCo solref (time constant, damping ratio) of its limit
    attachment_timeconst: Duration = 0.004
    attachment_damping_ratio: float = Field(1.0, gt=0)
    #: the neck end (cystic pedicle) is held firmly, as the cystic duct holds it
    firm_neck_attachments: int = Field(1, ge=0)


class GraspConfig(_Model):
    """The FBF grasp model."""

    max_vertices: int = Field(4, ge=1)
    half_width: Length = 0.0025  # jaw-volume half-extent across the jaws (tool x)
    # Half-extent between the jaws (tool y): 9 mm jaws open at 60° span 9 mm at the tips. At
    # 3 mm the jaws could close between two rows of the flex's 5-8 mm grid and catch nothing
    # (seed 10: vertices 3.4 and 4.1 mm either side), where a continuous sac would be caught.
    half_gap: Length = 0.0045
    half_length: Length = 0.005  # half-extent along the jaws (tool z)
    hold_angle: Angle = 0.35  # jaw angle at which tissue stops the jaws (≈ 20°)
    release_margin: Angle = 0.09  # opening beyond the hold angle that lets go
    tear_force: float = Field(1.2, gt=0, description="N, tension at which the grasp slips")
    tear_time: Duration = 0.03
    jaw_stiffness: float = Field(0.5, gt=0, description="N·m/rad, jaw effort per rad of squeeze")


class CutConfig(_Model):
    r_cut: Length = 0.0015
    t_dwell: Duration = 0.2
    liver_contact: Length = 0.001  # hook-to-liver distance counted as touching the liver
    collateral_exclusion: Length = 0.003  # closer than this to an attachment is dissection
    burn_radius: Length = 0.001
    burn_cell: Length = 0.0002
    power_cut: float = Field(30.0, gt=0, description="W")
    power_coag: float = Field(30.0, gt=0, description="W")
    #: where a cut attachment shows liver bed: ``fossa`` over all the liver its vertex has left
    #: since rest, following the freed edge (``SimWorld.expose_bed``; docs/sim.md); ``strand``
    #: a disc at the strand's midpoint when it was cut. ``fossa`` is the default since the
    #: eighteenth session: it is the more faithful, and the main tree separated more held-out
    #: seeds on it (docs/status.md). Each has its own builtin segmentation weights
    #: (``perception/weights/seg_unet.pt`` fossa, ``seg_unet_strand.pt`` strand, selected by
    #: ``config/perception_strand.yaml``); the sim backend refuses the other twin's.
    liver_bed: Literal["strand", "fossa"] = "fossa"


class EsuConfig(_Model):
    keep_alive_timeout: Duration = 0.2


class ArmConfig(_Model):
    """One simulated PSM."""

    tool: str
    #: RCM (base origin) relative to the gallbladder centre, world frame (z up)
    base_offset: tuple[Length, Length, Length]
    #: rotation of the base frame about world z, then about its x
    base_yaw: Angle = 0.0
    base_tilt: Angle = 0.0
    bias_translation: Length = 0.003
    bias_rotation: Angle = 0.0349066
    noise_translation: Length = 0.00005
    noise_rotation: Angle = 0.0005
    lag: Duration = 0.02
    max_speed: Speed = 0.1
    max_angular_speed: AngularSpeed = 2.0
    move_speed: Speed = 0.02
    move_angular_speed: AngularSpeed = 0.8
    jaw_lag: Duration = 0.03
    #: standard deviation of each ``measured_cf`` force component, N (the twin reports the
    #: grasped tissue's load exactly otherwise; a dVRK's estimate from joint efforts is worse)
    force_noise: float = Field(0.005, ge=0.0)
    #: home position of the tool tip relative to the gallbladder centre, world frame
    home_offset: tuple[Length, Length, Length] = (0.0, 0.0, 0.03)


def _default_arms() -> dict[str, ArmConfig]:
    return {
        "psm2": ArmConfig(
            tool="fbf", base_offset=(-0.09, -0.03, 0.11), home_offset=(-0.015, 0.0, 0.025)
        ),
        "psm1": ArmConfig(
            tool="pch", base_offset=(0.09, 0.03, 0.11), home_offset=(0.015, 0.02, 0.025)
        ),
    }


class CameraConfig(_Model):
    width: int = Field(640, ge=16)
    height: int = Field(512, ge=16)
    fovy: Angle = 0.8727  # 50° vertical, about 60° horizontal at 640×512
    baseline: Length = 0.005
    working_distance: LengthRange = LengthRange(low=0.08, high=0.12)
    tilt: AngleRange = AngleRange(low=0.35, high=0.6)  # from looking straight down
    azimuth: AngleRange = AngleRange(low=-0.25, high=0.25)
    #: fraction of the half-field (each axis) kept clear round the gallbladder at rest: where
    #: the drawn distance would crop it, the camera backs off along its axis (up to
    #: ``working_distance.high``), as a surgeon frames the organ before an autonomous task
    frame_margin: float = Field(0.05, ge=0.0, lt=1.0)
    znear: Length = 0.01
    zfar: Length = 0.5
    depth: bool = True
    labels: bool = True
    keypoints: bool = True
    #: tolerance for a keypoint counted as visible against the rendered depth
    keypoint_depth_tolerance: Length = 0.003
    #: how far behind a surface that is not its own tool a keypoint still counts as visible
    keypoint_cover_tolerance: Length = 0.0005


class PhysicsConfig(_Model):
    timestep: Duration = 0.002
    control_period: Duration = 0.004
    iterations: int = Field(20, ge=1)
    settle_time: Duration = 0.4  # stepped at construction so t=0 is a rested scene
    gravity: float = 9.81


class SimConfig(_Model):
    """Everything in ``config/sim.yaml``."""

    anatomy: AnatomyConfig = AnatomyConfig()
    tissue: TissueConfig = TissueConfig()
    grasp: GraspConfig = GraspConfig()
    cut: CutConfig = CutConfig()
    esu: EsuConfig = EsuConfig()
    arms: dict[str, ArmConfig] = Field(default_factory=_default_arms)
    camera: CameraConfig = CameraConfig()
    physics: PhysicsConfig = PhysicsConfig()

    @model_validator(mode="after")
    def _check(self) -> SimConfig:
        tools = sorted(a.tool for a in self.arms.values())
        if tools != ["fbf", "pch"]:
            raise ValueError(f"arms must carry exactly one 'fbf' and one 'pch', got {tools}")
        if self.physics.control_period < self.physics.timestep:
            raise ValueError("physics.control_period must be at least one timestep")
        return self


def load_config(path: str | Path) -> SimConfig:
    """Read and validate a sim config file; the error names the file."""
    path = Path(path)
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    try:
        return SimConfig.model_validate(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
