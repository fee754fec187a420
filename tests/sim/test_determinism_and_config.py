"""Same seed → same world; configs validate; preview and CLI wiring."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from executive.devices.interfaces import EnergyMode
from sim.backend import SimBackend, create
from sim.config import SimConfig, load_config
from tests.sim.conftest import advance, grasp_at, grasp_target, pull

ROOT = Path(__file__).resolve().parents[2]


def _scripted_run(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    backend: SimBackend
    with create(seed=seed) as backend:
        grasp_at(backend, grasp_target(backend))
        pull(backend, np.array([0.0, -1.0, 0.0]), 0.004)
        backend.energy_unit.on(EnergyMode.CUT)
        advance(backend, 0.1)
        backend.energy_unit.off()
        measured = backend.arms["psm2"].measured_cp().value.position
        frame = backend.camera.capture()
        state = np.concatenate([backend.world.data.qpos, backend.world.data.qvel, measured])
        return state, np.asarray(frame.left), np.asarray(frame.depth)


def test_same_seed_gives_identical_state_and_images() -> None:
    a, b = _scripted_run(4), _scripted_run(4)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])


def test_seed_varies_the_anatomy() -> None:
    cfg = SimConfig()
    with create(cfg, 0) as s0, create(cfg, 5) as s5:
        a0, a5 = s0.world.anatomy, s5.world.anatomy
        assert a0.length != a5.length
        assert a0.width != a5.width
        assert not np.allclose(a0.camera_position, a5.camera_position)
        assert not np.array_equal(a0.liver_texture, a5.liver_texture)


@pytest.mark.parametrize("seed", range(6))
def test_seeded_anatomy_within_ranges(seed: int) -> None:
    from sim.anatomy import boundary_deviation, generate

    cfg = SimConfig()
    a = generate(cfg, seed)
    extent = np.ptp(a.points, axis=0)
    assert 0.05 <= extent[0] <= 0.08
    boundary = a.points[list(a.boundary)]
    assert boundary_deviation(boundary) * (1 + 1e-6) >= 0.0015
    assert boundary_deviation(
        boundary
    ) <= 0.005 + 1e-6
    assert 0.08 <= np.linalg.norm(a.camera_position - a.centre) <= 0.125


def test_shipped_config_validates() -> None:
    cfg = load_config(ROOT / "config" / "sim.yaml")
    assert cfg.cut.r_cut == pytest.approx(0.0015)
    assert cfg.arms["psm2"].bias_translation == pytest.approx(0.003)
    assert cfg.camera.baseline == pytest.approx(0.005)


def test_config_rejects_unknown_and_wrong_units(tmp_path: Path) -> None:
    bad = tmp_path / "sim.yaml"
    bad.write_text("cut:\n  r_cutt: 1 mm\n")
    with pytest.raises(ValueError, match="r_cutt"):
        load_config(bad)
    bad.write_text("cut:\n  r_cut: 2 s\n")
    with pytest.raises(ValueError, match="duration"):
        load_config(bad)


def test_preview_writes_images(tmp_path: Path) -> None:
    from sim.preview import preview

    paths = preview(0, tmp_path)
    assert [p.name for p in paths] == ["left.png", "right.png", "depth.png", "labels.png"]
    assert all(p.stat().st_size > 1000 for p in paths)


def test_cli_registers_sim_preview(tmp_path: Path) -> None:
    from sim.cli import register_cli

    parser = argparse.ArgumentParser()
    register_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["sim", "preview", "--seed", "2", "--out", str(tmp_path)])
    assert args.seed == 2
    assert callable(args.func)
