"""config/safety.yaml states the defaults the code enforces, and agrees with config/run.yaml.

The file is documentation that a test keeps true: every value is compared with the code that
enforces it (a default changed in one place and not the other fails here), the energy and arm
limits with the run config that carries them, and every "enforced_by" entry must name a file
that exists and a symbol that file contains.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from pydantic import ValidationError

from executive.conditions import ArmReadyParams, KinematicsFreshParams, SceneFreshParams
from executive.config import RunConfig, load_run_config
from executive.deadman import DeadmanSettings
from executive.devices.esu_serial import FIRMWARE_LINK_TIMEOUT, MAX_ON_MS, EsuSerialConfig
from executive.energy import EnergyLimits
from executive.monitors import ArmHealthSettings, VisionKinematicsSettings
from executive.motion import MotionLimits, WorkspaceEnvelope
from executive.testing.fakes import FBF_JAW_LIMITS
from executive.tree.units import parse_quantity
from sim.config import load_config as load_sim_config
from sim.psm import FBF_LIMITS
from skills.conditions import HookClearOfForcepsParams, TipNearBoundaryParams
from skills.energize import EnergizeParams
from skills.follow_boundary import MAX_CUT_SPEED, FollowBoundaryParams
from skills.pull_until_linear import PullUntilLinearParams
from skills.scene_checks import DEFAULT_MAX_SCENE_AGE

ROOT = Path(__file__).resolve().parents[2]
SAFETY = yaml.safe_load((ROOT / "config" / "safety.yaml").read_text())
RUN = load_run_config(ROOT / "config" / "run.yaml")

#: Every section and the numbered keys it must hold (DESIGN §8 and the arm-health monitor).
SECTIONS: dict[str, set[str]] = {
    "readiness": set(),
    "freshness": {"max_kinematic_age", "max_scene_age", "min_boundary_points"},
    "motion": {"max_step", "control_period", "max_angular_step", "max_reposition_speed",
               "max_cut_speed"},
    "workspace": {"min_xyz", "max_xyz"},
    "target_sanity": {"max_target_distance", "max_direction_angle", "round_end_distance"},
    "pull": {"max_deviation", "step", "max_step_bound", "max_total", "max_total_bound"},
    "energy_interlock": {"tip_to_boundary", "hook_to_forceps", "deadman_required",
                         "deadman_timeout"},
    "energy_on_time": {"max_continuous", "min_off_gap", "max_per_round", "max_total",
                       "firmware_max_on", "firmware_min_gap"},
    "keep_alive": {"host_period", "serial_refresh", "serial_host_timeout", "firmware_timeout"},
    "single_energy_source": set(),
    "vision_kinematics": {"max_disagreement", "max_residual_age", "min_scenes"},
    "jaw": {"fbf_min", "fbf_max"},
    "arm_health": {"max_kinematic_age"},
    "hardware_arming": set(),
    "audit_log": set(),
}


def q(section: str, key: str, dimension: str) -> float:
    return parse_quantity(SAFETY[section][key], dimension)


def close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)


def test_every_section_holds_exactly_its_numbers_and_where_they_are_enforced() -> None:
    assert set(SAFETY) == set(SECTIONS)
    for name, keys in SECTIONS.items():
        section = SAFETY[name]
        assert set(section) == keys | {"enforced_by"}, name  # a misspelt key fails here
        assert section["enforced_by"], name
        assert all(isinstance(e, str) for e in section["enforced_by"]), name


def _enforced_by() -> Iterator[tuple[str, str]]:
    for name, section in SAFETY.items():
        for entry in section["enforced_by"]:
            yield name, entry


@pytest.mark.parametrize(("section", "entry"), list(_enforced_by()))
def test_every_enforcing_place_exists(section: str, entry: str) -> None:
    path, _, rest = entry.partition(" ")
    target = ROOT / path
    assert target.is_file(), f"{section}: {path} does not exist"
    symbol = re.search(r"[A-Za-z_][\w.]*", rest)
    assert symbol is not None, entry
    name = symbol.group(0).split(".")[-1]
    assert name in target.read_text(), f"{section}: {path} has no {name!r}"


def test_freshness_and_arm_health() -> None:
    kinematic = q("freshness", "max_kinematic_age", "duration")
    assert close(kinematic, 0.1)
    assert close(MotionLimits().max_kinematic_age, kinematic)
    assert close(ArmReadyParams(arm="psm1").max_kinematic_age, kinematic)
    assert close(KinematicsFreshParams(arm="psm1").max_age, kinematic)
    for arm in RUN.arms.values():
        assert close(arm.limits.max_kinematic_age, kinematic)
    assert close(q("arm_health", "max_kinematic_age", "duration"), kinematic)
    monitor_age = ArmHealthSettings().max_kinematic_age
    assert monitor_age is not None
    assert close(monitor_age, kinematic)
    assert RUN.safety.arm_health == ArmHealthSettings()
    scene = q("freshness", "max_scene_age", "duration")
    assert close(scene, 0.3)
    assert close(SceneFreshParams().max_age, scene)
    assert close(DEFAULT_MAX_SCENE_AGE, scene)
    assert SAFETY["freshness"]["min_boundary_points"] == 5
    assert SceneFreshParams().min_boundary_points == 5


def test_motion_limits_agree_with_the_code_and_the_run_config() -> None:
    limits = MotionLimits()
    assert close(limits.max_step, q("motion", "max_step", "length"))
    assert close(limits.control_period, q("motion", "control_period", "duration"))
    assert close(limits.max_angular_step, q("motion", "max_angular_step", "angle"))
    assert close(limits.max_speed, q("motion", "max_reposition_speed", "speed"))
    cut = q("motion", "max_cut_speed", "speed")
    assert close(MAX_CUT_SPEED, cut)
    FollowBoundaryParams(arm="psm1", speed=cut)
    with pytest.raises(ValidationError):
        FollowBoundaryParams(arm="psm1", speed=cut * 1.01)
    # The run config carries the arm limits: they must be the stated ones.
    assert RUN.arms
    for name, arm in RUN.arms.items():
        assert close(arm.limits.max_step, limits.max_step), name
        assert close(arm.limits.max_speed, limits.max_speed), name
        assert close(arm.limits.max_angular_step, limits.max_angular_step), name
        assert arm.limits.workspace == WorkspaceEnvelope(), name


def test_workspace() -> None:
    envelope = WorkspaceEnvelope()
    stated_min = [parse_quantity(v, "length") for v in SAFETY["workspace"]["min_xyz"]]
    stated_max = [parse_quantity(v, "length") for v in SAFETY["workspace"]["max_xyz"]]
    assert all(close(a, b) for a, b in zip(envelope.min_xyz, stated_min, strict=True))
    assert all(close(a, b) for a, b in zip(envelope.max_xyz, stated_max, strict=True))


def test_target_sanity_defaults_and_bounds() -> None:
    distance = q("target_sanity", "max_target_distance", "length")
    angle = q("target_sanity", "max_direction_angle", "angle")
    params = FollowBoundaryParams(arm="psm1")
    assert close(params.max_target_distance, distance)
    assert close(params.max_direction_angle, angle)
    assert close(params.min_distance, q("target_sanity", "round_end_distance", "length"))
    assert params.lookahead <= distance
    # A tree cannot loosen them: the parameters are bounded by the stated values.
    for field, value in (("max_target_distance", distance * 1.01),
                         ("max_direction_angle", angle * 1.01),
                         ("lookahead", distance * 1.01)):
        with pytest.raises(ValidationError, match=field):
            FollowBoundaryParams.model_validate({"arm": "psm1", field: value})


def _pull_params(node: Any) -> Iterator[dict[str, Any]]:
    if isinstance(node, dict):
        if node.get("skill") == "pull_until_linear":
            yield dict(node.get("params") or {})
        for value in node.values():
            yield from _pull_params(value)
    elif isinstance(node, list):
        for value in node:
            yield from _pull_params(value)


def test_pull_caps_agree_with_the_skill_and_the_shipped_trees() -> None:
    params = PullUntilLinearParams(arm="psm2")
    assert close(params.max_deviation, q("pull", "max_deviation", "length"))
    assert close(params.step, q("pull", "step", "length"))
    total = q("pull", "max_total", "length")
    assert close(params.max_total, total)
    for field, bound in (("step", q("pull", "max_step_bound", "length")),
                         ("max_total", q("pull", "max_total_bound", "length"))):
        PullUntilLinearParams.model_validate({"arm": "psm2", field: bound})
        with pytest.raises(ValidationError, match=field):
            PullUntilLinearParams.model_validate({"arm": "psm2", field: bound * 1.01})
    # Every pull in the shipped trees is capped within the bound (each tree sets its own cap).
    bound = q("pull", "max_total_bound", "length")
    pulls = [p for tree in sorted((ROOT / "trees").glob("*.yaml"))
             for p in _pull_params(yaml.safe_load(tree.read_text()))]
    assert pulls, "the shipped trees pull somewhere"
    for pull in pulls:
        value = pull.get("max_total", params.max_total)
        assert parse_quantity(value, "length") <= bound + 1e-12, pull


def test_energy_interlock_distances() -> None:
    assert close(TipNearBoundaryParams(arm="psm1").max_distance,
                 q("energy_interlock", "tip_to_boundary", "length"))
    assert close(HookClearOfForcepsParams(hook_arm="psm1", forceps_arm="psm2").min_distance,
                 q("energy_interlock", "hook_to_forceps", "length"))


def test_deadman_defaults_agree_with_the_code_and_the_run_config() -> None:
    settings = DeadmanSettings()
    assert settings.required is SAFETY["energy_interlock"]["deadman_required"]
    assert close(settings.timeout, q("energy_interlock", "deadman_timeout", "duration"))
    assert RUN.safety.deadman == settings
    assert RunConfig().safety.deadman == settings


def test_energy_on_time_agrees_with_the_run_config_and_the_code() -> None:
    stated = {key: q("energy_on_time", key, "duration")
              for key in ("max_continuous", "min_off_gap", "max_per_round", "max_total")}
    # The run config carries these: they must be the stated ones.
    for key, value in stated.items():
        assert close(getattr(RUN.energy, key), value), key
    # The code's own defaults (a run config without ``energy:``) are never looser.
    code = EnergyLimits()
    assert close(code.max_continuous, stated["max_continuous"])
    assert close(code.min_off_gap, stated["min_off_gap"])
    assert code.max_per_round <= stated["max_per_round"]
    assert code.max_total <= stated["max_total"]
    assert close(EnergizeParams().max_on, stated["max_continuous"])
    header = (ROOT / "firmware" / "esu" / "esu.h").read_text()

    def define(name: str) -> float:
        match = re.search(rf"#define {name} (\d+)u", header)
        assert match is not None, name
        return int(match.group(1)) / 1000.0

    assert close(define("ESU_MAX_ON_MS"), q("energy_on_time", "firmware_max_on", "duration"))
    assert close(MAX_ON_MS / 1000.0, q("energy_on_time", "firmware_max_on", "duration"))
    assert close(define("ESU_MIN_GAP_MS"), q("energy_on_time", "firmware_min_gap", "duration"))
    assert close(define("ESU_LINK_TIMEOUT_MS"), q("keep_alive", "firmware_timeout", "duration"))


def test_keep_alive() -> None:
    assert close(EnergyLimits().keepalive_period, q("keep_alive", "host_period", "duration"))
    assert close(RUN.energy.keepalive_period, q("keep_alive", "host_period", "duration"))
    serial = EsuSerialConfig.model_fields
    assert close(serial["keepalive_period"].default, q("keep_alive", "serial_refresh",
                                                       "duration"))
    assert close(serial["host_refresh_timeout"].default,
                 q("keep_alive", "serial_host_timeout", "duration"))
    firmware = q("keep_alive", "firmware_timeout", "duration")
    assert close(FIRMWARE_LINK_TIMEOUT, firmware)
    assert close(load_sim_config(ROOT / "config" / "sim.yaml").esu.keep_alive_timeout, firmware)


def test_vision_kinematics_consistency() -> None:
    settings = VisionKinematicsSettings()
    assert close(settings.max_disagreement, q("vision_kinematics", "max_disagreement", "length"))
    assert close(settings.max_disagreement, 0.008)
    assert close(settings.max_age, q("vision_kinematics", "max_residual_age", "duration"))
    assert settings.min_scenes == SAFETY["vision_kinematics"]["min_scenes"]
    assert RUN.safety.vision_kinematics == settings
    assert RunConfig().safety.vision_kinematics == settings


def test_jaw_limits() -> None:
    stated = (q("jaw", "fbf_min", "angle"), q("jaw", "fbf_max", "angle"))
    assert close(stated[0], math.radians(-40.0))
    assert close(stated[1], math.radians(80.0))
    for limits in (FBF_LIMITS, FBF_JAW_LIMITS):
        assert all(close(a, b) for a, b in zip(limits, stated, strict=True))
