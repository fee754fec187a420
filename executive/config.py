"""Run configuration (``config/*.yaml``), validated by pydantic with positioned errors.

Every model forbids unknown keys (STYLE §6): a misspelt safety limit is an error, never a
silently ignored line. Quantities accept units, as in tree files (``max_step: 0.5 mm``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from executive.energy import EnergyLimits
from executive.monitors import SafetySettings
from executive.motion import MotionLimits
from executive.supervisor import Autonomy
from executive.tree.units import Duration, Frequency, Length
from executive.yamlconfig import load_model


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArmConfig(_Strict):
    """One arm as the executive uses it."""

    tool: str = Field(description="expected tool (readiness refuses another), e.g. fbf or pch")
    limits: MotionLimits = Field(default_factory=MotionLimits)
    instrument: str | None = Field(
        default=None, description="perception's instrument for this tool (default: the tool)"
    )
    anchor_offset: tuple[Length, Length, Length] | None = Field(
        default=None,
        description="tracked anchor keypoint in the tool frame (default: per tool, "
        "executive.visual.DEFAULT_ANCHOR_OFFSETS)",
    )
    keypoint_offsets: dict[str, tuple[Length, Length, Length]] | None = Field(
        default=None,
        description="other keypoints rigid in the tool frame, name -> offset, which measure the "
        "bias while the anchor is hidden (default: per tool, executive.visual."
        "DEFAULT_KEYPOINT_OFFSETS, unless anchor_offset is set: then none)",
    )
    bias_frame: Literal["camera", "tool"] = Field(
        default="camera",
        description="the frame the kinematic bias is a constant translation of: camera (a "
        "registration error) or tool (an error rigid in the instrument, as the twin's; "
        "executive.visual.VisualCorrection)",
    )


class BackendConfig(_Strict):
    """Which backend provides the devices; ``options`` are validated by the backend itself."""

    type: str = "sim"
    options: dict[str, Any] = Field(default_factory=dict)


class RunConfig(_Strict):
    backend: BackendConfig = Field(default_factory=BackendConfig)
    rate_hz: Frequency = Field(default=10.0, gt=0, le=1000)
    autonomy: Autonomy = Autonomy.SUPERVISED
    auto_confirm: bool = False
    max_duration: Duration = Field(default=900.0, gt=0)
    visual_correction: bool = Field(
        default=True,
        description="correct kinematic bias from tracked tips (--no-visual-correction)",
    )
    hardware_armed: bool = Field(
        default=False, description="real hardware needs this and a runtime confirmation (§8.13)"
    )
    energy: EnergyLimits = Field(default_factory=EnergyLimits)
    safety: SafetySettings = Field(
        default_factory=SafetySettings,
        description="the runner monitors Session installs by default (executive.monitors; "
        "defaults in config/safety.yaml): vision/kinematics consistency, arm health",
    )
    arms: dict[str, ArmConfig] = Field(
        default_factory=lambda: {"psm1": ArmConfig(tool="pch"), "psm2": ArmConfig(tool="fbf")}
    )


def load_run_config(path: str | Path | None) -> RunConfig:
    """Load and validate a run config; ``None`` gives the defaults."""
    if path is None:
        return RunConfig()
    return load_model(Path(path), RunConfig)
