"""Run metrics, measured the way the paper measures them (Table IV), and beyond.

Per round (a pass of a ``repeat`` node, DESIGN §7):

* ``rmse_mm`` — the boundary's consistency: every boundary point of every Scene during the
  round, a smoothing cubic spline fitted to them (parametrised along their principal axis),
  and the RMSE of the points about it. The paper: "We fitted a cubic spline to the recorded
  boundary points … computing the residual mean squared error (RMSE) between the points and the
  fitted curve."
* ``scene_rmse_mm`` — not the paper's: the median over the round's Scenes of each Scene's own
  RMSE about its own spline, the boundary's roughness within one view. What ``rmse_mm`` holds
  beyond it is the boundary moving during the round: in the twin, the freed edge that springs
  back toward the forceps as attachments are cut and goes on being seen beside the liver
  (seed 30's first round: ``rmse_mm`` 4.2, ``scene_rmse_mm`` 0.5, the attached vertices
  themselves still to 0.12 mm; docs/status.md, thirteenth session).
* ``cut_rmse_mm`` — ``rmse_mm`` over the Scenes that arrived while a skill that requests
  energy ran (the cut itself, as ``cut_s`` below). The paper records the boundary during "one
  full boundary dissection"; a pass of the main tree's repeat also tugs the sac to feel for
  attachments (16 mm: the whole boundary moves), re-tensions and approaches: ``make run``'s
  seed 30 pools 5.5 mm over its feel's pass, which cuts nothing, and 1.0–3.3 mm over its cuts
  (fourteenth session, docs/status.md).
* ``followed_rmse_mm`` — ``rmse_mm`` over the boundary the hook actually followed: per new
  Scene while a skill that follows the boundary runs (``follow_boundary``), the points it chose
  its targets among (:meth:`executive.skill.Skill.followed_boundary`). The paper's follower
  took its targets from all of its boundary; ours, with ``dissected``, only from the
  stretches the dissection map may still count attached (not cut over, not moved off where
  the boundary was mapped attached: ``skills.dissection_map``). The Scene's boundary also
  holds freed edge lying beside the liver, which perception alone cannot tell from
  attachment and which the hook does not follow (held-out builtin 196's fourth round: 2.73 mm
  over the cut's Scenes, 0.51 mm over the points the map counts attached; twentieth session,
  docs/status.md). ``cut_rmse_mm`` keeps the Scene's whole boundary; both are reported.
* ``distance_mm`` — the PCH's travel during the round (sum of tick-to-tick displacements of its
  estimated true tip).
* ``duration_s`` — run-clock time of the round.
* ``cut_s`` and ``cut_distance_mm`` — the same two while a skill that requests energy runs
  (``energize``, in parallel with ``follow_boundary`` in the main tree): the paper's "travel
  distance of the PCH during dissection" and time of "one full boundary dissection". A pass of
  the main tree's repeat also observes, re-tensions, approaches the start and feels, which
  the paper's trials did not (seed 30's first pass: 173 mm in 43 s, of which the cut itself
  is a part; docs/status.md, thirteenth session).

Overall: ``rounds``, ``energy_on_s``, ``operator_interventions``, ``outcome``, and from a ground
truth when the backend has one (the twin): ``separation_fraction`` (1 − attached fraction),
``collateral_mm2``, and ``tip_error_mm`` — the mean distance between the tip the *executive*
believes (kinematics + estimated bias, or raw kinematics with ``--no-visual-correction``) and
the true tip: the error that decides where the hook actually cuts. ``tracked_tip_error_mm`` is
vision's own error, for comparison. Metrics that need ground truth are ``null`` without it;
none is ever estimated from something else.

The collector runs after every tick (``Runner.on_tick``); it only reads.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
from py_trees.common import Status
from scipy.interpolate import make_smoothing_spline

from executive.geometry import Pose
from executive.runtime import Runtime
from executive.skill import Skill
from perception.scene import Scene

FloatArray = npt.NDArray[np.float64]


@runtime_checkable
class GroundTruthSource(Protocol):
    """What the metrics read from a backend's ground truth (the twin provides it)."""

    @property
    def attached_fraction(self) -> float: ...

    @property
    def collateral_area_mm2(self) -> float: ...

    @property
    def attached(self) -> npt.NDArray[np.bool_]: ...

    def instrument_pose(self, tool: str) -> Pose: ...


#: Slices along the boundary's axis whose means the spline is fitted to (60 mm / 100: 0.6 mm).
SPLINE_BINS = 100


def spline_rmse(points: npt.ArrayLike) -> float | None:
    """RMSE of ``points`` (N, 3) about a smoothing cubic spline along their principal axis.

    In the points' principal frame (t along the first axis), the two cross coordinates are each
    fitted as a smoothing spline of t, with the smoothing chosen by generalised
    cross-validation (scipy), so the spline follows the boundary's shape but not the scatter
    between Scenes; the residual of a point is its distance across the axis from the spline
    (scatter *along* a boundary is no inconsistency of it). ``None`` for fewer than 8 points or
    when scipy finds the fit ill-posed.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 8:
        return None
    centred = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    local = centred @ vt.T  # columns: along, across 1, across 2
    t = local[:, 0]
    # Unit-scale abscissa and values: the smoothing parameter search is numerically fragile on
    # millimetre-spaced abscissae in metres.
    span = float(t.max() - t.min()) or 1.0
    s = (t - t.min()) / span
    # A round records every boundary point of every Scene (tens of thousands, many abscissae a
    # hair apart), on which scipy's GCV search is ill-posed: fit to the means of at most
    # SPLINE_BINS equal slices along the axis, weighted by how many points each holds. Every
    # point still counts in the RMSE, against the spline.
    bins = np.minimum((s * SPLINE_BINS).astype(int), SPLINE_BINS - 1)
    counts = np.bincount(bins, minlength=SPLINE_BINS)
    used = counts > 0
    if used.sum() < 8:
        return None
    s_fit = np.bincount(bins, weights=s, minlength=SPLINE_BINS)[used] / counts[used]
    weights = counts[used].astype(np.float64)
    squared = np.zeros(len(p))
    for axis in (1, 2):
        values = local[:, axis] / span
        v_fit = np.bincount(bins, weights=values, minlength=SPLINE_BINS)[used] / counts[used]
        try:
            spline = make_smoothing_spline(s_fit, v_fit, w=weights)
        except ValueError:
            # scipy refuses an ill-posed fit: no spline, so no RMSE — never a number made up
            # from a failed fit.
            return None
        squared += ((values - spline(s)) * span) ** 2
    return float(np.sqrt(np.mean(squared)))


@dataclass
class RoundRecord:
    index: int
    label: str
    start: float
    end: float | None = None
    boundary_points: list[FloatArray] = field(default_factory=list)
    cut_boundary_points: list[FloatArray] = field(default_factory=list)  # while cutting
    followed_points: list[FloatArray] = field(default_factory=list)  # what the hook followed
    distance: float = 0.0
    cut_time: float = 0.0
    cut_distance: float = 0.0

    def summary(self) -> dict[str, Any]:
        points = np.concatenate(self.boundary_points) if self.boundary_points else np.zeros((0, 3))
        rmse = spline_rmse(points)
        per_scene = [r for r in map(spline_rmse, self.boundary_points) if r is not None]
        cut = spline_rmse(np.concatenate(self.cut_boundary_points)
                          if self.cut_boundary_points else np.zeros((0, 3)))
        followed = spline_rmse(np.concatenate(self.followed_points)
                               if self.followed_points else np.zeros((0, 3)))
        return {
            "round": self.index,
            "rmse_mm": None if rmse is None else round(rmse * 1e3, 4),
            "scene_rmse_mm": round(float(np.median(per_scene)) * 1e3, 4) if per_scene else None,
            "cut_rmse_mm": None if cut is None else round(cut * 1e3, 4),
            "followed_rmse_mm": None if followed is None else round(followed * 1e3, 4),
            "distance_mm": round(self.distance * 1e3, 3),
            "duration_s": None if self.end is None else round(self.end - self.start, 3),
            "cut_s": round(self.cut_time, 3),
            "cut_distance_mm": round(self.cut_distance * 1e3, 3),
            "boundary_samples": len(points),
        }


class MetricsCollector:
    """Collects per-round and overall metrics from a running executive.

    Args:
        runtime: the run's runtime (Scenes, arms, visual corrections, energy, rounds).
        dissect_arm: the arm whose travel is the round's distance (PCH, ``psm1``).
        instruments: arm name → instrument name, for tip errors.
        ground_truth: the backend's ground truth, if it has one.
    """

    def __init__(
        self,
        runtime: Runtime,
        *,
        dissect_arm: str = "psm1",
        instruments: dict[str, str] | None = None,
        ground_truth: GroundTruthSource | None = None,
    ) -> None:
        self.runtime = runtime
        self.dissect_arm = dissect_arm
        self.instruments = instruments or {"psm1": "pch", "psm2": "fbf"}
        self.ground_truth = ground_truth
        self.rounds: list[RoundRecord] = []
        self._last_scene: float | None = None
        self._last_tip: FloatArray | None = None
        self._tip_errors: list[float] = []
        self._tracked_errors: list[float] = []
        self._energy_skills: list[Skill[Any]] | None = None
        self._skills: list[Skill[Any]] | None = None
        self._last_tick: float | None = None
        runtime.add_round_listener(self._on_round)

    def _on_round(self, index: int, label: str) -> None:
        now = self.runtime.clock.now()
        if self.rounds and self.rounds[-1].end is None:
            self.rounds[-1].end = now
        self.rounds.append(RoundRecord(index, label, now))
        self._last_tip = self._estimated_tip(self.dissect_arm)  # travel counts from here

    def close_round(self) -> None:
        if self.rounds and self.rounds[-1].end is None:
            self.rounds[-1].end = self.runtime.clock.now()

    def on_tick(self) -> None:
        scene = self.runtime.scene
        current = self.rounds[-1] if self.rounds and self.rounds[-1].end is None else None
        new_scene = scene is not None and scene.stamp != self._last_scene
        cutting = self._cutting()
        if new_scene and scene is not None:
            self._last_scene = scene.stamp
            if current is not None and scene.has_boundary:
                points = np.array(scene.boundary_points)
                current.boundary_points.append(points)
                if cutting:
                    current.cut_boundary_points.append(points)
            if current is not None:
                followed = self._followed(scene)
                if followed is not None:
                    current.followed_points.append(followed)
            self._record_tip_errors(scene)
        now = self.runtime.clock.now()
        if current is not None and cutting and self._last_tick is not None:
            current.cut_time += now - self._last_tick
        self._last_tick = now
        tip = self._estimated_tip(self.dissect_arm)
        if tip is not None:
            if current is not None and self._last_tip is not None:
                step = float(np.linalg.norm(tip - self._last_tip))
                current.distance += step
                if cutting:
                    current.cut_distance += step
            self._last_tip = tip

    def _tree_skills(self) -> list[Skill[Any]]:
        """The tree's skills (none before the runner has registered the tree)."""
        if self._skills is None:
            nodes = self.runtime.nodes()
            if not nodes:
                return []
            self._skills = [n for n in nodes.values() if isinstance(n, Skill)]
            self._energy_skills = [n for n in self._skills if n.requests_energy]
        return self._skills

    def _cutting(self) -> bool:
        """A skill that requests energy is running (its status after this tick)."""
        self._tree_skills()
        return any(n.status is Status.RUNNING for n in self._energy_skills or ())

    def _followed(self, scene: Scene) -> FloatArray | None:
        """The points a running boundary-following skill chose its targets among on this
        tick's Scene (``None``: none runs, or it has not read this Scene)."""
        for node in self._tree_skills():
            if node.status is not Status.RUNNING:
                continue
            followed = node.followed_boundary()
            if followed is not None and followed[0] == scene.stamp:
                return np.array(followed[1], dtype=np.float64).reshape(-1, 3)
        return None

    def _estimated_tip(self, arm: str) -> FloatArray | None:
        correction = self.runtime.visual.get(arm)
        if correction is not None:
            return np.asarray(correction.true_tip().position, dtype=np.float64)
        driver = self.runtime.arms.get(arm)
        if driver is None:
            return None
        return np.asarray(driver.measured_cp_camera().value.position, dtype=np.float64)

    def _record_tip_errors(self, scene: Scene) -> None:
        if self.ground_truth is None:
            return
        instrument = self.instruments.get(self.dissect_arm, "pch")
        true_tip = self.ground_truth.instrument_pose(instrument).position
        believed = self._estimated_tip(self.dissect_arm)
        if believed is not None:
            self._tip_errors.append(float(np.linalg.norm(believed - true_tip)))
        correction = self.runtime.visual.get(self.dissect_arm)
        tracked = correction.tracked(scene) if correction is not None else None
        if tracked is not None and correction is not None:
            true_anchor = self.ground_truth.instrument_pose(instrument).apply(
                correction.anchor_offset
            )
            self._tracked_errors.append(float(np.linalg.norm(tracked - true_anchor)))

    def summary(self, outcome: str, operator_interventions: int) -> dict[str, Any]:
        self.close_round()
        gt = self.ground_truth
        rounds = [r.summary() for r in self.rounds]
        rmses = [r["rmse_mm"] for r in rounds if r["rmse_mm"] is not None]
        scene_rmses = [r["scene_rmse_mm"] for r in rounds if r["scene_rmse_mm"] is not None]
        cut_rmses = [r["cut_rmse_mm"] for r in rounds if r["cut_rmse_mm"] is not None]
        followed = [r["followed_rmse_mm"] for r in rounds if r["followed_rmse_mm"] is not None]
        return {
            "outcome": outcome,
            "rounds": len(self.rounds),
            "per_round": rounds,
            "mean_rmse_mm": round(float(np.mean(rmses)), 4) if rmses else None,
            "mean_scene_rmse_mm": (round(float(np.mean(scene_rmses)), 4) if scene_rmses
                                   else None),
            "mean_cut_rmse_mm": round(float(np.mean(cut_rmses)), 4) if cut_rmses else None,
            "mean_followed_rmse_mm": (round(float(np.mean(followed)), 4) if followed
                                      else None),
            "separation_fraction": None if gt is None else round(1.0 - gt.attached_fraction, 4),
            # With ground truth, how many attachments still hold: a run the tree called
            # "succeeded" with any left is a false separation (the CLI says so).
            "attachments_holding": None if gt is None else int(np.count_nonzero(gt.attached)),
            "collateral_mm2": None if gt is None else round(gt.collateral_area_mm2, 3),
            "energy_on_s": round(self.runtime.energy.stats.total_on, 4),
            "tip_error_mm": _mean_mm(self._tip_errors),
            "tracked_tip_error_mm": _mean_mm(self._tracked_errors),
            "operator_interventions": operator_interventions,
        }


def _mean_mm(values: list[float]) -> float | None:
    return round(float(np.mean(values)) * 1e3, 3) if values else None
