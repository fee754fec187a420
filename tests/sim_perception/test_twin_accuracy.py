"""Perception against the twin's ground truth: boundary, SGBM depth, tips, kinematic bias.

Run with ``-s`` to see the per-seed figures (they are also in ``docs/perception.md``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from perception.scene import KEYPOINTS, LABELS, TIP_ANCHOR, Instrument
from perception.service import PerceptionPipeline, PerceptionService
from perception.stereo import StereoMatcher, StereoParams
from perception.tracking import KinematicBiasEstimator
from sim.backend import create as create_twin
from sim.executive_backend import SimRunBackend, create

from .conftest import densify, facing_pose, nearest

SEEDS = range(10)


@dataclass(frozen=True)
class SeedFigures:
    seed: int
    boundary_mean: float
    boundary_median: float
    boundary_coverage: float
    boundary_points: int
    sgbm_median: float  # default StereoParams, every valid pixel
    sgbm_gallbladder_median: float  # the twin's StereoParams (texture test off) on the organ
    working_distance: float
    grasp_off_middle: float  # the grasp point's distance from the true boundary's middle, along it
    frame_off_line_deg: float  # the surface frame's primary axis against the true boundary's line


def _off_line_deg(primary: np.ndarray, truth: np.ndarray) -> float:
    _, _, vt = np.linalg.svd(truth - truth.mean(axis=0), full_matrices=False)
    return float(np.degrees(np.arccos(min(1.0, abs(float(primary @ vt[0]))))))


def _off_middle(point: np.ndarray, truth: np.ndarray) -> float:
    arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(truth, axis=0), axis=1))))
    middle = truth[np.searchsorted(arc, 0.5 * arc[-1])]
    _, _, vt = np.linalg.svd(truth - truth.mean(axis=0), full_matrices=False)
    return float(abs((point - middle) @ vt[0]))


@pytest.fixture(scope="module")
def figures() -> list[SeedFigures]:
    out = []
    for seed in SEEDS:
        backend = create({"cloud": "depth"}, seed)
        try:
            service = backend.perception
            assert isinstance(service, PerceptionService)
            scene = service.latest()
            assert scene is not None
            truth = densify(backend.twin.ground_truth.boundary())
            error = nearest(scene.boundary_points, truth)
            covered = nearest(truth, scene.boundary_points) <= 0.003
            frame = backend.twin.camera.capture()
            assert frame.depth is not None
            assert frame.labels is not None
            depth = np.asarray(frame.depth)
            sgbm = StereoMatcher(frame_calibration := backend.twin.camera.calibration)
            z = sgbm.compute(frame).cloud
            assert z is not None
            valid = np.isfinite(z[..., 2]) & np.isfinite(depth)
            twin_sgbm = StereoMatcher(frame_calibration, StereoParams(min_texture_std=0.0))
            z2 = twin_sgbm.compute(frame).cloud
            assert z2 is not None
            organ = (np.asarray(frame.labels) == LABELS["gallbladder"]) & np.isfinite(z2[..., 2])
            out.append(SeedFigures(
                seed=seed,
                boundary_mean=float(error.mean()),
                boundary_median=float(np.median(error)),
                boundary_coverage=float(covered.mean()),
                boundary_points=int(scene.boundary_points.shape[0]),
                sgbm_median=float(np.median(np.abs(z[..., 2][valid] - depth[valid]))),
                sgbm_gallbladder_median=float(
                    np.median(np.abs(z2[..., 2][organ] - depth[organ]))),
                working_distance=float(np.nanmedian(depth)),
                grasp_off_middle=(np.inf if scene.grasp_point is None
                                  else _off_middle(scene.grasp_point, truth)),
                frame_off_line_deg=(90.0 if scene.surface_frame is None
                                    else _off_line_deg(scene.surface_frame.primary, truth)),
            ))
        finally:
            backend.close()
    print("\nseed  boundary mean/median mm  coverage  points  SGBM median mm (all / organ)  z mm"
          "  grasp off middle mm  frame off line deg")
    for f in out:
        print(f"{f.seed:4d}  {f.boundary_mean * 1e3:6.2f} / {f.boundary_median * 1e3:4.2f}"
              f"          {f.boundary_coverage:5.3f}  {f.boundary_points:6d}  "
              f"{f.sgbm_median * 1e3:5.2f} / {f.sgbm_gallbladder_median * 1e3:4.2f}"
              f"                  {f.working_distance * 1e3:5.1f}"
              f"  {f.grasp_off_middle * 1e3:5.1f}  {f.frame_off_line_deg:5.1f}")
    return out


def test_the_grasp_point_lies_across_the_middle_of_the_boundary(
    figures: list[SeedFigures],
) -> None:
    # The forceps waiting at its home hides the fundus end of the skeleton; a grasp from the
    # visible skeleton's centre lay up to 14 mm toward the neck (seed 10), and the pull left the
    # fundus half bowed. Measured 0.2-2.9 mm on seeds 0-9 (2026-12-17), under half the twin's
    # 5-8 mm grid spacing: the forceps takes the vertex across from the middle.
    for f in figures:
        assert f.grasp_off_middle <= 0.003, f


def test_the_surface_frame_runs_along_the_boundary(figures: list[SeedFigures]) -> None:
    # The FBF pulls along the frame's -secondary: square to the boundary it straightens it, 10°
    # off it shears it (docs/skills.md). 0.1-2.3° on seeds 0-9; the region's own PCA axes (the
    # paper's frame) were up to 9.5° off (seed 4).
    for f in figures:
        assert f.frame_off_line_deg <= 3.0, f


def test_boundary_covers_the_true_interface(figures: list[SeedFigures]) -> None:
    for f in figures:
        assert f.boundary_coverage >= 0.9, f


def test_boundary_lies_on_the_true_interface_where_it_is_attached(
    figures: list[SeedFigures],
) -> None:
    # The median point is on the interface: the offset is the flex's 0.8 mm vertex radius
    # (the rendered edge lies outside the vertex centres the ground truth gives).
    for f in figures:
        assert f.boundary_median <= 0.001, f


# Mean 0.68-0.91 mm on seeds 0-9 (2026-12-17). The floor is the flex's 0.8 mm vertex radius
# (median 0.80-0.81 mm). It was 0.97-1.30 mm while the precut fundus stretch, the free edge
# beside its liver-bed patch, counted as boundary; the extractor now ends the boundary where the
# bed begins (BoundaryParams.liver_bed_ends).
def test_boundary_mean_error_within_1mm(figures: list[SeedFigures]) -> None:
    for f in figures:
        assert f.boundary_mean <= 0.001, f


def test_sgbm_depth_error_at_working_distance(figures: list[SeedFigures]) -> None:
    for f in figures:
        assert 0.075 <= f.working_distance <= 0.125
        assert f.sgbm_median <= 0.0025, f
        assert f.sgbm_gallbladder_median <= 0.0025, f


# ------------------------------------------------------------------------------ instruments

#: Candidate tool positions relative to the interface's centre (camera frame): the first
#: where the anchor keypoint is visible is used (a seed's anatomy may hide one of them).
PCH_PLACES = [np.array([0.006, 0.0, -0.018]), np.array([0.0, 0.008, -0.02]),
              np.array([0.01, -0.008, -0.02])]
FBF_PLACE = np.array([-0.012, -0.005, -0.018])


def _anchor_index(instrument: Instrument) -> int:
    return KEYPOINTS[instrument].index(TIP_ANCHOR[instrument])


def _place_tools(backend: SimRunBackend) -> None:
    twin = backend.twin
    centre = np.median(twin.ground_truth.boundary(), axis=0)
    twin.psm("psm2").teleport(facing_pose(twin, "psm2", centre + FBF_PLACE, face="x"))
    twin.arms["psm2"].jaw.servo_jp(0.0)  # closed: the Center keypoint is inside the jaws
    for place in PCH_PLACES:
        twin.psm("psm1").teleport(facing_pose(twin, "psm1", centre + place))
        twin.clock.sleep_until(twin.clock.now() + 0.3)
        keypoints = twin.camera.capture().keypoints
        assert keypoints is not None
        if np.isfinite(keypoints["pch"][_anchor_index(Instrument.PCH)]).all():
            return
    pytest.fail("no candidate place shows the PCH's CentralScrew")


@dataclass
class TipRun:
    errors: dict[str, list[float]]
    bias: dict[str, KinematicBiasEstimator]
    origin_residual: list[float]  # |tracked anchor - kinematic tool origin|, PCH
    true_residual: dict[str, np.ndarray]  # true anchor - kinematic anchor, camera frame


def _track(backend: SimRunBackend, frames: int) -> TipRun:
    twin, service = backend.twin, backend.perception
    assert isinstance(service, PerceptionService)
    arms = {"pch": "psm1", "fbf": "psm2"}
    run = TipRun({"pch": [], "fbf": []}, {k: KinematicBiasEstimator() for k in arms}, [], {})
    start = twin.clock.now()
    for k in range(frames):
        twin.clock.sleep_until(start + 0.1 * (k + 1))
        scene = service.latest()
        assert scene is not None
        assert scene.sequence >= k + 1
        truth = twin.ground_truth.keypoints_3d()
        for tool, arm in arms.items():
            instrument = Instrument(tool)
            estimate = scene.instruments[tool]
            true_anchor = truth[tool][_anchor_index(instrument)]
            # Like with like: the kinematic anchor is measured_cp ∘ anchor offset, in the
            # camera frame through the registration.
            measured = twin.arms[arm].measured_cp().value
            to_camera = twin.registrations[arm].inverse()
            kinematic = to_camera.apply(measured.apply(backend.anchor_offsets[tool]))
            run.true_residual[tool] = true_anchor - kinematic
            run.bias[tool].update(estimate.tip, kinematic, estimate.tip_state)
            if estimate.tip is not None:
                run.errors[tool].append(float(np.linalg.norm(estimate.tip - true_anchor)))
                if tool == "pch":
                    origin = to_camera.apply(measured.position)
                    run.origin_residual.append(float(np.linalg.norm(estimate.tip - origin)))
    return run


@pytest.fixture(scope="module", params=[1, 2, 3], ids=lambda s: f"seed{s}")
def depth_run(request: pytest.FixtureRequest) -> Iterator[TipRun]:
    backend = create({"cloud": "depth"}, request.param)
    try:
        _place_tools(backend)
        yield _track(backend, 20)
    finally:
        backend.close()


def test_tracked_tips_within_2mm_on_rendered_depth(depth_run: TipRun) -> None:
    for tool, errors in depth_run.errors.items():
        assert len(errors) >= 15, tool  # tracked on (almost) every frame
        last = errors[9:]  # after ~10 frames
        print(f"\n{tool}: tip error after 10 frames, max {max(last) * 1e3:.2f} mm")
        assert max(last) <= 0.002, (tool, last)


def test_kinematic_bias_converges_to_the_twins_bias(depth_run: TipRun) -> None:
    estimate = depth_run.bias["pch"].estimate
    assert estimate.converged
    assert estimate.bias is not None
    truth = depth_run.true_residual["pch"]
    deviation = float(np.linalg.norm(estimate.bias - truth))
    norm = float(np.linalg.norm(estimate.bias))
    print(f"\npch bias {norm * 1e3:.2f} mm (twin: 3 mm, 2 deg; true residual "
          f"{np.linalg.norm(truth) * 1e3:.2f} mm), off by {deviation * 1e3:.2f} mm")
    assert deviation <= 0.0005
    assert abs(norm - 0.003) <= 0.0005  # 3 mm translation; the 2° rotation moves the anchor
    # Comparing with the tool origin instead would show the 6.5 mm anchor offset as "bias".
    assert min(depth_run.origin_residual) >= 0.004


def test_tracked_pch_tip_within_2mm_on_sgbm() -> None:
    for seed in (1, 2):
        backend = create({"cloud": "stereo"}, seed)
        try:
            _place_tools(backend)
            run = _track(backend, 10)
        finally:
            backend.close()
        errors = run.errors["pch"]
        print(f"\nseed {seed}: SGBM pch tip error, last {errors[-1] * 1e3:.2f} mm")
        assert len(errors) >= 8
        assert errors[-1] <= 0.002


def test_same_seed_same_scenes() -> None:
    def scenes(seed: int) -> list[tuple[bytes, bytes, str]]:
        backend = create({"cloud": "depth"}, seed)
        try:
            _place_tools(backend)
            out = []
            service = backend.perception
            assert isinstance(service, PerceptionService)
            for _ in range(4):
                backend.twin.clock.sleep_until(backend.twin.clock.now() + 0.1)
                scene = service.latest()
                assert scene is not None
                tip = scene.instruments["pch"].tip
                out.append((scene.boundary_points.tobytes(),
                            b"" if tip is None else tip.tobytes(), repr(scene.errors)))
            return out
        finally:
            backend.close()

    assert scenes(2) == scenes(2)


def test_pipeline_runs_on_a_bare_twin_camera() -> None:
    """The pipeline needs nothing of the executive backend: camera + clock suffice."""
    with create_twin(seed=0) as twin:
        pipeline = PerceptionPipeline(twin.camera.calibration, None, None, cloud="depth")
        scene = pipeline.process(twin.camera.capture(), twin.clock)
    assert "segmentation: no backend configured" in scene.errors
    assert scene.cloud is not None
    assert not scene.instruments


@pytest.mark.parametrize("seed", [1, 2])
def test_fbf_tip_with_jaws_open_and_closed(seed: int) -> None:
    """``Center`` lies between the jaws: open, the tissue behind them is under it.

    Lifted from the FBF's own pixels, it is NaN there (the track coasts, then is lost) and
    never a tissue depth: a tracked tip is within 2 mm, a confirmed one never 5 mm off.
    """
    from perception.scene import TrackState

    backend = create({"cloud": "depth"}, seed)
    try:
        _place_tools(backend)
        twin, service = backend.twin, backend.perception
        assert isinstance(service, PerceptionService)
        index = _anchor_index(Instrument.FBF)
        errors: dict[float, list[float]] = {0.0: [], 0.6: [], 0.1: []}
        start = twin.clock.now()
        k = 0
        for jaw in (0.0, 0.6, 0.1, 0.0):
            twin.arms["psm2"].jaw.servo_jp(jaw)
            for _ in range(8):
                k += 1
                twin.clock.sleep_until(start + 0.1 * k)
                scene = service.latest()
                assert scene is not None
                estimate = scene.instruments["fbf"]
                truth = twin.ground_truth.keypoints_3d()["fbf"][index]
                if estimate.tip is None:
                    continue
                error = float(np.linalg.norm(estimate.tip - truth))
                errors.setdefault(jaw, []).append(error)
                if estimate.tip_state is TrackState.CONFIRMED:
                    assert error <= 0.005, (jaw, error)
                assert error <= 0.002, (jaw, estimate.tip_state, error)
        print(f"\nseed {seed}: fbf tip errors by jaw angle (mm): " + ", ".join(
            f"{jaw}: n={len(e)} max={max(e) * 1e3:.2f}" if e else f"{jaw}: n=0"
            for jaw, e in errors.items()))
        assert len(errors[0.0]) >= 10  # closed: tracked
    finally:
        backend.close()
